"""Scale-out: scenes per hour with 1 and 2 workers, on the local pool and on a local Ray head.

Workloads (the defaults a user gets: INR, the default fitter and tracker):

- ``synthetic``: N built-in synthetic streets (``blinr.synthetic``), each a blinr sequence folder;
- ``nuscenes``: scene-0916's CAM_FRONT keyframes (``--frames``), as two tasks (the same scene twice, in
  two run folders: a stand-in for two scenes of equal cost).

For each (backend, workers) the tasks run into a fresh folder through ``blinr.scale.scheduler`` and the
wall time gives scenes per hour. Ray's own per-task overhead is measured with no-op tasks, and a blinr
task's process start (``python -m blinr.cli --version``) beside it. Prints one JSON object last.

    python benchmarks/scale.py [--quick] [--no-ray] [--no-nuscenes]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from blinr.scale.scheduler import Task, cores_available, run_tasks  # noqa: E402

SHARED = Path(os.environ.get("BLINR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def synthetic_sequences(root: Path, n: int, frames: int, size: tuple[int, int]) -> list[Path]:
    from blinr.datasets.sequence import write_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.synthetic import make_scenario, make_sequence

    out = []
    for k in range(n):
        folder = root / f"street{k}"
        seq = make_sequence(make_scenario(100 + k, frames=frames, width=size[0], height=size[1]), folder / "images")
        write_sequence(folder, seq, simulate_detections(seq, seed=k))
        out.append(folder)
    return out


def synthetic_tasks(out: Path, seqs: list[Path]) -> list[Task]:
    return [Task(p.name, ("track", "sequence", "--path", str(p), "--method", "inr", "--out", str(out / p.name)),
                 out / p.name / "tracking_results.json") for p in seqs]


def nuscenes_tasks(out: Path, frames: str) -> list[Task]:
    d = SHARED / "nuscenes" / "scene-0916"
    tasks = []
    for k in range(2):
        run = out / f"scene-0916-{k}"
        tasks.append(Task(run.name, ("track", "nuscenes", "--dataroot", str(d), "--scene", "scene-0916", "--detections",
                                     str(d / "detections" / "centerpoint_val.json"), "--cameras", "CAM_FRONT", "--frames", frames,
                                     "--method", "inr", "--out", str(run)), run / "tracking_results.json"))
    return tasks


def timed(tasks: list[Task], root: Path, workers: int, ray: str | None) -> dict:
    t0 = time.perf_counter()
    res = run_tasks(tasks, root / "logs", workers=workers, ray=ray, retries=0, progress=False)
    wall = time.perf_counter() - t0
    failed = [r.name for r in res if not r.ok]
    return {"wall_s": round(wall, 1), "scenes_per_hour": round(3600 * len(tasks) / wall, 1), "failed": failed}


def ray_head(temp: Path) -> tuple[str, dict]:
    port = 6300 + secrets.randbelow(500)
    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(16))  # Ray >= 2.61: head and driver share a token
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    subprocess.run([str(Path(sys.executable).parent / "ray"), "start", "--head", "--node-ip-address", "127.0.0.1", "--port",
                    str(port), "--num-cpus", str(cores_available()), "--include-dashboard", "false", "--disable-usage-stats",
                    "--temp-dir", str(temp)], check=True, capture_output=True, env=env, timeout=300)
    return f"127.0.0.1:{port}", env


def ray_overhead_ms(address: str, n: int) -> float:
    import ray

    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)

    @ray.remote(num_cpus=1)
    def noop(i):
        return i

    ray.get([noop.remote(i) for i in range(4)])  # warm the workers
    t0 = time.perf_counter()
    ray.get([noop.remote(i) for i in range(n)])
    return (time.perf_counter() - t0) / n * 1e3


def process_start_ms(reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "blinr.cli", "--version"], check=True, capture_output=True)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 synthetic streets of 4 frames, scene-0916 keyframes 0:4")
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--no-nuscenes", action="store_true")
    args = ap.parse_args(argv)
    n, frames, nus_frames = (2, 4, "0:4") if args.quick else (4, 8, "0:10")
    out: dict = {"cores": cores_available(), "load_avg_1m": round(os.getloadavg()[0], 2), "synthetic_sequences": n,
                 "synthetic_frames": frames, "nuscenes_frames": nus_frames, "method": "inr"}
    root = Path(tempfile.mkdtemp(prefix="blinr-scale-"))
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    address = None
    try:
        seqs = synthetic_sequences(root / "seqs", n, frames, (320, 180))
        workloads = {"synthetic": lambda o: synthetic_tasks(o, seqs)}
        if not args.no_nuscenes and (SHARED / "nuscenes" / "scene-0916").is_dir():
            workloads["nuscenes"] = lambda o: nuscenes_tasks(o, nus_frames)
        backends = [("local", None)]
        if not args.no_ray:
            try:
                import ray  # noqa: F401

                address, _ = ray_head(temp)
                backends.append(("ray", address))
            except (ImportError, subprocess.SubprocessError, OSError) as exc:
                print(f"ray skipped: {exc}", file=sys.stderr)
        for wname, make in workloads.items():
            for bname, addr in backends:
                for workers in (1, 2):
                    run_root = root / f"{wname}-{bname}-{workers}"
                    r = timed(make(run_root), run_root, workers, addr)
                    out[f"{wname}_{bname}_w{workers}"] = r
                    print(f"{wname} {bname} workers={workers}: {r}", file=sys.stderr)
        out["process_start_ms"] = round(process_start_ms(3), 1)
        if address:
            out["ray_task_overhead_ms"] = round(ray_overhead_ms(address, 200), 2)
    finally:
        if address:
            import ray

            ray.shutdown()
            subprocess.run([str(Path(sys.executable).parent / "ray"), "stop", "--force"], capture_output=True, timeout=120)
        shutil.rmtree(root, ignore_errors=True)
        shutil.rmtree(temp, ignore_errors=True)
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main()
