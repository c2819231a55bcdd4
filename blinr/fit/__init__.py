"""Inverse-rendering fitter (paper sections 3.1-3.2): scene rendering, losses, schedules.

``fit_frame(frame, detections, images=None, config=None, prior=None) -> list[FitResult]``."""

from __future__ import annotations

from blinr.fit.fitter import FitConfig, FitInputError, FitResult, fit_frame, initial_latents, load_image
from blinr.fit.schedule import PRESETS, make_schedule

__all__ = ["FitConfig", "FitInputError", "FitResult", "PRESETS", "fit_frame", "initial_latents", "load_image", "make_schedule"]
