"""``blinr report``: a run folder as a static HTML report you can look at (docs/report.md).

A summary with metrics and time per stage, a track timeline with identity switches, fragmentations and
false tracks marked, and per frame the camera mosaic with the fitted renders over the photos, a
bird's-eye view, every tracking decision and every object's optimisation strip.
"""

from blinr.report.build import Report, build_report

__all__ = ["Report", "build_report"]
