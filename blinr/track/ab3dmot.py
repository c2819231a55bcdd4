"""The AB3DMOT baseline (Weng et al. 2020), written from its published description (REFERENCE 4).

Kalman model ``ab3dmot`` (:mod:`blinr.track.kalman`), orientation correction, association on
3D GIoU (or IoU) with greedy or Hungarian matching, birth of unmatched detections, and the
output/deletion rule: a track is output while ``time_since_update < max_age`` and
(``hits >= min_hits`` or ``frame_count <= min_hits``); it is deleted once
``time_since_update >= max_age``. An unmatched track that is still output reports its
prediction. Embeddings are ignored.

Presets: ``nuscenes`` (CenterPoint, car: greedy, giou_3d, threshold -0.4, min_hits 1, max_age 2)
and ``kitti`` (car: Hungarian, giou_3d, -0.2, min_hits 3, max_age 2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from blinr.scene import Camera
from blinr.track.iou import giou_3d, iou_3d
from blinr.track.kalman import BoxKalman
from blinr.track.types import Observation, StepResult, TrackOutput, filter_observations


@dataclass(frozen=True)
class Ab3dmotConfig:
    name: str = "nuscenes"
    algm: str = "greedy"  # greedy | hungar
    metric: str = "giou_3d"  # giou_3d | iou_3d
    threshold: float = -0.4  # minimum affinity of a match
    min_hits: int = 1
    max_age: int = 2
    min_score: float = 0.0
    labels: tuple[str, ...] | None = ("car",)

    def __post_init__(self) -> None:
        """Checks itself, as TrackerConfig and FitConfig do: a bad preset or override fails here, naming the field."""
        for name, allowed in (("algm", ("greedy", "hungar")), ("metric", ("giou_3d", "iou_3d"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"Ab3dmotConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name, lo, hi in (("threshold", -1.0, 1.0), ("min_score", 0.0, 1.0)):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo <= v <= hi:
                raise ValueError(f"Ab3dmotConfig.{name} must be a number in [{lo:g}, {hi:g}], got {v!r}")
        for name in ("min_hits", "max_age"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"Ab3dmotConfig.{name} must be an integer >= 0, got {v!r}")
        if self.labels is not None and not all(isinstance(x, str) for x in self.labels):
            raise ValueError(f"Ab3dmotConfig.labels must be class names or None, got {self.labels!r}")

    def with_(self, **kw: Any) -> Ab3dmotConfig:
        return replace(self, **kw)


AB3DMOT_PRESETS = {
    "nuscenes": Ab3dmotConfig(name="nuscenes", algm="greedy", metric="giou_3d", threshold=-0.4, min_hits=1, max_age=2),
    "kitti": Ab3dmotConfig(
        name="kitti", algm="hungar", metric="giou_3d", threshold=-0.2, min_hits=3, max_age=2, labels=("Car", "car")
    ),
}


def greedy_match(aff: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """Pairs in decreasing affinity, each row/column used once, affinity >= threshold."""
    if aff.size == 0:
        return []
    order = np.argsort(-aff, axis=None, kind="stable")
    used_r, used_c, out = set(), set(), []
    for flat in order:
        r, c = divmod(int(flat), aff.shape[1])
        if aff[r, c] < threshold:
            break
        if r in used_r or c in used_c:
            continue
        used_r.add(r)
        used_c.add(c)
        out.append((r, c))
    return out


def hungarian_match(aff: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    from scipy.optimize import linear_sum_assignment

    if aff.size == 0:
        return []
    rows, cols = linear_sum_assignment(-aff)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if aff[r, c] >= threshold]


@dataclass
class _Trk:
    track_id: int
    kf: BoxKalman
    label: str
    score: float
    hits: int = 1
    age: int = 1
    time_since_update: int = 0
    detection_index: int | None = None
    aff: float | None = None


class Ab3dmot:
    """AB3DMOT with a preset (``nuscenes``/``kitti``) or a config. ``step`` once per frame."""

    def __init__(self, config: Ab3dmotConfig | str = "nuscenes"):
        if isinstance(config, str):
            if config not in AB3DMOT_PRESETS:
                raise ValueError(f"unknown AB3DMOT preset {config!r}; choose from {', '.join(AB3DMOT_PRESETS)}")
            config = AB3DMOT_PRESETS[config]
        self.config = config
        self.tracks: list[_Trk] = []
        self.next_id = 1
        self.frame_count = 0

    def step(self, observations: Sequence[Observation], cameras: Sequence[Camera] | None = None,
             timestamp: float | None = None) -> StepResult:
        """One frame. ``cameras`` and ``timestamp`` are accepted for interface parity and ignored (AB3DMOT steps one
        frame at a time and has no cameras)."""
        cfg = self.config
        self.frame_count += 1
        keep, skipped = filter_observations(observations, cfg.labels, cfg.min_score)
        obs = [observations[i] for i in keep]
        for t in self.tracks:
            t.kf.predict()
            t.age += 1
            t.time_since_update += 1
        pred = np.array([t.kf.box for t in self.tracks]).reshape(-1, 7)
        ob = np.array([o.box for o in obs]).reshape(-1, 7)
        aff = giou_3d(pred, ob) if cfg.metric == "giou_3d" else iou_3d(pred, ob)
        match = greedy_match if cfg.algm == "greedy" else hungarian_match
        matches = match(aff, cfg.threshold)
        matched_o = set()
        for t in self.tracks:
            t.detection_index, t.aff = None, None
        for r, c in matches:
            t, o = self.tracks[r], obs[c]
            t.kf.update(o.box)
            t.time_since_update = 0
            t.hits += 1
            t.score = o.score
            t.detection_index = o.detection_index
            t.aff = float(aff[r, c])
            matched_o.add(c)
        for c, o in enumerate(obs):
            if c not in matched_o:
                self.tracks.append(
                    _Trk(self.next_id, BoxKalman(o.box, "ab3dmot"), o.label, o.score, detection_index=o.detection_index)
                )
                self.next_id += 1
        outputs = []
        alive = []
        for t in self.tracks:
            removed = t.time_since_update >= cfg.max_age
            reported = (not removed) and (t.hits >= cfg.min_hits or self.frame_count <= cfg.min_hits)
            state = "removed" if removed else ("new" if t.age == 1 else ("tracked" if t.time_since_update == 0 else "lost"))
            outputs.append(
                TrackOutput(
                    track_id=t.track_id,
                    box=t.kf.box.copy(),
                    score=t.score,
                    label=t.label,
                    state=state,
                    age=t.age,
                    hits=t.hits,
                    lost_count=t.time_since_update,
                    reported=reported,
                    detection_index=t.detection_index,
                    affinity=None if t.aff is None else {"iou": t.aff, "latent": None, "centroid": None, "total": t.aff},
                    velocity=t.kf.velocity,
                    removed_reason="lost_too_long" if removed else None,
                )
            )
            if not removed:
                alive.append(t)
        self.tracks = alive
        return StepResult(tracks=outputs, skipped=skipped)
