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
    args = ap.parse_args(argv)
    import torch
    import trimesh

    from blinr.prior.evaluate import fit_latents, heldout_cars, mesh_metrics
    from blinr.prior.generator import WEIGHTS_PATH, load_prior

    n_held = args.heldout or (4 if args.quick else 20)
    n_samp = args.samples or (50 if args.quick else 1000)
    reps = args.repeats or (5 if args.quick else 15)
    wpath = Path(args.weights) if args.weights else WEIGHTS_PATH
    G = load_prior("cpu", wpath)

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
    cars = heldout_cars(n_held, resolution=0.03)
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


if __name__ == "__main__":
    sys.exit(main())
