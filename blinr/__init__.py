"""blinr: explainable multi-object tracking by inverse neural rendering.

Data flows one way: sequence -> detections -> fit -> track -> evaluate / explain / Blender.
Conventions (frames, units, box layout) live in :mod:`blinr.frames`.
"""

import os

# OpenMP threads that sleep instead of spinning while they wait: on a busy 2-core machine torch's spinning
# threads made `blinr demo` take 200 s instead of 31 s (idle: 14-15 s either way; docs/benchmarks.md). It
# takes effect when blinr is imported before torch (the CLI, and every blinr module, import torch after
# this); a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
