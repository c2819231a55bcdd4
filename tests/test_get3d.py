"""GET3D's generator in blinr (blinr.prior.get3d) against GET3D's own outputs (tests/data/get3d, written by
tests/data/get3d/make_fixture.py from nv-tlabs/GET3D's code), its load checks, gradients, and ``--prior get3d:``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from blinr.prior.get3d import NotAGet3dCheckpoint, load_get3d
from blinr.prior.get3d.generator import GET3DPrior, get3d_to_canonical, release_config

DATA = Path(__file__).parent / "data" / "get3d"
FIXTURE = DATA / "fixture.pt"
SHIPPED = Path(__file__).resolve().parents[1] / "blinr" / "prior" / "weights" / "prior.pt"
TOL = 1e-4


@pytest.fixture(scope="module")
def G():
    return load_get3d(f"get3d:{FIXTURE}")


@pytest.fixture(scope="module")
def ref():
    return torch.load(DATA / "fixture_outputs.pt", map_location="cpu", weights_only=True)


def _latents(G, ref):
    return (G.truncate(G.map_shape(ref["z_geo"]), ref["psi"], "shape"),
            G.truncate(G.map_texture(ref["z_tex"]), ref["psi"], "texture"))


def _split(v, f, vo, fo, b):
    offset = int((vo < b).sum())
    return v[vo == b], f[fo == b] - offset


def test_fixture_matches_get3d(G, ref):
    assert G.meta["tets"].endswith("16_compress.npz") and G.config["tet_res"] == 16
    w_s, w_t = _latents(G, ref)
    assert (w_s - ref["ws_geo"][:, 0]).abs().max() <= TOL and (w_t - ref["ws_tex"][:, 0]).abs().max() <= TOL
    ws_geo, ws_tex = G.ws_geo(w_s), G.ws_tex(w_t)
    assert ws_geo.shape == ref["ws_geo"].shape and ws_tex.shape == ref["ws_tex"].shape
    sdf_planes, tex_planes = G.planes(ws_geo, ws_tex)
    sdf, deformation = G.sdf_deformation(sdf_planes, ws_geo)
    assert (sdf - ref["sdf"]).abs().max() <= TOL and (deformation - ref["deformation"]).abs().max() <= TOL
    v, f, vo, fo = G.extract(sdf, deformation)
    errs = []
    for b in range(len(w_s)):
        vb, fb = _split(v, f, vo, fo, b)
        assert torch.equal(fb, ref["faces"][b]), f"object {b}: faces differ from GET3D's"
        errs.append(float((vb - ref["verts"][b]).abs().max()))
        pts = ref["points"][b]
        rgb = G.texture_rgb(tex_planes, pts, torch.full((len(pts),), b), ws_tex)
        errs.append(float((rgb - ref["rgb"][b]).abs().max()))
    assert max(errs) <= TOL, errs


def test_generate_is_get3d_in_the_canonical_frame(G, ref):
    w_s, w_t = _latents(G, ref)
    m = G.generate(w_s, w_t)
    R = get3d_to_canonical("-z")
    assert torch.allclose(R @ torch.tensor([0.0, 0.0, -1.0]), torch.tensor([1.0, 0.0, 0.0]))  # GET3D -z -> forward
    assert torch.allclose(R @ torch.tensor([0.0, 1.0, 0.0]), torch.tensor([0.0, 0.0, 1.0]))  # GET3D y -> up
    assert m.num_objects == 3 and m.colors.shape == m.verts.shape
    for b in range(3):
        vb, fb, cb = m.object_mesh(b)
        assert torch.equal(fb, ref["faces"][b])
        assert (vb - ref["verts"][b] @ R.t()).abs().max() <= TOL
        assert (cb[::7] - ((ref["rgb"][b] + 1) / 2).clamp(0, 1)).abs().max() <= TOL
    geo = G.geometry(w_s)
    assert torch.equal(geo.verts, m.verts) and geo.colors is None
    assert torch.allclose(G.colors_at(geo.verts, geo.vert_object, w_s, w_t), m.colors, atol=1e-5)


def test_another_box_and_deformation_bound_match_get3d(ref):
    sc = ref["scaled"]
    opts = "&".join(f"{k}={v}" for k, v in sc["options"].items())
    G = load_get3d(f"get3d:{FIXTURE}?{opts}")
    assert abs(G.grid.verts.min() + 0.4) < 1e-6 and G.config["deformation_multiplier"] == 2.0
    w_s, w_t = _latents(G, sc)
    ws_geo, ws_tex = G.ws_geo(w_s), G.ws_tex(w_t)
    sdf_planes, tex_planes = G.planes(ws_geo, ws_tex)
    v, f, vo, fo = G.extract(*G.sdf_deformation(sdf_planes, ws_geo))
    assert torch.equal(f, sc["faces"][0]) and (v - sc["verts"][0]).abs().max() <= TOL
    rgb = G.texture_rgb(tex_planes, sc["points"][0], torch.zeros(len(sc["points"][0]), dtype=torch.long), ws_tex)
    assert (rgb - sc["rgb"][0]).abs().max() <= TOL


def test_an_object_without_surface_gets_get3ds_fix(ref):
    G = load_get3d(f"get3d:{FIXTURE}")
    z = ref["zero_surface"]
    G.synthesis.generator.mlp_synthesis_sdf.layers[-1].bias.data.fill_(z["bias"])
    w_s, _ = _latents(G, ref)
    ws_geo = G.ws_geo(w_s[:2])
    sdf, deformation = G.sdf_deformation(G.planes(ws_geo, None)[0], ws_geo)
    assert (sdf - z["sdf"]).abs().max() <= TOL
    v, f, vo, fo = G.extract(sdf, deformation)
    for b in range(2):
        vb, fb = _split(v, f, vo, fo, b)
        assert torch.equal(fb, z["faces"][b]) and (vb - z["verts"][b]).abs().max() <= TOL


def test_gradients_reach_both_latents_and_texture_never_moves_vertices(G, ref):
    w_s, w_t = (w.detach().clone().requires_grad_(True) for w in _latents(G, ref))
    m = G.generate(w_s, w_t)  # with gradients: GET3D's non-fused modulated convolutions, the same numbers
    R = get3d_to_canonical("-z")
    for b in range(len(w_s)):
        vb, fb, cb = m.object_mesh(b)
        assert torch.equal(fb, ref["faces"][b]) and (vb - ref["verts"][b] @ R.t()).abs().max() <= TOL
        assert (cb[::7] - ((ref["rgb"][b] + 1) / 2).clamp(0, 1)).abs().max() <= TOL
    (m.verts.square().sum() + m.colors.sum()).backward()
    assert w_s.grad is not None and w_s.grad.abs().sum() > 0 and torch.isfinite(w_s.grad).all()
    assert w_t.grad is not None and w_t.grad.abs().sum() > 0 and torch.isfinite(w_t.grad).all()
    w_s = w_s.detach()
    assert torch.equal(G.generate(w_s, w_t.detach() + 1.0).verts, G.generate(w_s, w_t.detach()).verts)


def test_the_colour_field_holds_the_trunk_and_stays_exact(G, ref):
    """The caller holds ``colour_field`` while w_S is fixed: each call runs the texture skips only, with
    gradients to w_T, and gives what ``colors_at`` (the whole network) gives; with w_S trainable the
    gradient reaches w_S through the trunk."""
    w_s, w_t = _latents(G, ref)
    geo = G.geometry(w_s)
    with torch.no_grad():
        field = G.colour_field(geo.verts, geo.vert_object, w_s)
    calls = []
    tp = G.synthesis.generator.tri_plane_synthesis
    first_block = getattr(tp, f"b{tp.block_resolutions[0]}")  # runs in the trunk, not in the texture skips
    hook = first_block.register_forward_hook(lambda *a: calls.append(1))
    try:
        w_t = w_t.detach().clone().requires_grad_(True)
        c1 = field(w_t)
        c1.sum().backward()
        assert not calls and w_t.grad.abs().sum() > 0  # the trunk did not run again
        with torch.no_grad():
            G.colors_at(geo.verts, geo.vert_object, w_s, w_t)
        assert calls  # colors_at runs it (the hook sees the trunk)
    finally:
        hook.remove()
    w_s2 = w_s.detach().clone().requires_grad_(True)
    c2 = G.colors_at(geo.verts, geo.vert_object, w_s2, w_t)
    c2.sum().backward()
    assert (c1 - c2).abs().max() <= TOL and w_s2.grad.abs().sum() > 0


def test_prior_interface_used_by_the_fitter(G):
    from blinr.fit.fitter import initial_latents
    from blinr.prior.export import to_textured_mesh

    assert G.ws_dim == G.wt_dim == 32 and G.w_avg_shape.shape == (32,) and G.w_avg_texture.shape == (32,)
    ws, wt = initial_latents(G, 2)  # the fitter names the kind: GET3D's w_S and w_T are both w_dim wide
    assert torch.allclose(ws[0], G.w_avg_shape.lerp(G.map_shape(-0.1 * torch.ones(1, 32))[0], 0.7))
    assert torch.allclose(wt[0], G.w_avg_texture.lerp(G.map_texture(0.1 * torch.ones(1, 32))[0], 0.7))
    with pytest.raises(ValueError, match="kind"):
        G.truncate(G.map_shape(torch.zeros(1, 32)))  # no kind: refused, never guessed
    w_s, w_t = G.sample_w(2, generator=torch.Generator().manual_seed(0))
    H = G.at_resolution((24, 12, 12))
    assert H is G.at_resolution((24, 12, 12)) and H.mapping is G.mapping and H.grid.source == "kuhn:24x24x24"
    m = H.generate(w_s, w_t)
    assert len(m.faces) and m.colors.min() >= 0 and m.colors.max() <= 1
    tm = to_textured_mesh(G, w_s[0], w_t[0], texture_size=32)
    assert len(tm.faces) and tm.texture.shape == (32, 32, 3)
    assert tm.face_parts is None  # GET3D has no part field: one material


def test_the_shipped_priors_weights_are_refused_naming_the_keys():
    with pytest.raises(NotAGet3dCheckpoint) as err:
        load_get3d(f"get3d:{SHIPPED}")
    msg = str(err.value)
    assert "no 'G_ema' entry" in msg and "config" in msg and "state" in msg
    assert "missing" in msg and "mapping.fc0.weight" in msg
    assert "unexpected" in msg and "map_shape.0.weight" in msg


def test_a_damaged_get3d_state_dict_is_refused_naming_keys_and_shapes(tmp_path):
    sd = torch.load(FIXTURE, weights_only=True)["G_ema"]
    sd.pop("synthesis.to_rgb.bias")
    sd["synthesis.generator.mlp_synthesis_def.layers.1.weight"] = torch.zeros(4, 32)
    sd["extra.weight"] = torch.zeros(1)
    bad = tmp_path / "bad.pt"
    torch.save({"G_ema": sd}, bad)
    (tmp_path / "16_compress.npz").write_bytes((DATA / "16_compress.npz").read_bytes())
    with pytest.raises(NotAGet3dCheckpoint) as err:
        load_get3d(f"get3d:{bad}")
    msg = str(err.value)
    assert "missing 1 keys: synthesis.to_rgb.bias" in msg and "unexpected 1 keys: extra.weight" in msg
    assert "synthesis.generator.mlp_synthesis_def.layers.1.weight (4, 32) (expected (3, 32))" in msg
    torch.save([1, 2], bad)
    with pytest.raises(NotAGet3dCheckpoint, match="not a dict"):
        load_get3d(f"get3d:{bad}")


def test_prior_specs():
    from blinr.prior import check_prior_spec, load_prior_spec
    from blinr.prior.get3d import parse_spec

    assert parse_spec("get3d:a/b.pt?tet_res=64&forward=+x") == (Path("a/b.pt"), {"tet_res": 64, "forward": "+x"})
    with pytest.raises(ValueError, match="bad option"):
        parse_spec("get3d:a.pt?colour=red")
    with pytest.raises(ValueError, match="unknown prior"):
        check_prior_spec("get4d:x")
    with pytest.raises(FileNotFoundError):
        load_prior_spec("get3d:/nonexistent/ckpt.pt")
    G = load_prior_spec(f"get3d:{FIXTURE}?forward=+x&grid=kuhn:8")
    assert G.grid.source == "kuhn:8x8x8" and torch.equal(G.axes[0], torch.tensor([1.0, 0.0, 0.0]))


def _track(root, dets, out, *extra):
    from test_cli_track import _track as track_nuscenes

    return track_nuscenes(root, dets, out, "--method", "inr", "--cameras", "CAM_FRONT", *extra)


def _check_run(out: Path, frames: list[int]):
    from blinr.run import RunFolder

    run = RunFolder.open(out)
    assert run.meta["config"]["prior"] == f"get3d:{FIXTURE}"
    assert run.completed_frames() == frames
    recs = list(run.iter_frames())
    assert [r["frame_index"] for r in recs] == frames
    assert isinstance(json.loads((out / "tracking_results.json").read_text())["results"], dict)
    return recs


def test_track_nuscenes_with_the_get3d_prior(nuscenes_scene_dir, tmp_path):
    dets = nuscenes_scene_dir / "detections" / "centerpoint_val.json"
    out = tmp_path / "inr"
    assert _track(nuscenes_scene_dir, dets, out, "--frames", "0:4", "--prior", f"get3d:{FIXTURE}") == 0
    _check_run(out, [0, 1, 2, 3])


def test_track_refuses_a_bad_prior_in_one_line(nuscenes_scene_dir, tmp_path, capsys):
    dets = nuscenes_scene_dir / "detections" / "centerpoint_val.json"
    assert _track(nuscenes_scene_dir, dets, tmp_path / "a", "--frames", "0:1", "--prior", f"get3d:{SHIPPED}") == 2
    err = capsys.readouterr().err
    assert "not a GET3D checkpoint" in err and "mapping.fc0.weight" in err
    with pytest.raises(SystemExit):
        _track(nuscenes_scene_dir, dets, tmp_path / "b", "--prior", "nonsense")


def test_track_fits_cars_with_the_get3d_prior(nuscenes_scene_dir, tmp_path):
    from blinr.cli import main

    gt = tmp_path / "gt.json"
    assert main(["detections", "gt", "--dataroot", str(nuscenes_scene_dir), "--scene", "scene-0916", "--out", str(gt)]) == 0
    out = tmp_path / "inr"
    assert _track(nuscenes_scene_dir, gt, out, "--frames", "10:11", "--prior", f"get3d:{FIXTURE}") == 0
    (rec,) = _check_run(out, [10])
    assert rec["fits"] and len(rec["fits"][0]["w_shape"]) == 32 and (out / rec["fits"][0]["patch_render"]).is_file()
    # the Blender layer (bpy-free part) rebuilds the fitted meshes with the run's own prior, not the shipped one
    from blinr.blender.runs import generate_meshes, load_run

    run = load_run(out, meshes=False)
    assert run.prior_spec == f"get3d:{FIXTURE}"
    problems: list[str] = []
    made = generate_meshes(run.scenes, problems, prior=run.prior_spec, texture_size=32)
    assert not problems and made == len({tuple(f["w_shape"]) for f in rec["fits"] if f.get("w_shape")}) > 0
    assert all(o.mesh is not None and len(o.mesh.faces) > 0 for s in run.scenes for o in s.objects if o.w_shape is not None)


@pytest.mark.slow
def test_full_size_random_generator_loads_and_generates(tmp_path):
    torch.manual_seed(0)
    cfg = release_config()
    G0 = GET3DPrior(cfg)  # GET3D's initialisation (randn weights, unit affine biases)
    path = tmp_path / "shapenet_car_random.pt"
    torch.save({"G_ema": G0.state_dict()}, path)
    del G0
    G = load_get3d(f"get3d:{path}")  # no GET3D checkout: a Kuhn grid of 45 cells per side
    assert G.config["num_ws_geo"] == 22 and G.config["num_ws_tex"] == 9 and G.config["tri_plane_resolution"] == 256
    assert G.grid.source == "kuhn:45x45x45"
    w_s, w_t = (w.requires_grad_(True) for w in G.sample_w(2, generator=torch.Generator().manual_seed(1)))
    m = G.generate(w_s, w_t)
    assert len(m.faces) > 0 and torch.isfinite(m.verts).all() and torch.isfinite(m.colors).all()
    assert m.verts.abs().max() <= 0.5 + 1.0 / 90 + 1e-5  # inside the grid's box plus the deformation bound
    (m.verts.square().mean() + m.colors.mean()).backward()
    assert torch.isfinite(w_s.grad).all() and w_s.grad.abs().sum() > 0 and w_t.grad.abs().sum() > 0
