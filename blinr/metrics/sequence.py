"""nuScenes tracking metrics for any :class:`blinr.datasets.types.Sequence` (synthetic, KITTI, own data).

The ground truth comes from the sequence's annotations (boxes with ``num_pts == 0`` are dropped,
as the devkit drops boxes without lidar/radar points; beyond the class range of the ego, too);
the prediction from the trackers' reported tracks per frame. Scoring is the devkit's own
``TrackingEvaluation`` through :func:`blinr.metrics.nuscenes.evaluate_track_boxes`.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from collections.abc import Mapping
from collections.abc import Sequence as Seq
from types import SimpleNamespace
from typing import Any

import numpy as np

from blinr.datasets.types import Sequence
from blinr.frames import nuscenes_from_box7, project_points
from blinr.scene import Camera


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


def reported_from_records(records: Mapping[int, Mapping], frames: Seq[int], label: str = "car") -> list[list[Any]]:
    """Per frame of ``frames`` (record indices), the reported tracks of a run folder's records, as the objects
    :func:`evaluate_sequence` scores (``track_id``, ``box`` BOX7, ``score``, ``label``, ``velocity`` None)."""
    return [[SimpleNamespace(track_id=int(t["track_id"]), box=np.asarray(t["box"], float), score=float(t.get("score") or 0.0),
                             label=t.get("label", label), velocity=None)
             for t in records[i]["tracks"] if t.get("reported")] for i in frames]


def in_view(box: np.ndarray, cameras: Seq[Camera], min_depth: float = 0.5) -> bool:
    """Whether some camera sees the box centre: in front of it and inside its image."""
    for cam in cameras:
        uv, z = project_points(cam.K, cam.T_world_to_cam, np.asarray(box, float)[None, :3])
        if z[0] > min_depth and -0.5 <= uv[0, 0] <= cam.width - 0.5 and -0.5 <= uv[0, 1] <= cam.height - 0.5:
            return True
    return False


def restrict_to_view(sequence: Sequence, reported: Seq[Seq[Any]]) -> tuple[Sequence, list[list[Any]]]:
    """The sequence with only the annotations its own cameras see, and the reported tracks likewise: the
    ground truth of a run that looked through those cameras only (e.g. a CAM_FRONT run of a nuScenes scene,
    whose full GT surrounds the car)."""
    frames, out = [], []
    for f, tracks in zip(sequence.frames, reported, strict=True):
        frames.append(dataclasses.replace(f, annotations=[a for a in f.annotations if in_view(a.box, f.cameras)]))
        out.append([t for t in tracks if in_view(t.box, f.cameras)])
    return Sequence(sequence.name, frames), out
