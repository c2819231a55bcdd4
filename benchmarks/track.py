"""Tracking benchmark on nuScenes scene-0916 (car), scored by the devkit's TrackingEvaluation.

Runs, on the same inputs:

- ``ab3dmot``: the AB3DMOT baseline, nuScenes CenterPoint car settings (greedy, giou_3d, -0.4,
  min_hits 1, max_age 2);
- ``inr_nofit_<preset>``: the INR tracker with each of its presets (``paper``, the default;
  ``reference``; ``lidar``) on the raw detection boxes, without fitting (no latents): the tracker alone;
- ``inr_fit`` (only with ``--fit``): the full INR pipeline with the default tracker preset
  (``blinr.fit.fit_frame`` on ``--fit-cameras``; slow on a CPU);

for each detection source: CenterPoint (the scene's ``detections/centerpoint_val.json``),
simulated monocular detections (``blinr.detections.simulate``, seeds 0, 1, 2) and ground truth
(the evaluated GT boxes, a sanity check). Reports AMOTA, AMOTP, MOTA, recall, IDS, FP, FN and the
tracking time (reading and evaluation excluded; AB3DMOT target: within 10 s for the scene), plus
the wall time of the whole ``blinr track nuscenes --method ab3dmot`` command.
Prints a table and, as its last line, one JSON object.

    python benchmarks/track.py [--dataroot DIR] [--seeds 0,1,2] [--fit] [--fit-cameras CAM_FRONT] [--prior shipped|standin]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DEFAULT_ROOT = Path(os.environ.get("BLINR_SHARED_DATA", REPO.parent / "shared" / "data")) / "nuscenes" / "scene-0916"
KEYS = ("amota", "amotp", "mota", "recall", "ids", "fp", "fn")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, default=DEFAULT_ROOT)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--fit", action="store_true", help="also run the full INR pipeline (fitter; slow)")
    ap.add_argument("--fit-cameras", default="CAM_FRONT")
    ap.add_argument("--fit-sources", default="centerpoint,sim0", help="detection sources for --fit")
    ap.add_argument("--prior", default="shipped", choices=("shipped", "standin"))
    ap.add_argument("--no-cli", action="store_true", help="skip the CLI wall-time measurement")
    args = ap.parse_args()

    from blinr.datasets.nuscenes import load_nuscenes, parse_cameras, read_scene
    from blinr.detections.gt import gt_detections
    from blinr.detections.io import read_detection_results
    from blinr.detections.simulate import simulate_detections
    from blinr.metrics.nuscenes import evaluate_tracking
    from blinr.track.pipeline import load_fitter, nuscenes_results, run_tracking
    from blinr.track.tracker import PRESETS

    root = args.dataroot
    seq = read_scene(root, "scene-0916")
    nusc = load_nuscenes(root)
    sources = {"centerpoint": read_detection_results(root / "detections" / "centerpoint_val.json", seq)[0]}
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    for s in seeds:
        sources[f"sim{s}"] = simulate_detections(seq, seed=s)
    sources["gt"] = gt_detections(seq, mode="eval")

    def identity(frame, dets, cameras):
        return [{"detection_index": i, "box": d.box, "camera": d.camera} for i, d in enumerate(dets)]

    methods = {
        "ab3dmot": dict(method="ab3dmot", preset="nuscenes"),
        **{f"inr_nofit_{p}": dict(method="inr", preset=p, fit_fn=identity) for p in PRESETS},
    }
    rows: dict[str, dict[str, dict]] = {}
    for src, dets in sources.items():
        for name, kw in methods.items():
            run = run_tracking(seq, dets, **kw)
            m = evaluate_tracking(nusc, nuscenes_results(seq, run.reported))
            rows.setdefault(src, {})[name] = {**{k: m[k] for k in KEYS}, "track_s": round(run.seconds, 3)}
    if args.fit:
        fit_fn = load_fitter({"seed": 0}, prior=args.prior)
        cams = parse_cameras(args.fit_cameras)
        seq_c = read_scene(root, "scene-0916", cameras=cams)
        for src in args.fit_sources.split(","):
            run = run_tracking(seq_c, sources[src], method="inr", preset=None, cameras=cams, fit_fn=fit_fn, progress=True)
            m = evaluate_tracking(nusc, nuscenes_results(seq_c, run.reported))
            rows[src]["inr_fit"] = {**{k: m[k] for k in KEYS}, "track_s": round(run.seconds, 1), "cameras": cams}
            # the baseline on the same camera subset, for a like-for-like comparison
            run = run_tracking(
                seq_c, sources[src], method="ab3dmot", preset="nuscenes", cameras=cams, use_cameras_for_removal=True
            )
            m = evaluate_tracking(nusc, nuscenes_results(seq_c, run.reported))
            rows[src]["ab3dmot_same_cameras"] = {**{k: m[k] for k in KEYS}, "track_s": round(run.seconds, 3), "cameras": cams}

    sim = [f"sim{s}" for s in seeds]
    mean = {}
    for name in rows["centerpoint"]:
        if all(name in rows[s] for s in sim) and sim:
            mean[name] = {k: round(sum(rows[s][name][k] for s in sim) / len(sim), 4) for k in KEYS}

    cli_s = None
    if not args.no_cli:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            cmd = [sys.executable, "-m", "blinr.cli", "track", "nuscenes", "--dataroot", str(root), "--scene", "scene-0916"]
            cmd += [
                "--detections",
                str(root / "detections" / "centerpoint_val.json"),
                "--method",
                "ab3dmot",
                "--out",
                f"{tmp}/run",
            ]
            subprocess.run(cmd, check=True, capture_output=True, cwd=REPO)
            cli_s = round(time.perf_counter() - t0, 2)

    print(f"{'source':12s} {'method':22s} " + " ".join(f"{k:>7s}" for k in KEYS) + "  track_s")
    for src, by in rows.items():
        for name, r in by.items():
            vals = " ".join(f"{r[k]:7.3f}" if isinstance(r[k], float) else f"{r[k]:7d}" for k in KEYS)
            print(f"{src:12s} {name:22s} {vals}  {r['track_s']}")
    for name, r in mean.items():
        print(f"{'sim mean':12s} {name:22s} " + " ".join(f"{r[k]:7.3f}" for k in KEYS))
    out = {
        "benchmark": "track",
        "scene": "scene-0916",
        "class": "car",
        "results": rows,
        "sim_mean": mean,
        "sim_seeds": seeds,
        "ab3dmot_centerpoint_track_s": rows["centerpoint"]["ab3dmot"]["track_s"],
        "ab3dmot_cli_wall_s": cli_s,
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
