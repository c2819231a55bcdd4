"""What each observation knows of its own error: covariances for the tracker's fusion (docs/tracking.md, "Fusion").

Every observation the INR tracker receives (a detection, or a detection refined by a per-frame fit) can carry an
:class:`ObservationNoise`: the covariance of its centre in the world frame (m^2), the variance of its heading (rad^2)
and of its size (relative, per dimension: (sigma_l / l)^2). The Kalman update (:meth:`blinr.track.kalman.BoxKalman.update`)
weighs the observation by it.

Sources (:class:`NoiseModel`, standard deviations in metres, radians and pixels):

- **LiDAR boxes** (CenterPoint, PointRCNN, ...): nearly isotropic, ~0.2-0.3 m (REFERENCE 10), less near the
  sensor and more far from it, where the points thin out;
- **camera detections** (monocular 3D detectors): the range along the viewing ray is the weak direction,
  ``along_abs + along_rel * range``; across the ray the error is a few pixels of the image,
  ``across_px * range / f`` metres. So the covariance is an ellipsoid elongated along the ray from the camera
  centre (:func:`ray_covariance`). As the ego moves, the rays of a parked car's observations turn, and fusing them
  triangulates it: the parallax fixes the depth that one frame fixes only through apparent size.
- **per-frame fits**: the fit's centre across the ray is an image measurement of its own (``fit_across_px``); along
  the ray the image tells depth only through apparent size, which the fit shares with scale, so the fit's range is
  not counted: :func:`fuse_fit` keeps the detection's range and combines the two across the ray, each by its
  covariance (information form).

The defaults are the error models of the detectors they stand for: the camera model is blinr's simulated monocular
detector (:mod:`blinr.detections.simulate`: 0.2 m + 4 % of the range along the ray per frame, a 6 % per-car range
bias, 3 px across), the LiDAR model CenterPoint's error by range on scene-0916, and the fit's across-ray error the
one measured on the fits of scene-0916's simulated detections (10.4 px median; docs/tracking.md, "Fusion"). A user
with another detector sets its own (``--tracker-set 'fusion={"detector": {"across_px": 8}}'``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from blinr.scene import Camera


@dataclass(frozen=True)
class NoiseModel:
    """Standard deviations of an observation source: ``along_abs`` (m) + ``along_rel`` x range along the viewing ray
    per frame, and a per-car relative range bias ``bias_rel`` (persists over the car's frames); ``across_abs`` (m)
    + ``across_rel`` x range + ``across_px`` pixels (at the camera's focal length) across the ray, ``yaw`` (rad),
    ``size_rel`` (relative, each of l, w, h), ``velocity`` (m/s per axis, of a detection that carries a velocity;
    None: detections' velocities are not used).
    Without a camera (no ray), the larger of the two at the box's distance from the ego origin is used in every
    direction."""

    along_abs: float = 0.2
    along_rel: float = 0.04
    bias_rel: float = 0.06
    across_abs: float = 0.05
    across_rel: float = 0.0
    across_px: float = 3.0
    yaw: float = 0.12
    size_rel: float = 0.08
    velocity: float | None = None

    def __post_init__(self) -> None:
        for name in ("along_abs", "along_rel", "bias_rel", "across_abs", "across_rel", "across_px", "yaw", "size_rel",
                     *(("velocity",) if self.velocity is not None else ())):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise ValueError(f"NoiseModel.{name} must be a finite number >= 0, got {v!r}")
        if self.along_abs + self.along_rel <= 0 or self.across_abs + self.across_rel + self.across_px <= 0:
            raise ValueError("NoiseModel: the along-ray and across-ray errors must not both be zero")


NOISE_MODELS: dict[str, NoiseModel] = {
    # monocular camera detections (blinr's simulator's model, REFERENCE 10). Their velocities are not used: at monocular
    # detectors' ~1.5 m/s error (FCOS3D's nuScenes mAVE ~1.4) they changed AMOTA by -0.17..+0.12 on 10 synthetic
    # streets (mean -0.015) and -0.008..+0.030 on scene-0916 (docs/benchmarks.md); {"velocity": 1.5} uses them
    "camera": NoiseModel(),
    # LiDAR boxes: ~0.1 m near, growing with range as the points thin out (0.22 m at 10 m, 0.4 m at 25 m), the same in
    # every direction; headings and sizes from the points; velocity from two sweeps (CenterPoint's nuScenes mAVE ~0.3)
    "lidar": NoiseModel(along_abs=0.1, along_rel=0.012, bias_rel=0.0, across_abs=0.1, across_rel=0.012, across_px=0.0,
                        yaw=0.08, size_rel=0.05, velocity=0.4),
}


@dataclass
class ObservationNoise:
    """The uncertainty of one observation: ``cov`` (3, 3) of its centre's error of this frame, world frame, m^2;
    ``bias_cov`` (3, 3) of the part that persists per car (along the ray: (bias_rel x range)^2 u u^T); ``var_yaw``
    (rad^2); ``var_size`` ((sigma / size)^2 per dimension); ``origin`` (3,) the camera centre the range is measured
    from (None: no ray); ``bias_rel`` the relative standard deviation of that persistent range bias; ``velocity`` the
    observed bird's-eye velocity (vx, vy, m/s; None: not observed) and ``var_velocity`` its variance per axis
    ((m/s)^2)."""

    cov: np.ndarray
    var_yaw: float
    var_size: float
    origin: np.ndarray | None = None
    bias_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    bias_rel: float = 0.0
    velocity: np.ndarray | None = None
    var_velocity: float = 0.0
    _information: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def information(self) -> np.ndarray:
        """cov^-1 (m^-2), computed once: a parked car's joint estimate weighs every view by it at each update."""
        if self._information is None:
            self._information = np.linalg.inv(self.cov)
        return self._information

    @property
    def total(self) -> np.ndarray:
        """The covariance of the centre's whole error (this frame's and the car's persistent one), m^2: what a
        filter that cannot tell the two apart weighs the observation by."""
        return self.cov + self.bias_cov

    def to_record(self) -> dict:
        """JSON record: the centre's standard deviations along and across the ray (m) and the full covariance."""
        rec = {"cov": np.asarray(self.total).round(6).tolist(), "sigma_yaw": round(math.sqrt(self.var_yaw), 5),
               "sigma_size_rel": round(math.sqrt(self.var_size), 5)}
        if self.origin is not None:
            rec["origin"] = [round(float(v), 4) for v in self.origin]
        if self.velocity is not None:
            rec["velocity"] = [round(float(v), 4) for v in self.velocity]
            rec["sigma_velocity"] = round(math.sqrt(self.var_velocity), 4)
        return rec

    def with_velocity(self, velocity: np.ndarray | None, sigma: float | None) -> ObservationNoise:
        """This noise with an observed velocity (vx, vy, m/s) of standard deviation ``sigma`` per axis (either None:
        no velocity is counted)."""
        if velocity is None or sigma is None:
            return self
        return replace(self, velocity=np.asarray(velocity, dtype=float)[:2].copy(), var_velocity=float(sigma) ** 2)


def ray_covariance(point: np.ndarray, origin: np.ndarray, sigma_along: float, sigma_across: float) -> np.ndarray:
    """Covariance (3, 3, world, m^2) of a point seen from ``origin``: ``sigma_along`` along the ray origin -> point,
    ``sigma_across`` in the two directions across it: C = s_a^2 u u^T + s_c^2 (I - u u^T)."""
    u = np.asarray(point, dtype=float)[:3] - np.asarray(origin, dtype=float)[:3]
    n = float(np.linalg.norm(u))
    if n < 1e-9:
        return np.eye(3) * max(sigma_along, sigma_across) ** 2
    u /= n
    uu = np.outer(u, u)
    return sigma_along**2 * uu + sigma_across**2 * (np.eye(3) - uu)


def camera_centre(camera: Camera) -> np.ndarray:
    """The camera's optical centre in the world frame."""
    return camera.T_cam_to_world[:3, 3].copy()


def detection_noise(box: np.ndarray, model: NoiseModel, camera: Camera | None = None,
                    ego_origin: np.ndarray | None = None) -> ObservationNoise:
    """The noise of a detection BOX7 (world) from a source with ``model``, seen from ``camera`` (its ray) or, without
    one, from ``ego_origin`` (isotropic: LiDAR)."""
    box = np.asarray(box, dtype=float)
    if camera is not None:
        origin = camera_centre(camera)
        rng = float(np.linalg.norm(box[:3] - origin))
        along = model.along_abs + model.along_rel * rng
        across = model.across_abs + model.across_rel * rng + model.across_px * rng / float(camera.K[0, 0])
        cov = ray_covariance(box[:3], origin, along, across)
        bias = ray_covariance(box[:3], origin, model.bias_rel * rng, 0.0)
        return ObservationNoise(cov=cov, var_yaw=model.yaw**2, var_size=model.size_rel**2, origin=origin, bias_cov=bias,
                                bias_rel=model.bias_rel)
    rng = 0.0 if ego_origin is None else float(np.linalg.norm(box[:3] - np.asarray(ego_origin, dtype=float)[:3]))
    sigma = max(model.along_abs + model.along_rel * rng, model.across_abs + model.across_rel * rng)
    return ObservationNoise(cov=np.eye(3) * sigma**2, var_yaw=model.yaw**2, var_size=model.size_rel**2)


def information_fuse(means: list[np.ndarray], covs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Information-form fusion of independent Gaussian estimates of one vector: C = (sum C_i^-1)^-1,
    x = C sum C_i^-1 x_i."""
    info = sum(np.linalg.inv(c) for c in covs)
    cov = np.linalg.inv(info)
    x = cov @ sum(np.linalg.inv(c) @ np.asarray(m, dtype=float) for m, c in zip(means, covs, strict=True))
    return x, 0.5 * (cov + cov.T)


FIT_GATE = 9.0  # a fit farther than 3 sigma from its detection (Mahalanobis, across the ray) is not counted


def fuse_fit(det_box: np.ndarray, det_noise: ObservationNoise, fit_box: np.ndarray, camera: Camera,
             fit_across_px: float, gate: float = FIT_GATE) -> tuple[np.ndarray, ObservationNoise]:
    """A detection refined by its per-frame fit, as one observation: the fit's centre counts across the viewing ray
    (an image measurement of ``fit_across_px`` pixels), not along it (the image shares apparent size between depth
    and scale); the detection counts with its own covariance. The heading is the fit's (kept from the detection where
    the image cannot tell it, blinr.fit), the size the fit's apparent size at the fused range; their variances are
    the detection's. A fit inconsistent with its detection (squared Mahalanobis distance of the two centres under
    the sum of their covariances above ``gate``) is not counted: the detection is returned as it is."""
    det_box, fit_box = np.asarray(det_box, dtype=float), np.asarray(fit_box, dtype=float)
    origin = camera_centre(camera)
    rng = float(np.linalg.norm(fit_box[:3] - origin))
    across = max(fit_across_px * rng / float(camera.K[0, 0]), 1e-3)
    far = 1e3 * max(rng, 1.0)  # along the ray: no information
    fit_cov = ray_covariance(fit_box[:3], origin, far, across)
    y = fit_box[:3] - det_box[:3]
    if float(y @ np.linalg.solve(det_noise.total + fit_cov, y)) > gate:
        return det_box, det_noise
    centre, cov = information_fuse([det_box[:3], fit_box[:3]], [det_noise.cov, fit_cov])
    size = fit_box[3:6] * (float(np.linalg.norm(centre - origin)) / max(rng, 1e-6))  # the fit's angular size at that range
    box = np.concatenate([centre, size, fit_box[6:7]])
    return box, ObservationNoise(cov=cov, var_yaw=det_noise.var_yaw, var_size=det_noise.var_size, origin=origin,
                                 bias_cov=det_noise.bias_cov, bias_rel=det_noise.bias_rel)
