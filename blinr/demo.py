"""``blinr demo``: the main job on built-in data, no download.

A seeded synthetic street sequence (:mod:`blinr.synthetic`) -> simulated monocular detections
(:mod:`blinr.detections.simulate`) -> INR tracking (fit every detection, then track with latents)
and the AB3DMOT baseline on the same detections -> nuScenes-style metrics against the ground
truth -> an overlay video with track-coloured 3D boxes. Everything lands in one run folder:

    OUT/images/NNNNNN.png     rendered frames          OUT/inr/, OUT/ab3dmot/   run folders
    OUT/detections.json       simulated detections     OUT/metrics.json         both methods
    OUT/sequence.json         the sequence (blinr format: cameras, GT, detections; blinr report reads its GT)
    OUT/inr_tracks.mp4        overlay video            OUT/summary.json         what was printed
    OUT/demo.json             the demo's settings (a rerun with other settings is refused)

A rerun on a finished folder recomputes nothing and returns its summary; an interrupted one resumes.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from blinr.datasets.jsonfile import read_json
from blinr.io import OutputExistsError, atomic_write_json

log = logging.getLogger(__name__)


def _claim(out: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    """Make ``out`` this demo's folder. Returns the stored summary when the same demo already finished there;
    raises :class:`OutputExistsError` for a folder holding anything else (nothing a user made is touched)."""
    marker = out / "demo.json"
    if marker.is_file():
        old = read_json(marker, "demo settings")
        diffs = [f"{k} {old.get(k)!r} != {v!r}" for k, v in settings.items() if old.get(k) != v]
        if diffs:
            raise OutputExistsError(f"{marker}: holds a demo with other settings ({'; '.join(diffs)}); "
                                    "choose another --out folder")
        summary_path = out / "summary.json"
        return read_json(summary_path, "demo summary") if summary_path.is_file() else None
    if out.exists() and any(out.iterdir()):
        raise OutputExistsError(f"{out} exists, is not empty and is not a blinr demo folder (no demo.json); "
                                "choose another --out folder")
    atomic_write_json(marker, settings, indent=2)
    return None


def default_out() -> Path:
    return Path("runs") / f"demo-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"


def run_demo(out: Path, seed: int = 0, frames: int = 8, width: int = 480, height: int = 270,
             methods: tuple[str, ...] = ("ab3dmot", "inr"), progress: bool = True) -> dict[str, Any]:
    """Run the demo into ``out`` (resumable: rerunning continues the run folders there)."""
    from PIL import Image

    from blinr.datasets.sequence import write_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.metrics.sequence import evaluate_sequence
    from blinr.overlay import draw_tracks, write_mp4
    from blinr.run import RunFolder
    from blinr.synthetic import make_scenario, make_sequence
    from blinr.track.pipeline import default_preset, run_tracking, tracker_config_record

    t0 = time.perf_counter()
    out = Path(out)
    done = _claim(out, {"seed": seed, "frames": frames, "width": width, "height": height, "methods": list(methods)})
    if done is not None:
        log.info("%s: this demo already finished; its summary is shown (delete the folder to run it again)", out)
        return done
    resumed = (out / "images").is_dir()
    scenario = make_scenario(seed, frames=frames, width=width, height=height)
    sequence = make_sequence(scenario, out / "images", progress=progress)
    detections = simulate_detections(sequence, seed=seed)
    atomic_write_json(out / "detections.json", [[{"box": d.box.tolist(), "score": d.score, "label": d.label} for d in fd]
                                                for fd in detections])
    write_sequence(out, sequence, detections, overwrite=True)  # the run folders name it: their GT for blinr report
    metrics: dict[str, Any] = {}
    seconds: dict[str, float] = {}
    reported_by_method = {}
    for method in methods:
        preset = default_preset(method, "blinr")
        config = {"seed": seed, "frames": frames, "width": width, "height": height, "method": method, "preset": preset,
                  "tracker_config": tracker_config_record(method, preset), "path": str(out.resolve())}
        run = RunFolder.create(out / method, command="demo", config=config, dataset="blinr", sequence=sequence.name,
                               method=method, preset=preset, cameras=["CAM_FRONT"])
        result = run_tracking(sequence, detections, method=method, preset=preset, run=run, progress=progress)
        reported_by_method[method] = result.reported
        seconds[method] = round(result.seconds, 2)
        metrics[method] = evaluate_sequence(sequence, result.reported)
    atomic_write_json(out / "metrics.json", metrics, indent=2)

    show = "inr" if "inr" in reported_by_method else methods[0]
    video = (draw_tracks(np.asarray(Image.open(frame.cameras[0].image_path).convert("RGB")), frame.cameras[0],
                         [(t.track_id, t.box) for t in tracks])
             for frame, tracks in zip(sequence.frames, reported_by_method[show], strict=True))  # one frame at a time
    write_mp4(video, out / f"{show}_tracks.mp4", fps=2.0)
    summary = {
        "out": str(out),
        "frames": frames,
        "detections": int(sum(len(d) for d in detections)),
        **{f"{m}_{k}": metrics[m][k] for m in methods for k in ("amota", "amotp", "mota", "recall", "ids")},
        **{f"{m}_s": seconds[m] for m in methods},
        "total_s": round(time.perf_counter() - t0, 1),
        "resumed": resumed,  # true: the times are this invocation's, which resumed an interrupted demo
    }
    atomic_write_json(out / "summary.json", summary, indent=2)
    return summary


def format_table(summary: dict[str, Any], methods: tuple[str, ...]) -> str:
    rows = [f"{'method':<10}{'AMOTA':>8}{'AMOTP':>8}{'MOTA':>8}{'recall':>8}{'IDS':>6}{'time s':>8}"]
    for m in methods:
        rows.append(f"{m:<10}{summary[f'{m}_amota']:>8.3f}{summary[f'{m}_amotp']:>8.3f}{summary[f'{m}_mota']:>8.3f}"
                    f"{summary[f'{m}_recall']:>8.3f}{summary[f'{m}_ids']:>6d}{summary[f'{m}_s']:>8.1f}")
    return "\n".join(rows) + "\n" + json.dumps(summary)
