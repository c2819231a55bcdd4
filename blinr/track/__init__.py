"""Tracking: 3D IoU, Kalman models, affinity, the INR tracker and the AB3DMOT baseline.

Input per frame: a list of :class:`blinr.track.types.Observation`.
"""

from blinr.track.types import Observation

__all__ = ["Observation"]
