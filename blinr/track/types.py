"""Tracker input and output: one :class:`Observation` per detection (or per fitted object) of a frame;
per frame a :class:`StepResult` of :class:`TrackOutput` (what both trackers report).

The INR pipeline turns fit results into observations (refined box + ``[w_S, w_T]`` embedding);
AB3DMOT takes raw detections (no embedding). Boxes are BOX7 in the world frame
(:mod:`blinr.frames`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class Observation:
    """One observation for the tracker.

    ``box``: BOX7 ``(x, y, z, l, w, h, yaw)`` in the world; ``score``: detection confidence;
    ``label``: class name (nuScenes detection name, e.g. ``"car"``); ``embedding``: optional 1-D
    latent (the fitted ``[w_S, w_T]``) used by the latent affinity term; ``camera``: name of the
    camera the object was fitted in (optional); ``detection_index``: index of the detection in
    the frame's detection list it came from (-1 if none); ``detection_box``: the detection's own BOX7 when ``box`` is
    a fit's refinement of it (None: ``box`` is the detection's), which the tracker's fusion weighs with the fit by
    their uncertainties (:func:`blinr.track.noise.fuse_fit`); ``velocity``: the detector's bird's-eye velocity (vx, vy,
    m/s, world) when it estimates one (None: unknown).
    """

    box: np.ndarray
    score: float = 1.0
    label: str = "car"
    embedding: np.ndarray | None = None
    camera: str | None = None
    detection_index: int = -1
    detection_box: np.ndarray | None = None
    velocity: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.box = np.asarray(self.box, dtype=float).reshape(-1)
        where = f"observation (detection {self.detection_index})"
        if self.box.shape != (7,) or not np.isfinite(self.box).all():
            raise ValueError(f"{where}: box must be 7 finite numbers (x, y, z, l, w, h, yaw), got {self.box.tolist()}")
        if (self.box[3:6] <= 0).any():
            raise ValueError(f"{where}: box size (l, w, h) must be positive, got {self.box[3:6].tolist()}")
        self.score = float(self.score)
        if not np.isfinite(self.score):
            raise ValueError(f"{where}: score must be finite, got {self.score}")
        if self.embedding is not None:
            self.embedding = np.asarray(self.embedding, dtype=float).reshape(-1)
            if self.embedding.size == 0 or not np.isfinite(self.embedding).all():
                raise ValueError(f"{where}: embedding must be a non-empty finite 1-D vector")
        self.detection_index = int(self.detection_index)
        if self.velocity is not None:
            self.velocity = np.asarray(self.velocity, dtype=float).reshape(-1)
            if self.velocity.shape != (2,) or not np.isfinite(self.velocity).all():
                raise ValueError(f"{where}: velocity must be 2 finite numbers (vx, vy, m/s), got {self.velocity.tolist()}")
        if self.detection_box is not None:
            self.detection_box = np.asarray(self.detection_box, dtype=float).reshape(-1)
            if self.detection_box.shape != (7,) or not np.isfinite(self.detection_box).all():
                raise ValueError(f"{where}: detection_box must be 7 finite numbers, got {self.detection_box.tolist()}")


@dataclass
class TrackOutput:
    """A track's status after a frame (what the run folder's ``tracks`` records hold)."""

    track_id: int
    box: np.ndarray
    score: float
    label: str
    state: str
    age: int
    hits: int
    lost_count: int
    reported: bool
    detection_index: int | None
    affinity: dict[str, float | None] | None
    velocity: np.ndarray | None = None
    removed_reason: str | None = None
    motion: dict[str, Any] | None = None  # fusion: mode, window speed (m/s), centre sigmas (m), observation noise

    def to_record(self) -> dict[str, Any]:
        rec = {
            "track_id": self.track_id,
            "box": [float(v) for v in self.box],
            "score": float(self.score),
            "label": self.label,
            "state": self.state,
            "age": self.age,
            "hits": self.hits,
            "lost_count": self.lost_count,
            "reported": bool(self.reported),
            "detection_index": self.detection_index,
            "affinity": self.affinity,
        }
        if self.removed_reason:
            rec["removed_reason"] = self.removed_reason
        if self.motion is not None:
            rec["motion"] = self.motion
        return rec


@dataclass
class StepResult:
    tracks: list[TrackOutput]
    skipped: list[dict[str, Any]]

    @property
    def reported(self) -> list[TrackOutput]:
        return [t for t in self.tracks if t.reported]


def filter_observations(
    observations: Sequence[Observation], labels: tuple[str, ...] | None, min_score: float
) -> tuple[list[int], list[dict[str, Any]]]:
    keep, skipped = [], []
    for i, o in enumerate(observations):
        if labels is not None and o.label not in labels:
            continue  # other classes are simply not this tracker's business
        if o.score < min_score:
            skipped.append({"detection_index": o.detection_index, "reason": f"score {o.score:.3f} < {min_score}"})
            continue
        keep.append(i)
    return keep, skipped
