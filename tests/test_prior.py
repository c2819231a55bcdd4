"""Generative car prior: procedural cars, tet grid, DMTet, generator, training loop, export, CLI."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
import torch
import trimesh

from blinr.prior.dmtet import MarchingTets
from blinr.prior.procedural import BODY_TYPES, PAINT, SHAPE_PARAMS, generate_car, make_car
from blinr.prior.tetgrid import kuhn_tet_grid


# ----------------------------------------------------------------------------------------------- procedural
def test_procedural_car_is_seeded_closed_and_canonical():
    a, b = generate_car(3, resolution=0.06), generate_car(3, resolution=0.06)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and a.params == b.params
    for bt in BODY_TYPES:
        car = generate_car(11, body_type=bt, resolution=0.06)
        tm = trimesh.Trimesh(car.mesh.vertices, car.mesh.faces, process=False)
        assert tm.is_watertight and tm.volume > 0, bt
        lo, hi = car.mesh.vertices.min(0), car.mesh.vertices.max(0)
        assert np.allclose((lo + hi) / 2, 0, atol=0.05), bt  # centred
        L, W, H = car.size_lwh
        assert L > W and L > H and 3.5 < L < 5.8 and 1.1 < H < 2.2, bt  # x forward along the length, z up
        assert car.mesh.vertex_colors.shape == car.mesh.vertices.shape
        assert set(np.unique(car.vertex_labels)) >= {0, 1, 2, 3}  # paint, glass, tyre, rim at least
        nm = car.normalised_mesh()
        assert abs(np.abs(nm.vertices).max() - 0.45) < 0.02
    assert len(BODY_TYPES) >= 6 and len(SHAPE_PARAMS) >= 15


def test_paint_distribution_dominated_by_neutrals():
    cars = [make_car(s, resolution=None) for s in range(400)]
    names = Counter(c.paint_name for c in cars)
    neutral = sum(names[k] for k in ("white", "black", "grey", "silver")) / len(cars)
    assert 0.6 < neutral < 0.9
    assert len(names) >= 6
    assert len({c.body_type for c in cars}) == len(BODY_TYPES)


def test_procedural_sdf_matches_mesh():
    car = generate_car(5, resolution=0.05)
    d = car.sdf(car.mesh.vertices)
    assert np.abs(d).max() < 0.05
    assert car.sdf(np.zeros((1, 3)))[0] < 0 and car.sdf(np.array([[3.5, 0, 0]]))[0] > 0


# ----------------------------------------------------------------------------------------------- tet grid, DMTet
def test_kuhn_grid_counts_and_orientation():
    g = kuhn_tet_grid((4, 3, 2), (0, 0, 0), (4, 3, 2))
    assert len(g.verts) == 5 * 4 * 3 and len(g.tets) == 6 * 4 * 3 * 2
    p = g.verts[g.tets].astype(np.float64)
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6
    assert np.all(vol > 0) and np.isclose(vol.sum(), 24.0)
    e = g.edges[g.tet_edges]  # (T, 6, 2) must be the tets' local edges
    loc = np.sort(g.tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]], axis=2)
    assert np.array_equal(e, loc)


def test_dmtet_sphere_closed_outward_and_differentiable():
    g = kuhn_tet_grid((24, 24, 24), (-0.5,) * 3, (0.5,) * 3)
    mt = MarchingTets(g)
    v = torch.as_tensor(g.verts)
    radius = torch.tensor([0.3, 0.2], requires_grad=True)
    sdf = torch.stack([v.norm(dim=1) - radius[0], (v - 0.1).norm(dim=1) - radius[1]])
    m = mt(v, sdf)
    assert m.num_objects == 2 and set(m.face_object.tolist()) == {0, 1}
    for i, r in enumerate((0.3, 0.2)):
        vv, ff, _ = m.object_mesh(i)
        tm = trimesh.Trimesh(vv.detach().numpy(), ff.numpy(), process=False)
        assert tm.is_watertight
        assert abs(tm.volume / (4 / 3 * np.pi * r**3) - 1) < 0.05  # positive: outward normals
    m.verts.norm(dim=1).sum().backward()
    assert radius.grad is not None and torch.all(radius.grad > 0)
    empty = mt(v, torch.ones(1, len(v)))  # all outside: all-one-sign guard
    assert len(empty.verts) == 0 and len(empty.faces) == 0
    full = mt(v, -torch.ones(1, len(v)))
    assert len(full.faces) == 0


# ----------------------------------------------------------------------------------------------- generator
@pytest.fixture(scope="module")
def G():
    from blinr.prior.generator import WEIGHTS_PATH, load_prior

    if not WEIGHTS_PATH.exists():
        pytest.skip("no shipped prior weights")
    return load_prior("cpu")


def test_api_and_differentiable(G):
    zs = torch.full((3, G.config["z_dim"]), -0.1)
    w_s = G.truncate(G.map_shape(zs), psi=0.7)
    w_t = G.truncate(G.map_texture(torch.full((3, G.config["z_dim"]), 0.1)), psi=0.7)
    assert w_s.shape == (3, G.ws_dim) and w_t.shape == (3, G.wt_dim)
    assert G.w_avg_shape.shape == (G.ws_dim,) and G.w_avg_texture.shape == (G.wt_dim,)
    w_s, w_t = w_s.clone().requires_grad_(True), w_t.clone().requires_grad_(True)
    m = G.generate(w_s, w_t)
    assert m.verts.shape[1] == 3 and m.faces.shape[1] == 3 and m.colors.shape == m.verts.shape
    assert len(m.vert_object) == len(m.verts) and len(m.face_object) == len(m.faces)
    assert set(m.face_object.tolist()) == {0, 1, 2}
    assert torch.all(m.face_object == m.vert_object[m.faces[:, 0]])
    assert float(m.colors.detach().min()) >= 0 and float(m.colors.detach().max()) <= 1
    assert float(m.verts.detach().abs().max()) <= 0.55
    (m.verts.square().sum() + m.colors.sum()).backward()
    assert w_s.grad.abs().sum() > 0 and w_t.grad.abs().sum() > 0


def test_texture_latent_does_not_move_geometry(G):
    g = torch.Generator().manual_seed(4)
    w_s, w_t = G.sample_w(3, generator=g)
    _, w_t2 = G.sample_w(3, generator=g)
    a, b = G.generate(w_s, w_t), G.generate(w_s, w_t2)
    assert torch.equal(a.verts, b.verts) and torch.equal(a.faces, b.faces)
    assert not torch.allclose(a.colors, b.colors)


def test_shape_latent_keeps_paint_colour(G):
    g = torch.Generator().manual_seed(5)
    w_s, w_t = G.sample_w(4, generator=g)
    w_t = w_t[:1].repeat(4, 1)  # one texture, four shapes
    with torch.no_grad():
        m = G.generate(w_s, w_t)
        paint = G.palette(w_t)[0, PAINT]
        for i in range(4):
            v, _, c = m.object_mesh(i)
            part = G.part_logits(v, torch.zeros(len(v), dtype=torch.long), w_s[i : i + 1]).argmax(1)
            assert (part == PAINT).float().mean() > 0.3
            med = c[part == PAINT].median(0).values
            assert torch.allclose(med, paint, atol=0.03), (i, med, paint)


def test_random_samples_closed_fast(G):
    g = torch.Generator().manual_seed(123)
    w_s, w_t = G.sample_w(50, generator=g)
    with torch.no_grad():
        m = G.geometry(w_s)
    ok = 0
    for i in range(50):
        v, f, _ = m.object_mesh(i)
        ok += len(f) > 0 and trimesh.Trimesh(v.numpy(), f.numpy(), process=False).is_watertight
    assert ok >= 49


def test_heldout_fit_small(G):
    from blinr.prior.evaluate import fit_latents, heldout_cars, mesh_metrics

    cars = heldout_cars(3, resolution=0.05)
    w_s, w_t = fit_latents(G, cars, steps=80, chamfer_steps=10)
    r = mesh_metrics(G, w_s, w_t, cars, n_samples=4000)
    assert np.median(r["chamfer_pct"]) <= 2.0
    assert r["colour_err"].mean() <= 0.06
    assert r["closed"].all()


def test_export_textured_mesh_glb_obj(G, tmp_path):
    from blinr.io import OutputExistsError
    from blinr.mesh import TexturedMesh
    from blinr.prior.export import to_textured_mesh, write_glb, write_obj

    g = torch.Generator().manual_seed(1)
    w_s, w_t = G.sample_w(2, generator=g)
    tm = to_textured_mesh(G, w_s[0], w_t[0], texture_size=128)
    assert isinstance(tm, TexturedMesh) and tm.uvs is not None and tm.texture.shape == (128, 128, 3)
    assert tm.uvs.min() >= 0 and tm.uvs.max() <= 1
    assert (tm.texture.reshape(-1, 3).std(0) > 5).any()  # baked, not flat
    # every face carries its part (for materials): glass and tyres are there, in car-like shares
    from blinr.prior.procedural import PARTS

    share = np.bincount(tm.face_parts, minlength=len(PARTS)) / len(tm.faces)
    assert tm.part_names == PARTS and 0.05 < share[PARTS.index("glass")] < 0.35
    assert 0.02 < share[PARTS.index("tyre")] < 0.2 and share[PARTS.index("paint")] > 0.5
    write_glb(tm, tmp_path / "a.glb")
    write_obj(tm, tmp_path / "a.obj")
    write_obj(to_textured_mesh(G, w_s[1], w_t[1], texture_size=64), tmp_path / "b.obj")
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["a.glb", "a.mtl", "a.obj", "a.png", "b.mtl", "b.obj", "b.png"]
    assert "mtllib a.mtl" in (tmp_path / "a.obj").read_text() and "b.png" in (tmp_path / "b.mtl").read_text()
    loaded = trimesh.load(tmp_path / "a.obj", process=False)
    assert len(loaded.faces) == len(tm.faces) and loaded.visual.kind == "texture"
    with pytest.raises(OutputExistsError):
        write_glb(tm, tmp_path / "a.glb")


# ----------------------------------------------------------------------------------------------- training, CLI
def test_training_loop_learns_and_resumes(tmp_path):
    from blinr.prior.train import TrainConfig, train

    cfg = TrainConfig(
        n_train=24,
        steps=40,
        batch=8,
        n_pts=64,
        n_surface=256,
        chamfer_from=0.9,
        chamfer_batch=2,
        pca_cars=24,
        ckpt_every=20,
        log_every=5,
        lr=3e-3,
    )
    train(tmp_path, cfg, progress=False)
    recs = [json.loads(line) for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    first, last = recs[0], [r for r in recs if r["chamfer"] == 0][-1]
    assert last["sdf"] < first["sdf"] and last["seg"] < first["seg"]
    assert (tmp_path / "prior.pt").exists() and (tmp_path / "checkpoint.pt").exists()
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 40
    cfg.steps = 45
    G = train(tmp_path, cfg, progress=False, weights_out=tmp_path / "prior2.pt")  # resumes at 40
    assert G.meta["steps_done"] == 45
    cfg.lr = 1e-3  # another training: refused, not mixed into this one
    with pytest.raises(ValueError, match="lr 0.003 != 0.001"):
        train(tmp_path, cfg, progress=False, weights_out=tmp_path / "prior3.pt")


def test_cli_train_rerun_on_a_finished_training_recomputes_nothing(tmp_path, capsys):
    from blinr.cli import main

    argv = ["prior", "train", "--out", str(tmp_path), "--n-train", "24", "--steps", "4", "--batch", "8", "--ckpt-every", "2",
            "--no-progress"]
    assert main(argv) == 0
    stamp = (tmp_path / "prior.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["already_trained"] is True
    assert (tmp_path / "prior.pt").stat().st_mtime_ns == stamp


def test_cli_dataset(tmp_path):
    from blinr.cli import main

    assert main(["prior", "dataset", "--n", "2", "--seed", "7", "--out", str(tmp_path), "--resolution", "0.08"]) == 0
    index = json.loads((tmp_path / "cars.json").read_text())
    assert [c["seed"] for c in index["cars"]] == [7, 8] and "params" in index["cars"][0]
    loaded = trimesh.load(tmp_path / "car_00000007.glb", force="mesh")
    assert loaded.is_watertight
    assert main(["prior", "dataset", "--n", "2", "--seed", "7", "--out", str(tmp_path), "--resolution", "0.08"]) == 2


def test_cli_sample(G, tmp_path):
    from blinr.cli import main

    out = tmp_path / "s.png"
    assert main(["prior", "sample", "--n", "4", "--out", str(out), "--steps", "3", "--size", "64"]) == 0
    from PIL import Image

    assert Image.open(out).size == (128, 128) and Image.open(tmp_path / "s_interp.png").size == (192, 64)
    assert main(["prior", "sample", "--n", "4", "--out", str(out), "--size", "64"]) == 2


def test_latent_sampler_matches_seeded_sampler():
    from blinr.prior.procedural import SHAPE_LATENT_DIM, TEXTURE_LATENT_DIM, car_from_latent

    assert SHAPE_LATENT_DIM <= 32 and TEXTURE_LATENT_DIM <= 32
    rng = np.random.default_rng(0)
    a = [car_from_latent(rng.standard_normal(32), rng.standard_normal(32)) for _ in range(600)]
    b = [make_car(s, resolution=None) for s in range(600)]
    for key in ("length", "height", "wheel_radius"):
        va, vb = np.array([c.params[key] for c in a]), np.array([c.params[key] for c in b])
        assert abs(va.mean() - vb.mean()) < 0.1 * vb.std() + 1e-3, key
    ta, tb = Counter(c.body_type for c in a), Counter(c.body_type for c in b)
    assert all(abs(ta[t] - tb[t]) < 60 for t in BODY_TYPES)
    pa, pb = Counter(c.paint_name for c in a), Counter(c.paint_name for c in b)
    assert abs(pa["white"] - pb["white"]) < 50
    z = np.zeros(32)
    c1, c2 = car_from_latent(z, z, resolution=0.08), car_from_latent(z, z, resolution=0.08)
    assert np.array_equal(c1.mesh.vertices, c2.mesh.vertices)


def test_coarser_grid_keeps_the_surface_with_half_the_faces(G):
    from blinr.prior.evaluate import fit_latents, heldout_cars, mesh_metrics

    assert G.at_resolution(G.config["cells"]) is G
    H = G.at_resolution((24, 12, 12))
    assert H is G.at_resolution([24, 12, 12]) and H.config["cells"] == (24, 12, 12)
    cars = heldout_cars(3, resolution=0.05)
    w_s, w_t = fit_latents(G, cars, steps=80, chamfer_steps=10)
    fine, coarse = mesh_metrics(G, w_s, w_t, cars, n_samples=4000), mesh_metrics(H, w_s, w_t, cars, n_samples=4000)
    assert coarse["closed"].all()
    assert (coarse["faces"] < 0.6 * fine["faces"]).all(), (coarse["faces"], fine["faces"])
    assert np.median(coarse["chamfer_pct"]) <= np.median(fine["chamfer_pct"]) + 0.5, (coarse["chamfer_pct"], fine["chamfer_pct"])
    assert np.abs(coarse["colour_err"] - fine["colour_err"]).max() <= 0.02
    with pytest.raises(ValueError, match="cells"):
        G.at_resolution((24, 12))


def test_resampling_is_exact_on_shared_lattice_points_and_follows_the_weights():
    from blinr.prior import load_prior

    G = load_prior()  # own copy: its weights are changed below
    H = G.at_resolution((16, 8, 8))  # every point of the (16, 8, 8) lattice is a (32, 16, 16) lattice point
    sub = G.sdf_basis.view(-1, 33, 17, 17)[:, ::2, ::2, ::2].reshape(len(G.sdf_basis), -1)
    torch.testing.assert_close(H.sdf_basis, sub, rtol=0, atol=1e-6)
    torch.testing.assert_close(H.grid_verts, G.grid_verts.view(33, 17, 17, 3)[::2, ::2, ::2].reshape(-1, 3))
    assert H.deform_scale == G.deform_scale == 1 / 32 and H.config["deform_scale"] == 1 / 32
    with torch.no_grad():
        G.sdf_mean += 0.5
    H2 = G.at_resolution((16, 8, 8))
    assert H2 is not H and torch.allclose(H2.sdf_mean, H.sdf_mean + 0.5)
    assert G.at_resolution((16, 8, 8)) is H2


class _Code:
    """An object whose unpickling would run code."""

    def __reduce__(self):
        return (print, ("this must never run",))


def test_prior_files_are_read_as_data(tmp_path):
    """load_prior reads tensors and plain containers only: a pickled object (code) or garbage is refused, naming the file."""
    from blinr.prior import load_prior

    bad = tmp_path / "evil.pt"
    torch.save({"config": _Code(), "state": {}}, bad)
    with pytest.raises(ValueError, match="evil.pt: not a blinr prior file"):
        load_prior(path=bad)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="junk.pt"):
        load_prior(path=junk)
