"""Held-out evaluation of the prior: fit (w_S, w_T) to procedural cars in 3-D, then measure.

Fitting: Adam on the latents (G frozen) against the car's exact SDF at the tet-grid vertices and
its colours at surface points, then a few Chamfer steps through DMTet. Metrics, in the normalised
frame: symmetric Chamfer = (mean_a d(a, B) + mean_b d(b, A)) / 2 over 10k points sampled on each
surface, reported in percent of the car's length; colour error = mean absolute RGB difference
(in [0, 1], averaged over channels) between the generated vertex colours and the colour of the
nearest vertex of the procedural mesh.
"""

from __future__ import annotations

import numpy as np
import torch

from blinr.prior.procedural import ProceduralCar, make_car
from blinr.prior.train import HELDOUT_SEED, chamfer_loss


def heldout_cars(n: int, start: int = HELDOUT_SEED, resolution: float = 0.03, materials: bool = False) -> list[ProceduralCar]:
    """Held-out procedural cars (seeds from ``start``); with ``materials`` the materials recipe's
    (:func:`blinr.prior.materials.make_material_car`: the same shapes and palettes, with slots and materials)."""
    if materials:
        from blinr.prior.materials import make_material_car

        return [make_material_car(start + i, resolution=resolution) for i in range(n)]
    return [make_car(start + i, resolution=resolution) for i in range(n)]


def predicted_specular(G, verts: torch.Tensor, obj: torch.Tensor, w_s: torch.Tensor, w_t: torch.Tensor) -> torch.Tensor | None:
    """(N,) specular weights the prior gives points (its ``specular_field``, what the fitter's light reads), or None
    for a prior without one."""
    field = getattr(G, "specular_field", None)
    field = None if field is None else field(verts, obj, w_s)
    return None if field is None else field(w_t)[:, 0]


def _targets(G, cars, n_pts=2048, seed=0):
    rng = np.random.default_rng(seed)
    gv = G.grid_verts.cpu().numpy()
    t = G.config["trunc"]
    sdf = np.stack([np.clip(c.sdf(gv, normalised=True), -t, t) for c in cars]).astype(np.float32)
    pts, cols = [], []
    for c in cars:
        nm = c.normalised_mesh()
        i = rng.choice(len(nm.vertices), n_pts, replace=len(nm.vertices) < n_pts)
        pts.append(nm.vertices[i])
        cols.append(nm.vertex_colors[i])
    return torch.as_tensor(sdf), torch.as_tensor(np.stack(pts)), torch.as_tensor(np.stack(cols), dtype=torch.float32)


def fit_latents(G, cars: list[ProceduralCar], steps: int = 150, chamfer_steps: int = 30, lr: float = 0.05, seed: int = 0):
    """Optimise (w_S, w_T) per car (batched); returns detached (w_s, w_t)."""
    dev = G.device
    gt_sdf, pts, cols = _targets(G, cars, seed=seed)
    gt_sdf, pts, cols = gt_sdf.to(dev), pts.to(dev), cols.to(dev)
    B = len(cars)
    w_s = G.w_avg_shape.detach().repeat(B, 1).clone().requires_grad_(True)
    w_t = G.w_avg_texture.detach().repeat(B, 1).clone().requires_grad_(True)
    opt = torch.optim.Adam([w_s, w_t], lr=lr)
    trunc = G.config["trunc"]
    cell = float(G.grid.cell_size.min())
    obj = torch.arange(B, device=dev).repeat_interleave(pts.shape[1])
    flat_pts, flat_cols = pts.reshape(-1, 3), cols.reshape(-1, 3)
    wgt = 1 + 4 * (gt_sdf.abs() < 1.5 * cell).float()
    for it in range(steps + chamfer_steps):
        pred = G.sdf_grid(w_s).clamp(-trunc, trunc)
        loss = ((pred - gt_sdf).abs() * wgt).mean() / trunc * B
        loss = loss + (G.colors_at(flat_pts, obj, w_s, w_t) - flat_cols).abs().mean() * B
        if it >= steps:
            m = G.geometry(w_s)
            loss = loss + 20.0 * B * chamfer_loss(m.verts, m.vert_object, [p.cpu().numpy() for p in pts])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return w_s.detach(), w_t.detach()


def mesh_metrics(G, w_s, w_t, cars: list[ProceduralCar], n_samples: int = 10000, seed: int = 0) -> dict:
    """Per-car Chamfer (% of length), colour error, closedness and face count of G's meshes."""
    import trimesh
    from scipy.spatial import cKDTree

    with torch.no_grad():
        m = G.generate(w_s, w_t)
    chamfer, colour, closed, faces, specular = [], [], [], [], []
    for i, car in enumerate(cars):
        v, f, c = (x.cpu().numpy() for x in m.object_mesh(i))
        gt = car.normalised_mesh()
        faces.append(len(f))
        if len(f) == 0:
            chamfer.append(float("inf"))
            colour.append(1.0)
            closed.append(False)
            continue
        tm = trimesh.Trimesh(v, f, process=False)
        closed.append(bool(tm.is_watertight))
        gm = trimesh.Trimesh(gt.vertices, gt.faces, process=False)
        a = trimesh.sample.sample_surface(tm, n_samples, seed=seed)[0]
        b = trimesh.sample.sample_surface(gm, n_samples, seed=seed + 1)[0]
        d_ab = cKDTree(b).query(a)[0].mean()
        d_ba = cKDTree(a).query(b)[0].mean()
        length = car.size_lwh[0] * car.scale
        chamfer.append(100.0 * 0.5 * (d_ab + d_ba) / length)
        _, nn = cKDTree(gt.vertices).query(v)
        colour.append(float(np.abs(c - gt.vertex_colors[nn]).mean()))
        if getattr(car, "vertex_slots", None) is not None:  # a materials car: its specular weights are known
            with torch.no_grad():
                vt = torch.as_tensor(v, device=G.device)
                sp = predicted_specular(G, vt, torch.zeros(len(v), dtype=torch.long, device=G.device), w_s[i : i + 1],
                                        w_t[i : i + 1])
            if sp is not None:
                specular.append(float(np.abs(sp.cpu().numpy() - car.slot_specular[car.vertex_slots][nn]).mean()))
    return dict(
        chamfer_pct=np.asarray(chamfer), colour_err=np.asarray(colour), closed=np.asarray(closed), faces=np.asarray(faces),
        specular_err=np.asarray(specular),
    )
