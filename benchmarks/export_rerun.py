"""`blinr export rerun` beside `blinr report`: wall time and output size on the same run folders.

Runs (each timed from a fresh process, as a user types them):

- ``synthetic``: the INR run folder of ``blinr demo`` (8 frames, one camera, fitted latents: the
  exporter generates each fitted mesh with the prior);
- ``nuscenes``: scene-0916, all keyframes, six cameras, CenterPoint detections, ``--method inr
  --fit none`` (boxes, photos, no meshes), when the data is beside the checkout.

Target (issue 24): the 40-keyframe six-camera nuScenes run exports in <= 60 s on 2 cores into <= 150 MB.
Prints a table and, as its last line, one JSON object.

    python benchmarks/export_rerun.py [--dataroot DIR] [--skip-report]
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


def _blinr(*args: str) -> float:
    """Wall seconds of one `blinr ...` command in a fresh process (this checkout first on the path)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "blinr.cli", *args], env=env, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"blinr {' '.join(args)} failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    return time.perf_counter() - t0


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _measure(name: str, run: Path, work: Path, report: bool) -> dict:
    rrd = work / f"{name}.rrd"
    row = {"run": name, "frames": len(list((run / "frames").glob("*.json")))}
    row["export_s"] = round(_blinr("export", "rerun", str(run), "--out", str(rrd)), 2)
    row["rrd_mb"] = round(_size(rrd) / 1e6, 1)
    if report:
        row["report_s"] = round(_blinr("report", str(run), "--out", str(work / f"{name}-report")), 2)
        row["report_mb"] = round(_size(work / f"{name}-report") / 1e6, 1)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, default=DEFAULT_ROOT, help="nuScenes scene-0916 folder")
    ap.add_argument("--skip-report", action="store_true", help="time the export only")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="blinr-bench-rerun-") as tmp:
        work = Path(tmp)
        _blinr("demo", "--out", str(work / "demo"))
        rows.append(_measure("synthetic", work / "demo" / "inr", work, not args.skip_report))
        if (args.dataroot / "v1.0-mini").is_dir():
            run = work / "nus"
            _blinr("track", "nuscenes", "--dataroot", str(args.dataroot), "--version", "v1.0-mini", "--scene", "scene-0916",
                   "--detections", str(args.dataroot / "detections" / "centerpoint_val.json"), "--method", "inr",
                   "--fit", "none", "--cameras", "all", "--out", str(run))
            rows.append(_measure("nuscenes", run, work, not args.skip_report))
        else:
            print(f"nuscenes run skipped: {args.dataroot} not found", file=sys.stderr)
    for r in rows:
        print("  ".join(f"{k} {v}" for k, v in r.items()))
    import rerun

    print(json.dumps({"rerun_sdk": rerun.__version__, "cpus": os.cpu_count(), "load1": round(os.getloadavg()[0], 2),
                      "runs": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
