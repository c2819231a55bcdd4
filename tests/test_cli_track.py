"""The whole CLI path: detections -> blinr track -> blinr eval (in-process)."""

import dataclasses
import json
import sys

import numpy as np
import pytest

from blinr.cli import main


@pytest.fixture(scope="module")
def gt_file(nuscenes_scene_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("gt") / "gt.json"
    assert main(["detections", "gt", "--dataroot", str(nuscenes_scene_dir), "--scene", "scene-0916", "--out", str(out)]) == 0
    return out


def _track(root, dets, out, *extra):
    return main(
        [
            "track",
            "nuscenes",
            "--dataroot",
            str(root),
            "--scene",
            "scene-0916",
            "--detections",
            str(dets),
            "--out",
            str(out),
            *extra,
        ]
    )


def _eval(root, results, capsys):
    capsys.readouterr()
    assert main(["eval", "nuscenes", "--dataroot", str(root), "--results", str(results), "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_gt_as_detections_scores_one(nuscenes_scene_dir, gt_file, tmp_path, capsys):
    out = tmp_path / "inr"
    only = ["--tracker-set", "report_lost_parked=0"]  # only what was detected: perfect
    assert _track(nuscenes_scene_dir, gt_file, out, "--method", "inr", "--fit", "none", *only) == 0
    m = _eval(nuscenes_scene_dir, out / "tracking_results.json", capsys)
    assert set(m) == {"amota", "amotp", "mota", "recall", "ids", "fp", "fn", "samples_scored", "samples_in_scenes"}
    assert m["amota"] >= 0.99 and m["ids"] == 0 and m["samples_scored"] == m["samples_in_scenes"] == 41
    # by default a lost parked track is reported for 2 more frames: a car the devkit drops from the ground truth while
    # it is still there (hidden from the LiDAR) is then a false positive, nothing is missed
    assert _track(nuscenes_scene_dir, gt_file, tmp_path / "inr2", "--method", "inr", "--fit", "none") == 0
    m2 = _eval(nuscenes_scene_dir, tmp_path / "inr2" / "tracking_results.json", capsys)
    assert 0.95 <= m2["amota"] < m["amota"] and m2["ids"] == 0 and m2["fn"] == 0 and m2["fp"] > m["fp"]
    # ground truth is precise: the file says so (meta.blinr_gt), and the fusion weighs it with the lidar noise model
    from blinr.track.noise import NOISE_MODELS

    fusion = json.loads((out / "run.json").read_text())["config"]["tracker_config"]["fusion"]
    assert fusion["detector"] == dataclasses.asdict(NOISE_MODELS["lidar"])
    # AB3DMOT reports each ended track's prediction for one more frame (max_age 2): a few FPs
    out = tmp_path / "ab"
    assert _track(nuscenes_scene_dir, gt_file, out, "--method", "ab3dmot") == 0
    m = _eval(nuscenes_scene_dir, out / "tracking_results.json", capsys)
    assert m["amota"] >= 0.97 and m["ids"] == 0 and m["fn"] == 0
    run = json.loads((out / "run.json").read_text())
    assert run["command"] == "track nuscenes" and run["method"] == "ab3dmot" and run["preset"] == "nuscenes"
    rec = json.loads((out / "frames" / "000005.json").read_text())
    assert rec["frame_index"] == 5 and rec["fits"] == [] and len(rec["cameras"]) == 6
    assert {"track_id", "box", "score", "state", "affinity"} <= set(rec["tracks"][0])


def test_resume_and_refuse(nuscenes_scene_dir, tmp_path, capsys):
    dets = nuscenes_scene_dir / "detections" / "centerpoint_val.json"
    out = tmp_path / "run"
    assert _track(nuscenes_scene_dir, dets, out, "--method", "ab3dmot") == 0
    full = json.loads((out / "tracking_results.json").read_text())
    for i in range(20, 41):  # as if interrupted after frame 19
        (out / "frames" / f"{i:06d}.json").unlink()
    (out / "tracking_results.json").unlink()
    capsys.readouterr()
    assert _track(nuscenes_scene_dir, dets, out, "--method", "ab3dmot") == 0
    assert "(20 resumed)" in capsys.readouterr().out
    assert json.loads((out / "tracking_results.json").read_text()) == full
    assert _track(nuscenes_scene_dir, dets, out, "--method", "ab3dmot", "--preset", "kitti") == 2
    assert "different run" in capsys.readouterr().err


def test_lidar_detections_suggest_the_lidar_preset(nuscenes_scene_dir, tmp_path, caplog):
    dets = nuscenes_scene_dir / "detections" / "centerpoint_val.json"  # meta.use_lidar: true
    base = ("--method", "inr", "--fit", "none", "--frames", "0:3")
    with caplog.at_level("WARNING"):
        assert _track(nuscenes_scene_dir, dets, tmp_path / "default", *base) == 0
    assert "--preset lidar" in caplog.text and "centerpoint_val.json" in caplog.text
    run = json.loads((tmp_path / "default" / "run.json").read_text())
    assert run["preset"] == "paper" and run["config"]["tracker_config"]["name"] == "paper"
    assert run["config"]["tracker_config"]["weights"]["giou_gate"] is None  # every setting, defaults included
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert _track(nuscenes_scene_dir, dets, tmp_path / "lidar", *base, "--preset", "lidar") == 0
    assert "--preset lidar" not in caplog.text
    assert json.loads((tmp_path / "lidar" / "run.json").read_text())["preset"] == "lidar"


def test_bad_detections_file(nuscenes_scene_dir, tmp_path, capsys):
    wrong = tmp_path / "other_scene.json"
    wrong.write_text(json.dumps({"results": {"a" * 32: [], "b" * 32: []}}))
    assert _track(nuscenes_scene_dir, wrong, tmp_path / "r", "--method", "ab3dmot") == 2
    err = capsys.readouterr().err
    assert "other_scene.json" in err and "another scene" in err


def test_inr_without_fitter(nuscenes_scene_dir, gt_file, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "blinr.fit", None)  # import blinr.fit -> ImportError
    assert _track(nuscenes_scene_dir, gt_file, tmp_path / "r", "--method", "inr") == 2
    assert "fitter not available" in capsys.readouterr().err


def test_simulate_cli(nuscenes_scene_dir, tmp_path, capsys):
    out = tmp_path / "sim.json"
    args = [
        "detections",
        "simulate",
        "--dataroot",
        str(nuscenes_scene_dir),
        "--scene",
        "scene-0916",
        "--seed",
        "4",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["meta"]["use_camera"] is True and doc["meta"]["blinr_simulator"]["seed"] == 4
    assert len(doc["results"]) == 41
    assert main(args) == 2  # no overwrite
    assert "exists" in capsys.readouterr().err


def test_track_kitti_cli(kitti_mini_dir, tmp_path, capsys):
    out = tmp_path / "k"
    assert main(["track", "kitti", "--root", str(kitti_mini_dir), "--seq", "0016", "--method", "ab3dmot", "--out", str(out)]) == 0
    lines = (out / "tracking_results.txt").read_text().splitlines()
    assert len(lines) > 100
    f = lines[0].split()
    assert len(f) == 18 and f[2] == "Car"
    assert json.loads((out / "run.json").read_text())["preset"] == "kitti"


def test_track_sequence_cli(tmp_path):
    from blinr.datasets.sequence import write_sequence
    from blinr.datasets.types import Annotation, Detection, Frame, Sequence
    from blinr.scene import Camera

    cam = Camera("front", [[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]], np.eye(4), 128, 96)
    frames, dets = [], []
    for i in range(5):
        box = np.array([0.5 * i, 0, 10 + i, 4, 2, 1.5, 0])
        frames.append(Frame(i, 0.25 * i, f"t{i}", [cam], np.eye(4), [Annotation(box, "car", "car_001")]))
        dets.append([Detection(box, 0.9, "car", camera="front")])
    write_sequence(tmp_path / "seq", Sequence("fab", frames), dets)
    out = tmp_path / "run"
    assert main(["track", "sequence", "--path", str(tmp_path / "seq"), "--method", "ab3dmot", "--out", str(out)]) == 0
    res = json.loads((out / "tracking_results.json").read_text())["results"]
    assert [len(res[f"t{i}"]) for i in range(5)] == [1] * 5
    assert {b["tracking_id"] for r in res.values() for b in r} == {"1"}


def test_inr_pipeline_with_a_fake_fitter_resumes_without_refitting(nuscenes_scene_dir, gt_file, tmp_path, monkeypatch, capsys):
    import blinr.track.pipeline as pipeline

    calls = []

    def fake_load_fitter(options=None, patch_dir=None, prior="shipped"):
        def fit(frame, dets, cameras):
            calls.append(frame.index)
            out = []
            for i, d in enumerate(dets):
                emb = np.zeros(8)
                emb[i % 8] = 1.0
                out.append(
                    {
                        "detection_index": i,
                        "box": d.box,
                        "camera": cameras[0].name,
                        "scale": 4.0,
                        "w_shape": emb[:4],
                        "w_texture": emb[4:],
                        "losses": [1.0, 0.5],
                        "loss_terms": {"rgb": [0.2, 0.1]},
                    }
                )
            if dets:
                out.append({"detection_index": 0, "fitted": False, "skip_reason": "test"})
            return out

        return fit

    monkeypatch.setattr(pipeline, "load_fitter", fake_load_fitter)
    out = tmp_path / "inr"
    args = ["--method", "inr", "--cameras", "CAM_FRONT", "--frames", "0:6"]
    assert _track(nuscenes_scene_dir, gt_file, out, *args) == 0
    assert 5 in calls and calls == sorted(set(calls))  # once per frame with cars in view
    rec = json.loads((out / "frames" / "000003.json").read_text())
    assert rec["fits"] and [c["name"] for c in rec["cameras"]] == ["CAM_FRONT"]
    fit = rec["fits"][0]
    assert len(fit["w_shape"]) == 4 and fit["losses"][1] == {"step": 1, "total": 0.5, "rgb": 0.1}
    assert any(s["reason"] == "not fitted: test" for s in rec["skipped"])
    tracked = [t for t in rec["tracks"] if t["state"] == "tracked"]
    assert tracked and tracked[0]["affinity"]["latent"] is not None
    first = json.loads((out / "tracking_results.json").read_text())
    (out / "frames" / "000005.json").unlink()
    calls.clear()
    assert _track(nuscenes_scene_dir, gt_file, out, *args) == 0
    assert calls == [5]  # only the missing frame is fitted again
    assert json.loads((out / "tracking_results.json").read_text()) == first


def test_detections_under_fit_min_score_are_tracked_with_their_own_box(nuscenes_scene_dir, tmp_path, monkeypatch):
    import blinr.track.pipeline as pipeline

    scores = []

    def fake_load_fitter(options=None, patch_dir=None, prior="shipped"):
        def fit(frame, dets, cameras):
            scores.extend(d.score for d in dets)
            emb = {"w_shape": np.ones(2), "w_texture": np.ones(2)}
            return [{"detection_index": i, "box": d.box, "camera": cameras[0].name, **emb} for i, d in enumerate(dets)]

        return fit

    monkeypatch.setattr(pipeline, "load_fitter", fake_load_fitter)
    dets = nuscenes_scene_dir / "detections" / "centerpoint_val.json"
    out = tmp_path / "lidar"
    assert _track(nuscenes_scene_dir, dets, out, "--method", "inr", "--preset", "lidar", "--frames", "0:2") == 0
    assert scores and min(scores) >= 0.4  # lidar: every detection is tracked, only those >= 0.4 are fitted
    rec = json.loads((out / "frames" / "000001.json").read_text())
    low = {s["detection_index"] for s in rec["skipped"] if "fit_min_score" in s["reason"]}
    assert low and all(rec["detections"][i]["score"] < 0.4 for i in low)
    matched = {t["detection_index"] for t in rec["tracks"] if t["state"] in ("tracked", "new")}
    assert low <= matched  # observed with their own box, no latents


@pytest.mark.slow
def test_inr_with_the_real_fitter_two_frames(nuscenes_scene_dir, gt_file, tmp_path, capsys):
    pytest.importorskip("blinr.fit")
    out = tmp_path / "inr"
    args = ["--method", "inr", "--prior", "standin", "--cameras", "CAM_FRONT", "--frames", "10:12"]
    assert _track(nuscenes_scene_dir, gt_file, out, *args) == 0
    rec = json.loads((out / "frames" / "000011.json").read_text())
    assert rec["fits"] and rec["fits"][0]["w_texture"] and rec["fits"][0]["patch_render"].startswith("patches/")
    assert (out / rec["fits"][0]["patch_render"]).is_file()


def test_eval_kitti_cli(kitti_mini_dir, tmp_path, capsys):
    out = tmp_path / "k"
    assert main(["track", "kitti", "--root", str(kitti_mini_dir), "--seq", "0016", "--method", "ab3dmot", "--out", str(out)]) == 0
    capsys.readouterr()
    args = [
        "eval",
        "kitti",
        "--root",
        str(kitti_mini_dir),
        "--seq",
        "0016",
        "--results",
        str(out / "tracking_results.txt"),
        "--json",
        "--protocol",
        "bev",
    ]
    assert main(args) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"mota", "idf1", "ids", "fp", "fn"} <= set(m) and m["recall"] > 0.5


def test_a_detection_the_fitter_skips_is_still_observed_with_its_box():
    from blinr.datasets.types import Detection, Frame
    from blinr.track.pipeline import fit_frame_observations

    dets = [Detection(box=np.array([10.0, 0, 0.8, 4.5, 1.8, 1.6, 0.0]), score=0.9, label="car") for _ in range(3)]
    dets[2] = Detection(box=np.array([20.0, 5, 0.8, 4.5, 1.8, 1.6, 0.3]), score=0.7, label="car")

    def fit(frame, sub, cameras):  # fits the first, skips the second (e.g. fully occluded); the third was not wanted
        return [
            {"detection_index": 0, "box": sub[0].box + [0.5, 0, 0, 0, 0, 0, 0], "w_shape": np.ones(4), "w_texture": np.ones(2)},
            {"detection_index": 1, "fitted": False, "skip_reason": "occluded: 0 own pixels visible"},
        ]

    frame = Frame(index=0, timestamp=0.0, token="t", cameras=[])
    fits, obs, skipped, light = fit_frame_observations(fit, frame, dets, [], wanted=[0, 2])
    assert light is None  # the fitter gave no light
    assert [f["detection_index"] for f in fits] == [0]
    assert skipped == [{"detection_index": 2, "reason": "not fitted: occluded: 0 own pixels visible"}]
    assert [o.detection_index for o in obs] == [0, 2]
    assert obs[0].box[0] == 10.5 and obs[0].embedding is not None  # the fit's box and latents
    np.testing.assert_array_equal(obs[1].box, dets[2].box)  # the skipped one: its detection box, no latents
    assert obs[1].embedding is None and obs[1].score == 0.7


def test_tracker_settings_override_the_preset():
    from blinr.commands.track import parse_settings
    from blinr.track.pipeline import make_tracker

    over = parse_settings(["min_score=0", "accept=0.8", 'weights={"latent": 0}', "latent_norm=none"])
    assert over == {"min_score": 0, "accept": 0.8, "weights": {"latent": 0}, "latent_norm": "none"}
    cfg = make_tracker("inr", "paper", over).config
    assert (cfg.name, cfg.min_score, cfg.accept, cfg.weights.latent, cfg.weights.iou, cfg.latent_norm) == (
        "paper",
        0,
        0.8,
        0,
        1.4,
        "none",
    )
    assert make_tracker("ab3dmot", None, {"max_age": 3}).config.max_age == 3
    with pytest.raises(ValueError, match="no setting acept.*settings: accept"):
        make_tracker("inr", None, {"acept": 0.8})
    with pytest.raises(ValueError, match="weights has no field latnt; fields: iou, latent, "):
        make_tracker("inr", None, {"weights": {"latnt": 0}})
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_settings(["accept"])


def test_bad_tracker_setting_fails_before_the_run_folder_exists(nuscenes_scene_dir, gt_file, tmp_path, capsys):
    out = tmp_path / "bad"
    assert _track(nuscenes_scene_dir, gt_file, out, "--method", "ab3dmot", "--tracker-set", "max_agee=3") == 2
    assert "no setting max_agee" in capsys.readouterr().err and not out.exists()
    assert _track(nuscenes_scene_dir, gt_file, out, "--method", "ab3dmot", "--tracker-set", "max_age=1") == 0
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["tracker_set"] == {"max_age": 1}
    recs = [json.loads(p.read_text()) for p in sorted((out / "frames").glob("*.json"))]
    # max_age 1: an unmatched track is never reported (AB3DMOT's default 2 reports it once more)
    assert all(t["detection_index"] is not None for r in recs for t in r["tracks"] if t["reported"])


def test_fit_settings_reach_the_fitter_and_bad_ones_fail_early(nuscenes_scene_dir, gt_file, tmp_path, capsys):
    pytest.importorskip("blinr.fit")
    out = tmp_path / "inr"
    base = ["--method", "inr", "--prior", "standin", "--cameras", "CAM_FRONT", "--frames", "10:11"]
    assert _track(nuscenes_scene_dir, gt_file, out, *base, "--fit-set", "stepz=2") == 2
    assert "unknown fitter setting(s) stepz" in capsys.readouterr().err and not out.exists()
    assert _track(nuscenes_scene_dir, gt_file, out, *base, "--fit-set", "rotation=quaternion") == 2
    assert "FitConfig.rotation" in capsys.readouterr().err and not out.exists()
    for bad, says in (("perceptual=lpipz", "FitConfig.perceptual"), ("min_rotation_px=big", "FitConfig.min_rotation_px"),
                      ("device=cuda", "unknown fitter setting(s) device")):
        assert _track(nuscenes_scene_dir, gt_file, out, *base, "--fit-set", bad) == 2
        assert says in capsys.readouterr().err and not out.exists()
    assert _track(nuscenes_scene_dir, gt_file, out, "--method", "ab3dmot", "--fit-set", "steps=2") == 2
    assert "only with --method inr" in capsys.readouterr().err and not out.exists()
    assert _track(nuscenes_scene_dir, gt_file, out, *base, "--fit-set", "preset=none", "steps=2") == 0
    rec = json.loads((out / "frames" / "000010.json").read_text())
    # the losses of 2 steps and of the final state (the default schedule would give 9)
    assert rec["fits"] and all(len(f["losses"]) == 3 for f in rec["fits"])
    config = json.loads((out / "run.json").read_text())["config"]
    assert config["fit_set"] == {"preset": "none", "steps": 2}
    assert config["fit_config"]["steps"] == 2 and config["fit_config"]["mesh_cells"] == [24, 12, 12]  # defaults recorded too
    # a resume with other fitter settings is refused
    assert _track(nuscenes_scene_dir, gt_file, out, *base, "--fit-set", "preset=none", "steps=3") == 2
    assert "fit_set" in capsys.readouterr().err


def test_the_fitted_light_is_recorded_per_frame_and_explained(nuscenes_scene_dir, gt_file, tmp_path):
    """FitConfig.light: each frame record holds its fitted sun, sky and gains (docs/run_format.md), a resume reads it
    back, and ``blinr explain`` shows it."""
    pytest.importorskip("blinr.fit")
    from blinr.explain import explain_track, load_records

    out = tmp_path / "lit"
    base = ["--method", "inr", "--prior", "standin", "--cameras", "CAM_FRONT", "--frames", "10:11",
            "--fit-set", "preset=none", "steps=1", 'light="sun_sky"']
    assert _track(nuscenes_scene_dir, gt_file, out, *base) == 0
    rec = json.loads((out / "frames" / "000010.json").read_text())
    light = rec["light"]
    assert -90.0 <= light["sun_elevation_deg"] <= 90.0 and len(light["sky_rgb"]) == 3
    assert set(light["gain"]) == {"CAM_FRONT"} and light["gain"]["CAM_FRONT"] == pytest.approx(1.0)  # one camera
    track = next(t for t in rec["tracks"] if t["detection_index"] is not None)
    lines = dict(explain_track(load_records(out), 10, track["track_id"]))
    assert f"elevation {light['sun_elevation_deg']:.4g}" in lines["frame light: sun"]
    assert "CAM_FRONT" in lines["frame light: camera gains"]
    stamp = (out / "frames" / "000010.json").stat().st_mtime_ns
    assert _track(nuscenes_scene_dir, gt_file, out, *base) == 0  # resumed: the record is read back, not refitted
    assert (out / "frames" / "000010.json").stat().st_mtime_ns == stamp
    assert json.loads((out / "frames" / "000010.json").read_text())["light"] == light


def test_unknown_scene_is_one_line_without_stray_quotes(nuscenes_scene_dir, gt_file, tmp_path, capsys):
    assert main(["track", "nuscenes", "--dataroot", str(nuscenes_scene_dir), "--scene", "scene-0061", "--detections",
                 str(gt_file), "--method", "ab3dmot", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err == "blinr: error: scene 'scene-0061' not in this nuScenes database (have scene-0916)\n"


def test_a_partial_run_logs_the_frames_it_skips_and_refuses_an_empty_file(nuscenes_scene_dir, tmp_path, caplog, capsys):
    dets = nuscenes_scene_dir / "detections" / "centerpoint_val.json"  # scene-0916 only: 41 samples
    with caplog.at_level("INFO"):
        assert _track(nuscenes_scene_dir, dets, tmp_path / "r", "--method", "ab3dmot", "--frames", "0:8") == 0
    assert "33 sample(s) of scene-0916 outside the 8 frames run skipped" in caplog.text and "other scenes" not in caplog.text
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({"meta": {}, "results": {}}))
    capsys.readouterr()
    assert _track(nuscenes_scene_dir, empty, tmp_path / "e", "--method", "ab3dmot") == 2
    assert "empty.json: field 'results' is empty" in capsys.readouterr().err and not (tmp_path / "e").exists()


def test_a_partial_run_is_scored_on_its_frames_by_eval_track_and_report(nuscenes_scene_dir, gt_file, tmp_path, capsys):
    from blinr.report import build_report

    out = tmp_path / "part"
    assert _track(nuscenes_scene_dir, gt_file, out, "--method", "ab3dmot", "--frames", "0:8", "--eval") == 0
    m = _eval(nuscenes_scene_dir, out / "tracking_results.json", capsys)
    assert m["samples_scored"] == 8 and m["samples_in_scenes"] == 41
    assert m["recall"] > 0.5 and m["amota"] > 0.3  # GT as detections, scored on the 8 frames run (was 0: 33 empty frames)
    stored = json.loads((out / "metrics.json").read_text())
    assert {k: stored[k] for k in m} == m
    (out / "metrics.json").unlink()  # the report computes its own from the run's records and the GT
    build_report(out, tmp_path / "rep")
    html = (tmp_path / "rep" / "index.html").read_text()
    assert f"<td>{m['amota']:.4g}</td>" in html and f"<td>{m['recall']:.4g}</td>" in html
    assert "scored on the 8 of 41 samples" in html
    capsys.readouterr()
    assert main(["eval", "nuscenes", "--dataroot", str(nuscenes_scene_dir), "--results", str(out / "tracking_results.json"),
                 "--json", "--all-samples"]) == 0
    whole = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert whole["samples_scored"] == 41 and whole["recall"] < m["recall"]


def test_report_of_a_nuscenes_run_links_the_cameras_at_full_size(nuscenes_scene_dir, tmp_path):
    import cv2

    from blinr.report import build_report

    dets = nuscenes_scene_dir / "detections" / "centerpoint_val.json"
    assert _track(nuscenes_scene_dir, dets, tmp_path / "r", "--method", "ab3dmot", "--cameras", "CAM_FRONT", "--frames",
                  "0:2") == 0
    build_report(tmp_path / "r", tmp_path / "rep")
    assets = tmp_path / "rep" / "assets"
    assert cv2.imread(str(assets / "mosaic_000001.jpg")).shape[1] == 1400  # the page's width
    assert cv2.imread(str(assets / "mosaic_full_000001.jpg")).shape[1] == 1600  # the camera's own
    page = (tmp_path / "rep" / "frames" / "000001.html").read_text()
    assert '<a href="../assets/mosaic_full_000001.jpg"><img class="wide"' in page


def test_joint_settings_are_checked_before_the_run_folder_exists(nuscenes_scene_dir, gt_file, tmp_path, capsys):
    out = tmp_path / "bad"
    base = ["--method", "inr", "--prior", "standin", "--cameras", "CAM_FRONT", "--frames", "10:11"]
    assert _track(nuscenes_scene_dir, gt_file, out, *base, "--joint-set", "windw=3") == 2
    assert "--joint-set" in capsys.readouterr().err and not out.exists()
    assert _track(nuscenes_scene_dir, gt_file, out, *base, "--joint-set", "window=2", "min_frames=3") == 2
    assert "min_frames" in capsys.readouterr().err and not out.exists()
    assert _track(nuscenes_scene_dir, gt_file, out, "--method", "ab3dmot", "--joint-set", "window=2") == 2
    assert "only with --method inr" in capsys.readouterr().err and not out.exists()
    assert _track(nuscenes_scene_dir, gt_file, out, *base, "--joint", "off") == 0
    assert json.loads((out / "run.json").read_text())["config"]["joint"] is None
