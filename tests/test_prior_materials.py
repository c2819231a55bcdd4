"""The ``materials`` prior (issue 23, item 2): procedural cars with material slots, a texture field with a colour and
a specular weight per slot, its training recipe, its prior spec, and the light model reading its material head; the
shipped prior and its procedural cars unchanged."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from blinr.prior.generator import MATERIALS_WEIGHTS_PATH, WEIGHTS_PATH, Generator, has_part_field, load_prior
from blinr.prior.material_generator import MaterialGenerator
from blinr.prior.materials import (
    S_PLATE,
    S_ROOF,
    S_SILL,
    SLOT_PART,
    SLOTS,
    make_material_car,
    material_car_from_latent,
    slots_of,
)
from blinr.prior.procedural import TRIM, car_from_latent, make_car
from blinr.prior.train import training_latents

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------------- procedural
def test_material_cars_are_deterministic_per_seed_and_keep_the_plain_car():
    a, b = make_material_car(10_000_003, resolution=0.06), make_material_car(10_000_003, resolution=0.06)
    assert np.array_equal(a.vertex_slots, b.vertex_slots) and np.array_equal(a.mesh.vertex_colors, b.mesh.vertex_colors)
    assert a.material_draws == b.material_draws and np.array_equal(a.slot_specular, b.slot_specular)
    plain = make_car(10_000_003, resolution=0.06)  # same shape and palette; the plain car is still the plain car
    assert plain.params == a.params and np.array_equal(plain.palette, a.palette)
    assert np.array_equal(plain.mesh.vertices, a.mesh.vertices)
    assert np.array_equal(plain.mesh.vertex_colors, plain.palette[plain.vertex_labels])
    # slots refine parts: a vertex's slot belongs to its part, or is trim (B-pillar, beltline strip, plate)
    part_of = np.asarray(SLOT_PART)[a.vertex_slots]
    assert np.all((part_of == a.vertex_labels) | (part_of == TRIM)) and np.any(part_of != a.vertex_labels)


def test_material_latent_sampler_keeps_the_shipped_training_car():
    zs, zt = training_latents(5, 32)
    plain, mat = car_from_latent(zs, zt, seed=5), material_car_from_latent(zs, zt, seed=5)
    assert plain.params == mat.params and np.array_equal(plain.palette, mat.palette)
    assert mat.slot_albedo.shape == (len(SLOTS), 3) and mat.slot_specular.shape == (len(SLOTS),)
    zt2 = zt.copy()
    zt2[17:] += 1.5  # only the unused dimensions: another material, the same base car
    other = material_car_from_latent(zs, zt2, seed=5)
    assert np.array_equal(other.palette, plain.palette) and not np.array_equal(other.slot_specular, mat.slot_specular)


def test_material_distribution_has_detail():
    cars = [make_material_car(s, resolution=None) for s in range(300)]
    draws = [c.material_draws for c in cars]
    share = lambda k, v: np.mean([d[k] == v for d in draws])  # noqa: E731
    assert 0.05 < 1 - share("two_tone", "none") < 0.3 and 0.3 < np.mean([d["dirt"] > 0 for d in draws]) < 0.6
    assert 0.6 < share("plate", "white") < 0.9 and share("belt", "chrome") > 0.2
    c = make_material_car(3, body_type="sedan", resolution=0.05)
    counts = np.bincount(c.vertex_slots, minlength=len(SLOTS))
    assert counts[S_PLATE] > 10 and counts[S_ROOF] > 100 and counts[S_SILL] > 100
    spec = c.slot_specular
    assert spec[SLOTS.index("glass")] > spec[SLOTS.index("paint")] > spec[SLOTS.index("tyre")]
    assert np.array_equal(slots_of(c._geom, c.mesh.vertices.astype(np.float64)), c.vertex_slots)


# ----------------------------------------------------------------------------------------------- generator
@pytest.fixture(scope="module")
def shipped():
    if not WEIGHTS_PATH.exists():
        pytest.skip("no shipped prior weights")
    return load_prior()


@pytest.fixture(scope="module")
def materials():
    from blinr.prior import load_prior_spec

    return load_prior_spec("materials")


def test_the_materials_spec_loads_and_keeps_the_shipped_geometry(shipped, materials):
    from blinr.prior import check_prior_spec

    assert check_prior_spec("materials") == "materials"
    assert isinstance(materials, MaterialGenerator) and has_part_field(materials)
    assert materials.meta["recipe"] == "materials" and MATERIALS_WEIGHTS_PATH.stat().st_size < 25 * 2**20
    ws, wt = shipped.sample_w(2, generator=torch.Generator().manual_seed(0))
    a, b = shipped.generate(ws, wt), materials.generate(ws, wt)
    assert torch.equal(a.verts, b.verts) and torch.equal(a.faces, b.faces)  # geometry frozen in training
    assert b.colors.shape == a.colors.shape and torch.isfinite(b.colors).all()
    parts = torch.softmax(materials.part_logits(b.verts, b.vert_object, ws), -1)
    assert torch.allclose(parts.sum(-1), torch.ones(len(parts)), atol=1e-5)
    H = materials.at_resolution((24, 12, 12))
    assert isinstance(H, MaterialGenerator) and len(H.generate(ws, wt).faces) > 0


def test_the_shipped_prior_is_unchanged(shipped):
    assert type(shipped) is Generator and "n_slots" not in shipped.config
    head = subprocess.run(["git", "-C", str(ROOT), "show", "HEAD:blinr/prior/weights/prior.pt"], capture_output=True)
    if head.returncode != 0:
        pytest.skip("not a git checkout")
    assert hashlib.sha256(head.stdout).hexdigest() == hashlib.sha256(WEIGHTS_PATH.read_bytes()).hexdigest()


def test_init_from_the_shipped_prior_renders_like_it(shipped):
    M = MaterialGenerator()
    M.init_from(shipped)
    M.eval()
    ws, wt = shipped.sample_w(2, generator=torch.Generator().manual_seed(1))
    a, b = shipped.generate(ws, wt), M.generate(ws, wt)
    assert torch.allclose(a.colors, b.colors, atol=1e-4)
    pa = torch.softmax(shipped.part_logits(a.verts, a.vert_object, ws), -1)
    pb = torch.softmax(M.part_logits(b.verts, b.vert_object, ws), -1)
    assert torch.allclose(pa, pb, atol=1e-4)


def test_the_light_model_uses_the_material_head(shipped, materials):
    from types import SimpleNamespace

    from blinr.fit.light import part_specular
    from blinr.prior.procedural import PART_SPECULAR

    ws, wt = materials.sample_w(2, generator=torch.Generator().manual_seed(2))
    m = materials.generate(ws, wt)
    mesh = SimpleNamespace(verts=m.verts, vert_object=m.vert_object)
    spec = part_specular(materials, mesh, ws, {}, wt)
    assert torch.allclose(spec, materials.specular_at(m.verts, m.vert_object, ws, wt))
    cache: dict = {}
    s1 = part_specular(materials, mesh, ws, cache, wt)
    s2 = part_specular(materials, mesh, ws, cache, wt + 2.0 * torch.randn_like(wt))  # w_T moves: the weights too
    assert not torch.allclose(s1, s2)
    # the shipped prior: its part weights times the fixed PART_SPECULAR, as before
    old = part_specular(shipped, mesh, ws, {}, wt)
    ref = torch.softmax(shipped.part_logits(m.verts, m.vert_object, ws), -1) @ torch.tensor(PART_SPECULAR)[:, None]
    assert torch.allclose(old, ref)


def test_materials_colour_rows_are_colors_at_bit_for_bit(materials):
    from blinr.fit import FitConfig

    spec = importlib.util.spec_from_file_location("_colour_field_tests", ROOT / "tests" / "test_colour_field.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.test_colour_rows_are_colors_at_bit_for_bit(materials.at_resolution(FitConfig().mesh_cells))


# ----------------------------------------------------------------------------------------------- training
def test_materials_training_learns_and_resumes(tmp_path, shipped):
    from blinr.prior.train_materials import MaterialTrainConfig, train_materials

    cfg = MaterialTrainConfig(n_train=16, steps=30, batch=8, n_pts=64, n_surface=256, ckpt_every=15, log_every=5)
    train_materials(tmp_path, cfg, progress=False)
    recs = [json.loads(line) for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    assert recs[-1]["seg"] < recs[0]["seg"] and recs[-1]["spec"] < recs[0]["spec"]
    G = load_prior(path=tmp_path / "prior.pt")
    assert isinstance(G, MaterialGenerator) and G.meta["recipe"] == "materials"
    assert torch.equal(G.sdf_basis, shipped.sdf_basis) and torch.equal(G.w_avg_shape, shipped.w_avg_shape)
    cfg.steps = 32
    assert train_materials(tmp_path, cfg, progress=False, weights_out=tmp_path / "p2.pt").meta["steps_done"] == 32


def test_cli_trains_the_materials_recipe(tmp_path, capsys):
    from blinr.cli import main

    argv = ["prior", "train", "--recipe", "materials", "--out", str(tmp_path), "--n-train", "12", "--steps", "3",
            "--batch", "4", "--no-progress"]
    assert main(argv) == 0
    assert isinstance(load_prior(path=tmp_path / "prior.pt"), MaterialGenerator)
    capsys.readouterr()
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["already_trained"] is True
