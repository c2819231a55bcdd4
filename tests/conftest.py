"""Shared test fixtures: paths to the real data beside the checkout (never copied in)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("BLINR_SHARED_DATA", REPO.parent / "shared" / "data"))


def _data_dir(rel: str) -> Path:
    path = SHARED_DATA / rel
    if not path.is_dir():
        pytest.skip(f"real data not found at {path} (set BLINR_SHARED_DATA to the folder holding {rel})")
    return path


@pytest.fixture(scope="session")
def nuscenes_scene_dir() -> Path:
    """nuScenes scene-0916 in nuScenes layout (tables under v1.0-mini)."""
    return _data_dir("nuscenes/scene-0916")


@pytest.fixture(scope="session")
def kitti_mini_dir() -> Path:
    """KITTI tracking sequences 0001 and 0016 (labels, calib, detections, 3 images each)."""
    return _data_dir("kitti-tracking-mini")


@pytest.fixture(scope="module")
def small_sequence_dir(tmp_path_factory) -> Path:
    """A small blinr sequence folder: synthetic street, 6 frames at 192x108, simulated detections."""
    from blinr.datasets.sequence import write_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.synthetic import make_scenario, make_sequence

    folder = tmp_path_factory.mktemp("seq")
    seq = make_sequence(make_scenario(seed=0, frames=6, width=192, height=108), folder / "images")
    write_sequence(folder, seq, simulate_detections(seq, seed=0))
    return folder
