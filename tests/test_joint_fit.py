"""The joint fit of parked tracks over a window of keyframes (blinr.fit.joint, blinr.track.joint_window)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from blinr.fit.joint import JointConfig, JointFit, fit_window, split_camera, window_frame
from blinr.track.joint_window import JointWindow, joint_record


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """A small synthetic street with ego motion: 6 frames at 240x135."""
    from blinr.synthetic import make_scenario, make_sequence

    return make_sequence(make_scenario(seed=3, frames=6, width=240, height=135), tmp_path_factory.mktemp("street"))


@pytest.fixture(scope="module")
def standin():
    from blinr.prior.standin import TemplatePrior

    return TemplatePrior()


def _parked_car(seq):
    """The instance id and box of the parked car seen in the most frames (a parked car stands still)."""
    seen: dict[str, list] = {}
    for f in seq.frames:
        for a in f.annotations:
            if "-p" in a.instance_id and a.num_pts > 50:
                seen.setdefault(a.instance_id, []).append((f.index, np.asarray(a.box, float)))
    iid = max(seen, key=lambda k: len(seen[k]))
    return iid, seen[iid]


def test_window_frame_names_every_camera_by_its_frame(street):
    wf = window_frame(street.frames[:3])
    assert len(wf.cameras) == sum(len(f.cameras) for f in street.frames[:3])
    assert [split_camera(c.name) for c in wf.cameras] == [(c.name, f.index) for f in street.frames[:3] for c in f.cameras]
    assert wf.index == street.frames[2].index and wf.annotations == []
    with pytest.raises(ValueError, match="window camera"):
        split_camera("CAM_FRONT")


def test_fit_window_fits_one_pose_over_the_views_of_every_frame(street, standin):
    from blinr.fit import FitConfig

    _, seen = _parked_car(street)
    frames = [street.frames[i] for i, _ in seen[-3:]]
    box = seen[-1][1].copy()
    box[:2] += 0.3  # off the truth: the fit moves it, but not along the primary camera's ray (depth is not fitted)
    cfg = FitConfig(prefit_iters=5, repeat=1)
    (jf,) = fit_window(frames, [box], cfg, standin)
    assert jf.fitted, jf.result.skip_reason
    assert {v["frame_index"] for v in jf.views} == {f.index for f in frames}  # one pose, seen in every frame
    assert len(jf.view_renders) == len(jf.views) == len(jf.view_photos)
    assert all(v["residual"] is not None and 0.0 <= v["residual"] < 0.2 for v in jf.views)
    r = jf.result
    assert jf.embedding is not None and jf.embedding.shape == (r.w_shape.size + r.w_texture.size,)
    assert np.linalg.norm(r.box[:2] - box[:2]) < 0.5
    # latents to start from are used: a start of zeros gives another fit than the default start
    (jf0,) = fit_window(frames, [box], cfg, standin, latents=[np.zeros_like(jf.embedding)])
    assert not np.allclose(jf0.embedding, jf.embedding)
    with pytest.raises(ValueError, match="numbers"):
        fit_window(frames, [box], cfg, standin, latents=[np.zeros(3)])


def test_joint_config_checks_its_fields():
    assert JointConfig().span == 5
    with pytest.raises(ValueError, match="min_frames"):
        JointConfig(window=2, min_frames=3)
    with pytest.raises(ValueError, match="every"):
        JointConfig(every=0)
    with pytest.raises(ValueError, match="unknown FitConfig"):
        JointConfig(fit={"no_such_field": 1})


def _track(tid, mode, state="tracked"):
    return SimpleNamespace(track_id=tid, state=state, fusion=SimpleNamespace(motion=SimpleNamespace(mode=mode)),
                           kf=SimpleNamespace(box=np.array([float(tid), 0, 0, 4, 2, 1.5, 0])), embedding=np.zeros(4))


def test_window_fits_parked_tracks_seen_often_enough_every_few_frames():
    calls = []

    def fake_fit(frames, boxes, latents):
        calls.append(([f.index for f in frames], [float(b[0]) for b in boxes]))
        return [JointFit(_result(b, embedding=np.full(4, 7.0))) for b in boxes]

    w = JointWindow(JointConfig(window=3, stride=2, every=3, min_frames=2, associate=True), fake_fit)
    parked, moving, lost = _track(1, "parked"), _track(2, "moving"), _track(3, "parked", "lost")
    late = _track(4, "parked")
    tracker = SimpleNamespace(tracks=[parked, moving, lost, late])
    for i in range(7):
        seen = [parked, moving, lost] + ([late] if i >= 5 else [])
        res = SimpleNamespace(tracks=[SimpleNamespace(track_id=t.track_id, state=t.state, detection_index=0) for t in seen])
        frames, fits = w.after_step(tracker, _frame(i), [], res)
        if i == 5:
            assert frames == [1, 3, 5] and [tid for tid, _ in fits] == [1]  # 4 was seen in one window frame only
        else:
            assert fits == []  # not due: every 3 frames once 5 are kept (at frame 2 too few are kept)
    assert calls == [([1, 3, 5], [1.0])]
    assert np.all(parked.embedding == 7.0) and np.all(late.embedding == 0.0)  # the joint latents replace the track's
    kept = _track(1, "parked")
    w = JointWindow(JointConfig(window=3, stride=2, every=3, min_frames=2), fake_fit)  # the default: not associate
    for i in range(6):
        w.after_step(SimpleNamespace(tracks=[kept]), _frame(i), [],
                     SimpleNamespace(tracks=[SimpleNamespace(track_id=1, state="tracked", detection_index=0)]))
    assert len(calls) == 2 and np.all(kept.embedding == 0.0)  # fitted (the record, the mesh), association unchanged


def _result(box, **kw):
    from blinr.fit.fitter import FitResult

    return FitResult(detection_index=0, box_init=np.asarray(box, float), box=np.asarray(box, float), label="car",
                     score=1.0, **kw)


def _frame(i):
    from blinr.datasets.types import Frame

    return Frame(index=i, timestamp=0.5 * i, token=f"t{i}")


def test_replay_gives_tracks_the_stored_latents():
    w = JointWindow(JointConfig(associate=True), None)
    t = _track(5, "parked")
    jf = JointFit(_result(np.zeros(7), w_shape=np.ones(2), w_texture=np.full(2, 2.0)))
    rec = json.loads(json.dumps(joint_record(5, jf, [0, 2, 4])))
    w.replay(SimpleNamespace(tracks=[t]), _frame(0), [], SimpleNamespace(tracks=[]), [rec])
    assert t.embedding.tolist() == [1.0, 1.0, 2.0, 2.0]
    assert rec["frames"] == [0, 2, 4] and rec["fitted"] is True


def test_run_tracking_records_joint_fits_and_a_resume_reads_them_back(street, tmp_path):
    """The pipeline runs the joint fit after the tracker step, writes it (and its strip) into the frame record, and a
    resumed run replays it instead of fitting again: same tracks, same latents."""
    from blinr.detections.gt import gt_detections
    from blinr.run import RunFolder
    from blinr.track.pipeline import run_tracking

    window_calls = []

    def fit(frame, dets, cameras):
        return [{"detection_index": i, "box": d.box, "camera": cameras[0].name, "scale": 4.0,
                 "w_shape": np.full(2, float(i)), "w_texture": np.ones(2), "losses": [1.0]} for i, d in enumerate(dets)]

    def window(frames, boxes, latents, overrides):
        window_calls.append([f.index for f in frames])
        s = np.full((8, 8, 3), 0.5)
        return [JointFit(_result(b, w_shape=np.full(2, 9.0), w_texture=np.full(2, 9.0), embedding=np.full(4, 9.0)),
                         views=[{"frame_index": frames[0].index, "camera": "CAM", "visible_px": 10.0, "residual": 0.01}],
                         view_photos=[s], view_renders=[s]) for b in boxes]

    fit.window = window
    dets = gt_detections(street, mode="raw")
    cfg = JointConfig(window=2, stride=1, every=2, min_frames=2, associate=True)

    def track(out):
        run = RunFolder.create(out, command="test", config={}, dataset="blinr", sequence="s", method="inr") \
            if not (out / "run.json").exists() else RunFolder.open(out)
        return run_tracking(street, dets, method="inr", run=run, fit_fn=fit, joint=cfg)

    out = tmp_path / "run"
    first = track(out)
    assert window_calls and all(len(w) == 2 for w in window_calls)
    recs = {int(p.stem): json.loads(p.read_text()) for p in (out / "frames").glob("*.json")}
    joint = [(i, j) for i, r in sorted(recs.items()) for j in r.get("joint_fits", [])]
    assert joint, "no parked track was fitted jointly"
    i, j = joint[0]
    assert j["frames"] == [i - 1, i] and j["w_shape"] == [9.0, 9.0] and (out / j["strip"]).is_file()
    # after the first joint fit, the track compares its joint latents (9s), not the running average of its fits
    plain = run_tracking(street, dets, method="inr", fit_fn=fit, joint=None)
    assert [[t.track_id for t in f] for f in plain.reported] == [[t.track_id for t in f] for f in first.reported]

    def cosines(reported):
        return [t.affinity["latent_cosine"] for f in reported[i + 1:] for t in f
                if t.track_id == j["track_id"] and t.affinity]

    assert cosines(first.reported) and cosines(first.reported) != cosines(plain.reported)
    _explained_and_drawn(out, i, j)
    window_calls.clear()
    (out / "frames" / f"{max(recs):06d}.json").unlink()
    again = track(out)
    assert all(w[-1] == max(recs) for w in window_calls)  # only the recomputed last frame may fit again
    assert [[t.track_id for t in f] for f in again.reported] == [[t.track_id for t in f] for f in first.reported]


def _explained_and_drawn(out, frame: int, jf: dict) -> None:
    """blinr explain names the track's latest joint fit and its strip; the report shows the strip; the Blender
    loader draws the track's one car (the joint latents) in every frame of the track."""
    from blinr.blender.runs import load_run
    from blinr.explain import explain_track, load_records
    from blinr.report import build_report

    records = load_records(out)
    lines = dict(explain_track(records, frame, jf["track_id"]))
    assert lines["joint fit"].startswith(f"frame {frame}: frames {frame - 1}, {frame}; 1 views")
    assert lines["joint fit views (photos / fit)"] == jf["strip"]
    assert "joint fit" not in dict(explain_track(records, frame - 1, jf["track_id"]))
    build_report(out, out.parent / "report")
    page = (out.parent / "report" / "frames" / f"{frame:06d}.html").read_text()
    assert f'id="joint-{jf["track_id"]}"' in page and "joint fit views" in page
    run = load_run(out, meshes=False)
    drawn = [o for sc in run.scenes for o in sc.objects if o.track_id == jf["track_id"]]
    assert len(drawn) > 1 and all(list(o.w_shape) == [9.0, 9.0] for o in drawn)
