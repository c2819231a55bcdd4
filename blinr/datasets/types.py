"""The dataset-neutral sequence model every reader produces (frames, cameras, ground truth,
detections). Boxes are BOX7 in the world frame (:mod:`blinr.frames`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from blinr.scene import Camera


@dataclass
class Annotation:
    """A ground-truth box: BOX7 in the world, class label, instance (track) id, lidar+radar
    point count (-1 if unknown) and a visibility level (dataset-specific, -1 if unknown).

    ``label`` is the benchmark class (nuScenes detection/tracking name such as ``"car"``; KITTI
    types lower-cased, ``"car"``); ``category`` the dataset's full category (``"vehicle.car"``), or "";
    ``extra``: dataset-specific fields kept for writing back (KITTI: truncated, alpha, bbox)."""

    box: np.ndarray
    label: str
    instance_id: str
    num_pts: int = -1
    visibility: int = -1
    category: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class Detection:
    """A 3D detection: BOX7 in the world, confidence, class label; ``velocity`` (vx, vy) if known;
    ``camera``: the camera it was detected in (monocular detectors), if known."""

    box: np.ndarray
    score: float
    label: str
    velocity: np.ndarray | None = None
    camera: str | None = None


def detection_record(d: Detection) -> dict[str, Any]:
    """The JSON record of a detection (run folders, sequence folders): ``box`` (BOX7), ``score``, ``label``,
    ``camera`` and ``velocity`` (vx, vy, m/s, world) when known."""
    rec = {"box": [float(v) for v in d.box], "score": float(d.score), "label": d.label}
    if d.camera:
        rec["camera"] = d.camera
    if d.velocity is not None:
        rec["velocity"] = [float(v) for v in np.asarray(d.velocity).reshape(-1)[:2]]
    return rec


@dataclass
class Frame:
    """One time step: index in the sequence, timestamp (seconds), dataset token (nuScenes
    sample token, KITTI frame number as string), cameras, ego pose and ground truth."""

    index: int
    timestamp: float
    token: str
    cameras: list[Camera] = field(default_factory=list)
    T_ego_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    annotations: list[Annotation] = field(default_factory=list)


@dataclass
class Sequence:
    """Frames in time order (strictly increasing timestamps)."""

    name: str
    frames: list[Frame]

    def __post_init__(self) -> None:
        ts = [f.timestamp for f in self.frames]
        for a, b, f in zip(ts, ts[1:], self.frames[1:], strict=False):
            if not b > a:
                raise ValueError(f"sequence {self.name!r}: timestamps not strictly increasing at frame {f.index} ({a} -> {b})")


def visibility_level(fraction: float | None) -> int:
    """nuScenes visibility level of a visible fraction (1: 0-40 %, 2: 40-60 %, 3: 60-80 %, 4: 80-100 %; -1 unknown)."""
    if fraction is None:
        return -1
    return 1 if fraction < 0.4 else 2 if fraction < 0.6 else 3 if fraction < 0.8 else 4
