"""Tracker input: one :class:`Observation` per detection (or per fitted object) of a frame.

The INR pipeline turns fit results into observations (refined box + ``[w_S, w_T]`` embedding);
AB3DMOT takes raw detections (no embedding). Boxes are BOX7 in the world frame
(:mod:`blinr.frames`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Observation:
    """One observation for the tracker.

    ``box``: BOX7 ``(x, y, z, l, w, h, yaw)`` in the world; ``score``: detection confidence;
    ``label``: class name (nuScenes detection name, e.g. ``"car"``); ``embedding``: optional 1-D
    latent (the fitted ``[w_S, w_T]``) used by the latent affinity term; ``camera``: name of the
    camera the object was fitted in (optional); ``detection_index``: index of the detection in
    the frame's detection list it came from (-1 if none).
    """

    box: np.ndarray
    score: float = 1.0
    label: str = "car"
    embedding: np.ndarray | None = None
    camera: str | None = None
    detection_index: int = -1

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
