"""Detections: loading detection-results files and the monocular-detector simulator."""
