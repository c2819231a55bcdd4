"""``blinr report``: a static HTML report of a run folder (see :mod:`blinr.report`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="write a static HTML report of a run folder (timeline, overlays, decisions)")
    p.add_argument("run", type=Path, help="run folder (run.json, frames/)")
    p.add_argument("--out", type=Path, required=True, help="report folder (index.html; opens from disk)")
    p.add_argument("--dataroot", type=Path, default=None,
                   help="nuScenes dataroot, if not where the run found it (ground truth, metrics)")
    p.add_argument("--camera-width", type=int, default=None, help="pixels per camera in the frame mosaics (default: the "
                   "page's 1400 px shared by up to 3 cameras a row; each mosaic links to one at the cameras' own size)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report in --out")
    p.add_argument("--rerun", action="store_true",
                   help="also write the run's rerun recording into the report (run.rrd, linked from index.html; extra viewer)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from blinr.report import build_report

    rep = build_report(args.run, args.out, dataroot=args.dataroot, overwrite=args.overwrite, progress=True,
                       mosaic_width=args.camera_width, rerun=args.rerun)
    print(f"report of {rep.frames} frames, {rep.bytes / 1e6:.1f} MB, built in {rep.seconds:.1f} s -> {rep.path / 'index.html'}")
    return 0
