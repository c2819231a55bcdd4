"""CLEAR MOT metrics and IDF1 through motmetrics, for any sequence (KITTI, blinr sequences).

Matching: bird's-eye centre distance below ``max_dist`` metres (2 m, as nuScenes), one score
threshold (all tracks given). Returns ``mota``, ``motp`` (mean matched distance, m), ``idf1``,
``ids``, ``fp``, ``fn``, ``recall``, ``precision``, ``gt``.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from typing import Any

import numpy as np

from blinr.datasets.types import Sequence


def evaluate_clear(
    sequence: Sequence,
    predictions: Seq[Seq[tuple[str, np.ndarray]]],
    class_name: str = "car",
    max_dist: float = 2.0,
) -> dict[str, Any]:
    """``predictions[i]``: (track id, BOX7) of frame i's predicted boxes of ``class_name``."""
    import motmetrics as mm

    if len(predictions) != len(sequence.frames):
        raise ValueError(f"{sequence.name}: {len(predictions)} frames of predictions for {len(sequence.frames)} frames")
    acc = mm.MOTAccumulator(auto_id=True)
    gt_ids: dict[str, int] = {}
    hyp_ids: dict[str, int] = {}
    for frame, preds in zip(sequence.frames, predictions, strict=True):
        gts = [a for a in frame.annotations if a.label == class_name]
        g = np.array([a.box[:2] for a in gts]).reshape(-1, 2)
        p = np.array([b[:2] for _, b in preds]).reshape(-1, 2)
        d = np.sqrt(((g[:, None] - p[None]) ** 2).sum(-1)) if len(g) and len(p) else np.zeros((len(g), len(p)))
        d = np.where(d < max_dist, d, np.nan)
        # motmetrics keeps ids in float columns: map every id to an integer first
        acc.update(
            [gt_ids.setdefault(a.instance_id, len(gt_ids)) for a in gts],
            [hyp_ids.setdefault(str(t), len(hyp_ids)) for t, _ in preds],
            d,
        )
    mh = mm.metrics.create()
    names = ["mota", "motp", "idf1", "num_switches", "num_false_positives", "num_misses", "recall", "precision", "num_objects"]
    df = mh.compute(acc, metrics=names, name="all")
    row = df.loc["all"]

    def f(v):
        v = float(v)
        return None if not np.isfinite(v) else v

    return {
        "mota": f(row["mota"]),
        "motp": f(row["motp"]),
        "idf1": f(row["idf1"]),
        "ids": int(row["num_switches"]),
        "fp": int(row["num_false_positives"]),
        "fn": int(row["num_misses"]),
        "recall": f(row["recall"]),
        "precision": f(row["precision"]),
        "gt": int(row["num_objects"]),
    }
