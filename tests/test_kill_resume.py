"""Kill and resume (issue #13, Build 3): SIGKILL a blinr command at seeded random points in time, rerun the same
command, and get exactly what an uninterrupted run gives.

Each test runs the command once uninterrupted (the reference), noting when its progress markers appear (frame
records, checkpoints), then KILLS times: start the command in a fresh folder, SIGKILL it a random time after its
own first marker (stratum k of [0, 0.95 x the reference's first-to-last-marker time], seeded: anchored on the
run's own first marker, so that a slower start on a shared machine does not push the kills past the end), rerun
it to completion and compare.
Every command runs in its own working directory with the same relative ``--out``, so that ``run.json``'s
``command_line`` is the same; only its ``created`` time may differ.
"""

from __future__ import annotations

import json
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from runfolder_files import run_folder_files

pytestmark = pytest.mark.slow

KILLS = 10  # per command
MIN_MID_RUN = 7  # of KILLS: kills that must land between the first and the last progress marker
BLINR = [sys.executable, "-m", "blinr.cli"]


@dataclass
class Outcome:
    rc: int | None  # None: killed
    seconds: float  # when it ended or was killed
    marks: list[tuple[float, Any]] = field(default_factory=list)  # (time, progress) whenever the progress changed


def _run(cmd: list[str], cwd: Path, progress: Callable[[Path], Any],
         kill: tuple[Callable[[Any], bool], float] | None = None, timeout: float = 900) -> Outcome:
    """Run ``cmd`` in ``cwd`` polling ``progress(cwd)``; with ``kill=(started, after)``, SIGKILL it ``after`` seconds
    after ``started(progress)`` first holds."""
    cwd.mkdir(parents=True, exist_ok=True)
    with open(cwd / "log.txt", "ab") as log:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)
        marks: list[tuple[float, Any]] = []
        anchor = None
        try:
            while proc.poll() is None:
                now = time.perf_counter() - t0
                p = progress(cwd)
                if not marks or marks[-1][1] != p:
                    marks.append((now, p))
                if kill is not None and anchor is None and kill[0](p):
                    anchor = now
                if anchor is not None and now >= anchor + kill[1]:
                    proc.send_signal(signal.SIGKILL)
                    proc.wait()
                    return Outcome(None, now, marks)
                if now > timeout:
                    raise TimeoutError(f"{cmd} ran over {timeout} s")
                time.sleep(0.02)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    seconds = time.perf_counter() - t0
    marks.append((seconds, progress(cwd)))
    if proc.returncode != 0:
        raise AssertionError(f"{cmd} exited {proc.returncode}:\n{(cwd / 'log.txt').read_text()[-3000:]}")
    return Outcome(proc.returncode, seconds, marks)


def _window(ref: Outcome, started: Callable[[Any], bool], finished: Callable[[Any], bool]) -> tuple[float, float]:
    """Times of the reference's first progress marker and of its last one."""
    t_first = next(t for t, p in ref.marks if started(p))
    t_last = next(t for t, p in ref.marks if finished(p))
    assert t_last > t_first, ref.marks
    return t_first, t_last


def _kill_times(window: tuple[float, float], seed: int, n: int = KILLS) -> list[float]:
    """``n`` delays after the first marker spread over 0.95 x ``window``'s length: one drawn uniformly in each of
    ``n`` equal strata, in shuffled order."""
    rng = random.Random(seed)
    span = 0.95 * (window[1] - window[0])
    times = [(k + rng.random()) / n * span for k in range(n)]
    rng.shuffle(times)
    return times


# fields of a run folder that are wall-clock times (file pattern -> top-level keys), the only ones not compared


def _assert_same(ref: dict[str, bytes], got: dict[str, bytes], what: str) -> None:
    assert sorted(got) == sorted(ref), f"{what}: files differ: only in ref {sorted(set(ref) - set(got))}, " \
                                       f"only in resumed {sorted(set(got) - set(ref))}"
    differ = [k for k in ref if ref[k] != got[k]]
    assert not differ, f"{what}: not byte-identical to the uninterrupted run: {differ}"


def _report(name: str, ref: Outcome, window: tuple[float, float], kills: list[dict[str, Any]], t0: float,
            min_mid: int = MIN_MID_RUN) -> None:
    mid = sum(k["mid_run"] for k in kills)
    print(f"\n{name}: reference {ref.seconds:.1f} s, kill window {window[0]:.1f}-{window[1]:.1f} s, "
          f"{mid}/{len(kills)} kills mid-run, test {time.perf_counter() - t0:.0f} s")
    for k in kills:
        tag = " (mid-run)" if k["mid_run"] else ""
        print(f"  kill {k['after']:.2f} s after the first marker ({k['at']:.2f} s): {k['state']}{tag}")
    assert mid >= min_mid, f"only {mid} of {len(kills)} kills landed mid-run: {kills}"


# ------------------------------------------------------------------------------------------------ blinr track sequence
N_FRAMES = 6


@pytest.fixture(scope="module")
def sequence_dir(small_sequence_dir) -> Path:
    """The shared 6-frame synthetic sequence (tests/conftest.py)."""
    return small_sequence_dir


def _frame_records(folder: Path) -> int:
    d = folder / "frames"
    return len([p for p in d.iterdir() if p.name[0].isdigit() and p.suffix == ".json"]) if d.is_dir() else 0


def test_track_sequence_inr_resumes_byte_identical(sequence_dir, tmp_path):
    t0 = time.perf_counter()
    cmd = [*BLINR, "track", "sequence", "--path", str(sequence_dir), "--method", "inr", "--out", "run"]
    records = lambda cwd: _frame_records(cwd / "run")  # noqa: E731
    ref = _run(cmd, tmp_path / "ref", records)
    want = run_folder_files(tmp_path / "ref" / "run")
    assert "tracking_results.json" in want and sum(k.startswith("frames/") for k in want) == N_FRAMES
    window = _window(ref, lambda n: n >= 1, lambda n: n >= N_FRAMES)
    kills = []
    for k, after in enumerate(_kill_times(window, seed=13)):
        cwd = tmp_path / f"kill{k}"
        got = _run(cmd, cwd, records, kill=(lambda n: n >= 1, after))
        at = got.seconds
        n = _frame_records(cwd / "run")
        done = (cwd / "run" / "tracking_results.json").exists()
        kills.append({"at": at, "after": after, "state": "finished" if got.rc == 0 else f"{n} of {N_FRAMES} frame records",
                      "mid_run": got.rc is None and 1 <= n < N_FRAMES})
        _run(cmd, cwd, records)  # resume (a finished run: recomputes nothing, rewrites the same results)
        _assert_same(want, run_folder_files(cwd / "run"), f"kill {k} at {at:.2f} s ({n} records, results {done})")
        shutil.rmtree(cwd)
    _report("track sequence --method inr", ref, window, kills, t0)


# ------------------------------------------------------------------------------------------------ blinr prior train
STEPS, CKPT_EVERY = 100, 10


def _ckpt_version(cwd: Path) -> tuple[int | None, bool]:
    """(mtime of out/checkpoint.pt or None, out/prior.pt written): changes whenever a checkpoint is written."""
    ck = cwd / "out" / "checkpoint.pt"
    try:
        m = ck.stat().st_mtime_ns
    except FileNotFoundError:
        m = None
    return m, (cwd / "out" / "prior.pt").exists()


def _weights(cwd: Path) -> dict[str, Any]:
    import torch

    w = torch.load(cwd / "out" / "prior.pt", map_location="cpu", weights_only=True)
    ck = torch.load(cwd / "out" / "checkpoint.pt", map_location="cpu", weights_only=True)
    meta = {k: v for k, v in w["meta"].items() if k not in ("train_minutes", "data_minutes")}
    return {"config": w["config"], "meta": meta, "state": w["state"], "ckpt_G": ck["G"], "ckpt_opt": ck["opt"]["state"],
            "step": ck["step"]}


def _assert_tensors_equal(a: dict, b: dict, what: str) -> None:
    import torch

    assert sorted(a) == sorted(b), what
    for k in a:
        if isinstance(a[k], dict):
            _assert_tensors_equal(a[k], b[k], f"{what}.{k}")
        elif isinstance(a[k], torch.Tensor):
            assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), f"{what}.{k} differs"
        else:
            assert a[k] == b[k], f"{what}.{k}: {a[k]!r} != {b[k]!r}"


def test_prior_train_resumes_to_identical_weights(tmp_path):
    import torch

    t0 = time.perf_counter()
    cmd = [*BLINR, "prior", "train", "--out", "out", "--n-train", "24", "--steps", str(STEPS), "--batch", "8",
           "--ckpt-every", str(CKPT_EVERY), "--no-progress"]
    ref = _run(cmd, tmp_path / "ref", _ckpt_version)
    want = _weights(tmp_path / "ref")
    assert want["step"] == STEPS
    # from the first checkpoint (step CKPT_EVERY) to the last change of checkpoint.pt (step STEPS, just before prior.pt)
    written = [t for (t, (m, _)), (_, (m0, _)) in zip(ref.marks[1:], ref.marks, strict=False) if m is not None and m != m0]
    window = (written[0], written[-1])
    kills = []
    for k, after in enumerate(_kill_times(window, seed=14)):
        cwd = tmp_path / f"kill{k}"
        got = _run(cmd, cwd, _ckpt_version, kill=(lambda p: p[0] is not None, after))
        at = got.seconds
        ck = cwd / "out" / "checkpoint.pt"
        step = torch.load(ck, map_location="cpu", weights_only=True)["step"] if ck.exists() else 0
        finished = (cwd / "out" / "prior.pt").exists()
        kills.append({"at": at, "after": after, "state": "finished" if finished else f"checkpoint at step {step}",
                      "mid_run": got.rc is None and 0 < step < STEPS})
        if not finished:  # a finished run refuses to overwrite its prior.pt (--overwrite); nothing to resume
            _run(cmd, cwd, _ckpt_version)
        _assert_tensors_equal(want, _weights(cwd), f"kill {k} at {at:.2f} s (step {step})")
        logged = [json.loads(line)["step"] for line in (cwd / "out" / "train_log.jsonl").read_text().splitlines()]
        assert logged == sorted(set(logged)), f"kill {k}: the training log repeats steps after the resume"
        shutil.rmtree(cwd)
    _report("prior train", ref, window, kills, t0)


# ------------------------------------------------------------------------------------------------ blinr demo
DEMO_FRAMES = 3
DEMO_KILLS = 5  # each demo run is ~20-30 s on a shared 2-core machine


def _demo_records(cwd: Path) -> int:
    return sum(_frame_records(cwd / "D" / m) for m in ("ab3dmot", "inr"))


def test_demo_resumes_to_the_same_metrics_and_run_folders(tmp_path):
    t0 = time.perf_counter()
    cmd = [*BLINR, "demo", "--out", "D", "--frames", str(DEMO_FRAMES), "--size", "192x108"]
    ref = _run(cmd, tmp_path / "ref", _demo_records)
    times = ("ab3dmot_s", "inr_s", "total_s", "resumed")  # this invocation's timings, and whether it resumed

    def outputs(cwd: Path) -> tuple[dict[str, bytes], dict[str, Any]]:
        d = cwd / "D"
        files = {}
        for sub in ("ab3dmot", "inr", "images"):
            files.update({f"{sub}/{k}": v for k, v in run_folder_files(d / sub).items()})
        for name in ("metrics.json", "detections.json", "demo.json"):
            files[name] = (d / name).read_bytes()
        summary = json.loads((d / "summary.json").read_text())
        return files, {k: v for k, v in summary.items() if k not in times}

    want_files, want_summary = outputs(tmp_path / "ref")
    assert "inr_amota" in want_summary and sum(k.startswith("inr/frames/") for k in want_files) == DEMO_FRAMES
    total = 2 * DEMO_FRAMES
    window = _window(ref, lambda n: n >= 1, lambda n: n >= total)
    kills = []
    for k, after in enumerate(_kill_times(window, seed=15, n=DEMO_KILLS)):
        cwd = tmp_path / f"kill{k}"
        got = _run(cmd, cwd, _demo_records, kill=(lambda n: n >= 1, after))
        at = got.seconds
        n = _demo_records(cwd)
        finished = (cwd / "D" / "summary.json").exists()
        kills.append({"at": at, "after": after, "state": "finished" if finished else f"{n} of {total} frame records",
                      "mid_run": got.rc is None and 1 <= n < total})
        _run(cmd, cwd, _demo_records)
        files, summary = outputs(cwd)
        _assert_same(want_files, files, f"kill {k} at {at:.2f} s ({n} records)")
        assert summary == want_summary, f"kill {k} at {at:.2f} s: summary {summary} != {want_summary}"
        if not finished and (cwd / "D" / "images").is_dir():
            assert json.loads((cwd / "D" / "summary.json").read_text())["resumed"] is True
        shutil.rmtree(cwd)
    _report("demo", ref, window, kills, t0, min_mid=DEMO_KILLS - 1)
