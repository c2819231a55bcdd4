"""``blinr demo``: the main job on built-in synthetic data (see :mod:`blinr.demo`)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="track a built-in synthetic sequence with INR and AB3DMOT, score both, write a video")
    p.add_argument("--out", default=None, help="run folder (default: runs/demo-<time>); an existing demo folder is resumed")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic street, its detections and the fitter")
    p.add_argument("--frames", type=int, default=8, help="frames of the synthetic street")
    p.add_argument("--size", default="480x270", help="image size WxH")
    p.add_argument("--methods", default="ab3dmot,inr", help="comma-separated: ab3dmot, inr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from blinr.demo import default_out, format_table, run_demo

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--size: expected WxH, got {args.size!r}") from None
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    out = Path(args.out) if args.out else default_out()
    summary = run_demo(out, seed=args.seed, frames=args.frames, width=width, height=height, methods=methods)
    print(format_table(summary, methods))
    return 0
