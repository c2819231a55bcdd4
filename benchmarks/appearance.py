"""Appearance benchmark on nuScenes scene-0916: does the fit reproduce each car's look, and do its
latents tell cars apart?

Every car detection of the chosen keyframes is fitted with the defaults a user gets (all six cameras,
``blinr.fit.fit_frame``), for two detection sets: CenterPoint (LiDAR, the ``lidar`` preset's fitted
share: score >= 0.4) and the monocular simulator (``blinr detections simulate``, seed 0). Each fit is
tied to the ground-truth car nearest its initial box (bird's-eye centre, <= 2.5 m).

- Colour: mean RGB of the fitted render (as the fit renders it: image formation included) against the
  mean RGB of the photo, both inside the fit's own instance mask in its primary view.
  ``colour_slope``: per-channel least-squares slope of render on photo, averaged over channels
  (1 = the render follows the photo). ``colour_err_median``: median over fits of the mean absolute
  channel error. ``colour_err_const``: the same for one average colour painted on every car.
- Re-identification: pairs of fits in keyframes k and k+1 with known GT; same car, or different cars
  whose GT centres are within 10 m (the pairs association must resolve). AUC of same vs different:
  ``reid_auc_latent`` ([w_S, w_T] cosine after subtracting the mean of all fits, as the tracker
  compares them), ``reid_auc_texture`` (w_T alone), ``reid_auc_hist`` (4x4x4 RGB histogram of the photo
  under the fitted mask, Bhattacharyya coefficient), ``reid_auc_track`` (each car's EMA latent up to
  keyframe k, weight 2 / (T + 1) as the ``paper`` tracker, against the fit at k + 1),
  ``reid_auc_photo_colour`` (minus the CIELAB distance of the photo's mean colours under the fitted
  masks: what the one colour a fit reproduces could carry at best).
- Render fidelity, inside each fit's own mask in its primary view (the render put over the photo, so that the
  outline compares car against background in both): ``psnr_masked`` (mean over fits, dB) and ``gradpyr_masked``
  (mean of the offline perceptual distance, :class:`blinr.fit.perceptual.GradientPyramid`), and
  ``reid_auc_hist_render`` (the histogram AUC of the fitted *render* under the same mask).
- ``lights`` (with ``--set light='"sun_sky"'``): the fitted sun, sky and gains of every frame.
- ``fit_ms_per_object``: fitting wall time per fitted object.
- ``latent_calibration``: the latent distance (1 - centred cosine) binned, with the share of same-car
  pairs per bin; ``track_logistic``: (a, b) of p(same car) = sigmoid(a + b cos) fitted by maximum
  likelihood on the track (EMA) pairs, and ``track_logistic_pooled`` over all sets of the run (what
  ``AffinityWeights.latent_logistic`` of :mod:`blinr.track.affinity` takes).
- ``colour_bias_rgb``: mean signed render - photo colour per channel.

Prints a table per set and, as its last stdout line, one JSON object (keys above, per set, prefixed
``centerpoint_`` / ``simulated_``, plus the unprefixed CenterPoint values).

    python benchmarks/appearance.py [--quick] [--sets centerpoint,simulated] [--frames 0:41:1]
        [--set key=value ...] [--beside key=value ...] [--grid docs/appearance_grid.png] [--sequence SYNTH_DIR ...]

``--beside`` fits every set a second time in the same run with those overrides on top of ``--set`` (keys
``beside_SET_...``; a second ``--beside``: ``beside2_SET_...``), e.g. ``--set light='"sun_sky"' --beside light='"none"'``.

``--sequence`` runs the same measurements on blinr sequence folders with ground truth and detections
(``blinr synth --detections``) instead of scene-0916, each folder a set named after it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from blinr.commands.track import parse_settings  # noqa: E402
from blinr.fit import FitConfig, fit_frame  # noqa: E402
from blinr.fit.appearance import srgb_to_lab  # noqa: E402

SHARED = Path(os.environ.get("BLINR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
DATA = SHARED / "nuscenes" / "scene-0916"
QUICK_FRAMES = (0, 1, 20, 21, 38, 39)  # three keyframe pairs spread over the scene
TIE_M = 2.5
NEAR_M = 10.0


def detection_sets(seq, names: list[str]) -> dict[str, list]:
    from blinr.detections.io import read_detection_results
    from blinr.detections.simulate import simulate_detections
    from blinr.track.affinity import best_camera

    out = {}
    for name in names:
        if name == "centerpoint":
            dets, _ = read_detection_results(DATA / "detections" / "centerpoint_val.json", seq)
            dets = [[d for d in fd if d.label == "car" and d.score >= 0.4] for fd in dets]
        elif name == "simulated":
            dets = [[d for d in fd if d.label == "car"] for fd in simulate_detections(seq, seed=0)]
        else:
            raise SystemExit(f"unknown detection set {name!r} (centerpoint, simulated)")
        out[name] = [
            [d for d in fd if best_camera(d.box[:3], f.cameras)[1] >= 0] for f, fd in zip(seq.frames, dets, strict=True)
        ]
    return out


def tie_to_gt(frame, box: np.ndarray):
    cars = [a for a in frame.annotations if a.label == "car"]
    if not cars:
        return None
    d = [float(np.hypot(*(a.box[:2] - box[:2]))) for a in cars]
    k = int(np.argmin(d))
    return cars[k] if d[k] <= TIE_M else None


def colour_hist(photo: np.ndarray, mask: np.ndarray, bins: int = 4) -> np.ndarray:
    px = photo[mask]
    if len(px) == 0:
        return np.full(bins**3, 1.0 / bins**3)
    idx = np.clip((px * bins).astype(int), 0, bins - 1)
    h = np.bincount(idx[:, 0] * bins * bins + idx[:, 1] * bins + idx[:, 2], minlength=bins**3).astype(float)
    return h / h.sum()


def render_fidelity(photo: np.ndarray, render: np.ndarray, mask: np.ndarray, metric) -> tuple[float, float]:
    """(PSNR in dB, gradpyr distance) of a fit's render against the photo inside its own mask: the render put over
    the photo (so that the outline compares car against background in both), scored on the mask's pixels only."""
    mse = float(((render[mask] - photo[mask]) ** 2).mean())
    comp = np.where(mask[..., None], render, photo)
    x, y = (torch.as_tensor(a, dtype=torch.float32).permute(2, 0, 1)[None] for a in (comp, photo))
    with torch.no_grad():
        d = float(metric(x, y, valid=torch.as_tensor(mask, dtype=torch.float32)[None, None])[0])
    return 10.0 * math.log10(1.0 / max(mse, 1e-10)), d


def run_fits(seq, dets, frames, cfg: FitConfig, prior) -> tuple[list[dict], float, int, list[dict]]:
    """Rows of the fits with at least 16 own mask pixels, the fitting seconds, the number of fitted objects and
    the fitted light of every frame (``FitConfig.light``)."""
    from blinr.fit.perceptual import make_perceptual

    rows, seconds, fitted, lights = [], 0.0, 0, []
    metric = make_perceptual("gradpyr")
    for fi in frames:
        frame, fd = seq.frames[fi], dets[fi]
        if not fd:
            continue
        t0 = time.perf_counter()
        res = fit_frame(frame, fd, config=cfg, prior=prior)
        seconds += time.perf_counter() - t0
        fitted += sum(r.fitted for r in res)
        if res.light is not None:
            lights.append(dict(frame=fi, **res.light))
        for r in res:
            if not r.fitted or r.patch_mask is None or r.patch_mask.sum() < 16:
                continue
            gt = tie_to_gt(frame, r.box_init)
            m = r.patch_mask.astype(bool)
            psnr, perc = render_fidelity(r.patch_photo, r.patch_render, m, metric)
            rows.append(
                dict(
                    frame=fi, gt=None if gt is None else gt.instance_id, gt_xy=None if gt is None else gt.box[:2].copy(),
                    render=r.patch_render[m].mean(0), photo=r.patch_photo[m].mean(0), w_s=r.w_shape, w_t=r.w_texture,
                    hist=colour_hist(r.patch_photo, m), hist_render=colour_hist(r.patch_render, m), psnr=psnr,
                    gradpyr=perc, patch=(r.patch_photo, r.patch_render, m),
                )
            )
    return rows, seconds, fitted, lights


def auc(pos: list[float], neg: list[float]) -> float | None:
    """Mann-Whitney AUC of scores (same car should score higher)."""
    if not pos or not neg:
        return None
    from scipy.stats import rankdata

    r = rankdata(np.concatenate([pos, neg]))
    return float((r[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 else 0.0


def pair_scores(rows: list[dict]) -> dict:
    """Same / different-car scores of every pair of fits in keyframes k, k + 1."""
    tied = [r for r in rows if r["gt"] is not None]
    if not tied:
        return {}
    emb = np.stack([np.concatenate([r["w_s"], r["w_t"]]) for r in tied])
    tex = np.stack([r["w_t"] for r in tied])
    emb_c, tex_c = emb - emb.mean(0), tex - tex.mean(0)
    photo_lab = srgb_to_lab(torch.as_tensor(np.stack([r["photo"] for r in tied]), dtype=torch.float64)).numpy()
    by_frame: dict[int, list[int]] = {}
    for i, r in enumerate(tied):
        by_frame.setdefault(r["frame"], []).append(i)
    # the track's EMA latent: per car, over its fits in frame order (weight 2 / (T + 1))
    ema: dict[str, np.ndarray] = {}
    count: dict[str, int] = {}
    ema_at: dict[tuple[str, int], np.ndarray] = {}
    for f in sorted(by_frame):
        for i in by_frame[f]:
            g = tied[i]["gt"]
            count[g] = count.get(g, 0) + 1
            beta = 2.0 / (count[g] + 1.0)
            ema[g] = emb_c[i].copy() if g not in ema else (1 - beta) * ema[g] + beta * emb_c[i]
            ema_at[(g, f)] = ema[g].copy()
    out = {k: ([], []) for k in ("latent", "texture", "hist", "hist_render", "track", "photo_colour")}
    dist = ([], [])
    for f in sorted(by_frame):
        if f + 1 not in by_frame:
            continue
        for i in by_frame[f]:
            for j in by_frame[f + 1]:
                a, b = tied[i], tied[j]
                same = a["gt"] == b["gt"]
                if not same and np.hypot(*(a["gt_xy"] - b["gt_xy"])) > NEAR_M:
                    continue
                k = 0 if same else 1
                c = _cos(emb_c[i], emb_c[j])
                out["latent"][k].append(c)
                dist[k].append(1.0 - c)
                out["texture"][k].append(_cos(tex_c[i], tex_c[j]))
                out["hist"][k].append(float(np.sqrt(a["hist"] * b["hist"]).sum()))
                out["hist_render"][k].append(float(np.sqrt(a["hist_render"] * b["hist_render"]).sum()))
                out["track"][k].append(_cos(ema_at[(a["gt"], f)], emb_c[j]))
                out["photo_colour"][k].append(-float(np.linalg.norm(photo_lab[i] - photo_lab[j])))
    res = {f"reid_auc_{k}": auc(*v) for k, v in out.items()}
    res["pairs_same"], res["pairs_different"] = len(out["latent"][0]), len(out["latent"][1])
    res["latent_calibration"] = calibration(*dist)
    res["track_logistic"] = logistic_fit(*out["track"])
    res["_track_scores"] = out["track"]
    return res


def logistic_fit(same: list[float], diff: list[float]) -> list[float] | None:
    """(a, b) of p(same car | c) = sigmoid(a + b c), maximum likelihood over the pairs (c: centred cosine)."""
    if len(same) < 3 or len(diff) < 3:
        return None
    from scipy.optimize import minimize

    c = np.concatenate([same, diff])
    y = np.concatenate([np.ones(len(same)), np.zeros(len(diff))])

    def nll(p):
        z = p[0] + p[1] * c
        return float(np.sum(np.logaddexp(0.0, z) - y * z))

    r = minimize(nll, np.zeros(2), method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000})
    return [round(float(r.x[0]), 4), round(float(r.x[1]), 4)]


def calibration(same: list[float], diff: list[float], edges=(0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 2.01)) -> list[dict]:
    """Share of same-car pairs per bin of latent distance (1 - centred cosine)."""
    out = []
    s, d = np.asarray(same), np.asarray(diff)
    for lo, hi in zip(edges, edges[1:], strict=False):
        ns = int(((s >= lo) & (s < hi)).sum())
        nd = int(((d >= lo) & (d < hi)).sum())
        out.append(dict(lo=lo, hi=hi, same=ns, different=nd, p_same=round(ns / (ns + nd), 3) if ns + nd else None))
    return out


def colour_scores(rows: list[dict]) -> dict:
    if len(rows) < 2:
        return {}
    R = np.stack([r["render"] for r in rows])
    P = np.stack([r["photo"] for r in rows])
    slopes = []
    for c in range(3):
        x = P[:, c] - P[:, c].mean()
        slopes.append(float((x * (R[:, c] - R[:, c].mean())).sum() / max((x * x).sum(), 1e-12)))
    err = np.abs(R - P).mean(1)
    const = np.abs(P.mean(0) - P).mean(1)
    return dict(
        colour_slope=round(float(np.mean(slopes)), 4), colour_slope_rgb=[round(s, 4) for s in slopes],
        colour_bias_rgb=[round(float(b), 4) for b in (R - P).mean(0)],
        colour_err_median=round(float(np.median(err)), 4), colour_err_const=round(float(np.median(const)), 4),
        psnr_masked=round(float(np.mean([r["psnr"] for r in rows])), 3),
        gradpyr_masked=round(float(np.mean([r["gradpyr"] for r in rows])), 4),
    )


def save_grid(rows: list[dict], path: Path, n: int = 24, seed: int = 0) -> None:
    """photo | fitted render | overlay, for ``n`` random fits (same seed: the same fits before and after)."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(rows), size=min(n, len(rows)), replace=False).tolist())
    tiles = []
    for i in pick:
        photo, render, m = rows[i]["patch"]
        over = photo.copy()
        over[m] = 0.35 * photo[m] + 0.65 * render[m]
        tiles.append(np.concatenate([photo, np.where(m[..., None], render, 1.0), over], 1))
    cols = 4
    h, w = tiles[0].shape[:2]
    pad = 4
    sheet = np.ones(((h + pad) * math.ceil(len(tiles) / cols), (w + pad) * cols, 3))
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * (h + pad) : r * (h + pad) + h, c * (w + pad) : c * (w + pad) + w] = t
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((np.clip(sheet, 0, 1) * 255 + 0.5).astype(np.uint8)).save(path)


def sun_errors(lights: list[dict], sun_truth) -> list[float]:
    """Angle (degrees) between each frame's fitted sun and the true direction towards the sun (3,)."""
    from blinr.fit.light import sun_direction

    t = torch.as_tensor(sun_truth, dtype=torch.float32)
    t = t / t.norm()
    return [round(math.degrees(math.acos(float((sun_direction(li["sun_elevation_deg"], li["sun_azimuth_deg"]) * t).sum()
                                                     .clamp(-1, 1)))), 2) for li in lights]


def score_set(name: str, seq, dets, frames: list[int], cfg: FitConfig, prior, grid: str | None,
              sun_truth=None) -> tuple[dict, tuple]:
    """Fit the frames of one detection set and score them (printed as a table); the scores and the track pairs.
    ``sun_truth``: the direction towards the sun the set was rendered with (``blinr synth``), if known."""
    rows, seconds, fitted, lights = run_fits(seq, dets, frames, cfg, prior)
    s = {**colour_scores(rows), **pair_scores(rows)}
    s["fits"] = len(rows)
    s["fits_tied"] = sum(r["gt"] is not None for r in rows)
    s["fit_ms_per_object"] = round(1e3 * seconds / max(fitted, 1), 1)
    if lights:
        s["lights"] = lights
        if sun_truth is not None:
            err = sun_errors(lights, sun_truth)
            s["sun_error_deg"], s["sun_error_deg_median"] = err, float(np.median(err))
    scores = s.pop("_track_scores", ([], []))
    print(f"# {name}: " + ", ".join(f"{k} {v}" for k, v in s.items() if k not in ("latent_calibration", "lights")))
    for b in s.get("latent_calibration", []):
        lo, hi = b["lo"], b["hi"]
        print(f"#   latent distance {lo:.2f}-{hi:.2f}: same {b['same']}, different {b['different']}, p {b['p_same']}")
    for li in lights:
        print(f"#   frame {li['frame']}: sun elevation {li['sun_elevation_deg']}, azimuth {li['sun_azimuth_deg']}, "
              f"sun {li['sun_rgb']}, sky {li['sky_rgb']}, ground {li['ground_rgb']}, gains {li['gain']}")
    if grid and rows:
        save_grid(rows, Path(grid))
    return s, scores


def load_sets(args) -> dict[str, tuple]:
    """name -> (sequence, detections per frame, direction towards the sun or None): the ``--sequence`` folders
    (their ``lighting``), else scene-0916's ``--sets``."""
    if args.sequence:
        from blinr.datasets.sequence import read_sequence

        sets = {}
        for folder in args.sequence:
            seq_k, dets_k = read_sequence(folder)
            if dets_k is None:
                raise SystemExit(f"{folder}: the sequence has no detections (blinr synth --detections)")
            lighting = json.loads((Path(folder) / "sequence.json").read_text()).get("lighting") or {}
            sun = [-x for x in lighting["sun_direction"]] if "sun_direction" in lighting else None  # towards the sun
            sets[Path(folder).name] = (seq_k, [[d for d in fd if d.label == "car"] for fd in dets_k], sun)
        return sets
    if not DATA.is_dir():
        raise SystemExit(f"scene-0916 not found at {DATA} (set BLINR_SHARED_DATA)")
    from blinr.datasets.nuscenes import read_scene

    seq = read_scene(DATA, "scene-0916", cameras="all")
    return {k: (seq, v, None) for k, v in detection_sets(seq, args.sets.split(",")).items()}


def frames_of(args, seq) -> list[int]:
    if args.frames and ":" in args.frames:
        a, b, c = (int(x) if x else None for x in (args.frames.split(":") + ["", ""])[:3])
        return list(range(len(seq.frames)))[slice(a, b, c)]
    if args.frames:
        return [int(x) for x in args.frames.split(",")]
    return list(QUICK_FRAMES) if args.quick and not args.sequence else list(range(len(seq.frames)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"keyframes {QUICK_FRAMES} only (under 3 minutes)")
    ap.add_argument("--sets", default="centerpoint,simulated")
    ap.add_argument("--frames", default=None, help="keyframes: start:stop:step or a comma list (default all; --quick: 3 pairs)")
    ap.add_argument("--set", nargs="*", default=[], help="FitConfig overrides key=value (JSON values)")
    ap.add_argument("--beside", nargs="*", action="append", default=[],
                    help="also fit every set with these overrides on top of --set, in the same run (keys beside_SET_...; "
                         "given again: beside2_SET_..., ...)")
    ap.add_argument("--sequence", nargs="*", default=[], help="blinr sequence folders (GT and detections) instead of scene-0916")
    ap.add_argument("--grid", default=None, help="write a photo | render | overlay grid of 24 random fits of the first set")
    ap.add_argument("--prior", default="shipped",
                    help="prior spec(s), comma-separated (blinr.prior.load_prior_spec): the first one's keys as above, "
                         "every other's prefixed with its spec and '_' (e.g. --prior shipped,materials: materials_...)")
    args = ap.parse_args(argv)
    from blinr.prior import check_prior_spec, load_prior_spec

    base = parse_settings(args.set, "--set")
    variants = [("", FitConfig(**base))]
    result: dict = {"fit_set": base}
    for k, beside in enumerate(args.beside):
        prefix = "beside_" if k == 0 else f"beside{k + 1}_"
        result[f"{prefix}set"] = parse_settings(beside, "--beside")
        variants.append((prefix, FitConfig(**{**base, **result[f"{prefix}set"]})))
    specs = [check_prior_spec(p.strip()) for p in args.prior.split(",") if p.strip()]
    result["priors"] = specs
    sets = load_sets(args)
    for spec_k, spec in enumerate(specs):
        prior = load_prior_spec(spec)
        tag = "" if spec_k == 0 else f"{spec}_"
        _score_variants(result, variants, sets, args, prior, tag)
    print(json.dumps(result, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    return 0


def _score_variants(result: dict, variants, sets, args, prior, tag: str) -> None:
    """Fit and score every set with every variant's config and ``prior``; keys prefixed with ``tag``."""
    for prefix, cfg in variants:
        prefix = tag + prefix
        pooled: tuple[list, list] = ([], [])
        for name, (seq, dets, sun) in sets.items():
            frames = frames_of(args, seq)
            result[f"{name}_frames"] = frames if len(frames) < len(seq.frames) else "all"
            grid = None
            if args.grid and prefix == tag and name == next(iter(sets)):
                grid = args.grid if not tag else str(Path(args.grid).with_name(tag + Path(args.grid).name))
            s, scores = score_set(prefix + name, seq, dets, frames, cfg, prior, grid, sun)
            pooled[0].extend(scores[0])
            pooled[1].extend(scores[1])
            result.update({f"{prefix}{name}_{k}": v for k, v in s.items()})
            if name == "centerpoint" and prefix == tag:
                result.update({tag + k: v for k, v in s.items() if k not in ("latent_calibration", "lights")})
        result[f"{prefix}track_logistic_pooled"] = logistic_fit(*pooled)


if __name__ == "__main__":
    raise SystemExit(main())
