"""`blinr export rerun`: the recording read back with rerun's own reader (no viewer)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from blinr.cli import main

rr = pytest.importorskip("rerun")


def _entity(chunks, path: str) -> list[dict]:
    """All rows of one entity across its chunks, one dict per row (``frame``, ``time``, ``Boxes3D:centers`` ...)."""
    rows = []
    for c in chunks:
        if c.entity_path == path:
            d = c.to_record_batch().to_pydict()
            rows += [{k: v[i] for k, v in d.items()} for i in range(c.num_rows)]
    return sorted(rows, key=lambda r: r.get("frame", -1))


def _column(rows: list[dict], column: str) -> list:
    """(frame, value) of the rows that have ``column``."""
    return [(r.get("frame"), r[column]) for r in rows if r.get(column) is not None]


def _at(rows: list[dict], frame: int, column: str):
    """The value of ``column`` logged at ``frame`` (the last such row)."""
    vals = [v for f, v in _column(rows, column) if f == frame]
    assert vals, f"nothing in {column} at frame {frame}"
    return vals[-1]


def _mat3(col_major) -> np.ndarray:
    return np.asarray(col_major, float).reshape(3, 3).T  # rerun stores Mat3x3 column-major


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    """A real AB3DMOT run of a 4-frame synthetic blinr sequence (photos, ground truth, ego poses)."""
    from blinr.datasets.sequence import write_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.synthetic import make_scenario, make_sequence

    root = tmp_path_factory.mktemp("rerun_run")
    seq = make_sequence(make_scenario(2, frames=4, width=160, height=90), root / "seq" / "images")
    write_sequence(root / "seq", seq, simulate_detections(seq, seed=0))
    assert main(["track", "sequence", "--path", str(root / "seq"), "--method", "ab3dmot", "--out", str(root / "run")]) == 0
    return root / "run", seq


@pytest.fixture(scope="module")
def exported(synthetic_run, tmp_path_factory):
    from rerun.chunk import RrdReader

    run, _ = synthetic_run
    out = tmp_path_factory.mktemp("rrd") / "run.rrd"
    assert main(["export", "rerun", str(run), "--out", str(out)]) == 0
    return out, list(RrdReader(out).stream())


def _records(run):
    return {int(p.stem): json.loads(p.read_text()) for p in sorted((run / "frames").glob("*.json"))}


def test_entities_and_counts_per_timeline(exported, synthetic_run):
    from rerun.chunk import RrdReader

    out, chunks = exported
    records = _records(synthetic_run[0])
    cam = records[0]["cameras"][0]["name"]
    paths = {c.entity_path for c in chunks}
    want = {"/world", "/world/ego", f"/world/cameras/{cam}", "/world/tracks", "/world/detections", "/world/gt"}
    assert want <= paths
    assert any(p.startswith("/series/affinity/total/track_") for p in paths)
    for entity in ("/world/tracks", "/world/detections", "/world/gt", "/world/ego", f"/world/cameras/{cam}"):
        rows = [r for r in _entity(chunks, entity) if "frame" in r]  # not the static rows
        assert sorted({r["frame"] for r in rows}) == sorted(records), entity
        assert len({r["time"] for r in rows}) == len(records), entity
    blobs = _column(_entity(chunks, f"/world/cameras/{cam}"), "EncodedImage:blob")
    assert [f for f, _ in blobs] == sorted(records)
    assert bytes(blobs[0][1][0][:8]) == open(records[0]["cameras"][0]["image_path"], "rb").read(8)  # the file, not pixels
    assert RrdReader(out).blueprints(), "no default blueprint in the file"
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


def test_box_centre_track_ids_and_colours_equal_the_run(exported, synthetic_run):
    from blinr.overlay import track_colour

    _, chunks = exported
    records = _records(synthetic_run[0])
    rows = _entity(chunks, "/world/tracks")
    frame = max(records)
    tracks = records[frame]["tracks"]
    assert tracks, "the fixture run has no track in its last frame"
    centres = np.asarray(_at(rows, frame, "Boxes3D:centers"))
    np.testing.assert_allclose(centres[0], tracks[0]["box"][:3], atol=1e-4)
    half = np.asarray(_at(rows, frame, "Boxes3D:half_sizes"))[0]
    np.testing.assert_allclose(half, np.asarray(tracks[0]["box"][3:6]) / 2, atol=1e-5)
    assert _at(rows, frame, "Boxes3D:class_ids") == [t["track_id"] for t in tracks]
    r, g, b = track_colour(tracks[0]["track_id"])
    assert _at(rows, frame, "Boxes3D:colors")[0] == (r << 24) | (g << 16) | (b << 8) | 255


def test_camera_pose_and_projection_match_blinr(exported, synthetic_run):
    from blinr.frames import box7_corners, project_points

    _, chunks = exported
    records = _records(synthetic_run[0])
    frame = max(records)
    cam = records[frame]["cameras"][0]
    rows = _entity(chunks, f"/world/cameras/{cam['name']}")
    R = _mat3(_at(rows, frame, "Transform3D:mat3x3")[0])
    t = np.asarray(_at(rows, frame, "Transform3D:translation")[0], float)
    cam_to_world = np.linalg.inv(np.asarray(cam["T_world_to_cam"]))
    np.testing.assert_allclose(R, cam_to_world[:3, :3], atol=1e-6)
    np.testing.assert_allclose(t, cam_to_world[:3, 3], atol=1e-4)
    K_rr = _mat3(_at(rows, frame, "Pinhole:image_from_camera")[0])
    assert _at(rows, frame, "Pinhole:resolution")[0] == [cam["width"], cam["height"]]
    box = records[frame]["tracks"][0]["box"]
    corners = box7_corners(np.asarray([box]))[0]
    ours, _ = project_points(np.asarray(cam["K"]), np.asarray(cam["T_world_to_cam"]), corners)
    pc = (corners - t) @ R  # world -> camera with the exported pose
    uv = pc @ K_rr.T
    theirs = uv[:, :2] / uv[:, 2:3] - 0.5  # rerun's pixel centres are at +0.5
    assert np.abs(theirs - ours).max() < 1.0
    assert np.abs(theirs - ours).max() < 1e-2  # in fact float32 round-off only


def test_ground_truth_and_ego_pose(exported, synthetic_run):
    _, chunks = exported
    run, seq = synthetic_run
    records = _records(run)
    by_token = {f.token: f for f in seq.frames}
    frame = max(records)
    src = by_token[records[frame]["token"]]
    gt = _entity(chunks, "/world/gt")
    cars = [a for a in src.annotations if a.label == "car" and a.num_pts != 0]
    assert len(_at(gt, frame, "Boxes3D:centers")) == len(cars) > 0
    ego = _entity(chunks, "/world/ego")
    np.testing.assert_allclose(_at(ego, frame, "Transform3D:translation")[0], src.T_ego_to_world[:3, 3], atol=1e-4)


def test_meshes_fit_losses_and_latent_distance(tmp_path):
    from rerun.chunk import RrdReader

    from blinr.blender.testing import write_demo_run
    from blinr.overlay import track_colour

    run = write_demo_run(tmp_path / "run", frames=3, image_dir=tmp_path / "img")
    out = tmp_path / "demo.rrd"
    assert main(["export", "rerun", str(run), "--out", str(out)]) == 0
    chunks = list(RrdReader(out).stream())
    mesh = _entity(chunks, "/world/meshes/track_1")
    assert [f for f, v in _column(mesh, "Mesh3D:vertex_positions")] == [0, 1, 2]
    assert "/world/meshes/track_2" not in {c.entity_path for c in chunks}  # track 2 has no fit
    records = _records(run)
    loss = _entity(chunks, "/series/fit/total/track_1")
    assert _at(loss, 2, "Scalars:scalars") == pytest.approx([records[2]["fits"][0]["losses"][-1]["total"]])
    dist = _entity(chunks, "/series/latent_distance/track_1")
    w = [np.r_[r["fits"][0]["w_shape"], r["fits"][0]["w_texture"]] for r in (records[1], records[2])]
    assert _at(dist, 2, "Scalars:scalars") == pytest.approx([np.linalg.norm(w[1] - w[0])], rel=1e-5)
    aff = _entity(chunks, "/series/affinity/iou/track_2")
    assert [f for f, _ in _column(aff, "Scalars:scalars")] == [1, 2] and _at(aff, 1, "Scalars:scalars") == pytest.approx([0.6])
    r, g, b = track_colour(2)
    assert _column(aff, "SeriesLines:colors") == [(None, [(r << 24) | (g << 16) | (b << 8) | 255])]  # static, the track's
    boxes_only = tmp_path / "boxes.rrd"
    assert main(["export", "rerun", str(run), "--out", str(boxes_only), "--no-meshes"]) == 0
    assert not any(c.entity_path.startswith("/world/meshes") for c in RrdReader(boxes_only).stream())


def test_bad_run_folder_gets_one_clear_error(tmp_path, capsys):
    (tmp_path / "notarun").mkdir()
    assert main(["export", "rerun", str(tmp_path / "notarun"), "--out", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "notarun/run.json" in err[0] and "not a run folder" in err[0]
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "run.json").write_text('{"command": "track sequence"}')
    assert main(["export", "rerun", str(tmp_path / "empty"), "--out", str(tmp_path / "x.rrd")]) == 2
    assert "frames" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()


def test_refuses_to_overwrite(tmp_path, capsys):
    from blinr.blender.testing import write_demo_run

    run = write_demo_run(tmp_path / "run", frames=1, meshes=False)
    out = tmp_path / "r.rrd"
    out.write_bytes(b"mine")
    assert main(["export", "rerun", str(run), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err and out.read_bytes() == b"mine"
    assert main(["export", "rerun", str(run), "--out", str(out), "--overwrite"]) == 0
    assert out.read_bytes()[:4] != b"mine"


@pytest.mark.slow
def test_meshes_generated_from_a_real_inr_runs_latents_sit_in_their_boxes(tmp_path):
    """A real INR run keeps latents, not GLBs: the exporter generates each mesh with the run's prior."""
    from rerun.chunk import RrdReader

    from blinr.datasets.sequence import write_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.synthetic import make_scenario, make_sequence

    seq = make_sequence(make_scenario(2, frames=2, width=240, height=135), tmp_path / "seq" / "images")
    write_sequence(tmp_path / "seq", seq, simulate_detections(seq, seed=0))
    run = tmp_path / "run"
    assert main(["track", "sequence", "--path", str(tmp_path / "seq"), "--method", "inr", "--out", str(run)]) == 0
    out = tmp_path / "inr.rrd"
    assert main(["export", "rerun", str(run), "--out", str(out)]) == 0
    chunks = list(RrdReader(out).stream())
    records = _records(run)
    frame = max(records)
    fitted = {t["track_id"]: t for t in records[frame]["tracks"] if t.get("detection_index") is not None}
    assert fitted and not any(f.get("mesh") for f in records[frame]["fits"])
    for tid, track in fitted.items():
        rows = _entity(chunks, f"/world/meshes/track_{tid}")
        v = np.asarray(_column(rows, "Mesh3D:vertex_positions")[-1][1], float)
        assert len(_column(rows, "Mesh3D:vertex_colors")[-1][1]) == len(v) > 100
        R = _mat3(_at(rows, frame, "Transform3D:mat3x3")[0])
        t = np.asarray(_at(rows, frame, "Transform3D:translation")[0], float)
        world = v @ R.T + t
        box = np.asarray(track["box"])
        np.testing.assert_allclose((world.min(0) + world.max(0))[:2] / 2, box[:2], atol=0.5)
        assert abs(np.ptp(world[:, :2], axis=0).max() - box[3]) < 0.25 * box[3]  # about the box's length


def test_report_links_the_recording(tmp_path, capsys):
    from rerun.chunk import RrdReader

    from blinr.blender.testing import write_demo_run

    run = write_demo_run(tmp_path / "run", frames=2, image_dir=tmp_path / "img")
    assert main(["report", str(run), "--out", str(tmp_path / "rep"), "--rerun"]) == 0
    index = (tmp_path / "rep" / "index.html").read_text()
    assert '<a href="run.rrd">' in index
    assert "/world/tracks" in {c.entity_path for c in RrdReader(tmp_path / "rep" / "run.rrd").stream()}
    assert main(["report", str(run), "--out", str(tmp_path / "rep2")]) == 0
    assert "run.rrd" not in (tmp_path / "rep2" / "index.html").read_text()
    assert not (tmp_path / "rep2" / "run.rrd").exists()


def test_photo_textures_reach_the_recording(tmp_path, monkeypatch):
    """--photo-textures: a joint-fitted track (one mesh in every frame; the prior stubbed with a UV-mapped sphere)
    is logged with its baked atlas and texture coordinates (v flipped to rerun's top-left origin)."""
    from rerun.chunk import RrdReader

    import blinr.prior
    import blinr.prior.export as export
    from blinr.blender.testing import uv_ball, write_demo_run

    ball = uv_ball()
    run = write_demo_run(tmp_path / "run", frames=2, width=160, height=120, image_dir=tmp_path / "img")
    for p in (run / "meshes").glob("*.glb"):
        p.unlink()
    last = run / "frames" / "000001.json"  # track 1's joint fit: one car for the whole track
    rec = json.loads(last.read_text())
    rec["joint_fits"] = [{"track_id": 1, "w_shape": [0.1] * 4, "w_texture": [0.2] * 4}]
    last.write_text(json.dumps(rec))
    monkeypatch.setattr(blinr.prior, "load_prior", lambda *a, **k: "G")
    monkeypatch.setattr(export, "to_textured_mesh", lambda G, ws, wt, **kw: ball)  # the joint-fitted track only
    out = tmp_path / "pt.rrd"
    assert main(["export", "rerun", str(run), "--out", str(out), "--photo-textures"]) == 0
    mesh = _entity(list(RrdReader(out).stream()), "/world/meshes/track_1")
    uv = np.asarray(_column(mesh, "Mesh3D:vertex_texcoords")[0][1], float)
    assert np.allclose(uv[:, 1], 1.0 - ball.uvs[:, 1], atol=1e-6) and np.allclose(uv[:, 0], ball.uvs[:, 0], atol=1e-6)
    tex = np.asarray(_column(mesh, "Mesh3D:albedo_texture_buffer")[0][1], np.uint8).ravel()
    assert tex.size == 32 * 32 * 3 and np.abs(tex.astype(int) - 128).max() > 25  # the photos' colours, baked
