"""KITTI tracking's own metric: HOTA, CLEAR MOT and IDF1 by TrackEval on 2D image boxes.

TrackEval's ``Kitti2DBox`` dataset class (the code KITTI's benchmark runs) reads the 2D box columns of
a label_02 ground-truth file and of a tracking result file in KITTI's format (``blinr track kitti``
writes them, boxes = the tracks' 3D corners projected into image_02 and clipped to the image). Its
protocol: IoU >= 0.5; class ``car`` with ``van`` as distractor; ground truth truncated or occluded
beyond KITTI's levels is ignored; unmatched tracker boxes inside DontCare regions or at most 25 px
tall are dropped. This module only lays the two files out as TrackEval expects and calls it; every
number comes from TrackEval.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

# the summary fields reported by `blinr eval kitti` (TrackEval's names), in TrackEval's order
SUMMARY = ("HOTA", "DetA", "AssA", "LocA", "MOTA", "MOTP", "IDF1", "IDSW", "CLR_FP", "CLR_FN", "GT_Dets", "Dets")
TRACKER = "blinr"


def layout_trackeval(folder: str | os.PathLike, labels: str | os.PathLike, results: str | os.PathLike, seq: str, n_frames: int):
    """TrackEval's KITTI layout under ``folder``: ``gt/label_02/SEQ.txt`` + ``gt/evaluate_tracking.seqmap.training``
    and ``trackers/blinr/data/SEQ.txt``. Returns (gt folder, trackers folder)."""
    folder = Path(folder)
    gt, trackers = folder / "gt", folder / "trackers"
    (gt / "label_02").mkdir(parents=True, exist_ok=True)
    (trackers / TRACKER / "data").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(labels, gt / "label_02" / f"{seq}.txt")
    shutil.copyfile(results, trackers / TRACKER / "data" / f"{seq}.txt")
    (gt / "evaluate_tracking.seqmap.training").write_text(f"{seq} empty 000000 {n_frames:06d}\n")
    return gt, trackers


def _check_results(path: Path, n_frames: int, seq: str) -> None:
    """Clear one-line errors for what TrackEval would reject with a traceback (frame range, field count)."""
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 17:
            raise ValueError(f"{path}:{n}: expected at least 17 fields (KITTI tracking format), got {len(parts)}")
        try:
            frame = int(parts[0])
        except ValueError:
            raise ValueError(f"{path}:{n}: field 'frame' is not an integer: {parts[0]!r}") from None
        if not 0 <= frame < n_frames:
            raise ValueError(f"{path}:{n}: frame {frame} is not a frame of sequence {seq} (0..{n_frames - 1})")


def evaluate_kitti_2d(
    labels: str | os.PathLike, results: str | os.PathLike, seq: str, n_frames: int, class_name: str = "car"
) -> dict[str, Any]:
    """TrackEval's HOTA / CLEAR / Identity on KITTI 2D boxes for one sequence.

    Returns every summary field TrackEval computes (fractions as TrackEval keeps them, e.g. ``HOTA``
    is the mean over its 19 alpha thresholds; counts as ints), plus ``class`` and ``seq``."""
    import trackeval

    results = Path(results)
    if class_name not in ("car", "pedestrian"):
        raise ValueError(f"class {class_name!r}: TrackEval's KITTI 2D protocol scores only car and pedestrian")
    if not Path(labels).is_file():
        raise FileNotFoundError(f"{labels}: ground-truth label file not found")
    if not results.is_file():
        raise FileNotFoundError(f"{results}: tracking results not found")
    _check_results(results, n_frames, seq)
    with tempfile.TemporaryDirectory(prefix="blinr-trackeval-") as tmp:
        gt, trackers = layout_trackeval(tmp, labels, results, seq, n_frames)
        quiet = {"PRINT_RESULTS": False, "PRINT_CONFIG": False, "TIME_PROGRESS": False, "OUTPUT_SUMMARY": False}
        quiet |= {"OUTPUT_DETAILED": False, "PLOT_CURVES": False, "USE_PARALLEL": False, "BREAK_ON_ERROR": True}
        evaluator = trackeval.Evaluator(quiet)
        dataset = trackeval.datasets.Kitti2DBox(
            {"GT_FOLDER": str(gt), "TRACKERS_FOLDER": str(trackers), "TRACKERS_TO_EVAL": [TRACKER]}
            | {"CLASSES_TO_EVAL": [class_name], "PRINT_CONFIG": False, "OUTPUT_FOLDER": str(Path(tmp) / "out")}
        )
        cfg = {"PRINT_CONFIG": False}
        metrics = [trackeval.metrics.HOTA(cfg), trackeval.metrics.CLEAR(cfg), trackeval.metrics.Identity(cfg)]
        with contextlib.redirect_stdout(io.StringIO()):  # its progress lines; the numbers are returned
            res, msg = evaluator.evaluate([dataset], metrics)
    if msg["Kitti2DBox"][TRACKER] != "Success":
        raise ValueError(f"{results}: TrackEval could not evaluate it: {msg['Kitti2DBox'][TRACKER]}")
    per_metric = res["Kitti2DBox"][TRACKER]["COMBINED_SEQ"][class_name]
    return {"class": class_name, "seq": seq} | _summary(per_metric, metrics + [trackeval.metrics.Count()])


def _summary(per_metric: dict, metrics) -> dict[str, Any]:
    """The summary fields of each metric, typed as TrackEval's summary row treats them (array fields
    averaged over the alpha thresholds, integer fields as ints)."""
    import numpy as np

    out: dict[str, Any] = {}
    for m in metrics:
        r = per_metric[m.get_name()]
        for field in m.summary_fields:
            if field in m.float_array_fields:
                out[field] = float(np.mean(r[field]))
            elif field in m.integer_fields:
                out[field] = int(r[field])
            else:
                out[field] = float(r[field])
    return out


def trackeval_format(value) -> str:
    """A summary value as TrackEval prints it in its tables and summary files (``1.5g`` of the percentage; ints as is)."""
    if isinstance(value, int):
        return f"{value:d}"
    return f"{100 * float(value):1.5g}"
