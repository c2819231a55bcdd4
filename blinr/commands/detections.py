"""``blinr detections``: make detection-results files.

- ``blinr detections simulate --dataroot DIR --version v1.0-mini --scene SCENE --seed N --out FILE``:
  monocular-detector-like detections simulated from ground truth (``blinr.detections.simulate``)
- ``blinr detections gt --dataroot DIR --version v1.0-mini --scene SCENE --out FILE``: ground truth
  as detections (``--mode eval``: the boxes the tracking evaluation scores against)
"""

from __future__ import annotations

import json
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "detections", help="make detection-results files (simulated, ground truth)", description=__doc__.splitlines()[0]
    )
    sub = p.add_subparsers(dest="detections_command", metavar="JOB")

    def common(q):
        q.add_argument("--dataroot", type=Path, required=True, help="nuScenes root (holds the version folder)")
        q.add_argument("--version", default="v1.0-mini", help="nuScenes version folder under DATAROOT")
        q.add_argument("--scene", required=True, help="scene name, e.g. scene-0916")
        q.add_argument("--out", type=Path, required=True, help="detection-results JSON to write")
        q.add_argument("--labels", default="car", help="comma-separated classes (default car)")
        q.add_argument("--overwrite", action="store_true", help="replace an existing --out file")

    s = sub.add_parser("simulate", help="simulated monocular detections from ground truth")
    common(s)
    s.add_argument("--seed", type=int, default=0, help="seed of the simulated errors")
    s.add_argument("--cameras", default="all", help="CAM_FRONT,... or all (detections are made in these cameras)")
    s.add_argument("--errors", choices=("iid", "persistent", "lidar"), default="iid",
                   help="iid: mostly independent noise per frame (default); persistent: each car's depth and size errors "
                        "drawn once per car plus a small jitter per frame, as real monocular detectors err; lidar: the "
                        "small errors of LiDAR boxes (track them with --preset lidar)")
    s.add_argument("--velocity-sigma", type=float, default=None, metavar="M_PER_S",
                   help="give each detection its car's true velocity plus this noise (m/s per axis), as detectors that "
                        "estimate velocity do (default: no velocities)")
    s.add_argument("--config", type=Path, default=None, help="JSON object overriding SimulatorConfig fields (after --errors)")
    s.set_defaults(func=_simulate)
    g = sub.add_parser("gt", help="ground truth as detections")
    common(g)
    g.add_argument("--mode", choices=("eval", "raw"), default="eval",
                   help="eval: the boxes the devkit scores (filtered as its evaluation does); raw: every annotation")
    g.add_argument("--score", type=float, default=1.0, help="detection_score of every box")
    g.set_defaults(func=_gt)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _labels(spec: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in spec.split(",") if s.strip())


def _simulate(args) -> int:
    from dataclasses import fields

    from blinr.datasets.nuscenes import read_scene
    from blinr.detections.io import write_detection_results
    from blinr.detections.simulate import SimulatorConfig, simulate_detections, simulator_config
    from blinr.io import check_new_output

    check_new_output(args.out, args.overwrite)
    overrides = {}
    if args.config is not None:
        overrides = json.loads(args.config.read_text())
        known = {f.name for f in fields(SimulatorConfig)}
        bad = set(overrides) - known
        if bad:
            raise ValueError(f"{args.config}: unknown simulator field(s) {sorted(bad)}; fields: {', '.join(sorted(known))}")
        if "vis" in overrides:
            overrides["vis"] = {int(k): float(v) for k, v in overrides["vis"].items()}
        for k in ("labels", "fp_size"):
            if k in overrides:
                overrides[k] = tuple(overrides[k])
    if args.velocity_sigma is not None:
        if not args.velocity_sigma >= 0:
            raise ValueError(f"--velocity-sigma must be >= 0, got {args.velocity_sigma}")
        overrides.setdefault("sigma_velocity", args.velocity_sigma)
    cfg = simulator_config(args.errors, **{"labels": _labels(args.labels), **overrides})
    seq = read_scene(args.dataroot, args.scene, args.version, cameras=args.cameras)
    dets = simulate_detections(seq, seed=args.seed, config=cfg)
    meta = {"use_camera": True, "blinr_simulator": {"seed": args.seed, "scene": seq.name, "errors": args.errors,
                                                "config": cfg.to_dict()}}
    write_detection_results(args.out, seq, dets, meta)
    print(f"{sum(len(d) for d in dets)} simulated detections in {len(dets)} frames -> {args.out}")
    return 0


def _gt(args) -> int:
    from blinr.datasets.nuscenes import read_scene
    from blinr.detections.gt import gt_detections
    from blinr.detections.io import write_detection_results
    from blinr.io import check_new_output

    check_new_output(args.out, args.overwrite)
    seq = read_scene(args.dataroot, args.scene, args.version, cameras="all")
    dets = gt_detections(seq, _labels(args.labels), mode=args.mode, score=args.score)
    write_detection_results(args.out, seq, dets, {"use_camera": False, "use_lidar": False, "blinr_gt": args.mode})
    print(f"{sum(len(d) for d in dets)} ground-truth detections in {len(dets)} frames -> {args.out}")
    return 0
