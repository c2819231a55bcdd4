"""Fusion by uncertainty: each track's Kalman filter weighs every observation by its own covariance, under a motion
mode decided from the track's own observations (docs/tracking.md, "Fusion").

Per observation (:func:`observation_noise`): the detection's covariance from the detector's :class:`NoiseModel`
(LiDAR boxes nearly isotropic, camera detections elongated along the viewing ray), combined with the per-frame fit's
image measurement across the ray where the observation is a fit (:func:`blinr.track.noise.fuse_fit`).
Per track (:class:`TrackFusion`): the process noise of its motion mode (:mod:`blinr.track.motion`) for each
prediction, a robust update (outliers down-weighted by their normalised innovation), and on a switch to ``parked`` a
zero velocity, to ``moving`` the window's velocity: a car that starts driving is not followed with a lag.

For a parked car the centre is the joint estimate of its one position from all of its views since it was parked
(:func:`parked_estimate`, up to ``max_views``): generalised least squares over the rays that turn as the ego moves
(the parallax a single frame lacks), with one unknown range bias shared by the car's observations (a detector
misjudges the same car the same way frame after frame: averaging keeps such a bias, triangulation removes it).
The filter's centre and its covariance are set to that estimate after each update. For a moving car seen along a
straight line, range stays unobservable from bearings (REFERENCE 10): its depth comes from the detections' ranges.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from blinr.scene import Camera
from blinr.track.kalman import BoxKalman
from blinr.track.motion import MotionConfig, MotionMode
from blinr.track.noise import NOISE_MODELS, NoiseModel, ObservationNoise, camera_centre, detection_noise, fuse_fit
from blinr.track.types import Observation

DEFAULT_DT = 0.5  # s between frames when the tracker is given no timestamps (nuScenes keyframes)


@dataclass(frozen=True)
class FusionConfig:
    """``detector``: the detections' :class:`NoiseModel`; ``fit_across_px``: the per-frame fit's error across the
    viewing ray, pixels (None: fits are not counted, only their detections); ``motion``: mode decision and process
    noise; ``init_speed``: standard deviation (m/s) of a new track's unknown velocity; ``max_views``: the most
    observations a parked car's joint estimate (:func:`parked_estimate`) holds; ``fit_size``: a fit's size counts (its
    apparent size at the fused range), else the detection's; ``gate_nis``: a track and an
    observation whose bird's-eye centres differ by a squared Mahalanobis distance above it (2 dof; 30 is ~5.5 sigma)
    are not matched (None: no such gate)."""

    detector: NoiseModel = field(default_factory=NoiseModel)
    fit_across_px: float | None = 12.0
    motion: MotionConfig = field(default_factory=MotionConfig)
    init_speed: float = 10.0
    max_views: int = 30  # observations of a parked car in its joint estimate (the latest)
    fit_size: bool = True  # a fit's size (its apparent size at the fused range) is the observation's; False: the detection's
    gate_nis: float | None = 30.0  # pairs whose centres differ beyond their uncertainties (2-dof NIS) are not matched

    def with_(self, **kw: Any) -> FusionConfig:
        """A copy with fields replaced; ``detector`` takes a noise-model name (``camera``, ``lidar``) or a dict of
        fields, ``motion`` a dict of fields. An unknown field is refused, naming the known ones."""
        _check_fields("fusion", kw, FusionConfig)
        if isinstance(kw.get("detector"), str):
            if kw["detector"] not in NOISE_MODELS:
                raise ValueError(f"unknown detector noise model {kw['detector']!r}; choose from {', '.join(NOISE_MODELS)}")
            kw["detector"] = NOISE_MODELS[kw["detector"]]
        elif isinstance(kw.get("detector"), dict):
            _check_fields("fusion.detector", kw["detector"], NoiseModel)
            kw["detector"] = replace(self.detector, **kw["detector"])
        if isinstance(kw.get("motion"), dict):
            _check_fields("fusion.motion", kw["motion"], MotionConfig)
            kw["motion"] = replace(self.motion, **kw["motion"])
        return replace(self, **kw)


def _check_fields(where: str, given: dict[str, Any], cls: type) -> None:
    known = {f.name for f in fields(cls)}
    bad = sorted(set(given) - known)
    if bad:
        raise ValueError(f"tracker setting {where} has no field {', '.join(bad)}; fields: {', '.join(sorted(known))}")


def _camera(o: Observation, cameras: Sequence[Camera] | None) -> Camera | None:
    if not cameras:
        return None
    by_name = {c.name: c for c in cameras}
    if o.camera in by_name:
        return by_name[o.camera]
    from blinr.track.affinity import best_camera

    name, _ = best_camera(o.box[:3], cameras)
    return by_name.get(name)


def observation_noise(o: Observation, cameras: Sequence[Camera] | None, cfg: FusionConfig
                      ) -> tuple[np.ndarray, ObservationNoise]:
    """The box the filter is updated with and its uncertainty: the detection's noise model, seen from the camera
    that saw it (the best-placed one when unnamed); a fit (``o.detection_box`` set) adds its centre across the ray;
    a detector's velocity counts with the model's ``velocity`` standard deviation."""
    cam = _camera(o, cameras)
    det_box = o.box if o.detection_box is None else o.detection_box
    noise = detection_noise(det_box, cfg.detector, cam)
    if o.detection_box is None or cam is None or cfg.fit_across_px is None:
        box = o.box if cfg.fit_across_px is not None else det_box
    else:
        box, noise = fuse_fit(det_box, noise, o.box, cam, cfg.fit_across_px)
        if not cfg.fit_size:
            box = np.concatenate([box[:3], det_box[3:6], box[6:7]])
    return box, noise.with_velocity(o.velocity, cfg.detector.velocity)


def _velocity(noise: ObservationNoise) -> tuple[np.ndarray, float] | None:
    """An observed velocity for the motion decision: (vx, vy m/s, variance), or None."""
    return None if noise.velocity is None else (noise.velocity, noise.var_velocity)


def parked_estimate(views: Sequence[tuple[float, np.ndarray, ObservationNoise]]) -> tuple[np.ndarray, float, np.ndarray]:
    """The joint estimate of a parked car's centre from its views (time s, centre (3,), noise): generalised least
    squares of z_i = p + b r_i u_i + e_i, with p the centre, b one relative range bias shared by the views (prior
    N(0, bias_rel^2)), r_i u_i the ray from the view's camera to z_i and e_i ~ N(0, cov_i) the view's own error.
    Returns (p, b, cov(p)); b is 0 when no view has a ray or a bias prior."""
    a = np.zeros((4, 4))
    g = np.zeros(4)
    prior = 0.0
    for _, z, n in views:
        w = n.information
        col = np.zeros(3) if n.origin is None or n.bias_rel <= 0 else np.asarray(z[:3], dtype=float) - n.origin
        j = np.hstack([np.eye(3), col[:, None]])
        a += j.T @ w @ j
        g += j.T @ w @ np.asarray(z[:3], dtype=float)
        prior = max(prior, n.bias_rel)
    a[3, 3] += 1.0 / prior**2 if prior > 0 else 1.0  # no bias prior: b is pinned at 0
    cov = np.linalg.inv(a)
    x = cov @ g
    return x[:3], float(x[3]), 0.5 * (cov[:3, :3] + cov[:3, :3].T)


class TrackFusion:
    """One track's fusion state: its motion mode and what the filter was last told (see the module docstring)."""

    def __init__(self, kf: BoxKalman, noise: ObservationNoise, box: np.ndarray, time: float, dt: float,
                 cfg: FusionConfig):
        self.cfg = cfg
        self.motion = MotionMode(cfg.motion)
        self.switched: str | None = None  # the mode this step switched to
        self.last_noise = noise
        self.views: deque[tuple[float, np.ndarray, ObservationNoise]] = deque(maxlen=cfg.max_views)  # since parked
        self.recent: deque[tuple[float, np.ndarray, ObservationNoise]] = deque(maxlen=cfg.motion.window)
        self.bias: float | None = None  # the parked estimate's range bias
        self.spread = np.zeros((2, 2))  # bird's-eye scatter (m^2) of a parked car's latest views about its estimate
        lay = kf.layout
        r = lay.obs_cov(noise.total, noise.var_yaw, noise.var_size, np.asarray(box, dtype=float))
        kf.kf.P[: lay.dim_z, : lay.dim_z] = r  # the first observation's own uncertainty
        if noise.velocity is None:
            kf.set_velocity(np.zeros(3), (cfg.init_speed * dt) ** 2)  # per frame of dt seconds
        else:  # the detector's own velocity
            kf.set_velocity(np.array([*noise.velocity, 0.0]) * dt, noise.var_velocity * dt * dt)
        self.recent.append((float(time), np.asarray(box, dtype=float)[:3].copy(), noise))
        self.motion.observe(time, box[:3], noise.total, _velocity(noise))

    def predict(self, kf: BoxKalman, dt: float) -> None:
        """Set the process noise of the track's mode for a step of ``dt`` seconds, then predict."""
        self.switched = None
        kf.set_process_noise(*self.cfg.motion.process_noise(self.motion.mode, dt))
        kf.predict()

    def update(self, kf: BoxKalman, box: np.ndarray, noise: ObservationNoise, time: float, dt: float) -> None:
        """Robust Kalman update with the observation's own covariance; then the mode decision, and on a switch the
        velocity it implies (zero for parked, the window's for moving, per frame of ``dt`` s)."""
        kf.update(box, noise=noise, robust_nis=self.cfg.motion.robust_nis)
        if noise.velocity is not None and self.motion.mode == "moving":
            kf.update_velocity(noise.velocity * dt, noise.var_velocity * dt * dt)
        self.last_noise = noise
        view = (float(time), np.asarray(box, dtype=float)[:3].copy(), noise)
        self.recent.append(view)
        switched = self.motion.observe(time, box[:3], noise.total, _velocity(noise))
        if switched == "parked":
            kf.set_velocity(np.zeros(3), 1e-8)
            self.views.extend(self.recent)  # the decision window's views were of the parked car
        elif switched == "moving":  # it has left the parked position: start from this view and the window's velocity
            kf.set_centre(box[:3], noise.total)
            v = np.zeros(3) if self.motion.velocity is None else self.motion.velocity
            kf.set_velocity(v * dt, (self.cfg.motion.move_speed * dt) ** 2)
            self.views.clear()
            self.bias = None
        elif self.motion.mode == "parked":
            self.views.append(view)
        self.switched = switched
        if self.motion.mode == "parked" and len(self.views) >= 2:
            centre, self.bias, cov = parked_estimate(list(self.views))
            kf.set_centre(centre, cov)
            resid = np.array([z[:2] - self.expected_centre(centre, n)[:2] for _, z, n in list(self.views)[-3:]])
            self.spread = resid.T @ resid / len(resid)
        else:
            self.spread = np.zeros((2, 2))

    def expected_box(self, kf: BoxKalman, camera: str | None, cameras: Sequence[Camera] | None) -> np.ndarray:
        """The predicted box where its next detection is expected: for a parked car with an estimated range bias b,
        the centre moved by b x its ray from ``camera`` (its last camera, by name); otherwise the filter's box. The
        detector misjudges the car the same way again, so association compares like with like."""
        box = kf.box
        if self.motion.mode != "parked" or not self.bias or not cameras:
            return box
        cam = next((c for c in cameras if c.name == camera), None)
        if cam is None:
            return box
        box = box.copy()
        box[:3] = box[:3] + self.bias * (box[:3] - camera_centre(cam))
        return box

    def expected_centre(self, centre: np.ndarray, noise: ObservationNoise) -> np.ndarray:
        """Where a view with ``noise`` (its camera centre) sees a parked car at ``centre``: the range bias applied."""
        if not self.bias or noise.origin is None:
            return centre
        return centre + self.bias * (centre - noise.origin)

    def record(self, kf: BoxKalman) -> dict[str, Any]:
        """What the run folder keeps per track and frame: mode, window speed, the fused centre's standard deviations
        (the principal axes of its covariance, m, largest first) and its bird's-eye covariance (m^2), the last
        observation's noise, the views and range bias of a parked car's joint estimate, and ``switched`` (the mode it
        switched to in this frame, or None)."""
        sig = np.sqrt(np.clip(np.linalg.eigvalsh(kf.centre_cov), 0.0, None))[::-1]
        sp = self.motion.speed, self.motion.speed_sigma
        return {"mode": self.motion.mode, "speed": None if sp[0] is None else round(sp[0], 3),
                "speed_sigma": None if sp[1] is None else round(sp[1], 3),
                "centre_sigma": [round(float(s), 4) for s in sig],
                "centre_cov_xy": np.asarray(kf.centre_cov[:2, :2]).round(6).tolist(),
                "observation": self.last_noise.to_record(),
                "views": len(self.views), "range_bias": None if self.bias is None else round(self.bias, 4),
                "switched": self.switched}
