"""nuScenes tracking metrics through the devkit's TrackingEvaluation."""

import numpy as np
import pytest


@pytest.fixture(scope="module")
def nus(nuscenes_scene_dir):
    from blinr.datasets.nuscenes import load_nuscenes, read_scene

    return load_nuscenes(nuscenes_scene_dir), read_scene(nuscenes_scene_dir, "scene-0916")


def _results(seq, per_frame_boxes):
    from blinr.datasets.nuscenes import tracking_box_json, tracking_results_json

    return tracking_results_json(
        seq,
        [
            [tracking_box_json(f.token, b, tid, s) for b, tid, s in boxes]
            for f, boxes in zip(seq.frames, per_frame_boxes, strict=True)
        ],
    )


def test_filtered_gt_scores_one_raw_gt_less(nus):
    from blinr.detections.gt import gt_detections
    from blinr.metrics.nuscenes import evaluate_tracking

    nusc, seq = nus
    ids = {}
    raw = [[(a.box, ids.setdefault(a.instance_id, len(ids)), 1.0) for a in f.annotations if a.label == "car"] for f in seq.frames]
    m_raw = evaluate_tracking(nusc, _results(seq, raw))
    assert 0.9 < m_raw["amota"] < 0.99 and m_raw["fp"] > 0  # zero-point boxes are not in the evaluated GT
    filt = [[(a.box, ids[a.instance_id], 1.0) for a in f.annotations if a.label == "car" and a.num_pts > 0] for f in seq.frames]
    m = evaluate_tracking(nusc, _results(seq, filt))
    assert m["amota"] == pytest.approx(1.0) and m["ids"] == 0 and m["fn"] == 0 and m["recall"] == 1.0
    assert m["amotp"] < 0.05
    # the eval-mode GT detections are the evaluated set
    gt = gt_detections(seq, mode="eval")
    assert sum(map(len, gt)) == m["gt"]


def test_shifted_tracks_and_empty(nus):
    from blinr.metrics.nuscenes import evaluate_tracking

    nusc, seq = nus
    ids = {}
    shifted = [
        [
            (a.box + np.array([3.0, 0, 0, 0, 0, 0, 0]), ids.setdefault(a.instance_id, len(ids)), 1.0)
            for a in f.annotations
            if a.label == "car"
        ]
        for f in seq.frames
    ]
    m = evaluate_tracking(nusc, _results(seq, shifted))
    assert m["amota"] < 0.05 and m["recall"] < 0.3  # 3 m off: beyond the 2 m match distance (but near other cars)
    m = evaluate_tracking(nusc, _results(seq, [[] for _ in seq.frames]))
    assert m["amota"] == 0.0 and m["fn"] == m["gt_boxes"] > 0


def test_bad_results(nus):
    from blinr.metrics.nuscenes import ResultsFileError, evaluate_tracking

    nusc, seq = nus
    tok = seq.frames[0].token
    box = {
        "sample_token": tok,
        "translation": [0, 0, 0],
        "size": [1, 1, 1],
        "rotation": [1, 0, 0, 0],
        "velocity": [0, 0],
        "tracking_id": "1",
        "tracking_name": "car",
        "tracking_score": 0.5,
    }
    with pytest.raises(ResultsFileError, match="unknown sample token"):
        evaluate_tracking(nusc, {"results": {"x" * 32: []}})
    with pytest.raises(ResultsFileError, match="finite"):
        evaluate_tracking(nusc, {"results": {tok: [dict(box, translation=[0, float("nan"), 0])]}})
    with pytest.raises(ResultsFileError, match="tracking_name"):
        evaluate_tracking(nusc, {"results": {tok: [dict(box, tracking_name="tree")]}})
    with pytest.raises(ResultsFileError, match="tracking_score"):
        evaluate_tracking(nusc, {"results": {tok: [{k: v for k, v in box.items() if k != "tracking_score"}]}})


def test_clear_metrics_motmetrics():
    from blinr.datasets.types import Annotation, Frame, Sequence
    from blinr.metrics.clear import evaluate_clear

    frames, preds = [], []
    for i in range(6):
        a = np.array([i, 0.0, 0.5, 4, 2, 1.5, 0])
        b = np.array([i, 5.0, 0.5, 4, 2, 1.5, 0])
        frames.append(Frame(i, 0.1 * i, str(i), annotations=[Annotation(a, "car", "A"), Annotation(b, "car", "B")]))
        # B's track changes id at frame 3; one false positive at frame 5; A missed at frame 4
        p = [("1", a + [0.3, 0, 0, 0, 0, 0, 0]), ("2" if i < 3 else "3", b)]
        if i == 4:
            p = p[1:]
        if i == 5:
            p.append(("9", np.array([50.0, 50, 0.5, 4, 2, 1.5, 0])))
        preds.append(p)
    m = evaluate_clear(Sequence("fab", frames), preds)
    assert (m["ids"], m["fp"], m["fn"], m["gt"]) == (1, 1, 1, 12)
    assert m["mota"] == pytest.approx(1 - 3 / 12) and 0 < m["idf1"] < 1
