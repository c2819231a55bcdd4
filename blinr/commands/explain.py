"""``blinr explain``: why each track at a frame is what it is (see :mod:`blinr.explain`)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("explain", help="explain the tracks of a run folder at a frame (affinity terms, losses, latents)")
    p.add_argument("run", help="run folder (run.json, frames/)")
    p.add_argument("--frame", type=int, required=True, help="frame index")
    p.add_argument("--track", type=int, default=None, help="one track id (default: every track alive at the frame)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    _explain(args)
    return 0


def _explain(args: argparse.Namespace) -> None:
    from blinr.explain import explain_track, load_records

    records = load_records(args.run)
    if args.frame not in records:
        have = f"{min(records)}..{max(records)}" if records else "none"
        raise ValueError(f"{args.run}: no record for frame {args.frame} (frames: {have})")
    ids = [args.track] if args.track is not None else [int(t["track_id"]) for t in records[args.frame]["tracks"]]
    for tid in ids:
        for label, value in explain_track(records, args.frame, tid):
            print(f"{label:<32} {value}")
        print()
