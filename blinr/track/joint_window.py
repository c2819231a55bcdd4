"""The joint fit of a tracker's parked tracks over a sliding window of keyframes (:mod:`blinr.fit.joint`).

After each tracker step, :class:`JointWindow` keeps the frame and the tracks it observed. Every ``every`` keyframes
it fits every parked track observed in at least ``min_frames`` of the window's frames, all of them together, once
over all of their views, from the track's latents and fused box (the track's one pose while parked). The joint fit's
latents are the track's one shape and texture: the car the Blender replay draws for the track, and, with
``JointConfig.associate``, what association compares instead of the running average of single views. The track's
box stays the fused one (the joint fit's photometric centre and size were not better than the geometric estimate on
real photos, docs/benchmarks.md "Joint fit").

Each joint fit is one entry of the frame record's ``joint_fits`` (docs/run_format.md): a resumed run reads them
back (:meth:`JointWindow.replay`) instead of fitting again.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from blinr.datasets.types import Frame
from blinr.fit.joint import JointConfig, JointFit
from blinr.scene import Camera

WindowFitFn = Callable[[list[Frame], list[np.ndarray], list[np.ndarray | None]], list[JointFit]]


class JointWindow:
    """The window's frames and observed tracks, and the joint fits due after a tracker step."""

    def __init__(self, config: JointConfig, fit_fn: WindowFitFn | None):
        self.config = config
        self.fit_fn = fit_fn
        self.frames: deque[Frame] = deque(maxlen=config.span)
        self.observed: deque[set[int]] = deque(maxlen=config.span)
        self.steps = 0

    def push(self, frame: Frame, cameras: Sequence[Camera], result) -> None:
        """Keep ``frame`` (with the cameras tracked) and the ids of the tracks a detection updated in it."""
        self.frames.append(dataclasses.replace(frame, cameras=list(cameras), annotations=[]))
        self.observed.append({t.track_id for t in result.tracks if t.state == "tracked" and t.detection_index is not None})
        self.steps += 1

    def window(self) -> list[int]:
        """Indices into the kept frames of the window's frames (oldest first), or [] when no joint fit is due."""
        cfg = self.config
        if self.steps % cfg.every or len(self.frames) < cfg.span:
            return []
        return list(range(len(self.frames) - 1, -1, -cfg.stride))[: cfg.window][::-1]

    def due(self, tracker, idx: Sequence[int]) -> list:
        """The tracks to fit: parked, observed in this frame and in at least ``min_frames`` of the window's frames."""
        seen = [self.observed[i] for i in idx]
        return [t for t in tracker.tracks
                if t.fusion is not None and t.fusion.motion.mode == "parked" and t.state == "tracked"
                and sum(t.track_id in s for s in seen) >= self.config.min_frames]

    def after_step(self, tracker, frame: Frame, cameras: Sequence[Camera], result
                   ) -> tuple[list[int], list[tuple[int, JointFit]]]:
        """Push the frame; when a joint fit is due, run it and give each fitted track its latents. Returns the
        window's frame indices and the (track id, joint fit) pairs, fitted or not (both empty: none was due)."""
        self.push(frame, cameras, result)
        idx = self.window()
        tracks = self.due(tracker, idx) if idx else []
        if not tracks or self.fit_fn is None:
            return [], []
        frames = [self.frames[i] for i in idx]
        fits = self.fit_fn(frames, [t.kf.box.copy() for t in tracks], [t.embedding for t in tracks])
        if self.config.associate:
            for t, jf in zip(tracks, fits, strict=True):
                adopt(t, jf.embedding if jf.fitted else None)
        return [f.index for f in frames], [(t.track_id, jf) for t, jf in zip(tracks, fits, strict=True)]

    def replay(self, tracker, frame: Frame, cameras: Sequence[Camera], result, records: Sequence[dict[str, Any]]) -> None:
        """A resumed frame: push it and, with ``associate``, give the tracks the latents of its stored joint fits."""
        self.push(frame, cameras, result)
        if not self.config.associate:
            return
        by_id = {t.track_id: t for t in tracker.tracks}
        for rec in records:
            t = by_id.get(int(rec["track_id"]))
            if t is not None and rec.get("w_shape") is not None:
                adopt(t, np.concatenate([np.asarray(rec["w_shape"], float), np.asarray(rec["w_texture"], float)]))


def adopt(track, embedding: np.ndarray | None) -> None:
    """The track holds ``embedding`` (a joint fit's [w_S, w_T]) as its latent from now on."""
    if embedding is not None:
        track.embedding = np.asarray(embedding, dtype=float).copy()


def joint_record(track_id: int, jf: JointFit, frames: Sequence[int], strip: str | None = None) -> dict[str, Any]:
    """The frame record's entry of one joint fit (docs/run_format.md ``joint_fits``)."""
    def nums(a):
        return None if a is None else [float(v) for v in np.asarray(a).reshape(-1)]

    r = jf.result
    return {"track_id": int(track_id), "frames": [int(f) for f in frames], "fitted": bool(r.fitted),
            "skip_reason": r.skip_reason or None, "box_init": nums(r.box_init), "box": nums(r.box), "scale": r.scale,
            "w_shape": nums(r.w_shape), "w_texture": nums(r.w_texture), "loss": float(r.losses[-1]) if r.losses else None,
            "views": jf.views, "strip": strip}
