"""Generative car prior: speed, mesh size, held-out reconstruction, closedness of random samples.

- gen_b8_ms: generate 8 textured meshes (random truncated latents) and back-propagate a loss to
  (w_S, w_T); median over repeats; measured with 1 and 2 torch threads, the faster one reported.
- faces_mean / closed_frac: over N random samples (z ~ N(0, I), psi 0.7); closed = non-empty and
  watertight.
- chamfer_heldout_pct / colour_err_heldout: procedural cars with held-out seeds (>= 10_000_000,
  never trained on); (w_S, w_T) optimised against each car in 3-D (SDF at the grid vertices and
  colours at surface points, then Chamfer steps); median symmetric Chamfer in percent of the car's
  length and mean absolute RGB error (see blinr/prior/evaluate.py).
- weights_mb, train_minutes: shipped weights file and the training time recorded in it.

Usage: python benchmarks/prior.py [--quick] [--weights PATH] [--heldout N] [--samples N]
Last stdout line: a JSON object.

GET3D (docs/get3d.md): ``python benchmarks/prior.py --prior get3d:PATH [--random-init] [--repeats N]`` measures
only speed: generate 8 textured cars and back-propagate to (w_S, w_T) (gen_b8_ms, median of the repeats after
one warm-up), forward only (gen_b8_fwd_ms), its phases, a fitter texture step (texture_step_b8_ms: w_S frozen,
colours and backward to w_T), mesh sizes, on the checkpoint's tet grid and on the
fitter's default grid (``FitConfig.mesh_cells``); ``--random-init`` first writes a full-size checkpoint with GET3D's
random initialisation to PATH (speed does not depend on the weights' values; no NVIDIA weights needed).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cars and samples (under a minute)")
    ap.add_argument("--weights", default=None)
    ap.add_argument("--heldout", type=int, default=None, help="held-out cars (default 20, quick 4)")
    ap.add_argument("--samples", type=int, default=None, help="random samples for closedness (default 1000, quick 50)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--prior", default=None,
                    help="shipped / materials: that spec's weights (as --weights); get3d:PATH[?options]: GET3D speed only "
                         "(docs/get3d.md)")
    ap.add_argument("--heldout-recipe", choices=("plain", "materials"), default=None,
                    help="held-out cars: plain make_car, or with materials (default: materials for the materials prior)")
    ap.add_argument("--random-init", action="store_true", help="with --prior get3d:PATH: write a random full-size checkpoint")
    ap.add_argument("--threads", type=int, default=None, help="with --prior: torch threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.prior is not None and args.prior not in ("shipped", "materials"):
        return get3d_speed(args)
    import torch
    import trimesh

    from blinr.prior.evaluate import fit_latents, heldout_cars, mesh_metrics
    from blinr.prior.generator import MATERIALS_WEIGHTS_PATH, WEIGHTS_PATH, load_prior

    n_held = args.heldout or (4 if args.quick else 20)
    n_samp = args.samples or (50 if args.quick else 1000)
    reps = args.repeats or (5 if args.quick else 15)
    wpath = Path(args.weights) if args.weights else (MATERIALS_WEIGHTS_PATH if args.prior == "materials" else WEIGHTS_PATH)
    G = load_prior("cpu", wpath)
    recipe = args.heldout_recipe or ("materials" if G.config.get("n_slots") else "plain")

    # speed: 8 textured meshes + backward to the latents, with 1 and 2 intra-op threads (on a shared
    # 2-core machine one thread is often faster); the faster setting is reported and used below
    g = torch.Generator().manual_seed(0)
    w_s0, w_t0 = G.sample_w(8, generator=g)
    by_threads = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        times = []
        for _ in range(reps + 2):
            w_s, w_t = w_s0.clone().requires_grad_(True), w_t0.clone().requires_grad_(True)
            t = time.perf_counter()
            m = G.generate(w_s, w_t)
            loss = m.verts.square().mean() + m.colors.mean()
            loss.backward()
            times.append(time.perf_counter() - t)
        by_threads[threads] = float(np.median(times[2:]) * 1000)
    best_threads = min(by_threads, key=by_threads.get)
    gen_ms = by_threads[best_threads]
    torch.set_num_threads(best_threads)

    # random samples: closed, faces
    t0 = time.time()
    closed, faces = [], []
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for start in range(0, n_samp, 50):
            k = min(50, n_samp - start)
            w_s, _ = G.sample_w(k, generator=g)
            m = G.geometry(w_s)
            for i in range(k):
                v, f, _ = m.object_mesh(i)
                faces.append(len(f))
                closed.append(len(f) > 0 and trimesh.Trimesh(v.numpy(), f.numpy(), process=False).is_watertight)
    samples_s = time.time() - t0

    # held-out reconstruction
    t0 = time.time()
    cars = heldout_cars(n_held, resolution=0.03, materials=recipe == "materials")
    w_s, w_t = fit_latents(G, cars, steps=150, chamfer_steps=30)
    r = mesh_metrics(G, w_s, w_t, cars)
    fit_s = time.time() - t0

    res = {
        "benchmark": "prior",
        "quick": bool(args.quick),
        "gen_b8_ms": round(gen_ms, 1),
        "gen_b8_ms_1thread": round(by_threads[1], 1),
        "gen_b8_ms_2threads": round(by_threads[2], 1),
        "torch_threads": best_threads,
        "faces_mean": round(float(np.mean(faces)), 1),
        "closed_frac": round(float(np.mean(closed)), 4),
        "n_samples": n_samp,
        "chamfer_heldout_pct": round(float(np.median(r["chamfer_pct"])), 3),
        "chamfer_heldout_pct_max": round(float(np.max(r["chamfer_pct"])), 3),
        "colour_err_heldout": round(float(np.mean(r["colour_err"])), 4),
        "n_heldout": n_held,
        "heldout_recipe": recipe,
        "specular_err_heldout": round(float(np.mean(r["specular_err"])), 4) if len(r["specular_err"]) else None,
        "weights_mb": round(wpath.stat().st_size / 2**20, 2),
        "train_minutes": G.meta.get("train_minutes"),
        "fit_s": round(fit_s, 1),
        "samples_s": round(samples_s, 1),
    }
    res["targets_met"] = bool(
        res["gen_b8_ms"] <= 120
        and res["chamfer_heldout_pct"] <= 2.0
        and res["colour_err_heldout"] <= 0.05
        and res["closed_frac"] >= 0.99
        and res["weights_mb"] <= 20
        and (res["train_minutes"] or 1e9) <= 90
    )
    print(json.dumps(res))
    return 0


def get3d_speed(args) -> int:
    import torch

    from blinr.fit.fitter import FitConfig
    from blinr.prior import check_prior_spec
    from blinr.prior.get3d import load_get3d, parse_spec
    from blinr.prior.get3d.generator import GET3DPrior, release_config

    spec = check_prior_spec(args.prior)
    if not spec.startswith("get3d:"):
        raise SystemExit("--prior: only get3d:PATH is measured here (the shipped prior: no --prior)")
    path, _ = parse_spec(spec)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.random_init:
        torch.manual_seed(0)
        G0 = GET3DPrior(release_config())
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"G_ema": G0.state_dict()}, path)
        del G0
    t0 = time.perf_counter()
    G = load_get3d(spec)
    load_s = time.perf_counter() - t0
    reps = args.repeats or (1 if args.quick else 3)
    w_s0, w_t0 = G.sample_w(8, generator=torch.Generator().manual_seed(0))

    def timed(H, backward: bool):
        times, faces, verts = [], 0, 0
        for _ in range(reps + 1):
            w_s, w_t = w_s0.clone().requires_grad_(backward), w_t0.clone().requires_grad_(backward)
            t = time.perf_counter()
            with torch.set_grad_enabled(backward):
                m = H.generate(w_s, w_t)
                if backward:
                    (m.verts.square().mean() + m.colors.mean()).backward()
            times.append(time.perf_counter() - t)
            faces, verts = len(m.faces) / 8, len(m.verts) / 8
        return float(np.median(times[1:]) * 1000), faces, verts

    def texture_step(H):  # a fitter texture step: w_S frozen, its colour field held, colours + backward to w_T
        with torch.no_grad():
            geo = H.geometry(w_s0)
            field = H.colour_field(geo.verts, geo.vert_object, w_s0)
        times = []
        for _ in range(reps + 1):
            w_t = w_t0.clone().requires_grad_(True)
            t = time.perf_counter()
            field(w_t).mean().backward()
            times.append(time.perf_counter() - t)
        return float(np.median(times[1:]) * 1000)

    @torch.no_grad()
    def phases(H):
        ws_geo, ws_tex = H.ws_geo(w_s0), H.ws_tex(w_t0)
        t = time.perf_counter()
        sdf_planes, tex_planes = H.planes(ws_geo, ws_tex)
        t_planes = time.perf_counter()
        sdf, d = H.sdf_deformation(sdf_planes, ws_geo)
        t_sdf = time.perf_counter()
        v, f, vo, fo = H.extract(sdf, d)
        t_mt = time.perf_counter()
        H.texture_rgb(tex_planes, v, vo, ws_tex)
        t_tex = time.perf_counter()
        return {
            "triplanes_ms": (t_planes - t) * 1000,
            "sdf_mlp_ms": (t_sdf - t_planes) * 1000,
            "dmtet_ms": (t_mt - t_sdf) * 1000,
            "texture_ms": (t_tex - t_mt) * 1000,
        }

    res = {
        "benchmark": "prior_get3d",
        "prior": spec,
        "device": "cpu",
        "torch_threads": torch.get_num_threads(),
        "grid": G.grid.source,
        "grid_verts": G.grid.num_verts,
        "load_s": round(load_s, 2),
        "repeats": reps,
        "params_m": round(sum(p.numel() for p in G.parameters()) / 1e6, 2),
        "checkpoint_mb": round(path.stat().st_size / 2**20, 1),
    }
    for label, H in (("", G), ("_fitgrid", G.at_resolution(FitConfig().mesh_cells))):
        ms, faces, verts = timed(H, True)
        fwd, _, _ = timed(H, False)
        res.update(
            {
                f"gen_b8_ms{label}": round(ms, 1),
                f"gen_b8_fwd_ms{label}": round(fwd, 1),
                f"faces_mean{label}": round(faces, 1),
                f"verts_mean{label}": round(verts, 1),
            }
        )
        res.update({f"{k}{label}": round(v, 1) for k, v in phases(H).items()})
        res[f"texture_step_b8_ms{label}"] = round(texture_step(H), 1)
    res["fit_grid"] = G.at_resolution(FitConfig().mesh_cells).grid.source
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
