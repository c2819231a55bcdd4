import numpy as np

from blinr.frames import box7_corners, project_points
from blinr.synthetic import make_scenario, make_sequence


def test_synthetic_sequence_is_deterministic_and_masks_match_boxes(tmp_path):
    sc = make_scenario(seed=3, frames=2, width=160, height=90, n_parked=2, n_moving=1)
    seq = make_sequence(sc, tmp_path / "a")
    seq2 = make_sequence(make_scenario(seed=3, frames=2, width=160, height=90, n_parked=2, n_moving=1), tmp_path / "b")
    assert (tmp_path / "a" / "000001.png").read_bytes() == (tmp_path / "b" / "000001.png").read_bytes()
    assert [a.instance_id for a in seq.frames[1].annotations] == [a.instance_id for a in seq2.frames[1].annotations]
    assert seq.frames[1].timestamp - seq.frames[0].timestamp == 0.5
    f0 = seq.frames[0]
    assert len(f0.annotations) >= 2
    cam = f0.cameras[0]
    from blinr.synthetic import render_frame

    _, inst = render_frame(sc, 0)
    for k, car in enumerate(sc.cars):
        ys, xs = np.nonzero(inst == k)
        if len(xs) < 20:
            continue
        pix, z = project_points(cam.K, cam.T_world_to_cam, box7_corners(car.box(0.0)[None])[0])
        # every rendered pixel of a car lies inside its projected 3D box (1 px slack)
        assert xs.min() >= pix[:, 0].min() - 1 and xs.max() <= pix[:, 0].max() + 1
        assert ys.min() >= pix[:, 1].min() - 1 and ys.max() <= pix[:, 1].max() + 1
        # and the car sits on the ground: box bottom at z = 0
        assert abs(car.box(0.0)[2] - car.box(0.0)[5] / 2) < 1e-9
