"""``blinr eval``: score tracking results with the benchmark's own code.

- ``blinr eval nuscenes --dataroot DIR --version v1.0-mini --results FILE [--json] [--class car]``:
  nuscenes-devkit ``TrackingEvaluation`` (``blinr.metrics.nuscenes``); with ``--json`` the last
  stdout line is a JSON object with ``amota, amotp, mota, recall, ids, fp, fn`` and ``samples_scored`` /
  ``samples_in_scenes`` (a partial run is scored on its samples; ``--all-samples``: every sample, missing ones empty).
- ``blinr eval kitti --root DIR --seq 0001 --results FILE [--json] [--protocol 2d|bev]``: ``2d``
  (default) is KITTI's own: HOTA, DetA, AssA, LocA, MOTA, MOTP, IDF1, IDSW, FP, FN by TrackEval
  on the 2D image boxes (``blinr.metrics.kitti2d``; printed as TrackEval prints them, JSON as
  fractions); ``bev``: MOTA, MOTP, IDF1, IDS, FP, FN through motmetrics (``blinr.metrics.clear``),
  2 m bird's-eye centre matching.
"""

from __future__ import annotations

import json
from pathlib import Path

KEYS = ("amota", "amotp", "mota", "recall", "ids", "fp", "fn")


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate tracking results (nuScenes devkit)", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="eval_command", metavar="DATASET")
    n = sub.add_parser("nuscenes", help="nuScenes tracking metrics (AMOTA, AMOTP, MOTA, recall, IDS, FP, FN)")
    n.add_argument("--dataroot", type=Path, required=True, help="nuScenes root (holds the version folder)")
    n.add_argument("--version", default="v1.0-mini", help="nuScenes version folder under DATAROOT")
    n.add_argument("--results", type=Path, required=True, help="tracking results JSON (official submission format)")
    n.add_argument("--class", dest="class_name", default="car", help="tracking class to score (car, pedestrian, truck, ...)")
    n.add_argument("--json", action="store_true", help="print the metrics as one JSON object on the last line")
    n.add_argument("--out", type=Path, default=None, help="also write all metrics to this JSON file")
    n.add_argument("--all-samples", action="store_true", help="score every sample of the scenes, those without an entry "
                   "as empty (the benchmark's rule); without it a partial run (--frames) is scored on its samples")
    n.set_defaults(func=_nuscenes)
    k = sub.add_parser("kitti", help="HOTA, CLEAR MOT, IDF1 of KITTI tracking results (TrackEval, 2D boxes)")
    k.add_argument("--root", type=Path, required=True, help="folder with training/label_02, training/calib")
    k.add_argument("--seq", required=True, help="KITTI tracking sequence, e.g. 0001")
    k.add_argument(
        "--results", type=Path, required=True, help="tracking results in KITTI's format (blinr track kitti writes them)"
    )
    k.add_argument("--class", dest="class_name", default="car", help="class to score (default car)")
    k.add_argument(
        "--protocol",
        choices=("2d", "bev"),
        default="2d",
        help="2d (default): KITTI's benchmark, TrackEval on image boxes, IoU >= 0.5, DontCare removed; "
        "bev: CLEAR MOT with a 2 m bird's-eye centre match (motmetrics)",
    )
    k.add_argument("--json", action="store_true", help="print the metrics as one JSON object on the last line")
    k.set_defaults(func=_kitti)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _nuscenes(args) -> int:
    from blinr.datasets.nuscenes import load_nuscenes
    from blinr.io import atomic_write_json
    from blinr.metrics.nuscenes import evaluate_tracking, load_results

    results = load_results(args.results)
    nusc = load_nuscenes(args.dataroot, args.version)
    m = evaluate_tracking(nusc, results, class_name=args.class_name, source=str(args.results), all_samples=args.all_samples)
    if args.out is not None:
        atomic_write_json(args.out, m, indent=2)
    summary = {k: m.get(k) for k in (*KEYS, "samples_scored", "samples_in_scenes")}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"nuScenes tracking, class {m['class']}, scenes {', '.join(m['scenes'])}, "
              f"{m['samples_scored']} of {m['samples_in_scenes']} samples scored")
        for k in KEYS:
            v = m.get(k)
            print(f"  {k:7s} {v:.4f}" if isinstance(v, float) else f"  {k:7s} {v}")
    return 0


def _kitti(args) -> int:
    from blinr.datasets.kitti import read_kitti_sequence

    seq = read_kitti_sequence(args.root, args.seq)
    return (_kitti_2d if args.protocol == "2d" else _kitti_bev)(args, seq)


def _kitti_2d(args, seq) -> int:
    from blinr.metrics.kitti2d import SUMMARY, evaluate_kitti_2d, trackeval_format

    labels = Path(args.root) / "training" / "label_02" / f"{args.seq}.txt"
    m = evaluate_kitti_2d(labels, args.results, args.seq, len(seq.frames), args.class_name)
    if args.json:
        print(json.dumps(m))
    else:
        print(
            f"KITTI {args.seq}, class {args.class_name} (TrackEval, 2D boxes): "
            + ", ".join(f"{k} {trackeval_format(m[k])}" for k in SUMMARY)
        )
    return 0


def _kitti_bev(args, seq) -> int:
    from blinr.datasets.kitti import read_label_file
    from blinr.metrics.clear import evaluate_clear

    res = read_label_file(args.results)
    bad = [f for f in res if not 0 <= f < len(seq.frames)]
    if bad:
        raise ValueError(f"{args.results}: frame {bad[0]} is not a frame of sequence {args.seq}")
    preds = [[(a.instance_id, a.box) for a in res.get(i, []) if a.label == args.class_name] for i in range(len(seq.frames))]
    m = evaluate_clear(seq, preds, args.class_name)
    if args.json:
        print(json.dumps(m))
    else:
        print(
            f"KITTI {args.seq}, class {args.class_name}: "
            + ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items())
        )
    return 0
