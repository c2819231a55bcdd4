"""The add-on: build the zip, install it into the bpy module, register/unregister, run its operators
in background mode (open run, build scene, scrub, explanation, modal fit with progress/cancel,
replay) and bad input (missing files, zero focal length) reported without stopping Blender."""

from __future__ import annotations

import json
import sys
import zipfile

import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from blinr.blender.addon_build import build_addon_zip, read_manifest  # noqa: E402
from blinr.blender.testing import write_demo_run  # noqa: E402
from blinr.blender.util import reset_blender  # noqa: E402

MODULE = "bl_ext.blinr_test.blinr"


@pytest.fixture(scope="module")
def addon_zip(tmp_path_factory):
    return build_addon_zip(tmp_path_factory.mktemp("zip"))


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    return write_demo_run(root / "run", frames=3, width=48, height=32, image_dir=root / "images")


@pytest.fixture
def addon(addon_zip, tmp_path):
    reset_blender()
    bpy.context.preferences.extensions.repos.new(name="blinr_test", module="blinr_test", custom_directory=str(tmp_path / "ext"),
                                                 source="USER")
    done = bpy.ops.extensions.package_install_files(filepath=str(addon_zip), repo="blinr_test", enable_on_install=True)
    assert done == {"FINISHED"}
    yield sys.modules[MODULE]
    reset_blender()


def test_zip_is_an_extension(addon_zip):
    with zipfile.ZipFile(addon_zip) as zf:
        names = set(zf.namelist())
    assert {"blender_manifest.toml", "__init__.py"} <= names
    m = read_manifest()
    assert m["type"] == "add-on" and m["blender_version_min"] >= "4.2"
    # Blender's own extension validator (what `blender --command extension validate` runs)
    import subprocess
    from pathlib import Path

    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    if tool.is_file():
        out = subprocess.run([sys.executable, str(tool), "validate", str(addon_zip)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "Success" in out.stdout, out.stdout + out.stderr


def test_register_unregister(addon):
    assert hasattr(bpy.types, "BLINR_PT_panel") and hasattr(bpy.types.Scene, "blinr")
    assert MODULE in bpy.context.preferences.addons
    bpy.ops.preferences.addon_disable(module=MODULE)
    assert not hasattr(bpy.types, "BLINR_PT_panel") and not hasattr(bpy.types.Scene, "blinr")
    bpy.ops.preferences.addon_enable(module=MODULE)
    assert hasattr(bpy.types, "BLINR_PT_panel")


def test_operators_open_build_scrub_explain_replay(addon, demo_run, tmp_path):
    assert bpy.app.background
    sc = bpy.context.scene
    assert bpy.ops.blinr.open_run(directory=str(demo_run)) == {"FINISHED"}
    assert bpy.ops.blinr.build_scene() == {"FINISHED"}
    assert "track_0001" in bpy.data.collections and "track_0002" in bpy.data.collections
    assert (sc.frame_start, sc.frame_end) == (0, 2)
    assert bpy.ops.blinr.step_frame(delta=1) == {"FINISHED"} and sc.frame_current == 1
    bpy.ops.blinr.step_frame(delta=5)
    assert sc.frame_current == 2
    # select the track-1 mesh: the panel explains it through its parent empty
    mesh = next(o for o in bpy.data.objects if o.name.startswith("track_0001_mesh"))
    bpy.context.view_layer.objects.active = mesh
    lines = dict(addon.panel_explanation(bpy.context))
    assert lines["track"] == "1" and lines["state"] == "tracked" and lines["matched detection"] == "0"
    for term in ("iou", "latent", "centroid", "total"):
        assert f"affinity {term}" in lines
    assert "loss total" in lines and lines["latent distance to previous fit"] != "-"
    sc.blinr.replay_dir = str(tmp_path / "replay")
    sc.blinr.replay_samples = 2
    assert bpy.ops.blinr.render_replay() == {"FINISHED"}
    assert (tmp_path / "replay" / "replay.mp4").stat().st_size > 0
    assert len(list((tmp_path / "replay" / "frames").glob("*.png"))) == 3
    assert bpy.ops.blinr.render_reference() == {"FINISHED"}
    assert (tmp_path / "replay_reference_f000002" / "side_by_side.png").is_file()
    assert "blinr_reference_f000002" in bpy.data.images
    assert "track_0001" in bpy.data.collections  # the user's scene is left as it was


def _fake_steps(n, cancel_at=None):
    def steps(run_path, frame_index, **kw):
        import numpy as np

        for i in range(n):
            if cancel_at is not None and i == cancel_at:
                bpy.context.scene.blinr.cancel_requested = True
            yield i / n, f"step {i}"
        box = np.array([0, 0, 0.75, 4.5, 1.9, 1.5, 0.1])
        return [{"detection_index": 0, "fitted": True, "box": box, "scale": 5.0, "mesh": None}]
    return steps


def test_fit_frame_progress_and_cancel(addon, demo_run, monkeypatch):
    from blinr.blender import fitjob

    sc = bpy.context.scene
    sc.blinr.run_path = str(demo_run)
    sc.frame_set(0)
    monkeypatch.setattr(fitjob, "fit_frame_steps", _fake_steps(4))
    assert bpy.ops.blinr.fit_frame() == {"FINISHED"}
    assert sc.blinr.fit_progress == 1.0 and sc.blinr.fit_message.startswith("done")
    assert "blinr_fit_f000000" in bpy.data.collections
    monkeypatch.setattr(fitjob, "fit_frame_steps", _fake_steps(6, cancel_at=2))
    assert bpy.ops.blinr.fit_frame() == {"CANCELLED"}
    assert sc.blinr.fit_message == "cancelled" and sc.blinr.fit_progress < 1.0


def test_bad_input_is_reported_and_blender_keeps_running(addon, demo_run, tmp_path, capsys):
    sc = bpy.context.scene
    # not a run folder
    (tmp_path / "empty").mkdir()
    sc.blinr.run_path = str(tmp_path / "empty")
    with pytest.raises(RuntimeError, match="run.json"):  # bpy.ops turns an ERROR report into RuntimeError
        bpy.ops.blinr.build_scene()
    assert "run.json" in capsys.readouterr().err
    # zero focal length in a frame record
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(demo_run, bad)
    rec = json.loads((bad / "frames" / "000001.json").read_text())
    rec["cameras"][0]["K"][0][0] = 0.0
    (bad / "frames" / "000001.json").write_text(json.dumps(rec))
    sc.blinr.run_path = str(bad)
    with pytest.raises(RuntimeError, match="focal"):
        bpy.ops.blinr.open_run()
    # a missing mesh file: a warning, the rest is built
    shutil.copytree(demo_run, tmp_path / "nomesh")
    (tmp_path / "nomesh" / "meshes" / "f000001_o000.glb").unlink()
    sc.blinr.run_path = str(tmp_path / "nomesh")
    assert bpy.ops.blinr.build_scene() == {"FINISHED"}
    assert "f000001_o000.glb missing" in capsys.readouterr().err
    # fitting with no detections
    rec = json.loads((tmp_path / "nomesh" / "frames" / "000000.json").read_text())
    rec["detections"] = []
    (tmp_path / "nomesh" / "frames" / "000000.json").write_text(json.dumps(rec))
    sc.frame_set(0)
    with pytest.raises(RuntimeError, match="no detections"):
        bpy.ops.blinr.fit_frame()
    assert bpy.context.scene is not None and bpy.ops.blinr.step_frame(delta=1) == {"FINISHED"}


def test_addon_import_does_not_import_torch(addon_zip, tmp_path):
    import subprocess

    code = (
        "import sys, bpy\n"
        f"bpy.context.preferences.extensions.repos.new(name='t', module='t', custom_directory={str(tmp_path / 'e')!r},"
        " source='USER')\n"
        f"bpy.ops.extensions.package_install_files(filepath={str(addon_zip)!r}, repo='t', enable_on_install=True)\n"
        "assert hasattr(bpy.types, 'BLINR_PT_panel')\n"
        "print('TORCH' if 'torch' in sys.modules else 'NOTORCH')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env={"HOME": str(tmp_path)})
    assert "NOTORCH" in out.stdout, out.stdout + out.stderr


class _Layout:
    """Stands in for a UILayout: accepts every call, records the labels."""

    def __init__(self, log):
        self.log = log

    def __getattr__(self, name):
        def call(*args, **kw):
            if name == "label":
                self.log.append(kw.get("text", ""))
            return _Layout(self.log)

        return call


def test_panel_draws_explanation(addon, demo_run):
    sc = bpy.context.scene
    sc.blinr.run_path = str(demo_run)
    bpy.ops.blinr.build_scene()
    sc.frame_set(1)
    bpy.context.view_layer.objects.active = bpy.data.objects["track_0002"]
    log: list[str] = []
    fake = type("P", (), {"layout": _Layout(log)})()
    addon.BLINR_PT_panel.draw(fake, bpy.context)
    assert "affinity latent" in log and "tracked" in log and "Explanation" in log


def test_panel_shows_the_tracks_appearance_next_to_the_new_patch(addon, tmp_path):
    run = write_demo_run(tmp_path / "run", frames=3, width=48, height=32, patches=True)
    sc = bpy.context.scene
    sc.blinr.run_path = str(run)
    bpy.ops.blinr.build_scene()
    sc.frame_set(2)
    bpy.context.view_layer.objects.active = bpy.data.objects["track_0001"]
    lines = dict(addon.panel_explanation(bpy.context))
    assert lines["track appearance (previous fit render)"] == "patches/000001_detection000_render.png"
    assert lines["detection patch (photo)"] == "patches/000002_detection000_photo.png"
    # the panel loads both images as previews (drawn as icons in the UI; background mode has no icons)
    for key in ("track appearance (previous fit render)", "detection patch (photo)"):
        assert tuple(addon._patch_preview(bpy.context, lines[key]).image_size) == (16, 16)
    assert addon._patch_preview(bpy.context, "patches/missing.png") is None
    log: list[str] = []
    addon.BLINR_PT_panel.draw(type("P", (), {"layout": _Layout(log)})(), bpy.context)
    assert "patches/000002_detection000_photo.png" in log


def test_panel_says_what_is_missing_when_blinr_is_not_importable(addon, monkeypatch):
    assert addon.blinr_problem(bpy.context) is None
    monkeypatch.setitem(sys.modules, "blinr.blender.runs", None)  # as if blinr were not installed in Blender
    problem = addon.blinr_problem(bpy.context)
    assert "not importable" in problem and "preferences" in problem and "pip install" in problem
    log: list[str] = []
    addon.BLINR_PT_panel.draw(type("P", (), {"layout": _Layout(log)})(), bpy.context)
    assert "blinr is not importable" in log
    with pytest.raises(ImportError, match="add-on's preferences"):
        addon._import_blinr(bpy.context)


def test_fit_job_drives_the_fitter(addon, demo_run, monkeypatch):
    """The real fitjob with the fitter and the prior stubbed: frames, detections and results flow."""
    pytest.importorskip("torch")
    fitter = pytest.importorskip("blinr.fit.fitter")
    import numpy as np

    import blinr.prior

    calls = []

    def fake_fit_frame(frame, detections, config=None, prior=None):
        calls.append((frame.index, [c.name for c in frame.cameras], len(detections)))
        from types import SimpleNamespace

        d = detections[0]  # the FitResult fields the job reads
        return [SimpleNamespace(detection_index=0, fitted=True, skip_reason="", box=np.asarray(d.box) + 0.1, scale=4.0,
                                losses=[2.0, 1.0], w_shape=None, w_texture=None)]

    monkeypatch.setattr(fitter, "fit_frame", fake_fit_frame)
    monkeypatch.setattr(blinr.prior, "load_prior", lambda *a, **k: object())
    sc = bpy.context.scene
    sc.blinr.run_path = str(demo_run)
    sc.frame_set(1)
    assert bpy.ops.blinr.fit_frame() == {"FINISHED"}
    assert calls == [(1, ["front"], 1), (1, ["front"], 1)]
    col = bpy.data.collections["blinr_fit_f000001"]
    empties = [o for o in col.all_objects if o.type == "EMPTY"]
    assert len(empties) == 2 and abs(empties[0].scale[0] - 4.0) < 1e-6
