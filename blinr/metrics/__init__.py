"""Evaluation: nuScenes TrackingEvaluation wrapper (and KITTI / motmetrics helpers)."""
