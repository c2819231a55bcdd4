"""Coordinate frames, units and box layouts: the one place they are defined.

Frames
------
- **world**: nuScenes global frame (metres), z up. KITTI and blinr's own sequences are
  converted into a z-up world frame by their readers.
- **camera**: OpenCV, x right, y down, z forward (optical axis). ``T_world_to_cam`` is a
  4x4 matrix mapping homogeneous world points to camera points. Blender's camera frame
  (x right, y up, z backward) is converted in exactly one function,
  ``blinr.blender.camera.opencv_to_blender_camera``.
- **object**: canonical car frame, x forward along the length, y to the left, z up, origin at
  the box centre. ``T_obj_to_world`` places it in the world.

Units: metres and radians everywhere.

Box layout
----------
``BOX7 = (x, y, z, l, w, h, yaw)``: box centre in world coordinates, length along the
object's x axis, width along y, height along z, and yaw = rotation of the object's x axis
about world +z, counter-clockwise from world +x, wrapped to [-pi, pi).
nuScenes stores size as ``[w, l, h]`` and rotation as a quaternion ``[w, x, y, z]``;
``box7_from_nuscenes`` / ``nuscenes_from_box7`` convert.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

BOX7_FIELDS = ("x", "y", "z", "l", "w", "h", "yaw")


def wrap_angle(a):
    """Wrap angles (radians, scalar or array) to [-pi, pi)."""
    out = (np.asarray(a, dtype=float) + math.pi) % (2 * math.pi) - math.pi
    return float(out) if out.ndim == 0 else out


def yaw_from_quaternion(q: Sequence[float]) -> float:
    """Yaw (rotation about +z) of a quaternion given as ``[w, x, y, z]`` (nuScenes order); any non-zero
    norm (the form below is invariant to the quaternion's scale)."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quaternion_from_yaw(yaw: float) -> list[float]:
    """Quaternion ``[w, x, y, z]`` of a rotation by ``yaw`` about +z."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def rotation_matrix_from_quaternion(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("zero-norm quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rigid_transform(rotation: np.ndarray, translation: Sequence[float]) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = np.asarray(translation, dtype=float)
    return t


def yaw_rotation(yaw: float) -> np.ndarray:
    """3x3 rotation about +z by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box7_from_nuscenes(translation: Sequence[float], size_wlh: Sequence[float], rotation_wxyz: Sequence[float]) -> np.ndarray:
    """BOX7 from nuScenes' ``translation``, ``size`` ([w, l, h]) and ``rotation`` ([w, x, y, z])."""
    w, l, h = (float(v) for v in size_wlh)
    x, y, z = (float(v) for v in translation)
    return np.array([x, y, z, l, w, h, wrap_angle(yaw_from_quaternion(rotation_wxyz))])


def nuscenes_from_box7(box: Sequence[float]) -> dict[str, list[float]]:
    """nuScenes ``translation``, ``size`` ([w, l, h]) and ``rotation`` ([w, x, y, z]) of a BOX7."""
    x, y, z, l, w, h, yaw = (float(v) for v in box)
    return {"translation": [x, y, z], "size": [w, l, h], "rotation": quaternion_from_yaw(yaw)}


def obj_to_world(box: Sequence[float]) -> np.ndarray:
    """4x4 ``T_obj_to_world`` of a BOX7 (object frame at the box centre, x along the length)."""
    return rigid_transform(yaw_rotation(float(box[6])), box[:3])


def box7_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (N, 8, 3) of BOX7 boxes (N, 7) in world coordinates.

    Order: bottom face (z = -h/2) counter-clockwise seen from above starting at
    (+l/2, +w/2), then the top face in the same order.
    """
    boxes = np.atleast_2d(np.asarray(boxes, dtype=float))
    sx = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    local = np.stack([sx[None] * boxes[:, 3:4], sy[None] * boxes[:, 4:5], sz[None] * boxes[:, 5:6]], -1)
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + boxes[:, 0:1]
    y = s * local[..., 0] + c * local[..., 1] + boxes[:, 1:2]
    z = local[..., 2] + boxes[:, 2:3]
    return np.stack([x, y, z], -1)


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3)."""
    points = np.asarray(points, dtype=float)
    return points @ t[:3, :3].T + t[:3, 3]


def project_points(k: np.ndarray, t_world_to_cam: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) with OpenCV intrinsics ``k``; returns pixels (N, 2), depth (N,).

    Pixel coordinates are continuous with (0, 0) at the centre of the top-left pixel.
    """
    pc = transform_points(t_world_to_cam, points_world)
    z = pc[:, 2]
    uv = pc @ np.asarray(k, dtype=float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = uv[:, :2] / uv[:, 2:3]
    return pix, z
