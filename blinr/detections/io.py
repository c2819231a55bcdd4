"""nuScenes detection-results JSON: reading (validated against a sequence) and writing.

Format (nuScenes detection submission): ``{"meta": {...}, "results": {sample_token: [{"sample_token",
"translation" [x, y, z] (global), "size" [w, l, h], "rotation" [w, x, y, z], "velocity" [vx, vy],
"detection_name", "detection_score", "attribute_name"}]}}``.

Validation (errors name the file and the field):

- no token of the sequence at all (an empty ``results``, or a file for another scene or for other frames of
  this one): error;
- a token that is no sample of the sequence: a sample of the same scene outside the frames run (a
  ``--frames`` slice) or of another scene the database knows is skipped with a log line saying which;
  otherwise it is an unknown sample token (error);
- non-finite or malformed numbers, non-positive sizes, a zero quaternion: error; a quaternion whose norm is
  not 1 (beyond 1e-3) is normalised, with a log line;
- ``velocity`` [vx, vy] (m/s, global) is kept for the tracker; [NaN, NaN] means unknown; a file whose every velocity
  is [0, 0] carries none (logged, dropped);
- a key given twice in one object (e.g. a sample token in ``results``): error;
- samples of the sequence without an entry, or with an empty list: empty frames (logged).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

import numpy as np

from blinr.datasets.jsonfile import read_json
from blinr.datasets.types import Detection, Sequence
from blinr.frames import box7_from_nuscenes, nuscenes_from_box7
from blinr.io import atomic_write_json

log = logging.getLogger(__name__)


class DetectionFileError(ValueError):
    """A detection-results file that cannot be used as given."""


def _numbers(path, where: str, field: str, value: Any, n: int) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise DetectionFileError(f"{path}: {where}: field '{field}' must be a list of {n} numbers, got {value!r}")
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError, OverflowError):
        raise DetectionFileError(f"{path}: {where}: field '{field}' must be numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise DetectionFileError(f"{path}: {where}: field '{field}' is not finite: {value!r}")
    return out


def parse_detection(path, where: str, d: Any) -> Detection:
    """One detection-results entry -> :class:`Detection` (validated)."""
    if not isinstance(d, dict):
        raise DetectionFileError(f"{path}: {where}: expected an object, got {type(d).__name__}")
    for key in ("translation", "size", "rotation", "detection_name", "detection_score"):
        if key not in d:
            raise DetectionFileError(f"{path}: {where}: field '{key}' missing")
    t = _numbers(path, where, "translation", d["translation"], 3)
    s = _numbers(path, where, "size", d["size"], 3)
    if min(s) <= 0:
        raise DetectionFileError(f"{path}: {where}: field 'size' must be positive, got {s}")
    r = _numbers(path, where, "rotation", d["rotation"], 4)
    if sum(v * v for v in r) < 1e-12:
        raise DetectionFileError(f"{path}: {where}: field 'rotation' is a zero quaternion")
    try:
        score = float(d["detection_score"])
    except (TypeError, ValueError, OverflowError):
        raise DetectionFileError(
            f"{path}: {where}: field 'detection_score' must be a number, got {d['detection_score']!r}"
        ) from None
    if not math.isfinite(score):
        raise DetectionFileError(f"{path}: {where}: field 'detection_score' is not finite")
    vel = d.get("velocity")
    velocity = None
    if vel is not None:
        if not isinstance(vel, (list, tuple)) or len(vel) < 2:
            raise DetectionFileError(f"{path}: {where}: field 'velocity' must be [vx, vy], got {vel!r}")
        if not all(isinstance(v, float) and math.isnan(v) for v in vel[:2]):  # [NaN, NaN]: the devkit's "unknown"
            velocity = np.asarray(_numbers(path, where, "velocity", list(vel)[:2], 2))
    name = d["detection_name"]
    if not isinstance(name, str) or not name:
        raise DetectionFileError(f"{path}: {where}: field 'detection_name' must be a non-empty string")
    camera = d.get("camera")
    if camera is not None and not isinstance(camera, str):
        raise DetectionFileError(f"{path}: {where}: field 'camera' must be a camera name or null, got {camera!r}")
    box = box7_from_nuscenes(t, s, r)
    if not np.isfinite(box).all():  # finite but huge numbers (1e300) overflow in the conversion
        raise DetectionFileError(f"{path}: {where}: fields 'translation' / 'size' / 'rotation' out of range: {t} {s} {r}")
    return Detection(box=box, score=score, label=name, velocity=velocity, camera=camera)


def _check_tokens(path: Path, sequence: Sequence, results: dict, in_seq: list[str], outside: list[str]) -> None:
    """A file with no sample of the frames run is an error, naming what it holds instead."""
    if in_seq:
        return
    if not results:
        raise DetectionFileError(f"{path}: field 'results' is empty: no sample of sequence {sequence.name!r} has an entry")
    if outside:
        raise DetectionFileError(
            f"{path}: field 'results': its {len(outside)} sample(s) of {sequence.name!r} are all outside the "
            f"{len(sequence.frames)} frames run"
        )
    raise DetectionFileError(
        f"{path}: field 'results': none of its {len(results)} sample tokens belongs to sequence {sequence.name!r} "
        f"(first: {next(iter(results))!r}); is this a detections file for another scene?"
    )


def _drop_placeholder_velocities(path: Path, per_frame: list[list[Detection]]) -> None:
    """A file whose every velocity is exactly [0, 0] carries none (a detector without velocity head, or velocities
    stripped): they are dropped, with a log line, so that the tracker does not take every car to stand still."""
    dets = [d for frame in per_frame for d in frame]
    with_v = [d for d in dets if d.velocity is not None]
    if with_v and all(not np.any(d.velocity) for d in with_v):
        log.info("%s: every field 'velocity' is [0, 0]: the file carries no velocities; they are not used", path)
        for d in with_v:
            d.velocity = None


def read_detection_results(
    path: str | os.PathLike,
    sequence: Sequence,
    known_token: Callable[[str], bool] | None = None,
    scene_tokens: Collection[str] = (),
) -> tuple[list[list[Detection]], dict[str, Any]]:
    """Read a detection-results file for ``sequence``; returns (detections per frame, meta).

    ``known_token(token)`` tells whether a token not in the sequence is a sample of the database
    (then it is skipped); without it every such token is an error. ``scene_tokens``: every sample of the
    scene when ``sequence`` holds only some of its frames (those others are skipped, and said to be).
    """
    path = Path(path)
    data = read_json(path, "detections file", DetectionFileError)
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        raise DetectionFileError(f"{path}: field 'results' missing or not an object of sample_token -> list of detections")
    results: dict[str, Any] = data["results"]
    meta = data.get("meta") if isinstance(data.get("meta"), dict) else {}
    index = {f.token: i for i, f in enumerate(sequence.frames)}
    in_seq = [t for t in results if t in index]
    outside = [t for t in results if t not in index and t in scene_tokens]
    others = [t for t in results if t not in index and t not in scene_tokens]
    _check_tokens(path, sequence, results, in_seq, outside)
    unknown = [t for t in others if known_token is None or not known_token(t)]
    if unknown:
        raise DetectionFileError(
            f"{path}: field 'results': {len(unknown)} unknown sample token(s), e.g. {unknown[0]!r} (not in {sequence.name!r})"
        )
    if outside:
        log.info("%s: %d sample(s) of %s outside the %d frames run skipped", path, len(outside), sequence.name, len(index))
    if others:
        log.info("%s: %d sample(s) of other scenes skipped", path, len(others))
    per_frame: list[list[Detection]] = [[] for _ in sequence.frames]
    non_unit = []
    for tok in in_seq:
        entries = results[tok]
        if not isinstance(entries, list):
            raise DetectionFileError(f"{path}: results[{tok!r}] must be a list, got {type(entries).__name__}")
        dets = []
        for j, d in enumerate(entries):
            where = f"results[{tok!r}][{j}]"
            if isinstance(d, dict) and d.get("sample_token", tok) != tok:
                raise DetectionFileError(f"{path}: {where}: field 'sample_token' {d['sample_token']!r} differs from its key")
            dets.append(parse_detection(path, where, d))
            if abs(math.hypot(*(float(v) for v in d["rotation"])) - 1.0) > 1e-3:  # (v ** 2 overflows at 1e155)
                non_unit.append(where)
        per_frame[index[tok]] = dets
    _drop_placeholder_velocities(path, per_frame)
    if non_unit:
        log.warning("%s: field 'rotation' is not a unit quaternion in %d detection(s), e.g. %s; normalised",
                    path, len(non_unit), non_unit[0])
    missing = [f.index for f in sequence.frames if f.token not in results]
    if missing:
        log.warning(
            "%s: %d sample(s) of %s have no entry (frames %s); treated as empty", path, len(missing), sequence.name, missing[:10]
        )
    return per_frame, meta


def detection_json(sample_token: str, det: Detection) -> dict[str, Any]:
    nb = nuscenes_from_box7(det.box)
    out = {
        "sample_token": sample_token,
        "translation": nb["translation"],
        "size": nb["size"],
        "rotation": nb["rotation"],
        "velocity": [0.0, 0.0] if det.velocity is None else [float(v) for v in det.velocity[:2]],
        "detection_name": det.label,
        "detection_score": float(det.score),
        "attribute_name": "",
    }
    if det.camera is not None:
        out["camera"] = det.camera
    return out


def write_detection_results(
    path: str | os.PathLike, sequence: Sequence, per_frame: list[list[Detection]], meta: dict | None = None
) -> Path:
    """Write detections in the detection-results format (every sample gets an entry), atomically."""
    if len(per_frame) != len(sequence.frames):
        raise ValueError(f"{len(per_frame)} frames of detections for {len(sequence.frames)} samples")
    base = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    base.update(meta or {})
    results = {f.token: [detection_json(f.token, d) for d in dets] for f, dets in zip(sequence.frames, per_frame, strict=True)}
    return atomic_write_json(path, {"meta": base, "results": results})
