"""``blinr synth``: render a synthetic benchmark sequence of procedural cars with Cycles
(:mod:`blinr.blender.synth`; needs the bpy module from the ``blender`` extra)."""

from __future__ import annotations


def register(subparsers) -> None:
    from blinr.blender.synth import add_arguments  # bpy-free at import

    p = subparsers.add_parser("synth", help="render a synthetic sequence of procedural cars (Cycles)",
                              description=__doc__.splitlines()[0])
    add_arguments(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    from blinr.blender.util import have_bpy, run_job

    if not have_bpy("blinr/blender/synth.py -- --seed N --frames F --out DIR"):
        return 2
    from blinr.blender import synth

    return run_job(lambda _argv: synth.run_args(args), [])
