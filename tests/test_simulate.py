"""Monocular-detector simulator: seeded, documented noise behaviour."""

import math

import numpy as np
import pytest

from blinr.detections.simulate import SimulatorConfig, simulate_detections
from blinr.frames import wrap_angle


@pytest.fixture(scope="module")
def scene(nuscenes_scene_dir):
    from blinr.datasets.nuscenes import read_scene

    return read_scene(nuscenes_scene_dir, "scene-0916")


def _key(dets):
    return [[(tuple(np.round(d.box, 9)), d.score, d.camera) for d in f] for f in dets]


def test_seeded(scene):
    a, b, c = simulate_detections(scene, 1), simulate_detections(scene, 1), simulate_detections(scene, 2)
    assert _key(a) == _key(b) and _key(a) != _key(c)
    assert all(d.camera in {cam.name for cam in scene.frames[0].cameras} for f in a for d in f)


def _matched(scene, cfg, seed=0):
    """(range, centre error along the ray, heading error, score) of detections matched to their GT."""
    out = []
    for frame, dets in zip(scene.frames, simulate_detections(scene, seed, cfg), strict=True):
        gts = [a for a in frame.annotations if a.label == "car"]
        if not gts:
            continue
        g = np.array([a.box for a in gts])
        for d in dets:
            j = int(np.argmin(np.linalg.norm(g[:, :2] - d.box[:2], axis=1)))
            cam = next(c for c in frame.cameras if c.name == d.camera)
            pc = cam.T_world_to_cam[:3, :3] @ g[j, :3] + cam.T_world_to_cam[:3, 3]
            err = np.linalg.norm(d.box[:3] - g[j, :3])
            out.append((pc[2], err, abs(wrap_angle(d.box[6] - g[j, 6])), d.score, d.box[3] / g[j, 3]))
    return np.array(out)


def test_noise_grows_with_range_and_scores_follow_quality(scene):
    m = _matched(scene, SimulatorConfig(fp_rate=0.0))
    near, far = m[m[:, 0] < 15], m[m[:, 0] > 25]
    assert len(near) > 20 and len(far) > 20
    assert np.median(far[:, 1]) > 1.5 * np.median(near[:, 1])
    flips = (m[:, 2] > math.pi / 2).mean()
    assert 0.04 < flips < 0.2  # p_flip 0.1
    assert 0.9 < np.median(m[:, 4]) < 1.1 and np.std(m[:, 4]) > 0.02  # size noise
    good, bad = m[m[:, 1] < np.median(m[:, 1])], m[m[:, 1] >= np.median(m[:, 1])]
    assert good[:, 3].mean() > bad[:, 3].mean() + 0.03


def test_misses_grow_with_range_and_false_positives(scene):
    n_clean = sum(map(len, simulate_detections(scene, 0, SimulatorConfig(fp_rate=0.0, r_half=1000.0, p_max=1.0, vis={-1: 1.0}))))
    n_default = sum(map(len, simulate_detections(scene, 0, SimulatorConfig(fp_rate=0.0))))
    n_short = sum(map(len, simulate_detections(scene, 0, SimulatorConfig(fp_rate=0.0, r_half=15.0))))
    assert n_clean > n_default > n_short
    n_fp = sum(map(len, simulate_detections(scene, 0, SimulatorConfig(fp_rate=2.0))))
    assert n_fp > n_default + 41 * 6
