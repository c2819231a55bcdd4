"""``blinr track nuscenes --scenes ...`` / ``blinr track sequence --paths ...``: many scenes, one command
(see :mod:`blinr.scale.many`). Each scene runs as the one-scene command in its own process."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from blinr.scale.scheduler import Task


def _common_argv(args: argparse.Namespace) -> list[str]:
    """The options every scene's command shares, back as command-line arguments."""
    argv = ["--method", args.method, "--seed", str(args.seed), "--fit", args.fit, "--prior", args.prior]
    if args.preset:
        argv += ["--preset", args.preset]
    if args.tracker_set:
        argv += ["--tracker-set", *args.tracker_set]
    if args.fit_set:
        argv += ["--fit-set", *args.fit_set]
    argv += ["--joint", args.joint]
    if args.joint_set:
        argv += ["--joint-set", *args.joint_set]
    return argv


def _finish(args, tasks: list[Task], evaluate=None, evaluation: str = "") -> int:
    from blinr.scale.many import follow_up_tasks, format_table, run_many
    from blinr.scale.scheduler import run_tasks

    results, summary = run_many(tasks, args.out, workers=args.workers, ray=args.ray, retries=args.retries,
                                progress=True, nusc_evaluate=evaluate, evaluation=evaluation)
    done = [t for t, r in zip(tasks, results, strict=True) if r.ok]
    extra = follow_up_tasks(done, args.out, args.report, args.replay)
    failed = [r for r in results if not r.ok]
    if extra:
        failed += [r for r in run_tasks(extra, args.out / "logs", workers=args.workers, ray=args.ray, retries=args.retries)
                   if not r.ok]
    print(format_table(summary))
    for r in failed:
        print(f"blinr: error: {r.name} failed after {r.attempts} attempt(s): {r.error} (log: {r.log})", file=sys.stderr)
    print(f"{len(done)} of {len(tasks)} scenes -> {args.out / 'tracking_results.json'}")
    return 1 if failed else 0


def nuscenes_many(args: argparse.Namespace) -> int:
    from blinr.datasets.nuscenes import load_nuscenes, parse_cameras
    from blinr.metrics.nuscenes import evaluate_tracking
    from blinr.scale.many import list_scenes

    parse_cameras(args.cameras)
    names = list_scenes(args.dataroot, args.version, args.scenes)
    nusc = load_nuscenes(args.dataroot, args.version)
    samples = {s["name"]: int(s["nbr_samples"]) for s in nusc.scene}
    base = ["track", "nuscenes", "--dataroot", str(args.dataroot.resolve()), "--version", args.version,
            "--detections", str(args.detections.resolve()), "--cameras", args.cameras, "--eval", *_common_argv(args)]
    if args.frames:
        base += ["--frames", args.frames]
    tasks = []
    for name in names:
        run = args.out / "scenes" / name
        tasks.append(Task(name, (*base, "--scene", name, "--out", str(run)), run / "metrics.json", run / "frames", samples[name]))

    def evaluate(merged):
        return evaluate_tracking(nusc, merged, source=str(args.out / "tracking_results.json"))

    return _finish(args, tasks, evaluate, f"nuscenes {args.dataroot.resolve()} {args.version} car")


def sequences_many(args: argparse.Namespace) -> int:
    names = [Path(p).resolve().name for p in args.paths]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ValueError(f"--paths: sequence folders must have distinct names (run folders are named after them): {sorted(dup)}")
    base = ["track", "sequence", *_common_argv(args)]
    if args.detections is not None:
        raise ValueError("--paths: each sequence uses its own detections (--detections is for one --path)")
    if args.cameras:
        base += ["--cameras", args.cameras]
    tasks = []
    for name, path in sorted(zip(names, args.paths, strict=True)):
        run = args.out / "scenes" / name
        tasks.append(Task(name, (*base, "--path", str(Path(path).resolve()), "--out", str(run)), run / "tracking_results.json",
                          run / "frames"))
    return _finish(args, tasks)
