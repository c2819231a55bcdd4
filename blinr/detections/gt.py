"""Ground truth as detections (for checking the tracking and evaluation path).

``mode="eval"`` gives exactly the boxes nuScenes' tracking evaluation scores against: boxes of
the class with at least one lidar/radar point, within the class range (bird's-eye distance to the
ego), and each instance's gaps filled by linear interpolation (centre, size; yaw along the
shorter arc), as the devkit does. ``mode="raw"`` gives every annotation of the class.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from blinr.datasets.types import Detection, Sequence
from blinr.frames import wrap_angle

# nuScenes tracking_nips_2019 class ranges (metres)
CLASS_RANGE = {"car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0}


def gt_detections(
    sequence: Sequence, labels: tuple[str, ...] = ("car",), mode: str = "eval", score: float = 1.0
) -> list[list[Detection]]:
    if mode not in ("eval", "raw"):
        raise ValueError(f"mode must be 'eval' or 'raw', got {mode!r}")
    out: list[list[Detection]] = [[] for _ in sequence.frames]
    if mode == "raw":
        for i, f in enumerate(sequence.frames):
            out[i] = [Detection(box=a.box.copy(), score=score, label=a.label) for a in f.annotations if a.label in labels]
        return out
    tracks: dict[str, list[tuple[int, np.ndarray, str]]] = defaultdict(list)
    for i, f in enumerate(sequence.frames):
        ego = f.T_ego_to_world[:2, 3]
        for a in f.annotations:
            if a.label not in labels or a.num_pts == 0:
                continue
            if math.hypot(a.box[0] - ego[0], a.box[1] - ego[1]) > CLASS_RANGE.get(a.label, 50.0):
                continue
            tracks[a.instance_id].append((i, np.asarray(a.box, dtype=float), a.label))
    for items in tracks.values():
        for (i0, b0, lab), (i1, b1, _) in zip(items, items[1:], strict=False):
            out[i0].append(Detection(box=b0.copy(), score=score, label=lab))
            t0, t1 = sequence.frames[i0].timestamp, sequence.frames[i1].timestamp
            for k in range(i0 + 1, i1):
                r = (sequence.frames[k].timestamp - t0) / (t1 - t0)
                b = (1 - r) * b0 + r * b1
                b[6] = wrap_angle(b0[6] + r * wrap_angle(b1[6] - b0[6]))
                out[k].append(Detection(box=b, score=score, label=lab))
        i_last, b_last, lab = items[-1]
        out[i_last].append(Detection(box=b_last.copy(), score=score, label=lab))
    return out
