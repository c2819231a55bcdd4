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


def _pairs(scene, cfg, seed=0):
    """(detection, its nearest GT car annotation, their bird's-eye distance, the detection's camera) per detection."""
    for frame, dets in zip(scene.frames, simulate_detections(scene, seed, cfg), strict=True):
        gts = [a for a in frame.annotations if a.label == "car"]
        if not gts:
            continue
        g = np.array([a.box for a in gts])
        for d in dets:
            dist = np.linalg.norm(g[:, :2] - d.box[:2], axis=1)
            j = int(np.argmin(dist))
            yield d, gts[j], float(dist[j]), next(c for c in frame.cameras if c.name == d.camera)


def _matched(scene, cfg, seed=0):
    """(range, centre error along the ray, heading error, score) of detections matched to their GT."""
    out = []
    for d, a, _, cam in _pairs(scene, cfg, seed):
        g = np.asarray(a.box, dtype=float)
        pc = cam.T_world_to_cam[:3, :3] @ g[:3] + cam.T_world_to_cam[:3, 3]
        err = np.linalg.norm(d.box[:3] - g[:3])
        out.append((pc[2], err, abs(wrap_angle(d.box[6] - g[6])), d.score, d.box[3] / g[3]))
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


def _relative_range_errors(scene, cfg, seed=0):
    """Per car (instance id): the detections' relative range errors along the camera ray and log size errors."""
    per_car: dict[str, list[tuple[float, float]]] = {}
    for d, a, dist, cam in _pairs(scene, cfg, seed):
        if dist > 6.0:
            continue  # a false positive
        g, o = np.asarray(a.box, dtype=float), cam.T_cam_to_world[:3, 3]
        r_true, r_det = np.linalg.norm(g[:3] - o), np.linalg.norm(d.box[:3] - o)
        per_car.setdefault(a.instance_id, []).append((r_det / r_true - 1.0, float(np.log(d.box[3] / g[3]))))
    return {k: np.array(v) for k, v in per_car.items() if len(v) >= 5}


def test_persistent_errors_are_drawn_once_per_car_and_iid_streams_are_unchanged(scene):
    from blinr.detections.simulate import persistent_errors, simulator_config

    assert simulator_config("iid") == SimulatorConfig()
    cfg = simulator_config("persistent")
    assert cfg == persistent_errors() and cfg.sigma_size_bias == 0.08 and cfg.sigma_depth_bias == 0.08
    with pytest.raises(ValueError, match="unknown detection error mode"):
        simulator_config("gaussian")
    lidar = simulator_config("lidar", fp_rate=0.0)
    assert lidar.sigma_depth_bias == 0.0 and lidar.sigma_depth_rel == 0.005 and lidar.fp_rate == 0.0
    # iid detections are what they were before the mode existed (the per-car size biases have their own stream)
    assert _key(simulate_detections(scene, 4, SimulatorConfig(sigma_size_bias=0.0))) == _key(simulate_detections(scene, 4))
    ratios = {}
    lidar = _relative_range_errors(scene, simulator_config("lidar"))
    assert float(np.median([np.abs(v[:, 0]).mean() for v in lidar.values()])) < 0.02  # ~0.1 m + 0.5 % of the range
    for mode in ("persistent", "iid"):
        cars = _relative_range_errors(scene, simulator_config(mode))
        assert len(cars) >= 40
        for k, what in ((0, "range"), (1, "size")):
            within = float(np.median([np.std(v[:, k]) for v in cars.values()]))  # one car's jitter over its frames
            between = float(np.std([np.mean(v[:, k]) for v in cars.values()]))  # spread of the cars' mean errors
            ratios[mode, what] = between / within
    # persistent: each car keeps its range and size error (measured 2.0 x and 2.6 x its own jitter); iid: mostly
    # jitter (0.58 x and 0.29 x)
    assert ratios["persistent", "range"] > 1.6 and ratios["persistent", "size"] > 2.0, ratios
    assert ratios["iid", "range"] < 0.8 and ratios["iid", "size"] < 0.5, ratios
