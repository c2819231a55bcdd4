"""Determinism (issue #13, Build 4): ``blinr track sequence --method inr`` run twice gives byte-identical run folders,
and 1 vs 2 torch threads give the same tracks.

blinr has no thread option for ``blinr track``: torch uses ``OMP_NUM_THREADS`` threads (default: one per core),
and blinr only sets ``OMP_WAIT_POLICY=PASSIVE`` (blinr/__init__.py). The runs here set ``OMP_NUM_THREADS``.
Each run has its own working directory and the same relative ``--out``, so ``run.json``'s ``command_line`` is
the same. The fields that are wall-clock times: ``run.json``'s ``created`` and ``timing/NNNNNN.json``'s
``fit_s``, ``track_s`` and ``joint_s`` (frame records' ``timestamp`` is the frame's time in the sequence: data).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from runfolder_files import run_folder_files

N_FRAMES = 6
# 1 vs 2 threads: float32 reductions split differently; the fits amplify last-bit differences over their steps
# (measured on 2 Xeon cores: fitted boxes 0.043, latents 0.90, tracked boxes 0.040 apart at most; ids the same)
BOX_TOL = 0.1  # metres (and radians for yaw)
LATENT_TOL = 1.5


@pytest.fixture(scope="module")
def sequence_dir(small_sequence_dir) -> Path:
    """The shared 6-frame synthetic sequence (tests/conftest.py)."""
    return small_sequence_dir


@pytest.fixture(scope="module")
def track(sequence_dir, tmp_path_factory):
    """``track(name, threads)``: the run folder of ``blinr track sequence --method inr`` with that many torch
    threads (each name runs once)."""
    runs: dict[str, Path] = {}

    def run(name: str, threads: int) -> Path:
        if name not in runs:
            cwd = tmp_path_factory.mktemp(name)
            env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
            cmd = [sys.executable, "-m", "blinr.cli", "track", "sequence", "--path", str(sequence_dir), "--method", "inr",
                   "--out", "run"]
            p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
            assert p.returncode == 0, p.stderr[-3000:]
            runs[name] = cwd / "run"
        return runs[name]

    return run


def test_the_same_command_twice_gives_byte_identical_run_folders(track):
    a, b = run_folder_files(track("a", 2)), run_folder_files(track("b", 2))
    assert {"run.json", "tracking_results.json", *(f"frames/{i:06d}.json" for i in range(N_FRAMES))} <= set(a)
    assert any(k.startswith("patches/") for k in a)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def _tracks(run: Path) -> tuple[list, list, list]:
    """Per frame: track ids with boxes (every track of the record), fitted boxes with latents, reported results."""
    records = [json.loads(p.read_text()) for p in sorted((run / "frames").glob("*.json"))]
    tracks = [[(t["track_id"], t["state"], np.array(t["box"])) for t in r["tracks"]] for r in records]
    fits = [[(f["detection_index"], np.array(f["box"]), np.array(f["w_shape"] + f["w_texture"])) for f in r["fits"]]
            for r in records]
    res = json.loads((run / "tracking_results.json").read_text())["results"]
    reported = [[(b["tracking_id"], np.array(b["translation"] + b["size"])) for b in res[k]] for k in sorted(res)]
    return tracks, fits, reported


def _box_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference of two BOX7 (yaw wrapped to [-pi, pi))."""
    d = np.abs(a - b)
    d[6] = abs((a[6] - b[6] + np.pi) % (2 * np.pi) - np.pi)
    return float(d.max())


def test_one_and_two_threads_give_the_same_tracks(track):
    t1, f1, r1 = _tracks(track("one", 1))
    t2, f2, r2 = _tracks(track("a", 2))
    assert len(t1) == len(t2) == N_FRAMES
    assert [[(i, s) for i, s, _ in f] for f in t1] == [[(i, s) for i, s, _ in f] for f in t2]  # ids and states
    assert [[i for i, _ in f] for f in r1] == [[i for i, _ in f] for f in r2]
    assert [[d for d, _, _ in f] for f in f1] == [[d for d, _, _ in f] for f in f2]
    box = max(_box_diff(a[2], b[2]) for fa, fb in zip(t1, t2, strict=True) for a, b in zip(fa, fb, strict=True))
    fit_box = max(_box_diff(a[1], b[1]) for fa, fb in zip(f1, f2, strict=True) for a, b in zip(fa, fb, strict=True))
    latent = max(np.abs(a[2] - b[2]).max() for fa, fb in zip(f1, f2, strict=True) for a, b in zip(fa, fb, strict=True))
    rep = max(np.abs(a[1] - b[1]).max() for fa, fb in zip(r1, r2, strict=True) for a, b in zip(fa, fb, strict=True))
    print(f"\n1 vs 2 threads: track boxes {box:.3g}, fitted boxes {fit_box:.3g}, latents {latent:.3g}, results {rep:.3g}")
    assert max(box, fit_box, rep) <= BOX_TOL and latent <= LATENT_TOL
