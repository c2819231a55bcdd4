"""Detector velocities (nuScenes' [vx, vy]): read, kept in records, and fused by the INR tracker with their own
uncertainty (blinr.track.noise NoiseModel.velocity, BoxKalman.update_velocity, window_velocity)."""

import json

import numpy as np
import pytest

from blinr.synthetic import make_scenario
from blinr.track.kalman import BoxKalman
from blinr.track.motion import window_velocity
from blinr.track.tracker import InrTracker, preset
from blinr.track.types import Observation


def _prediction_errors(with_velocity: bool, seed: int, seen: int = 2, missed: int = 2) -> list[float]:
    """Bird's-eye errors of the reported predictions of a car driving past that is detected in its first ``seen``
    frames and then missed for ``missed`` (LiDAR-like boxes, 0.2 m noise per axis, with or without its velocity,
    0.3 m/s noise per axis)."""
    sc = make_scenario(seed=seed, frames=seen + missed)
    car = max(sc.cars, key=lambda c: c.speed)
    rng = np.random.default_rng(seed)
    tracker = InrTracker(preset("lidar", report_lost=missed))
    errs = []
    for i in range(seen + missed):
        t = i * sc.dt
        box = car.box(t)
        det = box.copy()
        det[:3] += rng.normal(0, 0.2, 3)
        v = (car.box(t + 0.05)[:2] - car.box(t - 0.05)[:2]) / 0.1 + rng.normal(0, 0.3, 2)
        obs = [Observation(box=det, score=0.9, velocity=v if with_velocity else None)] if i < seen else []
        res = tracker.step(obs, [sc.camera(i)], timestamp=t)
        if i >= seen:
            errs.append(float(np.linalg.norm(res.tracks[0].box[:2] - box[:2])))
    return errs


def test_a_detectors_velocity_keeps_a_missed_car_where_it_drove():
    """Seen twice, a new track knows its velocity only from two noisy positions (0.2 m each, 0.5 s apart: ~0.57 m/s
    per axis); with the detector's velocity (0.3 m/s) its predictions over two missed frames stay closer to the car.
    Pooled over 8 streets (per street the two noises may fall either way)."""
    plain = np.array([_prediction_errors(False, s) for s in range(8)])
    fused = np.array([_prediction_errors(True, s) for s in range(8)])
    assert fused.mean() < 0.6 * plain.mean(), (fused.mean(), plain.mean())
    assert np.median(fused) < 0.35, fused


def test_update_velocity_weighs_by_the_variances():
    kf = BoxKalman(np.array([0.0, 0, 0, 4, 2, 1.5, 0]), "ab3dmot")
    kf.set_velocity(np.zeros(3), 1.0)
    kf.update_velocity(np.array([2.0, -2.0]), 1.0)  # equal variances: half-way
    assert np.allclose(kf.velocity[:2], [1.0, -1.0]) and kf.velocity[2] == 0.0
    n = kf.layout.dim_x
    assert np.allclose(kf.kf.P[n - 3:n - 1, n - 3:n - 1], np.eye(2) * 0.5)
    assert np.allclose(kf.kf.P, kf.kf.P.T)


def test_window_velocity_counts_observed_velocities():
    t = np.arange(3) * 0.5
    p = np.zeros((3, 3))
    covs = np.array([np.eye(3) * 4.0] * 3)  # imprecise positions
    v0, c0 = window_velocity(t, p, covs)
    v1, c1 = window_velocity(t, p, covs, [(np.array([3.0, 0.0]), 0.01), None, None])
    assert abs(v0[0]) < 1e-9 and 2.5 < v1[0] < 3.0 and c1[0, 0] < 0.01 < c0[0, 0]


def test_velocities_are_read_kept_and_placeholders_dropped(nuscenes_scene_dir, tmp_path, caplog):
    from blinr.datasets.nuscenes import read_scene
    from blinr.datasets.types import detection_record
    from blinr.detections.io import read_detection_results, write_detection_results
    from blinr.detections.simulate import simulate_detections, simulator_config

    seq = read_scene(nuscenes_scene_dir, "scene-0916", cameras="all")
    seq.frames = seq.frames[:4]
    plain = simulate_detections(seq, seed=0)
    dets = simulate_detections(seq, seed=0, config=simulator_config("iid", sigma_velocity=0.3))
    assert [[d.box.tolist() for d in f] for f in dets] == [[d.box.tolist() for d in f] for f in plain]  # same boxes
    assert all(d.velocity is not None for f in dets for d in f) and all(d.velocity is None for f in plain for d in f)
    path = tmp_path / "v.json"
    write_detection_results(path, seq, dets, {"use_camera": True})
    back, _ = read_detection_results(path, seq)
    assert np.allclose(back[0][0].velocity, dets[0][0].velocity, atol=1e-6)
    assert detection_record(back[0][0])["velocity"] == pytest.approx(list(dets[0][0].velocity), abs=1e-6)
    data = json.loads(path.read_text())  # every velocity [0, 0]: the file carries none
    for entries in data["results"].values():
        for e in entries:
            e["velocity"] = [0.0, 0.0]
    path.write_text(json.dumps(data))
    with caplog.at_level("INFO"):
        zero, _ = read_detection_results(path, seq)
    assert all(d.velocity is None for f in zero for d in f) and "carries no velocities" in caplog.text


def test_a_sequence_folder_keeps_detection_velocities(tmp_path):
    from blinr.datasets.sequence import SequenceFormatError, read_sequence, write_sequence
    from blinr.detections.simulate import simulate_detections, simulator_config
    from blinr.synthetic import make_scenario, make_sequence

    seq = make_sequence(make_scenario(seed=0, frames=2, width=96, height=54), tmp_path / "images")
    dets = simulate_detections(seq, seed=0, config=simulator_config("iid", sigma_velocity=0.5))
    write_sequence(tmp_path / "s", seq, dets)
    _, back = read_sequence(tmp_path / "s")
    got, want = ([d.velocity for f in x for d in f] for x in (back, dets))
    assert np.allclose(np.concatenate(got), np.concatenate(want))
    data = json.loads((tmp_path / "s" / "sequence.json").read_text())
    data["frames"][0]["detections"][0]["velocity"] = [1.0]
    (tmp_path / "s" / "sequence.json").write_text(json.dumps(data))
    with pytest.raises(SequenceFormatError, match="velocity"):
        read_sequence(tmp_path / "s")


def test_the_camera_model_leaves_velocities_out_unless_told():
    from blinr.track.fusion import observation_noise

    sc = make_scenario(seed=0, frames=1)
    cam = sc.camera(0)
    o = Observation(box=sc.cars[0].box(0.0), score=0.9, camera=cam.name, velocity=np.array([1.0, 2.0]))
    assert observation_noise(o, [cam], preset("paper").fusion)[1].velocity is None
    told = preset("paper").with_(fusion={"detector": {"velocity": 1.5}}).fusion
    noise = observation_noise(o, [cam], told)[1]
    assert noise.velocity.tolist() == [1.0, 2.0] and noise.var_velocity == pytest.approx(2.25)
    assert observation_noise(o, [cam], preset("lidar").fusion)[1].var_velocity == pytest.approx(0.16)
