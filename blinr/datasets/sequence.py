"""blinr's own sequence format (synthetic data, fabricated tests): reader and writer.

Layout and fields: ``docs/sequence_format.md``. One folder::

    SEQ/
      sequence.json            # format "blinr-sequence", format_version 1, name, frames[...]
      images/<camera>/NNNNNN.png   (optional; paths in sequence.json are relative to SEQ/)

Each frame: ``index``, ``timestamp`` (s), ``token``, ``T_ego_to_world`` (4x4), ``cameras``
(``name, K, T_world_to_cam, width, height, image_path``), ``annotations`` (``box`` BOX7,
``label``, ``instance_id``, ``num_pts``, ``visibility``) and optionally ``detections`` (``box``,
``score``, ``label``, ``camera``). Extra keys anywhere are kept by producers and ignored here, so
the synthetic job's ``blinr-synth`` folders (same frame layout plus masks) read as well.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from blinr.datasets.jsonfile import read_json
from blinr.datasets.types import Annotation, Detection, Frame, Sequence, detection_record
from blinr.io import atomic_write_json, check_new_output
from blinr.scene import Camera, camera_record

FORMAT = "blinr-sequence"
FORMAT_VERSION = 1
ACCEPTED_FORMATS = (FORMAT, "blinr-synth")


class SequenceFormatError(ValueError):
    pass


def _arr(path, where: str, field: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise SequenceFormatError(f"{path}: {where}: field '{field}' must be numbers") from None
    if a.shape != shape:
        raise SequenceFormatError(f"{path}: {where}: field '{field}' must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise SequenceFormatError(f"{path}: {where}: field '{field}' is not finite")
    return a


def _int(path, where: str, field: str, value: Any) -> int:
    try:
        return int(value)
    except (TypeError, ValueError, OverflowError):
        raise SequenceFormatError(f"{path}: {where}: field '{field}' must be an integer, got {value!r}") from None


def _float(path, where: str, field: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise SequenceFormatError(f"{path}: {where}: field '{field}' must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise SequenceFormatError(f"{path}: {where}: field '{field}' is not finite")
    return v


def _objects(path, where: str, field: str, value: Any) -> list[dict[str, Any]]:
    """``value`` as a list of objects (field ``field`` of ``where``)."""
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise SequenceFormatError(f"{path}: {where}: field '{field}' must be a list of objects")
    return value


def _optional_str(path, where: str, field: str, value: Any) -> str | None:
    if value is not None and not isinstance(value, str):
        raise SequenceFormatError(f"{path}: {where}: field '{field}' must be a string or null, got {value!r}")
    return value


def _box(path, where: str, value: Any) -> np.ndarray:
    b = _arr(path, where, "box", value, (7,))
    if (b[3:6] <= 0).any():
        raise SequenceFormatError(f"{path}: {where}: field 'box' has a non-positive size {b[3:6].tolist()}")
    return b


def read_sequence(folder: str | os.PathLike) -> tuple[Sequence, list[list[Detection]] | None]:
    """Read a sequence folder; returns the sequence and its detections (None if it has none)."""
    folder = Path(folder)
    path = folder / "sequence.json" if folder.is_dir() or not folder.suffix else folder
    doc = read_json(path, "sequence file (sequence.json of a blinr sequence folder)", SequenceFormatError)
    return sequence_from_doc(doc, path)


def _check_header(doc: Any, path: Path) -> None:
    """``format`` is one we read, ``format_version`` an integer not newer than ours, ``frames`` a list."""
    if not isinstance(doc, dict) or doc.get("format") not in ACCEPTED_FORMATS:
        got = doc.get("format") if isinstance(doc, dict) else None
        raise SequenceFormatError(f"{path}: field 'format' must be one of {ACCEPTED_FORMATS}, got {got!r}")
    try:
        version = int(doc.get("format_version", 1))
    except (TypeError, ValueError, OverflowError):
        raise SequenceFormatError(
            f"{path}: field 'format_version' must be an integer, got {doc.get('format_version')!r}"
        ) from None
    if version > FORMAT_VERSION:
        raise SequenceFormatError(
            f"{path}: format_version {doc.get('format_version')} is newer than this blinr ({FORMAT_VERSION})"
        )
    if not isinstance(doc.get("frames"), list):
        raise SequenceFormatError(f"{path}: field 'frames' missing or not a list")


def _camera(path: Path, w: str, c: dict, folder: Path) -> Camera:
    """One ``cameras[j]`` record (``scene.camera_record``'s layout); image paths relative to ``folder``."""
    img = _optional_str(path, w, "image_path", c.get("image_path"))
    try:
        return Camera(
            str(c["name"]),
            _arr(path, w, "K", c["K"], (3, 3)),
            _arr(path, w, "T_world_to_cam", c["T_world_to_cam"], (4, 4)),
            _int(path, w, "width", c["width"]),
            _int(path, w, "height", c["height"]),
            (folder / img) if img else None,
        )
    except KeyError as exc:
        raise SequenceFormatError(f"{path}: {w}: field {exc} missing") from None
    except ValueError as exc:
        if isinstance(exc, SequenceFormatError):
            raise
        raise SequenceFormatError(f"{path}: {w}: {exc}") from None


def _annotation(path: Path, w: str, a: dict) -> Annotation:
    """One ``annotations[j]`` record: BOX7 in the world frame, label, instance id, optional points / visibility."""
    if "label" not in a or "instance_id" not in a:
        raise SequenceFormatError(f"{path}: {w}: fields 'label' and 'instance_id' are required")
    return Annotation(
        _box(path, w, a.get("box")),
        str(a["label"]),
        str(a["instance_id"]),
        _int(path, w, "num_pts", a.get("num_pts", -1)),
        _int(path, w, "visibility", a.get("visibility", -1) if a.get("visibility") is not None else -1),
        str(a.get("category", "")),
    )


def _detection(path: Path, w: str, d: dict) -> Detection:
    """One ``detections[j]`` record (``datasets.types.detection_record``'s layout)."""
    if d.get("score") is None:
        raise SequenceFormatError(f"{path}: {w}: field 'score' missing or not finite")
    score = _float(path, w, "score", d["score"])
    camera = _optional_str(path, w, "camera", d.get("camera"))
    vel = d.get("velocity")
    if vel is not None and (not isinstance(vel, list) or len(vel) != 2):
        raise SequenceFormatError(f"{path}: {w}: field 'velocity' must be [vx, vy] (m/s) or absent, got {vel!r}")
    velocity = None if vel is None else np.array([_float(path, w, "velocity", v) for v in vel])
    return Detection(_box(path, w, d.get("box")), score, str(d.get("label", "car")), velocity=velocity, camera=camera)


def _frame(path: Path, k: int, f: Any, folder: Path) -> tuple[Frame, list[Detection] | None]:
    """``frames[k]``: the frame and its detections (None when the record has no ``detections`` field)."""
    where = f"frames[{k}]"
    if not isinstance(f, dict):
        raise SequenceFormatError(f"{path}: {where}: expected an object, got {type(f).__name__}")
    for key in ("index", "timestamp", "token"):
        if key not in f:
            raise SequenceFormatError(f"{path}: {where}: field '{key}' missing")
    ts = _float(path, where, "timestamp", f["timestamp"])
    cams = [
        _camera(path, f"{where}.cameras[{j}]", c, folder)
        for j, c in enumerate(_objects(path, where, "cameras", f.get("cameras", [])))
    ]
    anns = [
        _annotation(path, f"{where}.annotations[{j}]", a)
        for j, a in enumerate(_objects(path, where, "annotations", f.get("annotations", [])))
    ]
    dets = None
    if f.get("detections") is not None:
        records = _objects(path, where, "detections", f["detections"])
        dets = [_detection(path, f"{where}.detections[{j}]", d) for j, d in enumerate(records)]
    t_ego = _arr(path, where, "T_ego_to_world", f.get("T_ego_to_world", np.eye(4).tolist()), (4, 4))
    return Frame(_int(path, where, "index", f["index"]), ts, str(f["token"]), cams, t_ego, anns), dets


def sequence_from_doc(doc: Any, path: Path) -> tuple[Sequence, list[list[Detection]] | None]:
    """The sequence (and detections) of a parsed ``sequence.json`` document; ``path`` is where it is (or will be)
    written: image paths are relative to its folder, and errors name it."""
    path = Path(path)
    folder = path.parent
    _check_header(doc, path)
    frames, dets_all, any_dets = [], [], False
    for k, f in enumerate(doc["frames"]):
        frame, dets = _frame(path, k, f, folder)
        any_dets = any_dets or dets is not None
        dets_all.append(dets or [])
        frames.append(frame)
    tokens = [f.token for f in frames]
    if len(set(tokens)) != len(tokens):
        dup = next(t for t in tokens if tokens.count(t) > 1)
        raise SequenceFormatError(f"{path}: field 'token': duplicate token {dup!r}")
    try:
        seq = Sequence(str(doc.get("name", folder.name)), frames)
    except ValueError as exc:
        raise SequenceFormatError(f"{path}: {exc}") from None
    return seq, (dets_all if any_dets else None)


def _rel(p: Path | None, folder: Path) -> str | None:
    if p is None:
        return None
    try:
        return str(Path(p).resolve().relative_to(folder.resolve()))
    except ValueError:
        return str(Path(p).resolve())


def write_sequence(
    folder: str | os.PathLike,
    sequence: Sequence,
    detections: list[list[Detection]] | None = None,
    extra: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``folder/sequence.json`` (images are not copied: image paths inside the folder are
    stored relative to it, others absolute)."""
    folder = Path(folder)
    check_new_output(folder / "sequence.json", overwrite)
    if detections is not None and len(detections) != len(sequence.frames):
        raise ValueError(f"{len(detections)} frames of detections for {len(sequence.frames)} frames")
    frames = []
    for i, f in enumerate(sequence.frames):
        rec = {
            "index": f.index,
            "timestamp": f.timestamp,
            "token": f.token,
            "T_ego_to_world": np.asarray(f.T_ego_to_world).tolist(),
            "cameras": [camera_record(c, _rel(c.image_path, folder)) for c in f.cameras],
            "annotations": [
                {
                    "box": [float(v) for v in a.box],
                    "label": a.label,
                    "instance_id": a.instance_id,
                    "num_pts": a.num_pts,
                    "visibility": a.visibility,
                    **({"category": a.category} if a.category else {}),
                }
                for a in f.annotations
            ],
        }
        if detections is not None:
            rec["detections"] = [detection_record(d) for d in detections[i]]
        frames.append(rec)
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "name": sequence.name, **(extra or {}), "frames": frames}
    return atomic_write_json(folder / "sequence.json", doc, indent=1)
