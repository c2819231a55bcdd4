"""Training of the ``materials`` prior (``blinr prior train --recipe materials``): the shipped prior's geometry with a
texture field over material slots (:mod:`blinr.prior.material_generator`), on procedural cars with materials
(:mod:`blinr.prior.materials`).

Recipe:
1. Start from the shipped weights (``blinr/prior/weights/prior.pt``, or ``base``): geometry, both mapping
   networks and the part field are copied (:meth:`MaterialGenerator.init_from`); geometry and the shape mapping
   stay frozen, so a w_S gives the same mesh in both priors and held-out Chamfer is the shipped prior's.
2. Data: car i (i < ``n_train``) has the latents of the shipped training car i (``train.training_latents``) and is
   built by :func:`materials.material_car_from_latent`: the shipped car's shape and part palette, materials from
   the texture latent's unused dimensions. Per car ``n_surface`` points on the surface (zero crossings of the SDF on
   a 1.5x finer tet grid, as the shipped recipe), with slot labels, albedo and specular weight there, and the
   car's slot albedo / specular table.
3. Losses per step (``batch`` cars, ``n_pts`` points each): slot cross-entropy (x0.5), colour L1 and specular L1
   at the points, L1 of the slot colour and specular tables (what w_T must give). Adam, cosine decay as the
   shipped recipe. Trained: the texture mapping, the slot field, the palette and specular heads.
Checkpoints every ``ckpt_every`` steps (and on Ctrl-C); rerunning the same command resumes.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from blinr.prior.generator import WEIGHTS_PATH, load_prior, save_weights
from blinr.prior.material_generator import MaterialGenerator
from blinr.prior.materials import SLOTS, material_car_from_latent
from blinr.prior.procedural import PARTS
from blinr.prior.train import (
    HELDOUT_SEED,
    TrainBase,
    _State,
    cached_data,
    fine_surface_grid,
    optimise,
    resume_state,
    training_latents,
)

log = logging.getLogger(__name__)
FROZEN = ("map_shape.", "shape_head.", "sdf_mean", "sdf_basis", "deform_basis")


@dataclass
class MaterialTrainConfig(TrainBase):
    steps: int = 12000
    n_pts: int = 384
    base_sha256: str = ""  # of the weights the training starts from (filled in by train_materials)
    recipe: str = "materials"


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def build_material_data(cfg: MaterialTrainConfig, G: MaterialGenerator, cache: Path | None = None,
                        progress: bool = True) -> dict:
    """Surface points, slot labels, albedo and specular there, and the slot tables of the training cars."""
    def build() -> dict[str, list]:
        from tqdm import tqdm

        from blinr.prior.materials import slot_targets_at

        fine, mt_fine = fine_surface_grid(G.config)
        fine_verts = torch.as_tensor(fine.verts)
        rng = np.random.default_rng(cfg.seed + 7)
        out = {k: [] for k in ("pts", "slots", "albedo", "spec", "slot_albedo", "slot_spec", "zs", "zt")}
        seeds = range(cfg.seed_offset, cfg.seed_offset + cfg.n_train)
        for s in tqdm(seeds, desc="procedural cars with materials", disable=not progress, mininterval=2.0):
            zs, zt = training_latents(s, G.config["z_dim"])
            car = material_car_from_latent(zs, zt, seed=s)
            fs = torch.as_tensor(car.sdf(fine.verts, normalised=True), dtype=torch.float32)[None]
            pts = mt_fine(fine_verts, fs).verts.numpy()
            pts = pts[rng.choice(len(pts), cfg.n_surface, replace=len(pts) < cfg.n_surface)]
            slots, alb, spec = slot_targets_at(car, pts, normalised=True)
            for k, v in zip(out, (pts.astype(np.float16), slots.astype(np.int8), alb.astype(np.float16),
                                  spec.astype(np.float16), car.slot_albedo, car.slot_specular, zs, zt), strict=True):
                out[k].append(v)
        return out

    return cached_data(cache, cfg.n_train, "pts", build)


def _step_losses(G: MaterialGenerator, d: dict, cfg: MaterialTrainConfig, rng: np.random.Generator) -> dict:
    idx = torch.as_tensor(rng.choice(len(d["pts"]), cfg.batch, replace=False))
    B = len(idx)
    with torch.no_grad():
        w_s = G.map_shape(d["zs"][idx])
    w_t = G.map_texture(d["zt"][idx])
    pi = torch.as_tensor(rng.integers(0, d["pts"].shape[1], (B, cfg.n_pts)))

    def gather(x):  # (B, n_pts, ...) of the chosen points
        x = x[idx]
        return torch.gather(x, 1, pi.view(B, -1, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:]))

    pts = gather(d["pts"]).float().reshape(-1, 3)
    slots = gather(d["slots"]).long().reshape(-1)
    alb = gather(d["albedo"]).float().reshape(-1, 3)
    spec = gather(d["spec"]).float().reshape(-1)
    obj = torch.arange(B).repeat_interleave(cfg.n_pts)
    logits = G.slot_logits(pts, obj, w_s)
    l_seg = nn.functional.cross_entropy(logits, slots)
    weights = torch.softmax(logits, -1)
    pal, sp = G.palette(w_t), G.slot_specular(w_t)
    l_pal = (pal - d["slot_albedo"][idx]).abs().mean()
    l_sptab = (sp - d["slot_spec"][idx]).abs().mean()
    l_col = ((weights.unsqueeze(-1) * pal[obj]).sum(1) - alb).abs().mean()
    l_spec = ((weights * sp[obj]).sum(1) - spec).abs().mean()
    loss = 0.5 * l_seg + l_col + l_pal + l_spec + l_sptab
    return dict(loss=loss, seg=l_seg, col=l_col, pal=l_pal, spec=l_spec, spec_table=l_sptab)


def train_materials(out_dir, cfg: MaterialTrainConfig | None = None, resume: bool = True, progress: bool = True,
                    weights_out=None, base=None, max_minutes: float | None = None) -> MaterialGenerator:
    """Train the materials prior; returns it (eval mode). Writes ``out_dir/checkpoint.pt``, ``out_dir/train_log.jsonl``,
    the weights (``weights_out``, default ``out_dir/prior.pt``) and the data cache."""

    cfg = cfg or MaterialTrainConfig()
    base = Path(base) if base is not None else WEIGHTS_PATH
    cfg.base_sha256 = _sha256(base)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    G = MaterialGenerator()
    G.init_from(load_prior("cpu", base))
    t_start = time.time()
    data = build_material_data(cfg, G, out / f"data_materials_{cfg.n_train}_{cfg.seed_offset}.npz", progress)
    data_minutes = max(float(data["build_minutes"]), (time.time() - t_start) / 60)
    d = {k: torch.as_tensor(v) for k, v in data.items() if k != "build_minutes"}
    for name, p in G.named_parameters():
        p.requires_grad_(not name.startswith(FROZEN))
    params = [p for p in G.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    state = resume_state(G, opt, cfg, out / "checkpoint.pt", resume) or _State(0, 0.0, np.random.default_rng(cfg.seed))
    train_minutes = optimise(G, opt, params, cfg, state, out, lambda: _step_losses(G, d, cfg, state.rng),
                             lambda r: dict(seg=f"{r['seg']:.3f}", col=f"{r['col']:.3f}", spec=f"{r['spec']:.3f}"),
                             "train materials prior", progress, max_minutes)
    train_minutes += data_minutes
    G.eval()
    w_avg_shape = G.w_avg_shape.clone()  # the shipped prior's (the shape mapping is frozen): the same average car
    G.update_w_avg()
    G.w_avg_shape.copy_(w_avg_shape)
    meta = dict(recipe="materials", train_config=asdict(cfg), steps_done=state.step, train_minutes=round(train_minutes, 2),
                data_minutes=round(data_minutes, 2), parts=list(PARTS), slots=list(SLOTS), heldout_seed=HELDOUT_SEED)
    save_weights(G, weights_out or out / "prior.pt", meta)
    G.meta = meta
    return G.requires_grad_(False)
