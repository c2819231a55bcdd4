"""Training of the generator G on procedural cars only (``blinr prior train``).

Recipe (a generator with a known latent; no adversary, no encoder):
1. Data: ``n_train`` procedural cars. Car i draws z_S, z_T ~ N(0, I) (32-d each) from
   ``default_rng(seed_offset + i)`` and is built by ``procedural.car_from_latent``, which turns the
   standard-normal vectors into procedural parameters with exactly the distribution of
   ``procedural.make_car`` (body type and paint colour from Phi(z) against their cumulative
   probabilities, each shape parameter ``lo + (hi - lo) * Phi(z_k)``, colour jitters = z). The unused
   latent dimensions are noise G learns to ignore. Held-out cars are ``make_car(seed)`` with seeds
   >= ``HELDOUT_SEED`` (the other sampler; never seen). Per car: the exact SDF at the tet-grid
   vertices (normalised frame, truncated at ``trunc``) and surface points with part labels from the
   zero crossings of the SDF on a 1.5x finer tet grid.
2. The SDF basis is initialised from a PCA of the training SDFs.
3. ``w = mapping(z)``; G decodes. Losses: truncated L1 on the grid SDF (near-surface vertices x5),
   part cross-entropy and colour L1 at surface points, palette L1, and from ``chamfer_from`` of the
   steps on, a Chamfer loss between the DMTet surface and the surface points, which also trains the
   bounded deformation. So z ~ N(0, I) maps to the procedural car distribution by construction.
Checkpoints every ``ckpt_every`` steps (and on Ctrl-C); rerunning the same command resumes.
"""

from __future__ import annotations

import json
import logging
import math
import pickle
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from blinr.prior.generator import Generator, save_weights
from blinr.prior.procedural import PARTS, SHAPE_PARAMS, car_from_latent
from blinr.prior.tetgrid import kuhn_tet_grid

log = logging.getLogger(__name__)
HELDOUT_SEED = 10_000_000  # procedural seeds >= this are never used for training


@dataclass
class TrainBase:
    """What every training recipe has: the data (cars, seeds), the optimiser, checkpoints and threads."""

    n_train: int = 4000
    seed_offset: int = 0
    seed: int = 0
    steps: int = 4000
    batch: int = 48
    lr: float = 2e-3
    n_pts: int = 128
    n_surface: int = 2048
    ckpt_every: int = 500
    log_every: int = 50
    threads: int = 1  # one intra-op thread: far faster than two on a shared, loaded 2-core machine


@dataclass
class TrainConfig(TrainBase):
    """The shipped recipe: :class:`TrainBase` and the Chamfer phase that trains the deformation."""

    chamfer_from: float = 0.85
    chamfer_batch: int = 8
    chamfer_weight: float = 20.0
    pca_cars: int = 1500


def training_latents(index: int, z_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(z_S, z_T) of training car ``index`` (drawn from ``default_rng(index)``)."""
    rng = np.random.default_rng(int(index))
    return rng.standard_normal(z_dim).astype(np.float32), rng.standard_normal(z_dim).astype(np.float32)


def car_targets(car, grid_verts: np.ndarray, fine, mt_fine, trunc: float, n_surface: int, rng: np.random.Generator):
    """(sdf at grid verts, surface points, labels, palette) of one procedural car."""
    sdf = np.clip(car.sdf(grid_verts, normalised=True), -trunc, trunc).astype(np.float32)
    fs = torch.as_tensor(car.sdf(fine.verts, normalised=True), dtype=torch.float32)[None]
    pts = mt_fine(torch.as_tensor(fine.verts), fs).verts.numpy()
    pts = pts[rng.choice(len(pts), n_surface, replace=len(pts) < n_surface)]
    labels = car.labels_at(pts, normalised=True)
    return sdf, pts.astype(np.float32), labels.astype(np.int8), car.palette.astype(np.float32)


def fine_surface_grid(config: dict):
    """The 1.5 x finer tet grid whose zero crossings give a training car's surface points, and its extractor."""
    from blinr.prior.dmtet import MarchingTets

    fine = kuhn_tet_grid(tuple(int(1.5 * n) for n in config["cells"]), config["lo"], config["hi"])
    return fine, MarchingTets(fine)


def cached_data(cache: Path | None, n_train: int, key: str, build: Callable[[], dict[str, list]]) -> dict:
    """The training data in ``cache`` when it holds ``n_train`` cars (rows of ``key``); else ``build()``'s per-car
    lists stacked, with ``build_minutes``, written to ``cache`` atomically."""
    if cache is not None and cache.exists():
        d = dict(np.load(cache))
        if len(d[key]) == n_train:
            return d
    t0 = time.time()
    d = {k: np.stack(v) for k, v in build().items()}
    d["build_minutes"] = np.array((time.time() - t0) / 60)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".tmp.npz")
        np.savez(tmp, **d)
        tmp.replace(cache)
    return d


def build_data(cfg: TrainConfig, G: Generator, cache: Path | None = None, progress: bool = True) -> dict:
    def build() -> dict[str, list]:
        from tqdm import tqdm

        c = G.config
        fine, mt_fine = fine_surface_grid(c)
        gv = G.grid_verts.cpu().numpy()
        rng = np.random.default_rng(cfg.seed + 7)
        out = {k: [] for k in ("sdf", "pts", "labels", "palette", "zs", "zt")}
        seeds = range(cfg.seed_offset, cfg.seed_offset + cfg.n_train)
        for s in tqdm(seeds, desc="procedural cars", disable=not progress, mininterval=2.0):
            zs, zt = training_latents(s, c["z_dim"])
            sdf, pts, labels, palette = car_targets(car_from_latent(zs, zt, seed=s), gv, fine, mt_fine, c["trunc"],
                                                    cfg.n_surface, rng)
            for k, v in zip(out, (sdf.astype(np.float16), pts.astype(np.float16), labels, palette, zs, zt), strict=True):
                out[k].append(v)
        return out

    return cached_data(cache, cfg.n_train, "sdf", build)


def pca_init(G: Generator, sdf: np.ndarray, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = torch.as_tensor(sdf[rng.choice(len(sdf), min(n, len(sdf)), replace=False)], dtype=torch.float32)
    mean = x.mean(0)
    K = min(G.config["n_basis"], len(x) - 1)
    _, S, Vt = torch.svd_lowrank(x - mean, q=min(K + 8, len(x)), niter=4)
    with torch.no_grad():
        G.sdf_mean.copy_(mean)
        G.sdf_basis[:K].copy_(Vt[:, :K].T * (S[:K, None] / math.sqrt(len(x))))


def chamfer_loss(verts: torch.Tensor, vert_object: torch.Tensor, targets: list[np.ndarray]) -> torch.Tensor:
    """Symmetric Chamfer (mean distances) between packed vertices and per-object target points."""
    from scipy.spatial import cKDTree

    losses = []
    vo = vert_object.cpu().numpy()
    for i, tgt in enumerate(targets):
        idx = np.nonzero(vo == i)[0]
        if len(idx) == 0:
            continue
        v = verts[torch.as_tensor(idx, device=verts.device)]
        vn = v.detach().cpu().numpy()
        _, nn_t = cKDTree(tgt).query(vn)
        _, nn_v = cKDTree(vn).query(tgt)
        t = torch.as_tensor(tgt, device=verts.device)
        d1 = (v - t[torch.as_tensor(nn_t, device=verts.device)]).norm(dim=1).mean()
        d2 = (t - v[torch.as_tensor(nn_v, device=verts.device)]).norm(dim=1).mean()
        losses.append(d1 + d2)
    return torch.stack(losses).mean() if losses else verts.sum() * 0


def load_checkpoint(path: Path, device="cpu") -> dict:
    """A training checkpoint, read as data (``weights_only``: tensors and plain containers, no code)."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        raise ValueError(f"{path}: not a blinr training checkpoint ({exc})") from None


def check_same_config(path: Path, ck: dict, cfg: TrainConfig) -> None:
    """A checkpoint is resumed only by the settings that made it, so two trainings never mix; ``steps`` may grow
    (train longer), and threads and checkpoint / log intervals do not change what is learnt."""
    old, new = dict(ck.get("config") or {}), asdict(cfg)
    free = {"steps", "threads", "ckpt_every", "log_every"}
    diffs = [f"{k} {old.get(k)!r} != {new[k]!r}" for k in new if k not in free and k in old and old[k] != new[k]]
    if diffs:
        raise ValueError(f"{path}: made by a training with other settings ({'; '.join(diffs)}); choose another --out "
                         "folder, or rerun with the settings it was made with")


def _truncate_log(path: Path, step: int) -> None:
    """Keep the log lines up to ``step`` (the checkpoint's; the steps after it are trained again)."""
    if not path.is_file():
        return
    from blinr.io import atomic_write_text

    keep = []
    for line in path.read_text().splitlines():
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                keep.append(line)
        except (ValueError, AttributeError):
            continue
    atomic_write_text(path, "".join(ln + "\n" for ln in keep))


@dataclass
class _Batches:
    """The training set as tensors (CPU), sampled per step by :func:`_step_losses`."""

    sdf: torch.Tensor
    pts: torch.Tensor
    labels: torch.Tensor
    zs: torch.Tensor
    zt: torch.Tensor
    palette: torch.Tensor

    @classmethod
    def from_data(cls, data) -> _Batches:
        return cls(
            sdf=torch.as_tensor(data["sdf"]), pts=torch.as_tensor(data["pts"]),
            labels=torch.as_tensor(data["labels"].astype(np.int64)), zs=torch.as_tensor(data["zs"]),
            zt=torch.as_tensor(data["zt"]), palette=torch.as_tensor(data["palette"]),
        )


@dataclass
class _State:
    """What a checkpoint holds besides the weights: the step, the training seconds before this run, the RNG."""

    step: int
    elapsed: float
    rng: np.random.Generator


def resume_state(G: nn.Module, opt: torch.optim.Optimizer, cfg: TrainBase, ckpt_path: Path, resume: bool,
                 device="cpu") -> _State | None:
    """The state of the checkpoint at ``ckpt_path`` (same settings only), with its weights, optimiser and RNGs put
    back; None when there is none (or ``resume`` is off)."""
    if not (resume and ckpt_path.exists()):
        return None
    state = _State(step=0, elapsed=0.0, rng=np.random.default_rng(cfg.seed))
    ck = load_checkpoint(ckpt_path, device)
    check_same_config(ckpt_path, ck, cfg)
    G.load_state_dict(ck["G"])
    opt.load_state_dict(ck["opt"])
    state.step, state.elapsed = ck["step"], ck.get("elapsed", 0.0)
    state.rng.bit_generator.state = ck["rng"]
    torch.set_rng_state(ck["torch_rng"])
    log.info("resumed from %s at step %d", ckpt_path, state.step)
    return state


def _start(G: Generator, opt: torch.optim.Optimizer, data, cfg: TrainConfig, ckpt_path: Path, resume: bool,
           device) -> _State:
    """Resume from ``ckpt_path`` (same settings only) or initialise the SDF basis from a PCA of the training SDFs."""
    state = resume_state(G, opt, cfg, ckpt_path, resume, device)
    if state is None:
        pca_init(G, data["sdf"].astype(np.float32), cfg.pca_cars, cfg.seed)
        state = _State(step=0, elapsed=0.0, rng=np.random.default_rng(cfg.seed))
    return state


def _save_checkpoint(path: Path, G: Generator, opt: torch.optim.Optimizer, state: _State, seconds_run: float,
                     cfg: TrainConfig) -> None:
    """Weights, optimiser, step, training time so far, RNG states and settings, written atomically."""
    import io

    from blinr.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(
        {
            "G": G.state_dict(),
            "opt": opt.state_dict(),
            "step": state.step,
            "elapsed": state.elapsed + seconds_run,
            "rng": state.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "config": asdict(cfg),
        },
        buf,
    )
    atomic_write_bytes(path, buf.getvalue())


def _learning_rate(cfg: TrainConfig, step: int) -> float:
    """Cosine decay from ``cfg.lr`` to 5 % of it."""
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / cfg.steps)))


def _step_losses(G: Generator, d: _Batches, cfg: TrainConfig, rng: np.random.Generator, with_chamfer: bool,
                 device) -> dict[str, torch.Tensor]:
    """The losses of one random batch (the model card's recipe): grid SDF, part segmentation, palette, colour at
    surface points, and the DMTet surface's Chamfer distance from step ``chamfer_from`` on; ``loss`` is their sum."""
    trunc = G.config["trunc"]
    cell = float(G.grid.cell_size.min())
    idx = torch.as_tensor(rng.choice(len(d.sdf), cfg.batch, replace=False))
    B = len(idx)
    w_s, w_t = G.map_shape(d.zs[idx].to(device)), G.map_texture(d.zt[idx].to(device))
    coeffs = G.shape_coeffs(w_s)
    gt = d.sdf[idx].to(device).float()
    pred = G.sdf_grid(w_s, coeffs).clamp(-trunc, trunc)
    wgt = 1 + 4 * (gt.abs() < 1.5 * cell).float()
    l_sdf = ((pred - gt).abs() * wgt).mean() / trunc
    pi = torch.as_tensor(rng.integers(0, d.pts.shape[1], (B, cfg.n_pts)))
    pts = torch.gather(d.pts[idx], 1, pi.unsqueeze(-1).expand(-1, -1, 3)).to(device).float().reshape(-1, 3)
    lab = torch.gather(d.labels[idx], 1, pi).to(device).reshape(-1)
    obj = torch.arange(B, device=device).repeat_interleave(cfg.n_pts)
    logits = G.part_logits(pts, obj, w_s)
    l_seg = nn.functional.cross_entropy(logits, lab)
    pal = G.palette(w_t)
    gt_pal = d.palette[idx].to(device)
    l_pal = (pal - gt_pal).abs().mean()
    col = (torch.softmax(logits, -1).unsqueeze(-1) * pal[obj]).sum(1)
    l_col = (col - gt_pal[obj, lab]).abs().mean()
    loss = l_sdf + 0.5 * l_seg + l_pal + l_col
    l_ch = torch.zeros(())
    if with_chamfer:
        nb = cfg.chamfer_batch
        m = G.geometry(w_s[:nb])
        tg = [d.pts[i].float().numpy() for i in idx[:nb].tolist()]
        l_ch = chamfer_loss(m.verts, m.vert_object, tg)
        loss = loss + cfg.chamfer_weight * l_ch
    return dict(loss=loss, sdf=l_sdf, seg=l_seg, pal=l_pal, col=l_col, chamfer=l_ch)


def _finish(G: Generator, cfg: TrainConfig, step: int, train_minutes: float, data_minutes: float, weights_out) -> Generator:
    """Eval mode, ``w_avg`` from 10,000 mapped z, the shipped-format weights with the run's metadata."""
    G.eval()
    G.update_w_avg()
    meta = dict(
        train_config=asdict(cfg),
        steps_done=step,
        train_minutes=round(train_minutes, 2),
        data_minutes=round(data_minutes, 2),
        shape_params=list(SHAPE_PARAMS),
        parts=list(PARTS),
        heldout_seed=HELDOUT_SEED,
    )
    save_weights(G, weights_out, meta)
    G.meta = meta
    return G.requires_grad_(False)


def train(
    out_dir,
    cfg: TrainConfig | None = None,
    resume: bool = True,
    progress: bool = True,
    weights_out=None,
    device="cpu",
    max_minutes: float | None = None,
) -> Generator:
    """Train G; returns it (eval mode). Writes ``out_dir/checkpoint.pt``, ``out_dir/prior.pt``, ``out_dir/train_log.jsonl``."""
    cfg = cfg or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    G = Generator().to(device)
    t_start = time.time()
    data = build_data(cfg, G, out / f"data_latent_{cfg.n_train}_{cfg.seed_offset}.npz", progress)
    data_minutes = max(float(data["build_minutes"]), (time.time() - t_start) / 60)
    params = list(G.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    state = _start(G, opt, data, cfg, out / "checkpoint.pt", resume, device)
    batches = _Batches.from_data(data)
    ch_start = int(cfg.chamfer_from * cfg.steps)
    train_minutes = optimise(G, opt, params, cfg, state, out,
                             lambda: _step_losses(G, batches, cfg, state.rng, state.step >= ch_start, device),
                             lambda r: dict(sdf=f"{r['sdf']:.4f}", seg=f"{r['seg']:.3f}", col=f"{r['col']:.3f}",
                                            ch=f"{r['chamfer']:.4f}"), "train prior", progress, max_minutes)
    return _finish(G, cfg, state.step, train_minutes + data_minutes, data_minutes, weights_out or out / "prior.pt")


def optimise(G: nn.Module, opt: torch.optim.Optimizer, params: list, cfg: TrainBase, state: _State, out: Path,
             step_losses: Callable[[], dict], postfix: Callable[[dict], dict], desc: str, progress: bool,
             max_minutes: float | None) -> float:
    """Adam steps from ``state.step`` to ``cfg.steps`` at the recipe's learning rate (:func:`_learning_rate`), each
    on ``step_losses()`` (a dict with ``loss``), gradients clipped at 5; every ``log_every`` steps a line of
    ``train_log.jsonl``, every ``ckpt_every`` steps and on Ctrl-C a checkpoint in ``out`` (what a resume reads).
    Stops early past ``max_minutes``. Returns the minutes trained, this run and the resumed ones."""
    from tqdm import tqdm

    ckpt_path = out / "checkpoint.pt"
    _truncate_log(out / "train_log.jsonl", state.step)  # a resume repeats the steps after its checkpoint: drop them
    logf = open(out / "train_log.jsonl", "a")
    t0 = time.time()

    def save() -> None:
        _save_checkpoint(ckpt_path, G, opt, state, time.time() - t0, cfg)

    bar = tqdm(total=cfg.steps, initial=state.step, desc=desc, disable=not progress, mininterval=2.0)
    G.train()
    try:
        while state.step < cfg.steps:
            if max_minutes is not None and (time.time() - t0) / 60 > max_minutes:
                log.info("stopping at the time limit (%.1f min)", max_minutes)
                break
            lr = _learning_rate(cfg, state.step)
            for gparam in opt.param_groups:
                gparam["lr"] = lr
            losses = step_losses()
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            state.step += 1
            bar.update(1)
            if state.step % cfg.log_every == 0 or state.step == cfg.steps:
                rec = dict(step=state.step, **{k: v.item() for k, v in losses.items()}, lr=lr,
                           minutes=(state.elapsed + time.time() - t0) / 60)
                bar.set_postfix(**postfix(rec))
                logf.write(json.dumps(rec) + "\n")
                logf.flush()
            if state.step % cfg.ckpt_every == 0:
                save()
    except KeyboardInterrupt:
        save()
        bar.close()
        logf.close()
        raise
    bar.close()
    save()
    logf.close()
    return (state.elapsed + time.time() - t0) / 60
