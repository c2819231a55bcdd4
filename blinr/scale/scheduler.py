"""Run many blinr commands (one scene each) on local worker processes or on a Ray cluster.

A :class:`Task` is one ``blinr`` command line with the run folder it fills and the file that marks it
finished. Every task runs as its own child process (``python -m blinr.cli ARGS``), so a crash, a kill
or Blender's memory stays inside it; its output goes to ``LOGS/<name>.log``. A finished task (its
``done`` file exists) is not started again, and an interrupted one resumes: blinr's run folders are
resumable, so a retry or a rerun continues where the task stopped.

Threads: each child gets ``OMP_NUM_THREADS`` = the cores it was given / the workers running beside it
(at least 1), so workers x threads <= cores (oversubscribed threads made a busy machine 4x slower).

Ray is optional (``pip install -e '.[cluster]'``) and imported here only: ``ray=ADDRESS`` (``"auto"``,
``"127.0.0.1:6379"``, ``"ray://head:10001"``) sends each task to the cluster as a Ray task with one CPU
per thread; Ray retries a task whose worker died (``max_retries``) or that failed (``retry_exceptions``).
The local pool retries the same way. Paths must be the same on every node (a shared file system).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Task:
    """``argv``: the blinr command line (without ``blinr``); ``done``: the file whose existence marks it
    finished; ``progress_dir``: a folder whose ``*.json`` files count its finished frames (or None)."""

    name: str
    argv: tuple[str, ...]
    done: Path
    progress_dir: Path | None = None
    frames: int = 0  # frames expected (for the progress bar; 0: unknown)


@dataclass
class TaskResult:
    name: str
    ok: bool
    skipped: bool = False  # finished before this run: not started
    attempts: int = 0
    seconds: float = 0.0
    error: str = ""
    log: Path | None = None
    extra: dict = field(default_factory=dict)


def cores_available() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def threads_per_worker(workers: int, cores: int | None = None) -> int:
    return max(1, (cores or cores_available()) // max(1, workers))


def child_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[k] = str(threads)
    return env


def _last_error(log_path: Path) -> str:
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    errors = [ln for ln in lines if ln.startswith("blinr: error:") or "Error" in ln]
    return (errors or lines or [""])[-1][:300]


def run_child(argv: Sequence[str], env: dict[str, str], log_path: Path, on_start: Callable[[subprocess.Popen], None] | None = None
              ) -> int:
    """Run ``python -m blinr.cli ARGV`` to completion, appending its output to ``log_path``; its exit code."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "ab") as fh:
        fh.write(f"\n$ blinr {' '.join(argv)}\n".encode())
        fh.flush()
        proc = subprocess.Popen([sys.executable, "-m", "blinr.cli", *argv], stdout=fh, stderr=subprocess.STDOUT, env=env,
                                stdin=subprocess.DEVNULL)
        if on_start is not None:
            on_start(proc)
        try:
            return proc.wait()
        except BaseException:
            proc.kill()
            proc.wait()
            raise


class _Progress:
    """A tqdm bar over tasks and one over frames (counted from the tasks' frame records every second)."""

    def __init__(self, tasks: Sequence[Task], enabled: bool):
        self.tasks, self.enabled, self.stop = tasks, enabled, threading.Event()
        if not enabled:
            return
        from tqdm import tqdm

        self.bar_tasks = tqdm(total=len(tasks), desc="scenes", unit="scene", position=0)
        self.bar_frames = tqdm(total=sum(t.frames for t in tasks) or None, desc="frames", unit="frame", position=1)
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()

    def _count(self) -> int:
        return sum(len(list(t.progress_dir.glob("*.json"))) for t in self.tasks if t.progress_dir and t.progress_dir.is_dir())

    def _poll(self) -> None:
        while not self.stop.wait(1.0):
            self.bar_frames.n = self._count()
            self.bar_frames.refresh()

    def task_done(self) -> None:
        if self.enabled:
            self.bar_tasks.update(1)

    def close(self) -> None:
        if self.enabled:
            self.stop.set()
            self.thread.join()
            self.bar_frames.n = self._count()
            self.bar_frames.close()
            self.bar_tasks.close()


def run_tasks(tasks: Sequence[Task], logs: Path, *, workers: int | None = None, ray: str | None = None, retries: int = 2,
              cores: int | None = None, progress: bool = True) -> list[TaskResult]:
    """Run every unfinished task, ``workers`` at a time (default: the cores), locally or on the Ray cluster at
    ``ray``; a task is tried ``1 + retries`` times. Returns one result per task, in order; a task that keeps
    failing is reported with its error and the others still finish."""
    workers = max(1, workers or cores_available())
    threads = threads_per_worker(workers, cores)
    results: dict[str, TaskResult] = {}
    todo = []
    for t in tasks:
        if t.done.is_file():
            results[t.name] = TaskResult(t.name, ok=True, skipped=True)
        else:
            todo.append(t)
    bar = _Progress(tasks, progress)
    for _ in range(len(tasks) - len(todo)):
        bar.task_done()
    try:
        runner = _run_ray if ray else _run_local
        for res in runner(todo, logs, workers, threads, retries, ray, bar):
            results[res.name] = res
    finally:
        bar.close()
    return [results[t.name] for t in tasks]


def _attempt_local(task: Task, logs: Path, threads: int, retries: int) -> TaskResult:
    log_path = logs / f"{task.name}.log"
    t0 = time.perf_counter()
    res = TaskResult(task.name, ok=False, log=log_path)
    for attempt in range(1, retries + 2):
        res.attempts = attempt
        rc = run_child(task.argv, child_env(threads), log_path)
        if rc == 0 and task.done.is_file():
            res.ok = True
            break
        res.error = f"exit code {rc}" + (f": {_last_error(log_path)}" if rc else f", but {task.done} was not written")
        if rc == 2:  # bad input: a retry gives the same answer
            break
        log.warning("%s: attempt %d failed (%s)%s", task.name, attempt, res.error, "; retrying" if attempt <= retries else "")
    res.seconds = time.perf_counter() - t0
    return res


def _run_local(todo, logs, workers, threads, retries, _ray, bar):
    with ThreadPoolExecutor(max_workers=workers) as pool:  # threads only wait on their child processes
        futures = [pool.submit(_attempt_local, t, logs, threads, retries) for t in todo]
        try:
            for fut in as_completed(futures):
                bar.task_done()
                yield fut.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _run_ray(todo, logs, workers, threads, retries, address, bar):
    import ray

    if not ray.is_initialized():
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)

    @ray.remote(num_cpus=threads, max_retries=retries, retry_exceptions=True)
    def remote_task(argv, env, log_path, done):
        rc = run_child(argv, env, Path(log_path))
        if rc != 0 or not Path(done).is_file():
            raise RuntimeError(f"exit code {rc}: {_last_error(Path(log_path))}")
        return rc

    refs = {}
    t0 = {}
    for t in todo:
        ref = remote_task.remote(list(t.argv), child_env(threads), str(logs / f"{t.name}.log"), str(t.done))
        refs[ref], t0[t.name] = t, time.perf_counter()
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        t = refs[done[0]]
        res = TaskResult(t.name, ok=False, log=logs / f"{t.name}.log")
        try:
            ray.get(done[0])
            res.ok = True
        except Exception as exc:  # noqa: BLE001 - Ray wraps the task's error; report it and go on
            res.error = str(exc).strip().splitlines()[-1][:300] if str(exc).strip() else type(exc).__name__
        res.seconds = time.perf_counter() - t0[t.name]
        res.attempts = 1 + retries if not res.ok else 1
        bar.task_done()
        yield res
