"""Many scenes in one output folder: one resumable run folder per scene, one merged submission.

Layout (``docs/scale.md``)::

    OUT/scenes/<scene>/        the run folder of each scene (``blinr track ... --out`` of one scene)
    OUT/logs/<task>.log        each task's output
    OUT/tracking_results.json  every scene's tracks: one nuScenes tracking submission
    OUT/metrics.json           the devkit's metrics over all scenes (nuScenes), once: kept with a digest of their
                               inputs (the merged submission and the evaluation), a rerun with the same inputs reuses them
    OUT/scenes.json            per-scene metrics and task outcomes
    OUT/reports/<scene>/, OUT/replays/<scene>/   with --report / --replay

A finished scene is never recomputed; a rerun on the same OUT resumes the unfinished ones.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from blinr.io import atomic_write_json
from blinr.scale.scheduler import Task, TaskResult, cores_available, run_tasks, threads_per_worker

log = logging.getLogger(__name__)

RESULTS = "tracking_results.json"


def list_scenes(dataroot: Path, version: str, spec: str) -> list[str]:
    """``all`` (the scenes whose keyframes the dataroot holds), ``split:NAME`` (a devkit split; every scene of it
    must be there) or ``scene-a,scene-b``. Sorted, so that the merged submission has one order."""
    from blinr.datasets.nuscenes import load_nuscenes

    nusc = load_nuscenes(dataroot, version)
    held = {s["name"] for s in nusc.scene if _has_images(nusc, s, dataroot)}
    if spec == "all":
        names = sorted(held)
    elif spec.startswith("split:"):
        from nuscenes.utils.splits import create_splits_scenes

        splits = create_splits_scenes()
        name = spec.split(":", 1)[1]
        if name not in splits:
            raise ValueError(f"--scenes {spec}: no devkit split {name!r} (have {', '.join(sorted(splits))})")
        names = sorted(splits[name])
    else:
        names = sorted({s.strip() for s in spec.split(",") if s.strip()})
    missing = [n for n in names if n not in held]
    if missing:
        raise ValueError(f"--scenes {spec}: {len(missing)} scene(s) not in {dataroot} ({version}): {', '.join(missing[:8])}"
                         f"{' ...' if len(missing) > 8 else ''}; the dataroot holds {', '.join(sorted(held)) or 'none'}")
    if not names:
        raise ValueError(f"--scenes {spec}: no scenes")
    return names


def _has_images(nusc, scene: dict, dataroot: Path) -> bool:
    sample = nusc.get("sample", scene["first_sample_token"])
    sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    return (Path(dataroot) / sd["filename"]).is_file()


def merge_submissions(paths: Sequence[Path]) -> dict[str, Any]:
    """One submission from per-scene ``tracking_results.json`` files, in the order given. ``meta`` says what the
    submission used: a field is true if it is for any scene (e.g. ``use_lidar`` when one scene's detections
    came from LiDAR). No sample token may appear twice."""
    merged: dict[str, Any] = {"meta": {}, "results": {}}
    for p in paths:
        doc = json.loads(Path(p).read_text())
        for k, v in (doc.get("meta") or {}).items():
            merged["meta"][k] = bool(merged["meta"].get(k, False) or v)
        dup = set(doc["results"]) & set(merged["results"])
        if dup:
            raise ValueError(f"{p}: sample token {sorted(dup)[0]!r} is in another scene's results too")
        merged["results"].update(doc["results"])
    return merged


def inputs_digest(merged: dict[str, Any], evaluation: str) -> str:
    """SHA-256 of what the merged metrics depend on: the submission and what evaluates it (``evaluation``)."""
    from blinr import __version__

    h = hashlib.sha256(f"{evaluation}\nblinr {__version__}\n".encode())
    h.update(json.dumps(merged, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()


def _kept_metrics(path: Path, digest: str) -> dict[str, Any] | None:
    """The metrics at ``path`` if they were computed from the inputs with ``digest``."""
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) and m.get("inputs_digest") == digest else None


def run_many(tasks: Sequence[Task], out: Path, *, workers: int | None, ray: str | None, retries: int, progress: bool,
             nusc_evaluate=None, evaluation: str = "", cores: int | None = None) -> tuple[list[TaskResult], dict[str, Any]]:
    """Run ``tasks`` (one scene each, filling ``OUT/scenes/<name>/``), then merge and (``nusc_evaluate``: a
    callable results -> metrics; ``evaluation`` names what it computes, e.g. its dataroot and class) evaluate once:
    metrics of the same inputs (:func:`inputs_digest`) are kept, not recomputed. A scene that failed is reported
    and left out of the merge."""
    out.mkdir(parents=True, exist_ok=True)
    results = run_tasks(tasks, out / "logs", workers=workers, ray=ray, retries=retries, progress=progress, cores=cores)
    ok = [t for t, r in zip(tasks, results, strict=True) if r.ok]
    summary: dict[str, Any] = {"torch_threads_per_scene": threads_per_worker(workers or cores_available(), cores), "scenes": {}}
    for t, r in zip(tasks, results, strict=True):
        m = t.done.parent / "metrics.json"
        summary["scenes"][t.name] = {"ok": r.ok, "skipped": r.skipped, "attempts": r.attempts, "seconds": round(r.seconds, 1),
                                     "error": r.error, "metrics": json.loads(m.read_text()) if m.is_file() else None}
    if ok:
        merged = merge_submissions([t.done.parent / RESULTS for t in ok])
        atomic_write_json(out / RESULTS, merged)
        if nusc_evaluate is not None:
            failed = [t.name for t, r in zip(tasks, results, strict=True) if not r.ok]
            digest = inputs_digest({**merged, "scenes_failed": failed}, evaluation)
            metrics = _kept_metrics(out / "metrics.json", digest)
            if metrics is None:
                metrics = {**nusc_evaluate(merged), "scenes_failed": failed, "inputs_digest": digest}
                atomic_write_json(out / "metrics.json", metrics, indent=2)
            else:
                log.info("%s: the same inputs as before (digest %s); kept, not recomputed", out / "metrics.json", digest[:12])
            summary["metrics"] = metrics
    atomic_write_json(out / "scenes.json", summary, indent=2)
    return results, summary


def follow_up_tasks(tasks: Sequence[Task], out: Path, report: bool, replay: bool) -> list[Task]:
    """Per finished scene: its HTML report and / or its six-camera Blender replay, as tasks of their own (one
    process per scene keeps Blender's memory bounded)."""
    extra = []
    for t in tasks:
        run = t.done.parent
        if report:
            dst = out / "reports" / t.name
            extra.append(Task(f"report-{t.name}", ("report", str(run), "--out", str(dst)), dst / "report.json"))
        if replay:
            dst = out / "replays" / t.name
            argv = ("blender", "replay", str(run), "--out", str(dst), "--camera", "all", "--photos", "--scale", "25",
                    "--generate")
            extra.append(Task(f"replay-{t.name}", argv, dst / "replay.mp4"))
    return extra


def format_table(summary: dict[str, Any]) -> str:
    rows = [f"{'scene':<16}{'status':>9}{'AMOTA':>8}{'MOTA':>8}{'IDS':>6}{'time s':>9}"]
    for name, s in summary["scenes"].items():
        m = s.get("metrics") or {}
        status = "done" if s["skipped"] else ("ok" if s["ok"] else "FAILED")
        amota, mota = (f"{m[k]:.3f}" if isinstance(m.get(k), (int, float)) else "-" for k in ("amota", "mota"))
        rows.append(f"{name:<16}{status:>9}{amota:>8}{mota:>8}{str(m.get('ids', '-')):>6}{s['seconds']:>9.1f}")
        if s["error"]:
            rows.append(f"    {s['error']}")
    m = summary.get("metrics")
    if m:
        rows.append(f"{'all scenes':<16}{'':>9}{m['amota']:>8.3f}{m['mota']:>8.3f}{m['ids']:>6}")
    return "\n".join(rows)
