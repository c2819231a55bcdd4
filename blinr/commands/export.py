"""``blinr export``: a run folder in another tool's format.

- ``blinr export rerun RUN [--out RUN.rrd] [--spawn] [--no-meshes] [--photo-textures] [--dataroot D] [--overwrite]``: one
  rerun recording of the run (``blinr.export.rerun``; needs the ``viewer`` extra).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a run folder (rerun recording)", description=__doc__.splitlines()[0])
    ex = p.add_subparsers(dest="export_command", metavar="FORMAT")
    r = ex.add_parser(
        "rerun",
        help="one rerun recording (.rrd) of a run: cameras, photos, boxes, meshes, per-track time series",
        description="Write a rerun recording of a run folder with a default layout (docs/viewer.md).",
    )
    r.add_argument("run", type=Path, help="run folder (run.json, frames/)")
    r.add_argument("--out", type=Path, default=None, help="recording file (default: RUN.rrd beside the run folder)")
    r.add_argument("--spawn", action="store_true", help="open the recording in the rerun viewer when written")
    r.add_argument("--no-meshes", dest="meshes", action="store_false",
                   help="boxes only: skip the fitted meshes (no prior is loaded)")
    r.add_argument("--dataroot", type=Path, default=None,
                   help="nuScenes dataroot, if not where the run found it (ground truth, ego poses)")
    r.add_argument("--photo-textures", action="store_true", help="textured meshes, each joint-fitted track in the "
                   "texture of its photos (docs/replay.md, Photo textures; about 3 s a car to generate, plus the bake)")
    r.add_argument("--overwrite", action="store_true", help="replace an existing recording at --out")
    r.set_defaults(func=_rerun)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _rerun(args: argparse.Namespace) -> int:
    import subprocess
    import sys

    from blinr.export.rerun import export_rerun

    out = args.out or args.run.with_name(args.run.name + ".rrd")
    res = export_rerun(args.run, out, dataroot=args.dataroot, meshes=args.meshes, overwrite=args.overwrite,
                       photo_textures=args.photo_textures)
    for p in res.problems:
        print(f"note: {p}", file=sys.stderr)
    print(f"rerun recording of {res.frames} frames ({res.meshes} meshes), {res.bytes / 1e6:.1f} MB, "
          f"written in {res.seconds:.1f} s -> {res.path}")
    if args.spawn:
        subprocess.Popen([sys.executable, "-m", "rerun", str(res.path)])
    return 0
