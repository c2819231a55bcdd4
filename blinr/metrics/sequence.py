"""nuScenes tracking metrics for any :class:`blinr.datasets.types.Sequence` (synthetic, KITTI, own data).

The ground truth comes from the sequence's annotations (boxes with ``num_pts == 0`` are dropped,
as the devkit drops boxes without lidar/radar points; beyond the class range of the ego, too);
the prediction from the trackers' reported tracks per frame. Scoring is the devkit's own
``TrackingEvaluation`` through :func:`blinr.metrics.nuscenes.evaluate_track_boxes`.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence as Seq
from typing import Any

import numpy as np

from blinr.datasets.types import Sequence
from blinr.frames import nuscenes_from_box7


def _box_fields(token: str, box: np.ndarray, ego: np.ndarray) -> dict[str, Any]:
    nb = nuscenes_from_box7(box)
    return dict(sample_token=token, translation=tuple(nb["translation"]), size=tuple(nb["size"]),
                rotation=tuple(nb["rotation"]), ego_translation=tuple(np.asarray(nb["translation"]) - ego))


def evaluate_sequence(sequence: Sequence, reported: Seq[Seq[Any]], class_name: str = "car") -> dict[str, Any]:
    """Score per-frame reported tracks (objects with ``track_id``, ``box`` (BOX7), ``score``,
    ``label``, optional ``velocity``) against the sequence's ground truth of ``class_name``."""
    from nuscenes.eval.common.config import config_factory

    cfg = config_factory("tracking_nips_2019")
    from nuscenes.eval.tracking.data_classes import TrackingBox

    from blinr.metrics.nuscenes import evaluate_track_boxes

    if len(reported) != len(sequence.frames):
        raise ValueError(f"{sequence.name}: {len(reported)} frames of tracks for {len(sequence.frames)} frames")
    class_range = float(cfg.class_range[class_name])
    gt: dict[int, list] = defaultdict(list)
    pred: dict[int, list] = defaultdict(list)
    for frame, tracks in zip(sequence.frames, reported, strict=True):
        ts = int(round(frame.timestamp * 1e6))
        gt[ts], pred[ts] = [], []
        ego = frame.T_ego_to_world[:3, 3]  # class range is measured from the ego, as the devkit does

        for a in frame.annotations:
            if a.label != class_name or a.num_pts == 0 or math.dist(a.box[:2], ego[:2]) > class_range:
                continue
            gt[ts].append(TrackingBox(**_box_fields(frame.token, a.box, ego), velocity=(0.0, 0.0), num_pts=int(max(a.num_pts, 1)),
                                      tracking_id=str(a.instance_id), tracking_name=class_name, tracking_score=-1.0))
        for t in tracks:
            if t.label != class_name or math.dist(t.box[:2], ego[:2]) > class_range:
                continue
            vel = tuple(float(v) for v in (t.velocity[:2] if getattr(t, "velocity", None) is not None else (0.0, 0.0)))
            pred[ts].append(TrackingBox(**_box_fields(frame.token, t.box, ego), velocity=vel, tracking_id=str(t.track_id),
                                        tracking_name=class_name, tracking_score=float(t.score)))
    out = evaluate_track_boxes({sequence.name: gt}, {sequence.name: pred}, class_name)
    out["scenes"] = [sequence.name]
    return out
