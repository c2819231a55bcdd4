"""Joint fit of a window of keyframes: each object is fitted once over every view of several frames.

A parked car stands at one world pose in every frame of the window, and its photos are taken from the ego's
successive positions (2-3 m apart per keyframe on nuScenes) and often by two cameras. So the window is one frame
with many cameras: :func:`window_frame` gathers every camera of the window's frames into one :class:`Frame`
(each camera renamed ``NAME@FRAME_INDEX``, its own calibration, ego pose and photo), and the per-frame fitter
(:func:`blinr.fit.fitter.prepare_fit` / ``optimise`` / ``collect``) then optimises one w_S, one w_T, one scale and
one pose per object against all of its views at once, with the objects of the window drawn together (they occlude
one another in every view). A moving object is not at one pose in the window: the caller passes only parked ones.

What is optimised is set by :class:`FitConfig` (``JointConfig.fit`` overrides). By default only the latents: the
pose and scale stay at the caller's box (the track's fused one). On scene-0916, moving them made the fused parked
boxes worse (centre 0.180 -> 0.242 m, size 6.6 -> 7.8 %, heading 1.5 -> 1.7 deg, docs/benchmarks.md "Joint fit"),
and a free depth made a 4-frame joint fit from the detections 0.51 -> 0.64-0.86 m: on real photos the prior's
render does not yet resemble the car well enough to place it better than the geometry does. The latents start
from the caller's (the track's), so the colour pre-fit is short.

Frames and boxes: world = nuScenes global (z up), BOX7 (x, y, z, l, w, h, yaw) (:mod:`blinr.frames`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from blinr.datasets.types import Detection, Frame
from blinr.fit.fitter import FitConfig, FitResult, FrameFits, collect, optimise, prepare_fit

SEPARATOR = "@"
# the joint fit's default: the latents over every view at the track's fused pose (a 20-iteration colour pre-fit from
# the track's latents, then shape); pose and scale fixed, since moving them made scene-0916's parked boxes worse
FIXED_POSE: dict[str, Any] = {"prefit_iters": 20, "lr": {"rotation": 0.0, "translation": 0.0, "depth": 0.0, "scale": 0.0}}


@dataclass
class JointConfig:
    """When and how a tracker's parked tracks are fitted jointly over a window of keyframes.

    Every ``every`` keyframes, the window is the last ``window`` keyframes taken ``stride`` apart (the latest
    included): ``stride`` > 1 widens the baseline for the same cost. A track is fitted when it is parked and was
    observed in at least ``min_frames`` of the window's frames. ``fit``: FitConfig fields that differ from the
    per-frame fit's (default :data:`FIXED_POSE`: a 20-iteration colour pre-fit, since the latents start from the
    track's, and the pose and scale fixed at the track's fused box). ``associate``: association compares the joint
    fit's latents from then on, instead of the running average of the track's per-frame fits (off: on scene-0916 it
    changed AMOTA by -0.004 to +0.003 over 4 detection sets and raised IDS on one, 38 -> 43; docs/benchmarks.md).
    The cost is about window / every of the per-frame fits' (docs/benchmarks.md "Joint fit")."""

    window: int = 3
    stride: int = 2
    every: int = 6
    min_frames: int = 2
    associate: bool = False
    fit: dict[str, Any] = field(default_factory=lambda: dict(FIXED_POSE))

    def __post_init__(self) -> None:
        if not isinstance(self.associate, bool):
            raise ValueError(f"JointConfig.associate must be true or false, got {self.associate!r}")
        for name in ("window", "stride", "every", "min_frames"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"JointConfig.{name} must be an integer >= 1, got {v!r}")
        if self.min_frames > self.window:
            raise ValueError(f"JointConfig.min_frames ({self.min_frames}) must be <= window ({self.window})")
        known = {f.name for f in dataclasses.fields(FitConfig)}
        bad = sorted(set(self.fit) - known)
        if bad:
            raise ValueError(f"JointConfig.fit: unknown FitConfig field(s) {', '.join(bad)}")

    @property
    def span(self) -> int:
        """Keyframes from the window's first frame to its last, both included."""
        return (self.window - 1) * self.stride + 1


@dataclass
class JointFit:
    """One object's joint fit: ``result``, the fitter's :class:`blinr.fit.fitter.FitResult` of it over the whole
    window (box BOX7 in the world, scale, latents, embedding, losses; ``fitted`` False with ``skip_reason`` where it
    was not optimised); ``views``: per view the frame index, the camera name, the projected box area and the mean
    squared RGB residual inside the object's own mask (``residual``, None where it covers no pixel); the photo patch
    and the render over it of every view (``view_photos``, ``view_renders``: (S, S, 3) each, in ``views`` order) for
    the explanation."""

    result: FitResult
    views: list[dict[str, Any]] = field(default_factory=list)
    view_photos: list[np.ndarray] = field(default_factory=list)
    view_renders: list[np.ndarray] = field(default_factory=list)

    @property
    def fitted(self) -> bool:
        return self.result.fitted

    @property
    def embedding(self) -> np.ndarray | None:
        return self.result.embedding


def window_frame(frames: Sequence[Frame]) -> Frame:
    """One Frame holding every camera of ``frames``, renamed ``NAME@INDEX`` (see :func:`split_camera`), with the
    last frame's index, timestamp, token and ego pose."""
    if not frames:
        raise ValueError("window_frame: no frames")
    cams = [dataclasses.replace(c, name=f"{c.name}{SEPARATOR}{f.index}") for f in frames for c in f.cameras]
    return dataclasses.replace(frames[-1], cameras=cams, annotations=[])


def split_camera(name: str) -> tuple[str, int]:
    """(camera name, frame index) of a window camera named by :func:`window_frame`."""
    cam, _, index = name.rpartition(SEPARATOR)
    if not cam or not index.lstrip("-").isdigit():
        raise ValueError(f"{name!r} is not a window camera name (NAME{SEPARATOR}FRAME_INDEX)")
    return cam, int(index)


def fit_window(frames: Sequence[Frame], boxes: Sequence[np.ndarray], config: FitConfig, prior,
               latents: Sequence[np.ndarray | None] | None = None, label: str = "car") -> list[JointFit]:
    """Fit every object (``boxes``, BOX7 in the world, one pose for the whole window) over all its views in
    ``frames``; ``latents``: per object the [w_S, w_T] to start from (None: the fitter's own start). One
    :class:`JointFit` per box, in order."""
    dets = [Detection(box=np.asarray(b, dtype=float), score=1.0, label=label) for b in boxes]
    problem = prepare_fit(window_frame(frames), dets, None, config, prior)
    if isinstance(problem, FrameFits):  # nothing to optimise
        return [JointFit(r) for r in problem]
    if latents is not None:
        _start_from(problem, latents)
    optimise(problem)
    collect(problem)
    out = [JointFit(r) for r in problem.results]
    _view_records(problem, out)
    for jf in out:
        if not jf.fitted:
            jf.views, jf.view_photos, jf.view_renders = [], [], []
    return out


def _start_from(problem, latents: Sequence[np.ndarray | None]) -> None:
    """Put each kept object's given [w_S, w_T] into the fitter's start (objects without one keep the default)."""
    ws, wt = problem.objs.params["shape"], problem.objs.params["texture"]
    for j, k in enumerate(problem.keep):
        lat = latents[problem.todo[k]]
        if lat is None:
            continue
        lat = torch.as_tensor(np.asarray(lat, dtype=np.float32))
        if lat.numel() != ws.shape[1] + wt.shape[1]:
            raise ValueError(f"fit_window: latents[{problem.todo[k]}] has {lat.numel()} numbers, the prior takes "
                             f"{ws.shape[1]} + {wt.shape[1]}")
        ws[j], wt[j] = lat[: ws.shape[1]], lat[ws.shape[1]:]


def _view_records(problem, out: list[JointFit]) -> None:
    """Every view's frame, camera and own-mask RGB residual, its photo and its render over the photo, into ``out``."""
    vs, rend = problem.vs, problem.final_render
    own = rend.own.float()  # (B, S, S)
    err = ((rend.rgb - vs.photo) ** 2).mean(1)  # (B, S, S)
    px = own.sum((1, 2))
    resid = (err * own).sum((1, 2)) / px.clamp_min(1.0)
    over = rend.rgb + (1.0 - rend.alpha) * vs.photo
    for vi, v in enumerate(vs.views):
        jf = out[problem.todo[problem.keep[v.obj]]]
        cam, frame = split_camera(problem.cams[v.cam].name)
        jf.views.append({"frame_index": frame, "camera": cam, "visible_px": round(float(v.visible_px), 1),
                         "residual": None if px[vi] < 1 else round(float(resid[vi]), 6)})
        jf.view_photos.append(vs.photo[vi].permute(1, 2, 0).numpy().copy())
        jf.view_renders.append(over[vi].permute(1, 2, 0).numpy().copy())
