"""``blinr ablate``: the fitter ablation (the paper's Table 2) on a nuScenes scene (see :mod:`blinr.ablation`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ablate", help="track a scene with each fitter variant (the paper's Table 2); table, JSON and chart")
    ds = p.add_subparsers(dest="ablate_command", metavar="DATASET")
    n = ds.add_parser("nuscenes", help="a nuScenes scene")
    n.add_argument("--dataroot", type=Path, required=True, help="nuScenes root (holds the version folder)")
    n.add_argument("--version", default="v1.0-mini", help="nuScenes version folder under DATAROOT")
    n.add_argument("--scene", required=True, help="scene name, e.g. scene-0916")
    src = n.add_mutually_exclusive_group(required=True)
    src.add_argument("--detections", type=Path, help="detection-results JSON (the same for every seed; --seeds seed the fitter)")
    src.add_argument("--simulate", action="store_true",
                     help="simulate camera detections per seed (blinr detections simulate --seed K) into OUT/detections/")
    n.add_argument("--variants", default="full,ir,perceptual,rgb,no-schedule,no-embed,no-fit",
                   help="comma-separated: full, ir, perceptual, rgb, no-schedule, no-embed, no-fit")
    n.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    n.add_argument("--cameras", default="all", help="CAM_FRONT,... or all")
    n.add_argument("--frames", default=None, help="START:STOP keyframes (default all)")
    n.add_argument("--preset", default=None, help="tracker preset (default: the INR default)")
    n.add_argument("--out", type=Path, required=True, help="folder: one run folder per variant and seed, ablation.md/json/png")
    n.set_defaults(func=run)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from blinr.ablation import VARIANTS, bar_chart_png, markdown_table, parse_variants, read_metrics, seeds_of, summarize
    from blinr.cli import main
    from blinr.datasets.nuscenes import parse_cameras, read_scene
    from blinr.io import atomic_write_bytes, atomic_write_json, atomic_write_text

    variants, seeds = parse_variants(args.variants), seeds_of(args.seeds)
    cams = parse_cameras(args.cameras)
    # fewer than all six cameras: score against the GT they see (the devkit's full-scene GT surrounds the car)
    in_view = read_scene(args.dataroot, args.scene, args.version, cameras=cams) if len(cams) < 6 else None
    base = ["--dataroot", str(args.dataroot), "--version", args.version, "--scene", args.scene, "--cameras", args.cameras]
    metrics: dict[str, dict[int, dict]] = {v: {} for v in variants}
    for seed in seeds:
        dets = args.detections
        if args.simulate:
            dets = args.out / "detections" / f"sim{seed}.json"
            if not dets.is_file() and main(["detections", "simulate", *base, "--seed", str(seed), "--out", str(dets)]) != 0:
                raise ValueError(f"{dets}: simulating the detections of seed {seed} failed (see above)")
        for variant in tqdm(variants, desc=f"ablation seed {seed}", unit="variant"):
            out = args.out / variant / f"seed{seed}"
            if not (out / "metrics.json").is_file():  # a finished variant is not recomputed
                argv = ["track", "nuscenes", *base, "--detections", str(dets), "--method", "inr", "--seed", str(seed),
                        "--out", str(out), "--eval", *VARIANTS[variant]]
                argv += ["--frames", args.frames] if args.frames else []
                argv += ["--preset", args.preset] if args.preset else []
                if main(argv) != 0:
                    raise ValueError(f"{out}: variant {variant!r}, seed {seed} failed (see above); rerun to resume")
            metrics[variant][seed] = read_metrics(out, in_view)
    summary = summarize(metrics)
    atomic_write_json(args.out / "ablation.json", {"scene": args.scene, "cameras": args.cameras, "frames": args.frames,
                                                   "scored_against": "GT in the cameras' view" if in_view else "full scene",
                                                   "detections": "simulated" if args.simulate else str(args.detections),
                                                   "seeds": list(seeds), "summary": summary,
                                                   "runs": {v: {str(s): m for s, m in ms.items()} for v, ms in metrics.items()}},
                      indent=2)
    table = markdown_table(summary)
    atomic_write_text(args.out / "ablation.md", table)
    atomic_write_bytes(args.out / "ablation.png", bar_chart_png(summary))
    print(table)
    return 0
