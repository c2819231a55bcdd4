"""How far reported boxes are from the truth, beside the detections they came from (docs/benchmarks.md, "Joint
estimate").

For every reported track that was matched to a detection in a frame, the detection's ground-truth car (the nearest
annotation of the class within ``gate`` metres, bird's-eye) gives two errors: the track's reported box against it, and
the detection's own box against it. Cars are split into parked and moving by the truth's own speed (its centre's
displacement between neighbouring frames, ``moving_speed`` m/s). The ratio of the medians says whether tracking made
the 3D estimate better (< 1) or worse than the detector's.

Centre errors are bird's-eye distances (m); size errors the mean of |l/l_gt - 1|, |w/w_gt - 1|, |h/h_gt - 1|.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from typing import Any

import numpy as np

from blinr.datasets.motion import annotation_velocities
from blinr.datasets.types import Detection, Sequence


def gt_speeds(sequence: Sequence, label: str = "car") -> dict[tuple[int, str], float]:
    """Speed (m/s, bird's-eye) of every annotation of ``label``, keyed by (frame index, instance id): the centre's
    displacement to the neighbouring frames where the instance is annotated."""
    return {k: float(np.linalg.norm(v)) for k, v in annotation_velocities(sequence, label).items()}


def _size_error(box: np.ndarray, gt: np.ndarray) -> float:
    return float(np.mean(np.abs(np.asarray(box[3:6]) / np.asarray(gt[3:6]) - 1.0)))


def reported_box_errors(sequence: Sequence, detections: Seq[Seq[Detection]], reported: Seq[Seq[Any]],
                        label: str = "car", gate: float = 3.0, moving_speed: float = 0.5) -> list[dict[str, Any]]:
    """One row per (frame, matched reported track): ``track`` and ``detection`` centre errors (m), their size
    errors, ``moving`` (the truth's speed > ``moving_speed`` m/s), ``range`` (m from the ego)."""
    speeds = gt_speeds(sequence, label)
    rows = []
    for frame, dets, tracks in zip(sequence.frames, detections, reported, strict=True):
        gts = [a for a in frame.annotations if a.label == label]
        if not gts:
            continue
        g = np.array([a.box for a in gts], dtype=float)
        ego = np.asarray(frame.T_ego_to_world, dtype=float)[:2, 3]
        for t in tracks:
            di = getattr(t, "detection_index", None)
            if di is None or not 0 <= di < len(dets) or getattr(t, "state", "tracked") not in ("tracked", "new"):
                continue
            det = np.asarray(dets[di].box, dtype=float)
            d = np.linalg.norm(g[:, :2] - det[:2], axis=1)
            k = int(d.argmin())
            if d[k] > gate:
                continue
            box = np.asarray(t.box, dtype=float)
            rows.append({"frame": frame.index, "instance": gts[k].instance_id,
                         "moving": speeds.get((frame.index, gts[k].instance_id), 0.0) > moving_speed,
                         "range": float(np.linalg.norm(g[k, :2] - ego)),
                         "track": float(np.linalg.norm(box[:2] - g[k, :2])), "detection": float(d[k]),
                         "track_size": _size_error(box, g[k]), "detection_size": _size_error(det, g[k])})
    return rows


def summarise_box_errors(rows: Seq[dict[str, Any]]) -> dict[str, Any]:
    """Medians of the rows of :func:`reported_box_errors` for all, parked and moving cars, and the ratios
    track / detection (None where a group is empty)."""
    out: dict[str, Any] = {}
    for name, keep in (("all", lambda r: True), ("parked", lambda r: not r["moving"]), ("moving", lambda r: r["moving"])):
        sel = [r for r in rows if keep(r)]
        out[f"{name}_n"] = len(sel)
        for what in ("", "_size"):
            tr = float(np.median([r["track" + what] for r in sel])) if sel else None
            de = float(np.median([r["detection" + what] for r in sel])) if sel else None
            out[f"{name}{what}_track"] = None if tr is None else round(tr, 4)
            out[f"{name}{what}_detection"] = None if de is None else round(de, 4)
            out[f"{name}{what}_ratio"] = None if not sel or de == 0 else round(tr / de, 4)
    return out
