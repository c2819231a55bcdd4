"""Blender jobs: tracking replays and the synthetic benchmark, as functions and as headless scripts
(``blender -b --python SCRIPT -- ARGS`` is emulated by running the script file with ``--``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from blinr.blender.testing import write_demo_run  # noqa: E402
from blinr.blender.util import reset_blender  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def fresh_blender():
    reset_blender()
    yield
    reset_blender()


def test_replay_over_photos(tmp_path):
    from blinr.blender.replay import render_replay

    run = write_demo_run(tmp_path / "run", frames=3, width=48, height=32, image_dir=tmp_path / "img")
    out = render_replay(run, tmp_path / "replay", samples=2, photos=True)
    assert [p.name for p in out["frames"]] == ["000000.png", "000001.png", "000002.png"]
    assert out["mp4"].stat().st_size > 0 and out["blend"].is_file()
    import cv2

    img = cv2.imread(str(out["frames"][0]))[:, :, ::-1]
    assert img.shape == (32, 48, 3)
    # the photo shows through where nothing was rendered (bottom rows: grey road of the photo)
    assert np.abs(img[-2, 2].astype(int) - 60).max() < 30
    # labels and box wireframes exist and are keyframed with the tracks
    assert "track_0001_label" in bpy.data.objects and "track_0002_box" in bpy.data.objects
    # the .blend shows each frame's photo behind the camera on that frame only, packed
    bgs = bpy.context.scene.camera.data.background_images
    assert len(bgs) == 3 and all(b.image.packed_file for b in bgs)
    bpy.context.scene.frame_set(1)
    assert [round(b.alpha) for b in bgs] == [0, 1, 0]


def test_replay_script_and_bad_input(tmp_path):
    run = write_demo_run(tmp_path / "run", frames=2, width=32, height=24, meshes=False)
    script = REPO / "blinr" / "blender" / "replay.py"
    args = [str(run), "--out", str(tmp_path / "r"), "--samples", "1", "--scale", "50"]
    out = subprocess.run([sys.executable, str(script), "--", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "r" / "replay.mp4").is_file()
    import cv2

    assert cv2.imread(str(tmp_path / "r" / "frames" / "000000.png")).shape == (12, 16, 3)  # --scale 50
    bad = subprocess.run([sys.executable, "-m", "blinr.blender.replay", str(tmp_path / "nope"), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert bad.returncode == 2 and "run folder not found" in bad.stderr


def _strip_times(doc: dict) -> dict:
    doc = dict(doc)
    doc.pop("seconds")
    doc["render"] = {k: v for k, v in doc["render"].items() if k != "seconds_total"}
    return doc


def test_synth_is_deterministic_and_readable(tmp_path):
    from blinr.blender.synth import CAR_SEED_BASE, render_sequence
    from blinr.blender.synth_format import read_mask, read_sequence

    kw = dict(width=48, height=32, samples=2, max_cars=3, layout="road", detections=True)
    a = render_sequence(7, 2, tmp_path / "a", **kw)
    reset_blender()
    b = render_sequence(7, 2, tmp_path / "b", **kw)
    da, db = json.loads(a.read_text()), json.loads(b.read_text())
    assert _strip_times(da) == _strip_times(db)
    for rel in ("images/front/000001.png", "masks/front/000001.png"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    assert all(i["car_seed"] >= CAR_SEED_BASE for i in da["instances"])
    seq = read_sequence(tmp_path / "a")
    assert len(seq.frames) == 2 and seq.frames[1].timestamp == pytest.approx(0.25)
    f0 = da["frames"][0]
    mask = read_mask(tmp_path / "a", f0, "front")
    assert mask.dtype == np.uint16 and mask.shape == (32, 48)
    for ann in f0["annotations"]:
        assert (mask == ann["mask_id"]).sum() == ann["mask_pixels"]
    assert {a.instance_id for a in seq.frames[0].annotations} <= {i["instance_id"] for i in da["instances"]}
    assert seq.frames[0].cameras[0].image_path.is_file()
    from blinr.datasets.sequence import read_sequence as read_blinr_sequence

    _, dets = read_blinr_sequence(tmp_path / "a")  # the tracker's reader, with the simulated detections
    assert dets is not None and len(dets) == 2
    # another seed is another sequence
    reset_blender()
    c = render_sequence(8, 1, tmp_path / "c", **kw)
    assert json.loads(c.read_text())["instances"] != da["instances"]


def test_synth_refuses_to_overwrite(tmp_path, capsys):
    from blinr.blender.synth import main
    from blinr.blender.util import run_job

    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "sequence.json").write_text("{}")
    rc = run_job(main, ["synth", "--seed", "1", "--frames", "1", "--out", str(tmp_path / "s")])
    assert rc == 2 and "exists" in capsys.readouterr().err


def test_reference_view_of_a_fitted_frame(tmp_path):
    from blinr.blender.reference import render_reference
    from blinr.blender.util import BlenderInputError

    run = write_demo_run(tmp_path / "run", frames=2, width=48, height=32, image_dir=tmp_path / "img")
    rep = render_reference(run, 1, tmp_path / "ref", samples=2)
    for name in ("cycles.png", "mask.png", "depth.npy", "side_by_side.png", "reference.json"):
        assert (tmp_path / "ref" / name).is_file()
    o = rep["objects"]["0"]
    assert o["track_id"] == 1 and o["pixels"] > 0
    if "iou" in o:  # diffrender importable
        assert o["iou"] >= 0.97
    depth = np.load(tmp_path / "ref" / "depth.npy")
    assert np.isfinite(depth).sum() == o["pixels"]
    no_fits = write_demo_run(tmp_path / "run2", frames=1, width=32, height=24, meshes=False)
    with pytest.raises(BlenderInputError, match="no fits"):
        render_reference(no_fits, 0, tmp_path / "ref2")


def test_replay_generates_meshes_from_latents(tmp_path, monkeypatch):
    """Fits stored without a GLB get the prior's mesh of their latents (prior stubbed here)."""
    pytest.importorskip("torch")
    export = pytest.importorskip("blinr.prior.export")
    import blinr.prior
    from blinr.blender.mesh import box_mesh
    from blinr.blender.replay import render_replay

    run = write_demo_run(tmp_path / "run", frames=2, width=32, height=24)
    for p in (run / "meshes").glob("*.glb"):
        p.unlink()
    made = []
    monkeypatch.setattr(blinr.prior, "load_prior", lambda *a, **k: "G")
    def fake_mesh(G, ws, wt, **kw):
        made.append(kw["name"])
        return box_mesh(kw["name"], (0.9, 0.4, 0.3))

    monkeypatch.setattr(export, "to_textured_mesh", fake_mesh)
    out = render_replay(run, tmp_path / "replay", samples=1, generate=True, save_blend=False)
    assert len(made) == 2  # one per distinct latent pair (track 1 on frames 0 and 1)
    assert sum("missing" in p for p in out["problems"]) == 2
    assert any(o.name.startswith("track_0001_mesh") for o in bpy.data.objects)


def test_replay_draws_a_joint_fitted_car_in_its_photos_texture(tmp_path, monkeypatch):
    """--photo-textures: a track drawn with one mesh in every frame (a joint fit's; the prior stubbed with one
    UV-mapped sphere) gets the texture of its photos, and the replay's .blend shows it; without one such track the
    replay says so."""
    pytest.importorskip("torch")
    export = pytest.importorskip("blinr.prior.export")
    import blinr.prior
    from blinr.blender.replay import render_replay
    from blinr.blender.testing import uv_ball

    ball = uv_ball()
    run = write_demo_run(tmp_path / "run", frames=2, width=160, height=120, image_dir=tmp_path / "img")
    for p in (run / "meshes").glob("*.glb"):
        p.unlink()
    monkeypatch.setattr(blinr.prior, "load_prior", lambda *a, **k: "G")
    monkeypatch.setattr(export, "to_textured_mesh", lambda G, ws, wt, **kw: ball)  # one car for the whole track
    import cv2

    out = render_replay(run, tmp_path / "replay", samples=4, generate=True, photo_textures=True, photos=True,
                        save_blend=False)
    assert not any("photo textures" in p for p in out["problems"])
    atlases = [np.array(im.pixels[:]).reshape(32, 32, 4)[..., :3] for im in bpy.data.images if im.size[:] == (32, 32)]
    assert atlases  # the track's mesh carries its atlas, with the photos' colours, not the prior's grey
    assert all(np.abs(px - 128 / 255).max() > 0.1 for px in atlases)
    grey = render_replay(run, tmp_path / "grey", samples=4, generate=True, photos=True, save_blend=False)
    baked, plain = (cv2.imread(str(o["frames"][0])).astype(int) for o in (out, grey))
    photo = cv2.imread(str(tmp_path / "img" / "000000.png")).astype(int)
    car = np.abs(baked - plain).max(2) > 30  # where the two renders differ: the car, drawn grey in one of them
    assert car.sum() > 100
    # drawn in the photo's own view, the photo-textured car matches the photo (emitted, not lit a second time);
    # the prior's grey car does not
    assert np.median(np.abs(baked - photo).max(2)[car]) < 20 < np.median(np.abs(plain - photo).max(2)[car])
    out = render_replay(run, tmp_path / "replay2", samples=1, photo_textures=True, save_blend=False)  # GLBs gone: none
    assert any("photo textures: no track was textured" in p for p in out["problems"])


def test_blinr_synth_and_build_addon_commands(tmp_path, capsys):
    from blinr.cli import main

    out = tmp_path / "seq"
    assert main(["synth", "--seed", "4", "--frames", "1", "--width", "32", "--height", "24", "--samples", "1", "--max-cars", "2",
                 "--no-visibility", "--out", str(out)]) == 0
    assert (out / "sequence.json").is_file() and (out / "masks" / "front" / "000000.png").is_file()
    assert main(["blender", "build-addon", "--out", str(tmp_path / "zip")]) == 0
    assert main(["blender", "build-addon", "--out", str(tmp_path / "zip")]) == 2  # exists: refused
    assert "--overwrite" in capsys.readouterr().err


def test_replay_of_a_real_nuscenes_run(nuscenes_scene_dir, tmp_path):
    """AB3DMOT on 3 keyframes of scene-0916 (CAM_FRONT), replayed over the real photos at 5 %."""
    from blinr.blender.replay import render_replay
    from blinr.cli import main

    run = tmp_path / "run"
    rc = main(["track", "nuscenes", "--dataroot", str(nuscenes_scene_dir), "--scene", "scene-0916", "--detections",
               str(nuscenes_scene_dir / "detections" / "centerpoint_val.json"), "--cameras", "CAM_FRONT", "--frames", "0:3",
               "--method", "ab3dmot", "--out", str(run)])
    assert rc == 0
    out = render_replay(run, tmp_path / "replay", samples=1, photos=True, resolution_percentage=5, save_blend=False)
    assert out["problems"] == [] and len(out["frames"]) == 3
    import cv2

    img = cv2.imread(str(out["frames"][0]))
    assert img.shape == (45, 80, 3) and img.std() > 10  # the photo shows through
    assert sum(o.name.endswith("_box") for o in bpy.data.objects) >= 3


def test_six_camera_replay_from_the_cli(nuscenes_scene_dir, tmp_path):
    """`blinr blender replay RUN --camera all`: every camera rendered, one nuScenes-layout mosaic per frame."""
    from blinr.cli import main

    run = tmp_path / "run"
    assert main(["track", "nuscenes", "--dataroot", str(nuscenes_scene_dir), "--scene", "scene-0916", "--detections",
                 str(nuscenes_scene_dir / "detections" / "centerpoint_val.json"), "--frames", "0:2",
                 "--method", "ab3dmot", "--out", str(run)]) == 0
    assert main(["blender", "replay", str(run), "--out", str(tmp_path / "replay"), "--camera", "all", "--photos",
                 "--scale", "5", "--samples", "1"]) == 0
    import cv2

    cams = sorted(p.name for p in (tmp_path / "replay" / "cameras").iterdir())
    assert len(cams) == 6 and "CAM_BACK_LEFT" in cams
    mosaic = cv2.imread(str(tmp_path / "replay" / "frames" / "000001.png"))
    assert mosaic.shape == (2 * 45, 3 * 80, 3) and (tmp_path / "replay" / "replay.mp4").stat().st_size > 0
    front = cv2.imread(str(tmp_path / "replay" / "cameras" / "CAM_FRONT" / "frames" / "000001.png"))
    assert (tmp_path / "replay" / "replay.blend").is_file()
    assert np.array_equal(mosaic[:45, 80:160], front)  # CAM_FRONT sits top centre
