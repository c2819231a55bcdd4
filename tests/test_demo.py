import json
from types import SimpleNamespace

import pytest

from blinr.demo import run_demo
from blinr.metrics.sequence import evaluate_sequence
from blinr.synthetic import make_scenario, make_sequence


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory):
    sc = make_scenario(seed=1, frames=4, width=192, height=108, n_parked=3, n_moving=2)
    return make_sequence(sc, tmp_path_factory.mktemp("seq"))


def _gt_tracks(sequence, drop_instance=None, swap_at=None):
    ids = {}
    out = []
    for f in sequence.frames:
        frame = []
        for a in f.annotations:
            if a.instance_id == drop_instance:
                continue
            tid = ids.setdefault(a.instance_id, len(ids))
            if swap_at is not None and f.index >= swap_at and tid in (0, 1):
                tid = 1 - tid
            frame.append(SimpleNamespace(track_id=tid, box=a.box, score=0.9, label="car", velocity=None))
        out.append(frame)
    return out


def test_ground_truth_scores_perfectly_and_errors_cost(small_sequence):
    perfect = evaluate_sequence(small_sequence, _gt_tracks(small_sequence))
    assert perfect["amota"] > 0.99 and perfect["ids"] == 0 and perfect["amotp"] < 0.01
    first = small_sequence.frames[0].annotations[0].instance_id
    missing = evaluate_sequence(small_sequence, _gt_tracks(small_sequence, drop_instance=first))
    assert missing["recall"] < 1.0 and missing["fn"] > 0
    swapped = evaluate_sequence(small_sequence, _gt_tracks(small_sequence, swap_at=2))
    assert swapped["ids"] >= 1


def test_demo_writes_a_complete_run_folder(tmp_path):
    summary = run_demo(tmp_path / "demo", seed=0, frames=3, width=192, height=108, methods=("ab3dmot",), progress=False)
    out = tmp_path / "demo"
    for name in ("summary.json", "metrics.json", "detections.json", "ab3dmot_tracks.mp4", "ab3dmot/run.json"):
        assert (out / name).is_file(), name
    assert len(list((out / "ab3dmot" / "frames").glob("*.json"))) == 3
    assert json.loads((out / "summary.json").read_text()) == summary
    assert 0.0 <= summary["ab3dmot_amota"] <= 1.0 and summary["detections"] > 0
    assert summary["resumed"] is False
    # rerunning a finished demo recomputes nothing: same summary (timings included), images not rewritten
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    again = run_demo(out, seed=0, frames=3, width=192, height=108, methods=("ab3dmot",), progress=False)
    assert again == summary
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == stamps
    # an interrupted demo (no summary yet) resumes its run folders and gives the same numbers
    (out / "summary.json").unlink()
    (out / "ab3dmot" / "frames" / "000002.json").unlink()
    resumed = run_demo(out, seed=0, frames=3, width=192, height=108, methods=("ab3dmot",), progress=False)
    assert resumed["resumed"] is True and resumed["ab3dmot_amota"] == summary["ab3dmot_amota"]
    cfg = json.loads((out / "ab3dmot" / "run.json").read_text())["config"]
    assert cfg["preset"] == "nuscenes" and cfg["tracker_config"]["max_age"] == 2  # a resume by other tracker settings is refused


def test_explain_reads_affinity_terms_from_a_demo_run(tmp_path, capsys):
    from blinr.cli import main
    from blinr.explain import explain_track, load_records

    run_demo(tmp_path / "d", seed=0, frames=3, width=192, height=108, methods=("ab3dmot",), progress=False)
    records = load_records(tmp_path / "d" / "ab3dmot")
    assert sorted(records) == [0, 1, 2]
    matched = [t for t in records[2]["tracks"] if t.get("affinity")]
    assert matched, "some track is matched at frame 2"
    lines = dict(explain_track(records, 2, matched[0]["track_id"]))
    assert float(lines["affinity total"]) == pytest.approx(matched[0]["affinity"]["total"], rel=1e-3)
    assert lines["state"] == matched[0]["state"]
    assert "not alive" in dict(explain_track(records, 2, 10_000))["track"]
    assert main(["explain", str(tmp_path / "d" / "ab3dmot"), "--frame", "2"]) == 0
    assert "affinity iou" in capsys.readouterr().out


def test_demo_refuses_other_settings_and_foreign_folders(tmp_path, capsys):
    from blinr.cli import main

    run_demo(tmp_path / "d", seed=0, frames=2, width=96, height=54, methods=("ab3dmot",), progress=False)
    assert main(["demo", "--out", str(tmp_path / "d"), "--frames", "3", "--size", "96x54", "--methods", "ab3dmot"]) == 2
    err = capsys.readouterr().err
    assert "demo.json" in err and "frames 2 != 3" in err and "Traceback" not in err
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(["demo", "--out", str(mine), "--frames", "2", "--size", "96x54", "--methods", "ab3dmot"]) == 2
    assert "not a blinr demo folder" in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


def test_the_demos_report_shows_the_demos_metrics(tmp_path):
    from blinr.report import build_report

    run_demo(tmp_path / "d", seed=0, frames=3, width=192, height=108, methods=("ab3dmot",), progress=False)
    demo = json.loads((tmp_path / "d" / "metrics.json").read_text())["ab3dmot"]
    build_report(tmp_path / "d" / "ab3dmot", tmp_path / "rep")
    html = (tmp_path / "rep" / "index.html").read_text()
    assert "No metrics" not in html and "No GT events" not in html
    assert f"<td>{demo['amota']:.4g}</td>" in html and f"<td>{demo['recall']:.4g}</td>" in html
