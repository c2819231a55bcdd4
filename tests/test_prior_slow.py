"""Slow acceptance checks of the shipped prior (run with ``pytest -m slow``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def G():
    from blinr.prior.generator import WEIGHTS_PATH, load_prior

    if not WEIGHTS_PATH.exists():
        pytest.skip("no shipped prior weights")
    return load_prior("cpu")


def test_1000_random_samples_closed(G):
    g = torch.Generator().manual_seed(2024)
    ok = 0
    with torch.no_grad():
        for _ in range(20):
            w_s, _ = G.sample_w(50, generator=g)
            m = G.geometry(w_s)
            for i in range(50):
                v, f, _ = m.object_mesh(i)
                ok += len(f) > 0 and trimesh.Trimesh(v.numpy(), f.numpy(), process=False).is_watertight
    assert ok >= 990


def test_heldout_reconstruction_20_cars(G):
    from blinr.prior.evaluate import fit_latents, heldout_cars, mesh_metrics

    cars = heldout_cars(20)
    w_s, w_t = fit_latents(G, cars)
    r = mesh_metrics(G, w_s, w_t, cars)
    assert np.median(r["chamfer_pct"]) <= 2.0
    assert r["colour_err"].mean() <= 0.05
