import math

import numpy as np

from blinr.frames import (
    box7_corners,
    box7_from_nuscenes,
    nuscenes_from_box7,
    project_points,
    quaternion_from_yaw,
    wrap_angle,
    yaw_from_quaternion,
)


def test_yaw_quaternion_round_trip():
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert abs(yaw_from_quaternion(quaternion_from_yaw(yaw)) - yaw) < 1e-9
        for scale in (0.5, 2.0, 1.003):  # a non-unit quaternion is the same rotation (was: a wrong yaw)
            q = [scale * v for v in quaternion_from_yaw(yaw)]
            assert abs(wrap_angle(yaw_from_quaternion(q) - yaw)) < 1e-9


def test_wrap_angle_range():
    a = wrap_angle(np.array([math.pi, -math.pi, 3 * math.pi + 0.1, -0.2]))
    assert np.all(a >= -math.pi) and np.all(a < math.pi)
    assert abs(a[2] - (-math.pi + 0.1)) < 1e-9 and abs(a[3] + 0.2) < 1e-12


def test_nuscenes_box_round_trip_and_size_order():
    box = box7_from_nuscenes([1, 2, 3], [1.8, 4.5, 1.5], quaternion_from_yaw(0.3))
    assert np.allclose(box, [1, 2, 3, 4.5, 1.8, 1.5, 0.3])
    back = nuscenes_from_box7(box)
    assert np.allclose(back["size"], [1.8, 4.5, 1.5])


def test_corners_follow_yaw():
    c = box7_corners(np.array([[0, 0, 0, 4.0, 2.0, 1.0, math.pi / 2]]))[0]
    assert np.allclose(c[0], [-1.0, 2.0, -0.5])  # (+l/2, +w/2) rotated by 90 deg
    assert np.allclose(c.mean(0), 0)


def test_projection_matches_k_rt():
    k = np.array([[1000.0, 0, 800], [0, 1000, 450], [0, 0, 1]])
    t = np.eye(4)
    pix, z = project_points(k, t, np.array([[1.0, -0.5, 10.0]]))
    assert np.allclose(pix, [[900, 400]]) and np.allclose(z, [10])
