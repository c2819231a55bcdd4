"""``blinr synth``: render a synthetic benchmark sequence of procedural cars with Cycles
(:mod:`blinr.blender.synth`; needs the bpy module from the ``blender`` extra)."""

from __future__ import annotations

import sys


def register(subparsers) -> None:
    from blinr.blender.synth import add_arguments  # bpy-free at import

    p = subparsers.add_parser("synth", help="render a synthetic sequence of procedural cars (Cycles)",
                              description=__doc__.splitlines()[0])
    add_arguments(p)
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

    return run_job(lambda _argv: synth.run_args(args), [])
