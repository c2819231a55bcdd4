"""Helpers shared by the Blender jobs (bpy-free at import time)."""

from __future__ import annotations

import sys


class BlenderInputError(ValueError):
    """Bad input for a Blender job (missing run-folder files, a mesh without UVs, a camera with
    zero focal length ...): the message says what and where; callers report it and go on."""


def script_args(argv: list[str] | None = None) -> list[str]:
    """The job's own arguments: after ``--`` when present (``blender -b --python S -- ARGS``),
    else everything after the program name (``python -m blinr.blender.JOB ARGS``)."""
    argv = list(sys.argv if argv is None else argv)
    if "--" in argv:
        return argv[argv.index("--") + 1 :]
    return argv[1:]


def have_bpy(script: str) -> bool:
    """Whether the bpy module imports; if not, say on stderr how to get it or to run ``script`` in Blender."""
    try:
        import bpy  # noqa: F401
    except ImportError:
        print(f"blinr: error: bpy is not installed (pip install -e '.[blender]'), or run `blender -b --python {script}`",
              file=sys.stderr)
        return False
    return True


def reset_blender() -> None:
    """Empty the bpy session (``read_factory_settings(use_empty=True)``)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)


def run_job(main, argv: list[str] | None = None) -> int:
    """Run a job's ``main(args)`` and turn bad input into one line on stderr and exit code 2,
    so a Blender session that ran the script keeps going."""
    try:
        return int(main(script_args(argv)) or 0)
    except BlenderInputError as exc:
        print(f"blinr: error: {exc}", file=sys.stderr)
        return 2
