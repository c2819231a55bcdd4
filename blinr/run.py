"""Run folders: what ``blinr track`` writes and ``blinr explain`` / the Blender layer read.

Layout and record schema: ``docs/run_format.md``. In short::

    RUN/
      run.json                 # who made it and with which settings
      frames/000000.json ...   # one record per frame, written atomically when the frame completes
      meshes/  patches/        # optional assets referenced by the frame records
      tracking_results.json    # official nuScenes submission (KITTI: tracking_results.txt)
      metrics.json             # if evaluated

Resuming: a command re-run on the same folder with the same ``config`` skips the frames that
already have a record. A folder made by a different command or with a different ``config`` is
refused (:class:`RunFolderMismatch`) so that two runs never mix in one folder.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
import re
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from blinr import __version__
from blinr.datasets.jsonfile import read_json
from blinr.io import OutputExistsError, atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
_FRAME_RE = re.compile(r"^(\d{6,})\.json$")


class RunFolderMismatch(ValueError):
    """The folder holds a run made by another command or with other settings."""


class CorruptFrameRecord(ValueError):
    """A frame record that cannot be read back (damaged outside blinr: records are written atomically)."""


def to_jsonable(obj: Any) -> Any:
    """Turn numpy arrays/scalars, paths, tuples and dataclass-free containers into JSON types.

    Non-finite floats become ``None`` (JSON has no NaN)."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in a run record: {obj!r}")


class RunFolder:
    """A run folder on disk. Make one with :meth:`create` (new or resume) or :meth:`open` (read)."""

    def __init__(self, path: str | os.PathLike, meta: dict[str, Any]):
        self.path = Path(path)
        self.meta = meta

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        command: str,
        config: Mapping[str, Any],
        dataset: str | None = None,
        sequence: str | None = None,
        method: str | None = None,
        preset: str | None = None,
        cameras: list[str] | None = None,
        argv: list[str] | None = None,
        resume: bool = True,
    ) -> RunFolder:
        """Create ``path`` with a ``run.json``, or resume the run already there.

        ``command`` names the producer (e.g. ``"track nuscenes"``); ``config`` holds every
        setting that changes the frame records (inputs, method, preset, cameras, seed...). An
        existing run is resumed only when ``resume`` is true and both match; otherwise this
        raises :class:`RunFolderMismatch` (different run) or :class:`OutputExistsError`
        (``resume=False``, or a non-empty folder without ``run.json``).
        """
        path = Path(path)
        config = to_jsonable(dict(config))
        run_json = path / "run.json"
        if run_json.exists():
            old = cls.open(path)
            diffs = []
            if old.meta.get("command") != command:
                diffs.append(f"command {old.meta.get('command')!r} != {command!r}")
            old_cfg = old.meta.get("config", {})
            for key in sorted(set(old_cfg) | set(config)):
                if old_cfg.get(key) != config.get(key):
                    diffs.append(f"config.{key} {old_cfg.get(key)!r} != {config.get(key)!r}")
            if diffs:
                raise RunFolderMismatch(f"{run_json}: made by a different run ({'; '.join(diffs)}); choose another --out folder, "
                    "or rerun with the settings it was made with")
            if not resume:
                raise OutputExistsError(f"{path} already holds this run; resume it or choose another folder")
            done = old.completed_frames()
            log.info("resuming run in %s (%d frame records already there)", path, len(done))
            return old
        if path.exists() and any(path.iterdir()):
            raise OutputExistsError(f"{path} exists, is not empty and has no run.json; choose another --out folder")
        meta = {  # run.json first: a folder left by a failed create is empty (resumable), not "foreign"
            "schema_version": SCHEMA_VERSION,
            "blinr_version": __version__,
            "command": command,
            "command_line": list(sys.argv if argv is None else argv),
            "dataset": dataset,
            "sequence": sequence,
            "method": method,
            "preset": preset,
            "cameras": list(cameras) if cameras is not None else None,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "config": config,
        }
        atomic_write_json(run_json, to_jsonable(meta), indent=2)
        (path / "frames").mkdir(exist_ok=True)
        return cls(path, meta)

    @classmethod
    def open(cls, path: str | os.PathLike) -> RunFolder:
        """Open an existing run folder (reads ``run.json``)."""
        path = Path(path)
        run_json = path / "run.json"
        if not run_json.is_file() and path.is_dir():
            inner = sorted(p.name for p in path.iterdir() if (p / "run.json").is_file())
            if inner:  # e.g. a `blinr demo` folder, which holds one run folder per method
                raise FileNotFoundError(
                    f"{path} is not a run folder (no run.json); it holds the run folders {', '.join(inner)}: "
                    f"pass one of them, e.g. {path / inner[0]}"
                )
        meta = read_json(run_json, "run.json (is this a run folder?)")
        if not isinstance(meta, dict) or "command" not in meta:
            raise ValueError(f"{run_json}: field 'command' missing")
        if int(meta.get("schema_version", 0)) > SCHEMA_VERSION:
            ver = meta.get("schema_version")
            raise ValueError(f"{run_json}: schema_version {ver} is newer than this blinr ({SCHEMA_VERSION})")
        return cls(path, meta)

    # ------------------------------------------------------------------ frames
    @property
    def frames_dir(self) -> Path:
        return self.path / "frames"

    @property
    def meshes_dir(self) -> Path:
        return self.path / "meshes"

    @property
    def patches_dir(self) -> Path:
        return self.path / "patches"

    def frame_path(self, frame_index: int) -> Path:
        return self.frames_dir / f"{int(frame_index):06d}.json"

    def write_frame(self, record: Mapping[str, Any]) -> Path:
        """Write one frame record atomically (``frames/NNNNNN.json`` from ``record['frame_index']``)."""
        if "frame_index" not in record:
            raise ValueError("frame record: field 'frame_index' missing")
        idx = record["frame_index"]
        if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or idx < 0:
            raise ValueError(f"frame record: 'frame_index' must be a non-negative integer, got {idx!r}")
        data = to_jsonable(record)
        return atomic_write_json(self.frame_path(int(idx)), data)

    def read_frame(self, frame_index: int) -> dict[str, Any]:
        """The record of ``frame_index``; :class:`CorruptFrameRecord` if it is not a readable JSON object of that frame."""
        p = self.frame_path(frame_index)
        try:
            rec = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CorruptFrameRecord(f"{p}: unreadable frame record ({exc})") from None
        if not isinstance(rec, dict) or rec.get("frame_index") != frame_index:
            raise CorruptFrameRecord(f"{p}: unreadable frame record (not a JSON object with frame_index {frame_index})")
        return rec

    def set_aside(self, frame_index: int) -> Path:
        """Rename a damaged frame record to ``NNNNNN.json.corrupt`` (kept for the user; no longer a record, so
        the frame counts as not done). Returns the new path."""
        src = self.frame_path(frame_index)
        dst = src.with_name(src.name + ".corrupt")
        n = 1
        while dst.exists():
            dst, n = src.with_name(f"{src.name}.corrupt{n}"), n + 1
        src.rename(dst)
        return dst

    def has_frame(self, frame_index: int) -> bool:
        return self.frame_path(frame_index).is_file()

    def completed_frames(self) -> list[int]:
        """Frame indices with a record, sorted (temp files of interrupted writes are ignored)."""
        if not self.frames_dir.is_dir():
            return []
        out = []
        for p in self.frames_dir.iterdir():
            m = _FRAME_RE.match(p.name)
            if m:
                out.append(int(m.group(1)))
        return sorted(out)

    def iter_frames(self) -> Iterator[dict[str, Any]]:
        for i in self.completed_frames():
            yield self.read_frame(i)

    # ------------------------------------------------------------------ other files
    def write_json(self, name: str, obj: Any, indent: int | None = None) -> Path:
        """Write a top-level JSON file (``tracking_results.json``, ``metrics.json``) atomically."""
        return atomic_write_json(self.path / name, to_jsonable(obj), indent=indent)

    def write_text(self, name: str, text: str) -> Path:
        return atomic_write_text(self.path / name, text)

    def read_json(self, name: str) -> Any:
        return json.loads((self.path / name).read_text())
