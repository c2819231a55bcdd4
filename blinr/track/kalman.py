"""Linear constant-velocity Kalman filters (filterpy) for BOX7 tracks, one step per frame.

Models (``KalmanModel``):

- ``ab3dmot`` (AB3DMOT, REFERENCE 4) and ``reference`` (the paper's public code, REFERENCE 2):
  state ``[x, y, z, theta, l, w, h, vx, vy, vz]``, observation the first 7 (a BOX7 reordered).
  They differ only in the noise matrices.
- ``paper`` (section 3.3 as printed): state ``[x, y, z, s, psi, w, h, l, vx, vy, vz]`` and
  observation ``y = [t, s, psi]`` with ``s = max(w, h, l)``. The printed observation does not
  contain w, h, l, so the filter would never see them; here they are copied from the matched
  observation after each update (a filter with zero measurement noise on them).

Orientation correction (AB3DMOT): before an update, if the observed heading differs from the
predicted one by more than 90 degrees the prediction is turned by pi; the observation is then
unwrapped next to the prediction so that the innovation is the small angle between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from blinr.frames import wrap_angle


@dataclass(frozen=True)
class KalmanModel:
    name: str
    p0: tuple[float, ...]  # initial state covariance diagonal
    q: tuple[float, ...]  # process noise diagonal
    r: tuple[float, ...]  # measurement noise diagonal


AB3DMOT = KalmanModel("ab3dmot", p0=(10.0,) * 7 + (1e4,) * 3, q=(1.0,) * 7 + (0.01,) * 3, r=(1.0,) * 7)
# R = 10 I with the position block x1e4 and theta x1e2; P = 10 I, velocity block 1e6; Q = I, velocity 0.5
REFERENCE = KalmanModel(
    "reference", p0=(10.0,) * 7 + (1e6,) * 3, q=(1.0,) * 7 + (0.5,) * 3, r=(1e5, 1e5, 1e5, 1e3, 10.0, 10.0, 10.0)
)
# the paper gives no noise values: AB3DMOT's, arranged for its 11-d state / 5-d observation
PAPER = KalmanModel("paper", p0=(10.0,) * 8 + (1e4,) * 3, q=(1.0,) * 8 + (0.01,) * 3, r=(1.0,) * 5)
MODELS = {m.name: m for m in (AB3DMOT, REFERENCE, PAPER)}


class BoxKalman:
    """A Kalman track filter over one of the models above; ``box`` is always a BOX7."""

    def __init__(self, box: np.ndarray, model: KalmanModel | str = "ab3dmot"):
        from filterpy.kalman import KalmanFilter

        self.model = MODELS[model] if isinstance(model, str) else model
        self.paper = self.model.name == "paper"
        dim_x = 11 if self.paper else 10
        dim_z = 5 if self.paper else 7
        kf = KalmanFilter(dim_x=dim_x, dim_z=dim_z)
        f = np.eye(dim_x)
        f[0, dim_x - 3] = f[1, dim_x - 2] = f[2, dim_x - 1] = 1.0
        kf.F = f
        kf.H = np.eye(dim_z, dim_x)
        kf.P = np.diag(self.model.p0).astype(float)
        kf.Q = np.diag(self.model.q).astype(float)
        kf.R = np.diag(self.model.r).astype(float)
        self.kf = kf
        self._size = np.asarray(box[3:6], dtype=float).copy()  # l, w, h (paper model)
        kf.x[:, 0] = 0.0
        kf.x[: dim_x - 3, 0] = self._state_from_box(np.asarray(box, dtype=float))

    # layout helpers ---------------------------------------------------------------
    @property
    def _yaw_index(self) -> int:
        return 4 if self.paper else 3

    def _state_from_box(self, b: np.ndarray) -> np.ndarray:
        if self.paper:
            return np.array([b[0], b[1], b[2], max(b[3], b[4], b[5]), b[6], b[4], b[5], b[3]])
        return np.array([b[0], b[1], b[2], b[6], b[3], b[4], b[5]])

    def _obs_from_box(self, b: np.ndarray) -> np.ndarray:
        if self.paper:
            return np.array([b[0], b[1], b[2], max(b[3], b[4], b[5]), b[6]])
        return np.array([b[0], b[1], b[2], b[6], b[3], b[4], b[5]])

    @property
    def box(self) -> np.ndarray:
        x = self.kf.x[:, 0]
        if self.paper:
            l, w, h = self._size * (max(x[3], 1e-3) / max(self._size.max(), 1e-6))
            return np.array([x[0], x[1], x[2], l, w, h, wrap_angle(x[4])])
        return np.array([x[0], x[1], x[2], max(x[4], 1e-3), max(x[5], 1e-3), max(x[6], 1e-3), wrap_angle(x[3])])

    @property
    def velocity(self) -> np.ndarray:
        """(vx, vy, vz) in metres per frame."""
        return self.kf.x[-3:, 0].copy()

    # filtering --------------------------------------------------------------------
    def predict(self) -> np.ndarray:
        self.kf.predict()
        k = self._yaw_index
        self.kf.x[k, 0] = wrap_angle(self.kf.x[k, 0])
        return self.box

    def update(self, box: np.ndarray) -> np.ndarray:
        box = np.asarray(box, dtype=float)
        z = self._obs_from_box(box)
        k = self._yaw_index  # the observation holds yaw at the state's index (both layouts start alike)
        pred = wrap_angle(self.kf.x[k, 0])
        diff = wrap_angle(z[k] - pred)
        if abs(diff) > math.pi / 2:  # orientation correction: turn the prediction around
            pred = wrap_angle(pred + math.pi)
            diff = wrap_angle(z[k] - pred)
        self.kf.x[k, 0] = pred
        z[k] = pred + diff
        self.kf.update(z)
        self.kf.x[k, 0] = wrap_angle(self.kf.x[k, 0])
        if self.paper:
            self._size = box[3:6].copy()
        return self.box
