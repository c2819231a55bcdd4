"""``blinr blender``: the Blender layer's jobs (bpy imported only when a job runs).

- ``blinr blender build-addon --out DIR``: write the installable add-on zip
- ``blinr blender replay RUN --out DIR``: render a tracking replay (PNGs, MP4, .blend)
"""

from __future__ import annotations

from pathlib import Path


def register(subparsers) -> None:
    from blinr.blender import replay  # bpy-free at import

    p = subparsers.add_parser("blender", help="Blender jobs: add-on zip, replays", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="blender_command", metavar="JOB")
    b = sub.add_parser("build-addon", help="write the installable add-on zip (Blender >= 4.2 extension)")
    b.add_argument("--out", type=Path, required=True, help="folder for <id>-<version>.zip")
    b.add_argument("--overwrite", action="store_true", help="replace an existing zip")
    b.set_defaults(func=_build_addon)
    r = replay.add_arguments(sub.add_parser("replay", help="render a tracking replay of a run folder"))
    r.set_defaults(func=_replay)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _build_addon(args) -> int:
    from blinr.blender.addon_build import build_addon_zip

    path = build_addon_zip(args.out, overwrite=args.overwrite)
    print(path)
    return 0


def _replay(args) -> int:
    from blinr.blender.util import have_bpy, run_job

    if not have_bpy("blinr/blender/replay.py -- RUN --out DIR"):
        return 2
    from blinr.blender import replay

    return run_job(lambda _argv: replay.run_args(args), [])
