"""``blinr synth``: render a synthetic benchmark sequence of procedural cars with Cycles
(:mod:`blinr.blender.synth`; needs the bpy module from the ``blender`` extra)."""

from __future__ import annotations

import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("synth", help="render a synthetic sequence of procedural cars (Cycles)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, required=True, help="sequence seed (car seeds 1_000_000 + 1000 * seed + k)")
    p.add_argument("--frames", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--dt", type=float, default=0.25)
    p.add_argument("--layout", choices=("road", "parking"), default=None)
    p.add_argument("--depth", action="store_true")
    p.add_argument("--max-cars", type=int, default=14)
    p.add_argument("--no-visibility", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    try:
        import bpy  # noqa: F401
    except ImportError:
        print("blinr: error: bpy is not installed (pip install -e '.[blender]'), or run "
              "`blender -b --python blinr/blender/synth.py -- --seed N --frames F --out DIR`", file=sys.stderr)
        return 2
    from blinr.blender import synth
    from blinr.blender.util import run_job

    argv = ["--seed", str(args.seed), "--frames", str(args.frames), "--out", str(args.out), "--width", str(args.width),
            "--height", str(args.height), "--samples", str(args.samples), "--dt", str(args.dt), "--max-cars", str(args.max_cars)]
    argv += ["--layout", args.layout] if args.layout else []
    argv += ["--depth"] if args.depth else []
    argv += ["--no-visibility"] if args.no_visibility else []
    argv += ["--overwrite"] if args.overwrite else []
    return run_job(synth.main, ["synth", *argv])
