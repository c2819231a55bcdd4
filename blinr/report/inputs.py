"""What a report reads besides the frame records: the run's ground truth and metrics, and its timings.

Ground truth is found from ``run.json`` (``dataset`` and ``config``): a blinr sequence folder
(``config.path``), a nuScenes scene (``config.dataroot`` or the ``--dataroot`` given, ``version``,
``scene``) or a KITTI sequence (``config.root``, ``seq``). Frames are joined on their ``token``, so a run
of a slice of a scene finds its frames. Boxes are BOX7 in the world frame.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from blinr.run import RunFolder

log = logging.getLogger(__name__)

GroundTruth = dict[int, list[tuple[str, np.ndarray]]]  # frame index -> [(instance id, BOX7)]


def _sequence_of(run: RunFolder, dataroot: Path | None):
    """The run's input sequence (with annotations), or None with the reason."""
    meta, cfg = run.meta, run.meta.get("config", {})
    dataset = meta.get("dataset")
    if dataset == "blinr" and cfg.get("path"):
        from blinr.datasets.sequence import read_sequence

        return read_sequence(cfg["path"])[0], ""
    if dataset == "nuscenes":
        root = dataroot or cfg.get("dataroot")
        if not root:
            return None, "no dataroot (pass --dataroot)"
        from blinr.datasets.nuscenes import read_scene

        return read_scene(root, cfg.get("scene") or meta.get("sequence"), cfg.get("version", "v1.0-mini"), cameras=None), ""
    if dataset == "kitti" and cfg.get("root"):
        from blinr.datasets.kitti import read_kitti_sequence

        return read_kitti_sequence(cfg["root"], cfg.get("seq") or meta.get("sequence")), ""
    return None, f"the run ({meta.get('command')}) names no annotated input"


@dataclass
class RunInputs:
    """``gt``: frame index -> [(instance id, BOX7)] of the evaluated class (annotations with points), None with
    ``gt_reason`` when the run's input cannot be found; ``metrics``: ``metrics.json``, or computed from the
    GT; ``timings``: seconds per stage over all frames."""

    gt: GroundTruth | None
    gt_reason: str
    metrics: dict[str, Any] | None
    timings: dict[str, float]


def load_inputs(run: RunFolder, records: Mapping[int, Mapping], dataroot: Path | None = None,
                label: str = "car") -> RunInputs:
    """Ground truth, metrics and timings of ``run``. An input that cannot be read is reported as the reason,
    not raised: the report still shows everything else."""
    metrics = load_metrics(run)
    gt, why, frames, seq = load_ground_truth(run, records, dataroot, label)
    if gt and metrics is None:
        metrics = _evaluate(seq.name, frames, records, label)
        if metrics is not None:  # the frames that were run, as blinr eval scores a partial run
            metrics.update(samples_scored=len(frames), samples_in_scenes=len(seq.frames))
    return RunInputs(gt=gt, gt_reason=why, metrics=metrics, timings=load_timings(run))


def load_ground_truth(run: RunFolder, records: Mapping[int, Mapping], dataroot: Path | None = None,
                      label: str = "car") -> tuple[GroundTruth | None, str, dict[int, Any], Any]:
    """(ground truth of the ``label`` class, the reason when there is none, the input's frames joined to the
    records on their token: frame index -> ``blinr.datasets.types.Frame``, with the ego pose, the input's
    ``Sequence`` or None)."""
    try:
        seq, why = _sequence_of(run, dataroot)
    except (OSError, ValueError, KeyError) as exc:
        seq, why = None, f"ground truth unreadable: {exc}"
    if seq is None:
        return None, why, {}, None
    by_token = {f.token: f for f in seq.frames}
    frames = {i: by_token[str(rec.get("token"))] for i, rec in records.items() if str(rec.get("token")) in by_token}
    gt = {i: [(a.instance_id, np.asarray(a.box, float)) for a in f.annotations if a.label == label and a.num_pts != 0]
          for i, f in frames.items()} or None
    return gt, "" if gt else f"no frame of {seq.name} matches the run's tokens", frames, seq


def _evaluate(name: str, frames: Mapping[int, Any], records: Mapping[int, Mapping], label: str) -> dict[str, Any] | None:
    """nuScenes tracking metrics (devkit) of the records' reported tracks against the GT of ``frames``."""
    from blinr.datasets.types import Sequence
    from blinr.metrics.sequence import evaluate_sequence, reported_from_records

    order = sorted(frames)
    try:
        return evaluate_sequence(Sequence(name, [frames[i] for i in order]), reported_from_records(records, order, label), label)
    except (ValueError, KeyError) as exc:
        log.warning("metrics not computed: %s", exc)
        return None


def load_metrics(run: RunFolder) -> dict[str, Any] | None:
    """``metrics.json`` of the run folder (written by ``--eval`` or ``blinr eval ... --out``), if any."""
    p = run.path / "metrics.json"
    if not p.is_file():
        return None
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable (%s); the report shows no metrics", p, exc)
        return None
    return m if isinstance(m, dict) else None


def load_timings(run: RunFolder) -> dict[str, float]:
    """Seconds per stage summed over the frames (``timing/NNNNNN.json``, written by the tracking pipeline)."""
    total: dict[str, float] = {}
    folder = run.path / "timing"
    if folder.is_dir():
        for p in sorted(folder.glob("*.json")):
            try:
                for k, v in json.loads(p.read_text()).items():
                    if isinstance(v, (int, float)):
                        total[k] = total.get(k, 0.0) + float(v)
            except (OSError, ValueError):
                continue
    return total
