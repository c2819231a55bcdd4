"""Scale-out: many scenes on the local pool and on a local Ray head; a worker killed mid-task; merged
submissions byte-identical to a sequential single-process run; a rerun recomputes nothing."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from blinr.cli import main
from blinr.io import atomic_write_json
from blinr.scale.many import RESULTS, merge_submissions, run_many
from blinr.scale.scheduler import Task, threads_per_worker


@pytest.fixture(scope="module")
def sequences(tmp_path_factory) -> list[Path]:
    """Two small synthetic sequence folders with detections."""
    from blinr.datasets.sequence import write_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.synthetic import make_scenario, make_sequence

    root = tmp_path_factory.mktemp("scale_seqs")
    out = []
    for name, seed in (("syn1", 1), ("syn2", 2)):
        seq = make_sequence(make_scenario(seed, frames=4, width=160, height=90), root / name / "images")
        write_sequence(root / name, seq, simulate_detections(seq, seed=0))
        out.append(root / name)
    return out


def _tasks(out: Path, sequences: list[Path], scene_dir: Path) -> list[Task]:
    """Scene-0916 CAM_FRONT keyframes 0:3 and two synthetic sequences, INR (fitting, so a task lasts)."""
    tasks = []
    run = out / "scenes" / "scene-0916"
    tasks.append(Task("scene-0916", ("track", "nuscenes", "--dataroot", str(scene_dir), "--scene", "scene-0916", "--detections",
                                     str(scene_dir / "detections" / "centerpoint_val.json"), "--cameras", "CAM_FRONT",
                                     "--frames", "0:3", "--method", "inr", "--out", str(run)), run / RESULTS, run / "frames", 3))
    for p in sequences:
        run = out / "scenes" / p.name
        tasks.append(Task(p.name, ("track", "sequence", "--path", str(p), "--method", "inr", "--out", str(run)), run / RESULTS,
                          run / "frames", 4))
    return tasks


def _merged_bytes(tasks: list[Task], path: Path) -> bytes:
    atomic_write_json(path, merge_submissions([t.done for t in tasks]))
    return path.read_bytes()


@pytest.fixture(scope="module")
def reference(sequences, nuscenes_scene_dir, tmp_path_factory) -> bytes:
    """The same three runs one after the other in this one process, merged. With one torch thread, as each of
    the two workers on this 2-core machine gets: fits are bit-identical for a given thread count, not across
    thread counts (float sums in another order; docs/reliability.md, "Determinism")."""
    import torch

    out = tmp_path_factory.mktemp("scale_ref")
    tasks = _tasks(out, sequences, nuscenes_scene_dir)
    before = torch.get_num_threads()
    torch.set_num_threads(threads_per_worker(2, cores=2))
    try:
        for t in tasks:
            assert main(list(t.argv)) == 0
    finally:
        torch.set_num_threads(before)
    return _merged_bytes(tasks, out / "merged.json")


def _pids_of(run: Path) -> list[int]:
    """Processes running a blinr command on the run folder ``run``."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"blinr.cli" in cmd and str(run).encode() in cmd:
            pids.append(int(d.name))
    return pids


def _kill_mid_task(task: Task, killed: list, timeout: float = 300.0) -> threading.Thread:
    """SIGKILL the process of ``task`` once it has written its first frame record (and before its last)."""

    def go():
        t_end = time.time() + timeout
        while time.time() < t_end:
            n = len(list(task.progress_dir.glob("*.json"))) if task.progress_dir.is_dir() else 0
            if n >= task.frames:
                return
            if n >= 1:
                for pid in _pids_of(task.done.parent):
                    os.kill(pid, signal.SIGKILL)
                    killed.append((pid, n))
                if killed:
                    return
            time.sleep(0.05)

    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th


def _run_and_check(tmp_path, sequences, scene_dir, reference, ray: str | None):
    out = tmp_path / "out"
    tasks = _tasks(out, sequences, scene_dir)
    killed: list = []
    th = _kill_mid_task(tasks[1], killed)
    results, summary = run_many(tasks, out, workers=2, ray=ray, retries=2, progress=False, cores=2)
    th.join()
    assert killed, "a worker process was killed mid-task"
    assert all(r.ok for r in results), [r.error for r in results]
    assert json.loads((out / "scenes.json").read_text())["scenes"]["syn1"]["ok"]
    assert (out / RESULTS).read_bytes() == _merged_bytes(tasks, tmp_path / "check.json") == reference
    # a rerun on the finished folder starts nothing and changes nothing
    stamps = {p: p.stat().st_mtime_ns for p in (out / "scenes").rglob("*") if p.is_file()}
    again, _ = run_many(tasks, out, workers=2, ray=ray, retries=2, progress=False, cores=2)
    assert all(r.skipped for r in again)
    assert {p: p.stat().st_mtime_ns for p in (out / "scenes").rglob("*") if p.is_file()} == stamps
    assert (out / RESULTS).read_bytes() == reference


def test_local_pool_survives_a_killed_worker(tmp_path, sequences, nuscenes_scene_dir, reference):
    _run_and_check(tmp_path, sequences, nuscenes_scene_dir, reference, ray=None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def ray_head(monkeypatch):
    """A local Ray head on 127.0.0.1 with 2 CPUs and its own auth token, stopped afterwards (its temp folder
    short: Ray's socket paths must stay under the OS limit)."""
    import tempfile

    pytest.importorskip("ray", reason="Ray not installed (pip install -e '.[cluster]')")
    ray_bin = Path(sys.executable).parent / "ray"
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    port = _free_port()
    # Ray >= 2.61 authenticates every cluster with a token: the head and this driver share one
    import secrets

    monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(16))
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    subprocess.run([str(ray_bin), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2",
                    "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", str(temp)],
                   check=True, capture_output=True, env=env, timeout=180)
    yield f"127.0.0.1:{port}"
    import ray

    ray.shutdown()
    subprocess.run([str(ray_bin), "stop", "--force"], capture_output=True, env=env, timeout=120)
    shutil.rmtree(temp, ignore_errors=True)


def test_ray_head_survives_a_killed_worker(tmp_path, sequences, nuscenes_scene_dir, reference, ray_head):
    _run_and_check(tmp_path, sequences, nuscenes_scene_dir, reference, ray=ray_head)


def test_failing_scene_is_reported_and_the_others_finish(tmp_path, sequences, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "sequence.json").write_text("{not json")
    assert main(["track", "sequence", "--paths", str(sequences[0]), str(bad), "--method", "ab3dmot", "--out",
                 str(tmp_path / "out"), "--workers", "2"]) == 1
    err = capsys.readouterr().err
    assert "bad failed after 1 attempt(s)" in err and "not valid JSON" in err
    merged = json.loads((tmp_path / "out" / RESULTS).read_text())
    single = json.loads((tmp_path / "out" / "scenes" / "syn1" / RESULTS).read_text())
    assert merged == single


def test_threads_never_oversubscribe():
    assert threads_per_worker(2, cores=2) == 1 and threads_per_worker(1, cores=16) == 16
    assert threads_per_worker(4, cores=2) == 1 and threads_per_worker(3, cores=16) == 5


def test_reports_per_scene_go_through_the_scheduler(tmp_path, sequences):
    """--report: each finished scene's HTML report is a task of its own (docs/scale.md)."""
    out = tmp_path / "out"
    argv = ["track", "sequence", "--paths", *map(str, sequences), "--method", "ab3dmot", "--out", str(out), "--workers", "2",
            "--report"]
    assert main(argv) == 0
    for p in sequences:
        assert (out / "reports" / p.name / "index.html").is_file()
        assert (out / "logs" / f"report-{p.name}.log").is_file()
    stamp = (out / "reports" / sequences[0].name / "report.json").stat().st_mtime_ns
    assert main(argv) == 0  # finished reports are not rebuilt
    assert (out / "reports" / sequences[0].name / "report.json").stat().st_mtime_ns == stamp


def test_finished_metrics_are_kept_with_a_digest_of_their_inputs(tmp_path):
    """A rerun of a finished many-scene job reuses OUT/metrics.json when the merged submission and the evaluation are
    the same (#25 item 21: it took 27 s for one scene); new results or another evaluation recompute it."""
    out = tmp_path / "out"
    tasks = []
    for name, tok in (("a", "t1"), ("b", "t2")):
        run = out / "scenes" / name
        atomic_write_json(run / RESULTS, {"meta": {"use_camera": True}, "results": {tok: []}})
        tasks.append(Task(name, ("never", "run"), run / RESULTS))  # done: the scheduler skips it
    calls = []

    def evaluate(merged):
        calls.append(sorted(merged["results"]))
        return {"amota": 0.5 + 0.1 * len(calls)}

    def job(evaluation="nuscenes D v1.0-mini car"):
        return run_many(tasks, out, workers=1, ray=None, retries=0, progress=False, nusc_evaluate=evaluate,
                        evaluation=evaluation, cores=1)[1]["metrics"]

    first = job()
    assert calls == [["t1", "t2"]] and first["amota"] == pytest.approx(0.6) and len(first["inputs_digest"]) == 64
    stamp = (out / "metrics.json").stat().st_mtime_ns
    assert job() == first and len(calls) == 1 and (out / "metrics.json").stat().st_mtime_ns == stamp
    atomic_write_json(tasks[1].done, {"meta": {}, "results": {"t2": [], "t3": []}})  # a scene's results changed
    assert job()["amota"] == pytest.approx(0.7) and calls[-1] == ["t1", "t2", "t3"]
    assert job("nuscenes D v1.0-trainval car")["amota"] == pytest.approx(0.8) and len(calls) == 3
