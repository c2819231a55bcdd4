"""blinr: explainable multi-object tracking by inverse neural rendering.

Data flows one way: sequence -> detections -> fit -> track -> evaluate / explain / Blender.
Conventions (frames, units, box layout) live in :mod:`blinr.frames`.
"""

__version__ = "0.1.0"
