import cv2
import numpy as np

from blinr.overlay import draw_tracks, track_colour, write_mp4
from blinr.scene import Camera

# OpenCV camera looking along world +x from 1.5 m height (world z up)
R = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
T = np.eye(4)
T[:3, :3] = R
T[:3, 3] = -R @ np.array([0.0, 0, 1.5])
CAM = Camera("cam", np.array([[200.0, 0, 159.5], [0, 200, 119.5], [0, 0, 1]]), T, 320, 240)


def test_box_drawn_where_projected_and_behind_camera_clipped():
    img = np.zeros((240, 320, 3), np.uint8)
    out = draw_tracks(img, CAM, [(3, [10, 0, 0.75, 4, 2, 1.5, 0]), (4, [-10, 0, 0.75, 4, 2, 1.5, 0])])
    ys, xs = np.nonzero(out.any(-1))
    # car at 8-12 m ahead: its horizontal extent is +-1 m -> about +-25 px around the centre column
    assert abs(xs.mean() - 159.5) < 10 and xs.max() - xs.min() < 80
    assert tuple(out[ys[0], xs[0]]) != (0, 0, 0) and track_colour(3) != track_colour(4)
    assert np.all(img == 0)  # input untouched


def test_write_mp4_round_trip(tmp_path):
    frames = [np.full((48, 64, 3), i * 40, np.uint8) for i in range(5)]
    path = write_mp4(frames, tmp_path / "v.mp4", fps=5)
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert n == 5 and not list(tmp_path.glob(".*"))


def test_atomic_writes_get_normal_permissions(tmp_path):
    import os

    from blinr.io import atomic_write_text

    p = atomic_write_text(tmp_path / "x.txt", "hi")
    mask = os.umask(0)
    os.umask(mask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~mask)
