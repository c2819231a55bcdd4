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


def _drawn(colour, xy, size=(60, 120)):
    from blinr.overlay import put_label

    img = np.zeros((*size, 3), np.uint8)
    put_label(img, "12", xy, colour)
    return np.all(np.abs(img.astype(int) - colour) <= 40, axis=-1)


def test_labels_stay_whole_inside_the_image():
    middle = _drawn((255, 200, 0), (50, 30))
    for xy in ((118, 30), (-20, 30), (50, 2), (50, 200)):  # past the right, left, top and bottom edges
        edge = _drawn((255, 200, 0), xy)
        assert edge.sum() == middle.sum(), xy  # no part cut off: as many label pixels as in the middle
    assert _drawn((255, 200, 0), (118, 30)).nonzero()[1].max() < 118


def test_replay_labels_are_drawn_in_their_boxs_colour_inside_the_image():
    from blinr.blender.replay import draw_labels
    from blinr.blender.scene import track_color
    from blinr.scene import Scene, SceneObject

    # a car 10 m ahead, its box centre 2.4 m left of the right image edge's ray: the label would pass the edge
    objs = [SceneObject(0, np.array([10.0, -7.8, 0.75, 4, 2, 1.5, 0]), track_id=2),
            SceneObject(1, np.array([-10.0, 0, 0.75, 4, 2, 1.5, 0]), track_id=3)]  # behind the camera: no label
    img = draw_labels(np.zeros((120, 160, 3), np.uint8), Scene(0, 0.0, cameras=[CAM], objects=objs), CAM)  # a 50 % render
    want = np.array([255 * c for c in track_color(2)[:3]])
    ys, xs = np.nonzero(np.all(np.abs(img.astype(int) - want) <= 30, axis=-1))
    assert len(xs) >= 5 and xs.max() < 160 and xs.min() > 130  # at the right edge, whole
    far = np.array([255 * c for c in track_color(3)[:3]])
    assert not np.all(np.abs(img.astype(int) - far) <= 30, axis=-1).any()


def test_replay_defaults_to_half_resolution_and_says_how_to_draw_fitted_cars():
    import argparse

    from blinr.blender.replay import add_arguments

    ap = add_arguments(argparse.ArgumentParser())
    assert ap.parse_args(["run", "--out", "o"]).scale == 50
    assert "boxes only" in next(a.help for a in ap._actions if a.dest == "generate")
