"""Linear constant-velocity Kalman filters (filterpy) for BOX7 tracks, one step per frame.

Models (``KalmanModel``):

- ``ab3dmot`` (AB3DMOT, REFERENCE 4) and ``reference`` (the paper's public code, REFERENCE 2):
  state ``[x, y, z, theta, l, w, h, vx, vy, vz]``, observation the first 7 (a BOX7 reordered).
  They differ only in the noise matrices.
- ``paper`` (section 3.3 as printed): state ``[x, y, z, s, psi, w, h, l, vx, vy, vz]`` and
  observation ``y = [t, s, psi]`` with ``s = max(w, h, l)``. The printed observation does not
  contain w, h, l, so the filter would never see them; here they are copied from the matched
  observation after each update (a filter with zero measurement noise on them).

The INR tracker's presets ``paper`` and ``lidar`` use the ``ab3dmot`` state: one l, w, h per track, fused over its
observations (docs/tracking.md, "One size per track").

Orientation correction (AB3DMOT): before an update, if the observed heading differs from the
predicted one by more than 90 degrees the prediction is turned by pi; the observation is then
unwrapped next to the prediction so that the innovation is the small angle between them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from blinr.frames import wrap_angle


def _box7_state(b: np.ndarray) -> np.ndarray:
    return np.array([b[0], b[1], b[2], b[6], b[3], b[4], b[5]])


def _box7_box(x: np.ndarray, size: np.ndarray) -> np.ndarray:
    return np.array([x[0], x[1], x[2], max(x[4], 1e-3), max(x[5], 1e-3), max(x[6], 1e-3), wrap_angle(x[3])])


def _paper_state(b: np.ndarray) -> np.ndarray:
    return np.array([b[0], b[1], b[2], max(b[3], b[4], b[5]), b[6], b[4], b[5], b[3]])


def _paper_obs(b: np.ndarray) -> np.ndarray:
    return np.array([b[0], b[1], b[2], max(b[3], b[4], b[5]), b[6]])


def _paper_box(x: np.ndarray, size: np.ndarray) -> np.ndarray:
    l, w, h = size * (max(x[3], 1e-3) / max(size.max(), 1e-6))
    return np.array([x[0], x[1], x[2], l, w, h, wrap_angle(x[4])])


def _box7_obs_cov(cov: np.ndarray, var_yaw: float, var_size: float, box: np.ndarray) -> np.ndarray:
    r = np.zeros((7, 7))
    r[:3, :3] = cov
    r[3, 3] = var_yaw
    r[4:7, 4:7] = np.diag(var_size * np.asarray(box[3:6], dtype=float) ** 2)
    return r


def _paper_obs_cov(cov: np.ndarray, var_yaw: float, var_size: float, box: np.ndarray) -> np.ndarray:
    r = np.zeros((5, 5))
    r[:3, :3] = cov
    r[3, 3] = var_size * float(max(box[3:6])) ** 2
    r[4, 4] = var_yaw
    return r


@dataclass(frozen=True)
class StateLayout:
    """How a model's state and observation vectors hold a BOX7: their sizes, where the heading is (the same index
    in both), and the maps box -> state (without the 3 velocities), box -> observation and (state, last observed
    size l, w, h) -> box; ``obs_cov`` builds the observation covariance R from an observation's uncertainty
    (:class:`blinr.track.noise.ObservationNoise`).
    ``size_from_observation``: the size is copied from each matched box (the paper's state
    holds only s = max(w, h, l))."""

    name: str
    dim_x: int
    dim_z: int
    yaw: int
    state_from_box: Callable[[np.ndarray], np.ndarray]
    obs_from_box: Callable[[np.ndarray], np.ndarray]
    box_from_state: Callable[[np.ndarray, np.ndarray], np.ndarray]
    obs_cov: Callable[[np.ndarray, float, float, np.ndarray], np.ndarray]  # (centre cov, var yaw, var size rel, box) -> R
    size_from_observation: bool = False


BOX7_LAYOUT = StateLayout("box7", dim_x=10, dim_z=7, yaw=3, state_from_box=_box7_state, obs_from_box=_box7_state,
                          box_from_state=_box7_box, obs_cov=_box7_obs_cov)
PAPER_LAYOUT = StateLayout("paper", dim_x=11, dim_z=5, yaw=4, state_from_box=_paper_state, obs_from_box=_paper_obs,
                           box_from_state=_paper_box, obs_cov=_paper_obs_cov,
                           size_from_observation=True)


@dataclass(frozen=True)
class KalmanModel:
    name: str
    p0: tuple[float, ...]  # initial state covariance diagonal
    q: tuple[float, ...]  # process noise diagonal
    r: tuple[float, ...]  # measurement noise diagonal
    layout: StateLayout = BOX7_LAYOUT


AB3DMOT = KalmanModel("ab3dmot", p0=(10.0,) * 7 + (1e4,) * 3, q=(1.0,) * 7 + (0.01,) * 3, r=(1.0,) * 7)
# R = 10 I with the position block x1e4 and theta x1e2; P = 10 I, velocity block 1e6; Q = I, velocity 0.5
REFERENCE = KalmanModel(
    "reference", p0=(10.0,) * 7 + (1e6,) * 3, q=(1.0,) * 7 + (0.5,) * 3, r=(1e5, 1e5, 1e5, 1e3, 10.0, 10.0, 10.0)
)
# the paper gives no noise values: AB3DMOT's, arranged for its 11-d state / 5-d observation
PAPER = KalmanModel("paper", p0=(10.0,) * 8 + (1e4,) * 3, q=(1.0,) * 8 + (0.01,) * 3, r=(1.0,) * 5, layout=PAPER_LAYOUT)
MODELS = {m.name: m for m in (AB3DMOT, REFERENCE, PAPER)}


class BoxKalman:
    """A constant-velocity Kalman track filter (filterpy) over one of the models above; ``box`` is always a
    BOX7. The model's :class:`StateLayout` says how its vectors hold the box: this class does not branch on it."""

    def __init__(self, box: np.ndarray, model: KalmanModel | str = "ab3dmot"):
        from filterpy.kalman import KalmanFilter

        self.model = MODELS[model] if isinstance(model, str) else model
        lay = self.layout = self.model.layout
        kf = KalmanFilter(dim_x=lay.dim_x, dim_z=lay.dim_z)
        f = np.eye(lay.dim_x)
        f[0, lay.dim_x - 3] = f[1, lay.dim_x - 2] = f[2, lay.dim_x - 1] = 1.0  # position += velocity (per frame)
        kf.F = f
        kf.H = np.eye(lay.dim_z, lay.dim_x)
        kf.P = np.diag(self.model.p0).astype(float)
        kf.Q = np.diag(self.model.q).astype(float)
        kf.R = np.diag(self.model.r).astype(float)
        self.kf = kf
        box = np.asarray(box, dtype=float)
        self._size = box[3:6].copy()  # l, w, h of the last matched box (used by size_from_observation layouts)
        kf.x[:, 0] = 0.0
        kf.x[: lay.dim_x - 3, 0] = lay.state_from_box(box)

    @property
    def box(self) -> np.ndarray:
        return self.layout.box_from_state(self.kf.x[:, 0], self._size)

    @property
    def velocity(self) -> np.ndarray:
        """(vx, vy, vz) in metres per frame."""
        return self.kf.x[-3:, 0].copy()

    def predict(self) -> np.ndarray:
        self.kf.predict()
        k = self.layout.yaw
        self.kf.x[k, 0] = wrap_angle(self.kf.x[k, 0])
        return self.box

    def update(self, box: np.ndarray, noise=None, robust_nis: float | None = None) -> np.ndarray:
        """Kalman update with an observed BOX7. ``noise`` (:class:`blinr.track.noise.ObservationNoise`): the
        observation's own covariance, R = blockdiag(centre cov, size, heading) in the layout's order, instead of the
        model's fixed R. ``robust_nis``: when the centre's normalised innovation squared d^2 = y^T S^-1 y (3 dof)
        exceeds it, R is inflated by d^2 / robust_nis (an outlier is down-weighted, not followed)."""
        box = np.asarray(box, dtype=float)
        z = self.layout.obs_from_box(box)
        k = self.layout.yaw
        pred = wrap_angle(self.kf.x[k, 0])
        diff = wrap_angle(z[k] - pred)
        if abs(diff) > math.pi / 2:  # orientation correction: turn the prediction around
            pred = wrap_angle(pred + math.pi)
            diff = wrap_angle(z[k] - pred)
        self.kf.x[k, 0] = pred
        z[k] = pred + diff
        r = None if noise is None else self.layout.obs_cov(noise.total, noise.var_yaw, noise.var_size, box)
        if r is not None and robust_nis is not None:
            nis = self.centre_nis(box[:3], r[:3, :3])
            if nis > robust_nis:
                r = r * (nis / robust_nis)
        self.kf.update(z, R=r)
        self.kf.x[k, 0] = wrap_angle(self.kf.x[k, 0])
        if self.layout.size_from_observation:
            self._size = box[3:6].copy()
        return self.box

    def update_velocity(self, velocity: np.ndarray, var: float) -> None:
        """Kalman update with an observed bird's-eye velocity (vx, vy) in metres per frame, variance ``var`` per axis
        (a detector that estimates velocity; filterpy's functional update, Joseph form, with H picking vx, vy)."""
        from filterpy.kalman import update

        n = self.layout.dim_x
        h = np.zeros((2, n))
        h[0, n - 3] = h[1, n - 2] = 1.0
        self.kf.x, self.kf.P = update(self.kf.x, self.kf.P, np.asarray(velocity, dtype=float)[:2], np.eye(2) * float(var), h)

    def centre_nis(self, centre: np.ndarray, cov: np.ndarray) -> float:
        """Normalised innovation squared of an observed centre (3,) with covariance ``cov`` (m^2):
        y^T (P_pos + cov)^-1 y, y = centre - predicted centre (chi-square with 3 dof when both are right)."""
        y = np.asarray(centre, dtype=float)[:3] - self.kf.x[:3, 0]
        s = self.kf.P[:3, :3] + cov
        return float(y @ np.linalg.solve(s, y))

    @property
    def centre_cov(self) -> np.ndarray:
        """Covariance (3, 3) of the estimated centre, m^2."""
        return self.kf.P[:3, :3].copy()

    def set_process_noise(self, q_pos: float, q_vel: float, q_yaw: float, q_size_rel: float) -> None:
        """Process noise per step (standard deviations: position m, velocity m/frame, heading rad, size relative)."""
        lay, x = self.layout, self.kf.x[:, 0]
        q = np.zeros(lay.dim_x)
        q[:3] = q_pos**2
        q[lay.dim_x - 3:] = q_vel**2
        q[lay.yaw] = q_yaw**2
        for i in range(3, lay.dim_x - 3):  # every size entry (the paper layout's copied w, h, l too)
            if i != lay.yaw:
                q[i] = (q_size_rel * max(abs(x[i]), 1e-3)) ** 2
        self.kf.Q = np.diag(q)

    def set_centre(self, centre: np.ndarray, cov: np.ndarray) -> None:
        """Set the centre (3,) and its covariance (3, 3, m^2), uncorrelated with the rest of the state (a joint estimate
        made outside the filter: blinr.track.fusion.parked_estimate)."""
        self.kf.x[:3, 0] = np.asarray(centre, dtype=float)[:3]
        self.kf.P[:3, :] = 0.0
        self.kf.P[:, :3] = 0.0
        self.kf.P[:3, :3] = np.asarray(cov, dtype=float)

    def set_velocity(self, velocity: np.ndarray, var: float) -> None:
        """Set the velocity (m/frame, (3,)) with variance ``var`` per axis and no correlation with the rest of the
        state: a track decided parked gets (0, 0, 0) and a tiny variance, one decided moving its window's estimate."""
        n = self.layout.dim_x
        self.kf.x[n - 3:, 0] = np.asarray(velocity, dtype=float)
        self.kf.P[n - 3:, :] = 0.0
        self.kf.P[:, n - 3:] = 0.0
        self.kf.P[n - 3:, n - 3:] = np.eye(3) * var
