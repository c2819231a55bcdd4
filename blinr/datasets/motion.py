"""Ground-truth motion of annotated objects: velocities by central differences over the frames they are annotated in."""

from __future__ import annotations

import numpy as np

from blinr.datasets.types import Sequence


def annotation_velocities(sequence: Sequence, label: str | None = "car") -> dict[tuple[int, str], np.ndarray]:
    """Bird's-eye velocity (vx, vy), m/s in the world frame, of every annotation of ``label`` (None: every class),
    keyed by (frame index, instance id): the centre's displacement between the neighbouring frames where the instance
    is annotated (one-sided at its first and last; zero for an instance annotated once)."""
    where: dict[str, dict[int, np.ndarray]] = {}
    times = {f.index: f.timestamp for f in sequence.frames}
    for f in sequence.frames:
        for a in f.annotations:
            if label is None or a.label == label:
                where.setdefault(a.instance_id, {})[f.index] = np.asarray(a.box[:2], dtype=float)
    out = {}
    for inst, pos in where.items():
        idx = sorted(pos)
        for k, i in enumerate(idx):
            lo, hi = idx[max(k - 1, 0)], idx[min(k + 1, len(idx) - 1)]
            dt = times[hi] - times[lo]
            out[(i, inst)] = (pos[hi] - pos[lo]) / dt if dt > 0 else np.zeros(2)
    return out
