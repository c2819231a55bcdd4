"""`blinr eval kitti` (2D protocol) against TrackEval's own KITTI entry point, on the real mini sequences."""

import json
import subprocess
import sys

import pytest

from blinr.cli import main

pytest.importorskip("trackeval")


@pytest.fixture(scope="module")
def tracked(kitti_mini_dir, tmp_path_factory):
    """``tracked(method, seq)``: tracking results of a mini sequence, made once per module. ``inr`` is the
    INR pipeline's tracker without fitting (fitting needs images; the mini data has 3 per sequence)."""
    done = {}
    root = tmp_path_factory.mktemp("kitti-runs")

    def track(method, seq):
        if (method, seq) not in done:
            run = root / f"{method}-{seq}"
            argv = ["track", "kitti", "--root", str(kitti_mini_dir), "--seq", seq, "--method", method, "--out", str(run)]
            assert main(argv + (["--fit", "none"] if method == "inr" else [])) == 0
            done[method, seq] = run / "tracking_results.txt"
        return done[method, seq]

    return track


def _trackeval_cli(kitti_mini_dir, results, seq, n_frames, folder):
    """TrackEval's run_kitti on files laid out by hand as its README says; its car_summary.txt (written beside
    the tracker's data: its --OUTPUT_FOLDER option cannot be set from the command line) as {field: text}."""
    gt, trk = folder / "gt", folder / "trk"
    (gt / "label_02").mkdir(parents=True)
    (trk / "mine" / "data").mkdir(parents=True)
    (gt / "label_02" / f"{seq}.txt").write_bytes((kitti_mini_dir / "training" / "label_02" / f"{seq}.txt").read_bytes())
    (trk / "mine" / "data" / f"{seq}.txt").write_bytes(results.read_bytes())
    (gt / "evaluate_tracking.seqmap.training").write_text(f"{seq} empty 000000 {n_frames:06d}\n")
    cmd = [sys.executable, "-m", "trackeval.cli.run_kitti", "--GT_FOLDER", str(gt), "--TRACKERS_FOLDER", str(trk)]
    cmd += ["--CLASSES_TO_EVAL", "car", "--USE_PARALLEL", "False", "--PLOT_CURVES", "False"]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=120)
    fields, values = (trk / "mine" / "car_summary.txt").read_text().splitlines()[:2]
    return dict(zip(fields.split(), values.split(), strict=True))


@pytest.mark.parametrize(
    "method,seq,n_frames",
    [
        ("ab3dmot", "0016", 209),
        pytest.param("inr", "0016", 209, marks=pytest.mark.slow),
        pytest.param("ab3dmot", "0001", 447, marks=pytest.mark.slow),
        pytest.param("inr", "0001", 447, marks=pytest.mark.slow),
    ],
)
def test_hota_equals_trackevals_own_entry_point(kitti_mini_dir, tracked, method, seq, n_frames, tmp_path, capsys):
    from blinr.metrics.kitti2d import SUMMARY, trackeval_format

    results = tracked(method, seq)
    theirs = _trackeval_cli(kitti_mini_dir, results, seq, n_frames, tmp_path)
    argv = ["eval", "kitti", "--root", str(kitti_mini_dir), "--seq", seq, "--results", str(results)]
    assert main(argv + ["--json"]) == 0
    ours = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"HOTA", "DetA", "AssA", "MOTA", "IDF1"} <= set(theirs)
    for field, text in theirs.items():
        assert trackeval_format(ours[field]) == text, field
    # the printed line shows TrackEval's digits too
    assert main(argv) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    for field in SUMMARY:
        assert f"{field} {theirs[field]}" in line
    # a LiDAR tracker on its own validation data: far from 0, not perfect
    assert 0.5 < ours["HOTA"] < 0.95 and ours["GT_Dets"] > 500


def test_ground_truth_as_results_scores_one(kitti_mini_dir, tmp_path):
    """The Car lines of the label file, as a tracker's output, are perfect; dropping every other frame halves DetRe."""
    from blinr.metrics.kitti2d import evaluate_kitti_2d

    labels = kitti_mini_dir / "training" / "label_02" / "0016.txt"
    cars = [ln for ln in labels.read_text().splitlines() if ln.split()[2] == "Car"]
    perfect = tmp_path / "perfect.txt"
    perfect.write_text("\n".join(ln + " 1.0" for ln in cars) + "\n")
    m = evaluate_kitti_2d(labels, perfect, "0016", 209)
    assert m["HOTA"] == pytest.approx(1.0) and m["MOTA"] == pytest.approx(1.0) and m["IDF1"] == pytest.approx(1.0)
    assert m["IDSW"] == 0 and m["CLR_FP"] == 0 and m["CLR_FN"] == 0
    half = tmp_path / "half.txt"
    half.write_text("\n".join(ln for ln in cars if int(ln.split()[0]) % 2 == 0) + "\n")
    h = evaluate_kitti_2d(labels, half, "0016", 209)
    assert h["DetPr"] == pytest.approx(1.0) and 0.4 < h["DetRe"] < 0.6 and h["CLR_FP"] == 0


def test_bad_results_get_one_clear_error(kitti_mini_dir, tmp_path, capsys):
    from blinr.metrics.kitti2d import evaluate_kitti_2d

    labels = kitti_mini_dir / "training" / "label_02" / "0016.txt"
    bad = tmp_path / "bad.txt"
    bad.write_text(labels.read_text().splitlines()[0].replace("0 ", "209 ", 1) + "\n")
    with pytest.raises(ValueError, match=r"bad.txt:1: frame 209 is not a frame of sequence 0016"):
        evaluate_kitti_2d(labels, bad, "0016", 209)
    with pytest.raises(ValueError, match="only car and pedestrian"):
        evaluate_kitti_2d(labels, labels, "0016", 209, class_name="cyclist")
    argv = ["eval", "kitti", "--root", str(kitti_mini_dir), "--seq", "0016", "--results", str(tmp_path / "none.txt")]
    assert main(argv) == 2
    assert "none.txt: tracking results not found" in capsys.readouterr().err
