"""Affinity of Eq. 10 between tracks and observations, and camera field-of-view checks.

A = w_iou * IoU_3D + w_latent * max(cos(z_track, z_obs), 0) + w_centroid * max(1 - d / d0, 0),
(or, with ``latent_logistic`` (a, b), ``w_latent * sigmoid(a + b cos)``: the cosine calibrated to the
probability that the two are the same car, on the pairs of benchmarks/appearance.py),
with d the bird's-eye centre distance; pairs with d >= gate (or, with ``giou_gate`` set, a 3D GIoU
below it) are implausible (no affinity, never matched). The latent term is 0 where either side has no embedding.

Latents are compared after centring (:class:`RunningMean`): the raw W-space ``[w_S, w_T]`` of any
two fitted cars have a cosine of ~0.93 (scene-0916, 1097 fits: 5-95 % 0.83-0.98), so the raw term
adds ~0.4 to every pair and lets distant pairs pass ``accept``. Subtracting the mean of the
embeddings observed so far gives same-car pairs in consecutive frames a median cosine of 0.57 and
different cars 0.07 (raw: 0.97 and 0.94; docs/tracking.md). The prior's ``w_avg`` does not do
this: fits share a common drift away from it (centred on it: 0.96 and 0.91).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from blinr.scene import Camera
from blinr.track.iou import giou_3d, iou_3d


@dataclass(frozen=True)
class AffinityWeights:
    iou: float = 1.4
    latent: float = 0.4
    centroid: float = 1.0
    centroid_scale: float = 8.5  # d0, metres
    gate: float = 15.0  # metres
    giou_gate: float | None = None  # also gate pairs whose 3D GIoU is below this (AB3DMOT's rule); None: off
    # latent term as p(same car) = sigmoid(a + b * cos) of the centred cosine (benchmarks/appearance.py fits
    # (a, b) on same/different-car pairs); None: max(cos, 0) as Eq. 10
    latent_logistic: tuple[float, float] | None = None


@dataclass
class Affinity:
    iou: np.ndarray
    latent: np.ndarray
    centroid: np.ndarray
    total: np.ndarray
    valid: np.ndarray  # False where gated out
    cosine: np.ndarray | None = None  # the (centred) latent cosine the latent term comes from; 0 where missing


def _stack(emb: Sequence[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    have = np.array([e is not None for e in emb], bool)
    if not have.any():
        return np.zeros((len(emb), 1)), have
    dim = next(e for e in emb if e is not None).shape[0]
    out = np.zeros((len(emb), dim))
    for i, e in enumerate(emb):
        if e is not None:
            if e.shape[0] != dim:
                raise ValueError(f"embeddings of different sizes ({e.shape[0]} vs {dim})")
            n = np.linalg.norm(e)
            out[i] = e / n if n > 0 else 0.0
    return out, have


class RunningMean:
    """Running mean of the embeddings a tracker has observed (causal: frames up to the current one);
    latents are compared after subtracting it."""

    def __init__(self) -> None:
        self.n = 0
        self.total: np.ndarray | None = None

    def add(self, embeddings: Sequence[np.ndarray | None]) -> None:
        for e in embeddings:
            if e is None:
                continue
            e = np.asarray(e, dtype=float)
            if self.total is None or self.total.shape != e.shape:
                self.n, self.total = 0, np.zeros_like(e)
            self.n += 1
            self.total += e

    def centre(self, embeddings: Sequence[np.ndarray | None]) -> list[np.ndarray | None]:
        """``e - mean``; unchanged before two embeddings have been seen."""
        if self.n < 2 or self.total is None:
            return list(embeddings)
        mean = self.total / self.n
        return [None if e is None or e.shape != mean.shape else e - mean for e in embeddings]


def cosine_matrix(a: Sequence[np.ndarray | None], b: Sequence[np.ndarray | None]) -> np.ndarray:
    """Cosine similarity (N, M); 0 where either embedding is missing."""
    return _cosines(a, b)[0]


def _cosines(a: Sequence[np.ndarray | None], b: Sequence[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    """Cosine similarity (N, M) and whether both embeddings exist (N, M)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b))), np.zeros((len(a), len(b)), bool)
    ea, ha = _stack(a)
    eb, hb = _stack(b)
    both = ha[:, None] & hb[None]
    if ea.shape[1] != eb.shape[1]:
        if ha.any() and hb.any():
            raise ValueError(f"track and observation embeddings differ in size ({ea.shape[1]} vs {eb.shape[1]})")
        return np.zeros((len(a), len(b))), np.zeros((len(a), len(b)), bool)
    return np.where(both, ea @ eb.T, 0.0), both


def latent_similarity(a: Sequence[np.ndarray | None], b: Sequence[np.ndarray | None],
                      logistic: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The affinity's latent term (N, M) in [0, 1] and the cosines it comes from: ``max(cos, 0)``, or with
    ``logistic`` (a, b) the calibrated probability of the same car, ``sigmoid(a + b cos)``; 0 where either
    embedding is missing."""
    cos, both = _cosines(a, b)
    if logistic is None:
        return np.maximum(cos, 0.0), cos
    return np.where(both, 1.0 / (1.0 + np.exp(-(logistic[0] + logistic[1] * cos))), 0.0), cos


def affinity(
    track_boxes: np.ndarray,
    track_emb: Sequence[np.ndarray | None],
    obs_boxes: np.ndarray,
    obs_emb: Sequence[np.ndarray | None],
    weights: AffinityWeights,
) -> Affinity:
    tb = np.asarray(track_boxes, dtype=float).reshape(-1, 7)
    ob = np.asarray(obs_boxes, dtype=float).reshape(-1, 7)
    iou = iou_3d(tb, ob)
    d = np.hypot(tb[:, None, 0] - ob[None, :, 0], tb[:, None, 1] - ob[None, :, 1])
    valid = d < weights.gate
    if weights.giou_gate is not None and valid.size:
        valid &= giou_3d(tb, ob) >= weights.giou_gate
    if weights.latent:
        lat, cos = latent_similarity(track_emb, obs_emb, weights.latent_logistic)
    else:
        lat, cos = np.zeros_like(iou), cosine_matrix(track_emb, obs_emb)
    cen = np.maximum(1.0 - d / weights.centroid_scale, 0.0)
    total = weights.iou * iou + weights.latent * lat + weights.centroid * cen
    total = np.where(valid, total, 0.0)
    return Affinity(iou=iou, latent=lat, centroid=cen, total=total, valid=valid, cosine=cos)


def fov_margin(point_world: np.ndarray, camera: Camera, tolerance_deg: float = 15.0) -> float:
    """Horizontal field-of-view margin (radians) of a world point in ``camera``: positive inside
    the horizontal FoV widened by ``tolerance_deg`` on each side, negative outside (behind the
    camera is always outside)."""
    p = camera.T_world_to_cam[:3, :3] @ np.asarray(point_world, dtype=float)[:3] + camera.T_world_to_cam[:3, 3]
    fx, cx = camera.K[0, 0], camera.K[0, 2]
    half_left = math.atan2(cx + 0.5, fx)
    half_right = math.atan2(camera.width - 0.5 - cx, fx)
    ang = math.atan2(p[0], p[2])  # 0 on the optical axis, +-pi behind
    tol = math.radians(tolerance_deg)
    return min(half_right + tol - ang, half_left + tol + ang)


def best_camera(point_world: np.ndarray, cameras: Sequence[Camera], tolerance_deg: float = 15.0) -> tuple[str | None, float]:
    """The camera with the largest FoV margin and that margin (name None if no camera)."""
    best, margin = None, -math.inf
    for cam in cameras:
        m = fov_margin(point_world, cam, tolerance_deg)
        if m > margin:
            best, margin = cam.name, m
    return best, margin
