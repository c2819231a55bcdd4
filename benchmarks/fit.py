"""Fitting benchmark and real-data acceptance on nuScenes scene-0916.

Detections: ground-truth car boxes perturbed by the monocular-detector simulator
(``blinr.detections.simulate``, default noise: depth error 0.2 m + 5 % of the range along the
ray, 3 px across it, heading 6 deg + 10 % pi flips, size 7 %), with misses and false positives
switched off so that every detection has its ground truth (matched back by the image position
of the centre and the range). Errors: bird's-eye centre distance and |yaw difference| to the
ground truth, before and after :func:`blinr.fit.fit_frame`, for cars with lidar/radar points
within 50 m, by range bins 0-15, 15-30, 30-50 m (range = BEV distance to the ego).

Prints a table and, as its last stdout line, a JSON object: ``step_ms_8obj`` (one optimisation
step, 8 cars, one camera, default working resolution), ``frame_s`` (whole default schedule for
one CAM_FRONT frame), ``centre_err_before_m`` / ``centre_err_after_m`` / ``yaw_err_before_deg`` /
``yaw_err_after_deg`` (medians), ``good_init_before_m`` / ``good_init_after_m`` (median centre error
of the detections that started under 0.3 m), per-bin medians, ``scale_signal`` (does the fitted size
change follow the needed one), ``apparent_size_ceiling_m`` (the median centre error of a perfect
single-scale fit, see :func:`apparent_size_ceiling`) and the settings used.

    python benchmarks/fit.py [--quick] [--cameras CAM_FRONT|all] [--frames 0:41:2] [--prior shipped|standin]
        [--preset blinr] [--repeat 1] [--perceptual gradpyr] [--set key=value ...]
    python benchmarks/fit.py --ab OLD_TREE [--quick] [--threads 1]   # the 8-car step, paired against OLD_TREE's fit
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parent))

from blinr.commands.track import parse_settings  # noqa: E402
from blinr.detections.simulate import SimulatorConfig  # noqa: E402
from blinr.fit import FitConfig, fit_frame  # noqa: E402
from blinr.frames import transform_points, wrap_angle  # noqa: E402

SHARED = Path(os.environ.get("BLINR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
DATA = SHARED / "nuscenes" / "scene-0916"
BINS = ((0.0, 15.0), (15.0, 30.0), (30.0, 50.0))
CONFIG_KEYS = (
    "preset", "repeat", "perceptual", "patch_size", "background", "min_rotation_px", "mesh_cells", "rotation_max_view_deg",
    "rotation_untruncated",
)


def load_prior(kind: str):
    if kind == "standin":
        from blinr.prior.standin import TemplatePrior

        return TemplatePrior(), "standin"
    try:
        from blinr.prior import load_prior as lp

        return lp(), "shipped"
    except (FileNotFoundError, ImportError, RuntimeError) as e:
        if kind == "shipped":
            raise
        from blinr.prior.standin import TemplatePrior

        print(f"# prior weights unavailable ({e}); using the stand-in template prior", file=sys.stderr)
        return TemplatePrior(), "standin"


def prepare(cameras: str, seed: int = 0):
    """Sequence, simulated detections per frame, and the ground-truth annotation of each."""
    from blinr.datasets.nuscenes import read_scene
    from blinr.detections.simulate import simulate_detections

    seq = read_scene(DATA, "scene-0916", cameras=cameras)
    sim = SimulatorConfig(p_max=1.0, r_half=1e4, vis={1: 1.0, 2: 1.0, 3: 1.0, 4: 1.0, -1: 1.0}, p_no_points=1.0, fp_rate=0.0)
    dets = simulate_detections(seq, seed=seed, config=sim)
    matches = []
    for frame, fd in zip(seq.frames, dets, strict=True):
        cams = {c.name: c for c in frame.cameras}
        cars = [a for a in frame.annotations if a.label == "car"]
        row = []
        for d in fd:
            cam = cams[d.camera]
            pd = transform_points(cam.T_world_to_cam, d.box[None, :3])[0]
            best, best_cost = None, math.inf
            for a in cars:
                pa = transform_points(cam.T_world_to_cam, a.box[None, :3])[0]
                if pa[2] <= 0.5:
                    continue
                du = cam.K[0, 0] * (pd[0] / pd[2] - pa[0] / pa[2])
                dv = cam.K[1, 1] * (pd[1] / pd[2] - pa[1] / pa[2])
                cost = math.hypot(du, dv) + 30.0 * abs(math.log(max(pd[2], 0.1) / pa[2]))
                if cost < best_cost:
                    best, best_cost = a, cost
            row.append(best if best_cost < 25.0 else None)
        matches.append(row)
    return seq, dets, matches


def evaluate(seq, dets, matches, frame_ids, cfg: FitConfig, prior, max_range: float = 50.0):
    rows, frame_times = [], []
    for fi in frame_ids:
        frame = seq.frames[fi]
        fd = dets[fi]
        if not fd:
            continue
        t0 = time.perf_counter()
        res = fit_frame(frame, fd, config=cfg, prior=prior)
        frame_times.append(time.perf_counter() - t0)
        ego = frame.T_ego_to_world[:2, 3]
        for r, gt in zip(res, matches[fi], strict=True):
            if gt is None or gt.num_pts == 0:
                continue
            rng = float(np.linalg.norm(gt.box[:2] - ego))
            if rng > max_range:
                continue
            rows.append(
                dict(
                    frame=fi, det=r.detection_index, range=rng, fitted=r.fitted, reason=r.skip_reason, camera=r.camera,
                    ctr_before=float(np.linalg.norm(r.box_init[:2] - gt.box[:2])),
                    ctr_after=float(np.linalg.norm(r.box[:2] - gt.box[:2])),
                    yaw_before=math.degrees(abs(wrap_angle(r.box_init[6] - gt.box[6]))),
                    yaw_after=math.degrees(abs(wrap_angle(r.box[6] - gt.box[6]))),
                    range_err_before=float(np.linalg.norm(r.box_init[:2] - ego)) - rng,  # signed: + too far
                    range_err_after=float(np.linalg.norm(r.box[:2] - ego)) - rng,
                    size_ratio_before=float(r.box_init[3] / gt.box[3]),
                    size_ratio_after=float(r.box[3] / gt.box[3]),
                )
            )
    return rows, frame_times


def _med(xs):
    return round(statistics.median(xs), 3) if xs else None


def summarise(rows):
    vis = [r for r in rows if r["fitted"]]
    out = {
        "n": len(vis), "n_unfitted": len(rows) - len(vis),
        "centre_err_before_m": _med([r["ctr_before"] for r in vis]), "centre_err_after_m": _med([r["ctr_after"] for r in vis]),
        "yaw_err_before_deg": _med([r["yaw_before"] for r in vis]), "yaw_err_after_deg": _med([r["yaw_after"] for r in vis]),
    }
    good = [r for r in vis if r["ctr_before"] < 0.3]
    out["good_init_n"] = len(good)
    out["good_init_before_m"] = _med([r["ctr_before"] for r in good])
    out["good_init_after_m"] = _med([r["ctr_after"] for r in good])
    bins = {}
    for lo, hi in BINS:
        b = [r for r in vis if lo <= r["range"] < hi]
        bins[f"{int(lo)}-{int(hi)}"] = {
            "n": len(b),
            "centre_before": _med([r["ctr_before"] for r in b]), "centre_after": _med([r["ctr_after"] for r in b]),
            "yaw_before": _med([r["yaw_before"] for r in b]), "yaw_after": _med([r["yaw_after"] for r in b]),
        }
    out["bins"] = bins
    out["scale_signal"] = scale_signal(vis)
    out["apparent_size_ceiling_m"] = apparent_size_ceiling(vis)
    return out


def apparent_size_ceiling(rows, sim: SimulatorConfig | None = None) -> float | None:
    """Median centre error a perfect single-scale fit would reach: one whose render matched each
    car's apparent size exactly (size / depth = the true ratio) and shared the change between depth
    and scale by the simulator's uncertainties (the MAP of w_anchor with the simulator's sigmas: relative
    depth ``sqrt(sigma_depth_bias^2 + (sigma_depth_0 / range + sigma_depth_rel)^2)``, scale ``sigma_size``;
    range here is the bird's-eye distance to the ego, the simulator's the camera depth); the error
    across the ray is kept. Monocular fitting cannot tell a larger, farther car from a smaller,
    nearer one, so this bounds what the image can give on these detections."""
    sim = sim or SimulatorConfig()
    out = []
    for r in rows:
        rng = r["range"]
        u_d, u_s = math.log1p(r["range_err_before"] / rng), math.log(r["size_ratio_before"])
        var_d = sim.sigma_depth_bias**2 + (sim.sigma_depth_0 / rng + sim.sigma_depth_rel) ** 2
        var_s = sim.sigma_size**2
        u = (u_d / var_d + u_s / var_s) / (1.0 / var_d + 1.0 / var_s)
        across2 = max(r["ctr_before"] ** 2 - r["range_err_before"] ** 2, 0.0)
        out.append(math.sqrt(across2 + (math.expm1(u) * rng) ** 2))
    return _med(out)


def scale_signal(rows, big: float = 0.05) -> dict:
    """Does the image loss carry an apparent-size signal? a = log(size_ratio_after / size_ratio_before)
    is the fitted change of the box size, a* = log((1 + range_err_before / range) / size_ratio_before)
    the change that would make the apparent size exact with the detection's depth kept. Returns
    corr(a, a*), the share of cars with |a*| > ``big`` whose a has a*'s sign, and the median |a|."""
    a = np.array([math.log(r["size_ratio_after"] / r["size_ratio_before"]) for r in rows])
    t = np.array([math.log((1.0 + r["range_err_before"] / r["range"]) / r["size_ratio_before"]) for r in rows])
    if len(a) < 3:
        return {"n": len(a)}
    m = np.abs(t) > big
    corr = float(np.corrcoef(a, t)[0, 1]) if a.std() > 0 and t.std() > 0 else None
    return {
        "corr": None if corr is None else round(corr, 3),
        "sign_agree": round(float((np.sign(a[m]) == np.sign(t[m])).mean()), 3) if m.any() else None,
        "n_big": int(m.sum()), "median_abs_change": round(float(np.median(np.abs(a))), 4),
    }


def step_time_8obj(seq, dets, cfg: FitConfig, prior, reps: int = 3, fit=fit_frame, fits_out: list | None = None) -> float | None:
    """Median ms of one Adam step (all groups moving) for 8 cars in one CAM_FRONT frame (``fit``: the fit_frame to
    time; its FrameFits are appended to ``fits_out``)."""
    for fi, fd in enumerate(dets):
        front = [d for d in fd if d.camera == "CAM_FRONT"]
        if len(front) >= 8:
            frame = dataclasses.replace(seq.frames[fi], cameras=[c for c in seq.frames[fi].cameras if c.name == "CAM_FRONT"])
            c = dataclasses.replace(cfg, preset="none", steps=reps + 1, repeat=1)
            fits = fit(frame, front[:8], config=c, prior=prior)
            if fits_out is not None:
                fits_out.append(fits)
            return statistics.median(fits.timings.steps[1:]) * 1e3
    return None


def _old_arm(tree: str, cfg: FitConfig, prior, prior_kind: str) -> tuple:
    """``tree``'s fit_frame, its FitConfig with ``cfg``'s settings, its prior (the same weights), its modules."""
    from abtree import load_tree_packages, tree_modules

    old = load_tree_packages(tree, ("blinr.fit", "blinr.prior", "blinr.prior.standin"))
    with tree_modules(old):
        fit_mod = old["blinr.fit"]
        names = {f.name for f in dataclasses.fields(fit_mod.FitConfig)}
        old_cfg = fit_mod.FitConfig(**{k: v for k, v in dataclasses.asdict(cfg).items() if k in names})
        old_prior = old["blinr.prior"].load_prior() if prior_kind == "shipped" else old["blinr.prior.standin"].TemplatePrior()
    return fit_mod.fit_frame, old_cfg, old_prior, old


def ab_step_8obj(tree: str, seq, dets, cfg: FitConfig, prior, reps: int, rounds: int, prior_kind: str = "shipped") -> dict:
    """:func:`step_time_8obj` paired against ``tree``'s whole fit (its ``blinr`` and ``diffrender``: fitter, render,
    perceptual metric, prior code; the same weights): after one warm-up fit each, ``rounds`` fits of ``reps`` + 1
    steps each, alternating new / old; medians of the per-fit median steps and of the per-pair ratios new / old,
    and the largest difference of the fitted boxes (x, y, z, l, w, h, yaw) between the two."""
    import contextlib

    from abtree import tree_modules

    old_fit, old_cfg, old_prior, old_modules = _old_arm(tree, cfg, prior, prior_kind)
    arms = {"new": (fit_frame, cfg, prior, contextlib.nullcontext), "old": (old_fit, old_cfg, old_prior,
                                                                            lambda: tree_modules(old_modules))}
    times: dict = {"new": [], "old": []}
    fits: dict = {"new": [], "old": []}
    ratios = []
    for fit, c, pr, ctx in arms.values():  # warm-up (first-call costs of the prior and the allocator), not counted
        with ctx():
            step_time_8obj(seq, dets, c, pr, 1, fit=fit)
    for i in range(rounds):
        res = {}
        for k in (("new", "old") if i % 2 == 0 else ("old", "new")):
            fit, c, pr, ctx = arms[k]
            with ctx():
                res[k] = step_time_8obj(seq, dets, c, pr, reps, fit=fit, fits_out=fits[k])
            times[k].append(res[k])
        ratios.append(res["new"] / res["old"])
    box_diff = max(float(np.abs(np.asarray(a.box) - np.asarray(b.box)).max())
                   for fa, fb in zip(fits["new"], fits["old"], strict=True) for a, b in zip(fa, fb, strict=True))
    return {"step_ms_8obj": round(statistics.median(times["new"]), 1),
            "step_ms_8obj_old": round(statistics.median(times["old"]), 1), "step_ratio": round(statistics.median(ratios), 3),
            "max_box_diff": box_diff}


def every_heading(perceptual: str) -> FitConfig:
    """Default settings with the heading refined for every size and view (the synthetic study)."""
    return FitConfig(perceptual=perceptual, min_rotation_px=0.0, rotation_max_view_deg=None, rotation_untruncated=False)


def perceptual_study(metrics=("gradpyr", "ssim", "randconv", "l2", "random_vgg"), seeds=(0, 1, 2, 3), cars: int = 5) -> dict:
    """Pose recovery on synthetic frames (stand-in prior, procedural background texture): cars at
    9-30 m, init perturbed like the simulator (depth 0.2 m + 5 %, 0.1 m across, heading 6 deg), the
    target paint differs from the init paint. Median centre / heading error after the default fit
    (heading refined for every size and view here),
    per perceptual metric."""
    import torch

    from blinr.datasets.types import Detection, Frame
    from blinr.fit.render import render_camera, yaw_matrix
    from blinr.frames import rigid_transform
    from blinr.prior.standin import TemplatePrior
    from blinr.scene import Camera

    G = TemplatePrior()
    Wd, Hd = 800, 450
    K = np.array([[640.0, 0, (Wd - 1) / 2], [0, 640.0, (Hd - 1) / 2], [0, 0, 1]])
    R = np.array([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]])
    cam = Camera("SYN", K, rigid_transform(R, -R @ np.array([0, 0, 1.5])), Wd, Hd)
    res = {m: {"ctr": [], "yaw": [], "s": 0.0} for m in metrics}
    before = {"ctr": [], "yaw": []}
    for seed in seeds:
        rng = np.random.default_rng(100 + seed)
        gt = []
        while len(gt) < cars:
            x, y = rng.uniform(9, 30), rng.uniform(-8, 8)
            if abs(y) < 0.35 * x and all(np.hypot(x - g[0], y - g[1]) > 5.5 for g in gt):
                gt.append([x, y, 0.75, rng.uniform(4.2, 4.8), 1.85, 1.5, rng.uniform(-np.pi, np.pi)])
        gt = np.array(gt)
        ws = torch.zeros(cars, G.config["ws_dim"])
        wt = torch.zeros(cars, G.config["wt_dim"])
        wt[:, :3] = torch.tensor(rng.normal(0, 1.5, (cars, 3)), dtype=torch.float32)
        m = G.generate(ws, wt)
        rgb, inst = render_camera(
            m, yaw_matrix(torch.tensor(gt[:, 6], dtype=torch.float32)), torch.tensor(gt[:, :3], dtype=torch.float32),
            torch.tensor(gt[:, 3:6].max(1) / 0.9, dtype=torch.float32), cam, list(range(cars)),
        )
        tex = np.kron(0.3 + 0.4 * rng.random((Hd // 10 + 1, Wd // 10 + 1, 3)), np.ones((10, 10, 1)))[:Hd, :Wd]
        photo = np.where(inst[..., None] >= 0, rgb, tex).astype(np.float32)
        init = gt.copy()
        rr = np.linalg.norm(gt[:, :2], axis=1)
        ray = gt[:, :2] / rr[:, None]
        init[:, :2] += ray * ((0.2 + 0.05 * rr) * rng.normal(size=cars))[:, None] + 0.1 * rng.normal(size=(cars, 2))
        init[:, 6] += np.radians(6.0) * rng.normal(size=cars)
        dets = [Detection(box=b, score=0.9, label="car") for b in init]
        frame = Frame(index=seed, timestamp=0.0, token="syn", cameras=[cam])
        seen = [k for k in range(cars) if (inst == k).sum() > 100]
        before["ctr"] += [float(np.linalg.norm(init[k, :2] - gt[k, :2])) for k in seen]
        before["yaw"] += [math.degrees(abs(wrap_angle(init[k, 6] - gt[k, 6]))) for k in seen]
        for name in metrics:
            t0 = time.perf_counter()
            out = fit_frame(frame, dets, {"SYN": photo}, every_heading(name), prior=G)
            res[name]["s"] += time.perf_counter() - t0
            res[name]["ctr"] += [float(np.linalg.norm(out[k].box[:2] - gt[k, :2])) for k in seen]
            res[name]["yaw"] += [math.degrees(abs(wrap_angle(out[k].box[6] - gt[k, 6]))) for k in seen]
    table = {"before": {"centre_m": _med(before["ctr"]), "yaw_deg": _med(before["yaw"]), "n": len(before["ctr"])}}
    for name, r in res.items():
        table[name] = {"centre_m": _med(r["ctr"]), "yaw_deg": _med(r["yaw"]), "fit_s": round(r["s"] / len(seeds), 2)}
    return table


def scale_scan(seq, dets, matches, frame_ids, cfg: FitConfig, prior, grid=None, max_range: float = 50.0) -> dict:
    """The loss landscape in the scale alone: per frame, the preset's texture-only steps are run, then every
    car's data loss (``cfg.perceptual`` over ``cfg.background``, the pose steps' levels) is evaluated with all
    log-scales set to each value of ``grid`` (depth and pose at the detection). Reports the per-car argmin
    (parabolic refinement) against the ideal change a* (as in :func:`scale_signal`), the share of cars whose
    argmin is at a grid edge (a monotone bias), and the same after removing the best constant "balloon"
    slope (loss / loss(0) - lam x log-scale, lam chosen so the median argmin equals the median a*)."""
    import torch

    from blinr.fit.fitter import FitProblem, prepare_fit
    from blinr.fit.render import render_views
    from blinr.fit.schedule import make_schedule

    grid = np.arange(-0.15, 0.1501, 0.025) if grid is None else np.asarray(grid)
    sched = make_schedule(cfg.preset, repeat=cfg.repeat, steps=cfg.steps, lr=cfg.lr)
    tex_steps = [st for st in sched.steps if st.groups == frozenset({"texture"})]
    pose_step = next((st for st in sched.steps if "scale" in st.groups), sched.steps[-1])
    curves, target = [], []
    for fi in frame_ids:
        frame, fd = seq.frames[fi], dets[fi]
        idx = [i for i, d in enumerate(fd) if d.label in cfg.labels]
        if not idx:
            continue
        problem = prepare_fit(frame, [fd[i] for i in idx], config=cfg, prior=prior)  # the fitter's own setup
        if not isinstance(problem, FitProblem):
            continue
        objs, vs, oov, n, metric = problem.objs, problem.vs, problem.obj_of_view, problem.n, problem.metric
        keep = [problem.todo[k] for k in problem.keep]  # positions in idx of the fitted objects
        boxes = [np.asarray(fd[i].box, float) for i in idx]
        opt = torch.optim.Adam([objs.params["texture"]], lr=sched.lr["texture"])
        for st in tex_steps:
            objs.params["texture"].requires_grad_(True)
            loss, _, _, _ = problem.losses(st)
            opt.zero_grad()
            loss.sum().backward()
            opt.step()
        objs.params["texture"].requires_grad_(False)
        L = np.zeros((len(grid), n))
        own = None
        with torch.no_grad():
            mesh = problem.G.generate(objs.params["shape"], objs.params["texture"])
            bg = {"plate": vs.plate, "photo": vs.photo}.get(cfg.background)
            nv = torch.bincount(oov, minlength=n).clamp_min(1).float()
            for gi, c in enumerate(grid):
                objs.params["scale"][:] = float(c)
                R, t, s = objs.pose()
                out = render_views(mesh, R, t, s, vs, background=bg, shading=cfg.shading, cull_backfaces=cfg.cull_backfaces)
                if own is None or abs(c) < 1e-9:
                    own = torch.zeros(n).index_add(0, oov, out.own.flatten(1).sum(1).float())
                pv = metric(out.rgb, vs.photo, layers=pose_step.layers, valid=vs.valid)
                L[gi] = (torch.zeros(n).index_add(0, oov, pv) / nv).numpy()
        ego = frame.T_ego_to_world[:2, 3]
        for j, k in enumerate(keep):
            gt = matches[fi][idx[k]]
            if gt is None or gt.num_pts == 0 or own[j] < cfg.min_visible_px:
                continue
            rng = float(np.linalg.norm(gt.box[:2] - ego))
            if rng > max_range:
                continue
            det = boxes[k]
            curves.append(L[:, j])
            target.append(math.log(gt.box[3] / det[3] * float(np.linalg.norm(det[:2] - ego)) / rng))

    def argmin(c):
        i = min(max(int(np.argmin(c)), 1), len(grid) - 2)
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        off = 0.5 * (c[i - 1] - c[i + 1]) / den if den > 0 else 0.0
        return grid[i] + float(np.clip(off, -1, 1)) * (grid[1] - grid[0])

    C, t = np.array(curves), np.array(target)
    if len(t) < 3:
        return {"n": len(t)}

    def stats(curves):
        am = np.array([argmin(c) for c in curves])
        m = np.abs(t - np.median(t)) > 0.05
        d = am - np.median(am)
        return {
            "corr": round(float(np.corrcoef(am, t)[0, 1]), 3) if am.std() > 0 else None,
            "sign_agree_centred": round(float((np.sign(d[m]) == np.sign((t - np.median(t))[m])).mean()), 3),
            "at_edge": round(float(np.isin(curves.argmin(1), (0, len(grid) - 1)).mean()), 3),
            "median_argmin": round(float(np.median(am)), 3),
        }

    rel = C / C[:, [int(np.argmin(np.abs(grid)))]]
    best = None
    for lam in np.linspace(-2, 2, 401):
        d = abs(float(np.median([argmin(c) for c in rel - lam * grid[None]]) - np.median(t)))
        if best is None or d < best[0] - 1e-12:
            best = (d, lam)
    lam = best[1]
    return {"n": len(t), "median_target": round(float(np.median(t)), 3), "raw": stats(C),
            "balloon": {"lam": round(float(lam), 2), **stats(rel - lam * grid[None])}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 CAM_FRONT frames (< 1 min)")
    ap.add_argument("--cameras", default="CAM_FRONT", help="CAM_FRONT, a comma list, or all")
    ap.add_argument("--frames", default=None, help="start:stop:step of keyframes (default: all; --quick: 16:33:8)")
    ap.add_argument("--prior", default="auto", choices=("auto", "shipped", "standin"))
    ap.add_argument("--preset", default=None)
    ap.add_argument("--repeat", type=int, default=None)
    ap.add_argument("--perceptual", default=None)
    ap.add_argument("--set", nargs="*", help="other FitConfig fields as key=value (JSON values)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", default=None, help="write per-detection rows as JSON here")
    ap.add_argument("--perceptual-study", action="store_true", help="only the synthetic pose-recovery comparison of the metrics")
    ap.add_argument("--scale-scan", action="store_true", help="only the loss landscape in the scale (see scale_scan)")
    ap.add_argument("--ab", metavar="TREE", default=None,
                    help="only the 8-car step, paired against the whole fit (blinr, diffrender) of TREE")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = ap.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    if args.perceptual_study:
        table = perceptual_study()
        for k, v in table.items():
            print(f"# {k:10s} {v}")
        print(json.dumps(table))
        return 0
    if not DATA.is_dir():
        print(json.dumps({"error": f"nuScenes scene-0916 not found at {DATA}"}))
        return 1
    kw = parse_settings(args.set, "--set")
    for k in ("preset", "repeat", "perceptual"):
        if getattr(args, k) is not None:
            kw[k] = getattr(args, k)
    cfg = FitConfig(**kw)
    prior, prior_kind = load_prior(args.prior)
    t0 = time.perf_counter()
    seq, dets, matches = prepare(args.cameras, seed=args.seed)
    t_prep = time.perf_counter() - t0
    if args.frames:
        a, b, c = (int(x) if x else None for x in (args.frames.split(":") + ["", ""])[:3])
        frame_ids = list(range(len(seq.frames)))[slice(a, b, c)]
    else:
        frame_ids = list(range(16, 33, 8)) if args.quick else list(range(len(seq.frames)))
    if args.scale_scan:
        print(json.dumps(scale_scan(seq, dets, matches, frame_ids, cfg, prior)))
        return 0
    if args.ab:
        load = round(os.getloadavg()[0], 2)
        out = ab_step_8obj(args.ab, seq, dets, cfg, prior, reps=3 if args.quick else 5, rounds=6 if args.quick else 10,
                           prior_kind=prior_kind)
        print(json.dumps({**out, "load_avg_1m": load, "load_avg_1m_end": round(os.getloadavg()[0], 2), "old_tree": args.ab}))
        return 0
    step_ms = step_time_8obj(seq, dets, cfg, prior, reps=2 if args.quick else 4)
    rows, frame_times = evaluate(seq, dets, matches, frame_ids, cfg, prior)
    s = summarise(rows)
    # frame_s: the default schedule on one CAM_FRONT frame (the first evaluated frame with CAM_FRONT detections)
    frame_s = None
    if args.cameras == "CAM_FRONT" and frame_times:
        frame_s = round(statistics.median(frame_times), 3)
    else:
        for fi in frame_ids:
            front = [d for d in dets[fi] if d.camera == "CAM_FRONT"]
            if front:
                fr = dataclasses.replace(seq.frames[fi], cameras=[c for c in seq.frames[fi].cameras if c.name == "CAM_FRONT"])
                t1 = time.perf_counter()
                fit_frame(fr, front, config=cfg, prior=prior)
                frame_s = round(time.perf_counter() - t1, 3)
                break
    print(f"# prepared {len(seq.frames)} frames in {t_prep:.1f} s; fitted {len(frame_ids)} frames ({args.cameras})")
    print(f"# prior {prior_kind}")
    print("# bin      n   centre before -> after (m)   yaw before -> after (deg)")
    for k, b in s["bins"].items():
        print(f"# {k:7s} {b['n']:4d}   {b['centre_before']} -> {b['centre_after']}   {b['yaw_before']} -> {b['yaw_after']}")
    if args.rows:
        Path(args.rows).write_text(json.dumps(rows, indent=1))
    out = {
        "step_ms_8obj": None if step_ms is None else round(step_ms, 1),
        "frame_s": frame_s,
        **{k: s[k] for k in ("centre_err_before_m", "centre_err_after_m", "yaw_err_before_deg", "yaw_err_after_deg")},
        **{k: s[k] for k in ("good_init_before_m", "good_init_after_m", "good_init_n")},
        "n": s["n"], "n_unfitted": s["n_unfitted"], "bins": s["bins"], "scale_signal": s["scale_signal"],
        "apparent_size_ceiling_m": s["apparent_size_ceiling_m"],
        "cameras": args.cameras, "frames": len(frame_ids), "prior": prior_kind,
        "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k in CONFIG_KEYS},
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
