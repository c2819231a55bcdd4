"""Memory soak: a long synthetic sequence tracked with INR (fitting) and AB3DMOT, and a Blender replay, in one process.

Builds a ``--frames`` long synthetic street (default 1,000 frames, 480x270, one camera) from
consecutive :func:`blinr.synthetic.make_scenario` blocks of ``--chunk`` frames (a scenario's cars are
passed after ~20 frames; each block is a new seeded scenario whose world is shifted along the road so
that the ego drives on continuously; the block's cars appear ahead as the previous block's are left
behind), simulates monocular detections (:func:`blinr.detections.simulate.simulate_detections`), then,
in the same process:

- ``inr``: ``run_tracking(method="inr")`` into a run folder, the fitter with its defaults except a
  small ``patch_size`` (``--patch-size``, default 32; the default a user gets is 96), patches written
  to the run folder as ``blinr track`` does;
- ``ab3dmot``: ``run_tracking(method="ab3dmot")`` into a run folder on the same detections;
- ``replay``: :func:`blinr.blender.replay.render_replay` of the INR run folder, its first
  ``--replay-frames`` frames (default 300), with the defaults of ``blinr blender replay RUN --out DIR``
  (Cycles, 8 samples, 100 % of the camera resolution, MP4 and .blend).

Memory is the process's resident set (``VmRSS`` of ``/proc/self/status``), sampled per phase at its
start, after warm-up (the first ``--warmup`` fraction of its frames, default 10 %), at the middle and
at the end, plus ~20 samples along the way; ``growth_after_warmup = (end - warmup) / warmup`` per
phase (target <= 10 %). Also wall seconds, ms/frame and the 1-min load average per phase, and the
metrics of both trackers against the ground truth (a sanity check that the soak tracked something).
Progress goes to stderr; the last stdout line is one JSON object.

    python benchmarks/soak.py [--quick] [--frames 1000] [--replay-frames 300] [--patch-size 32] [--out DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rss_mb() -> float:
    """Resident set size of this process (MiB), from ``/proc/self/status``."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024.0, 1)
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)  # peak, where /proc is missing


def hwm_mb() -> float | None:
    """Peak resident set size (MiB) since the last :func:`reset_hwm`."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    return None


def reset_hwm() -> bool:
    """Reset the kernel's peak-RSS counter (``echo 5 > /proc/self/clear_refs``); False where refused."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def load1() -> float:
    return round(os.getloadavg()[0], 2)


def log(msg: str) -> None:
    print(f"# {time.strftime('%H:%M:%S')} {msg}", file=sys.stderr, flush=True)


class Probe:
    """RSS samples of one phase of ``n`` frames: ``at(k)`` is called when ``k`` frames are done."""

    def __init__(self, name: str, n: int, warmup: float, every: int | None = None):
        self.name, self.n = name, n
        self.warm_k = max(1, int(math.ceil(warmup * n)))
        self.mid_k = max(self.warm_k, n // 2)
        self.every = every or max(1, n // 20)
        self.samples: list[tuple[int, float]] = []
        self.marks: dict[str, float] = {}
        self.t0 = time.perf_counter()
        self.load_start = load1()
        self.hwm_reset = reset_hwm()
        self.marks["start"] = rss_mb()
        self.samples.append((0, self.marks["start"]))

    def at(self, k: int) -> None:
        if k == self.warm_k or k == self.mid_k or k % self.every == 0:
            r = rss_mb()
            if not self.samples or self.samples[-1][0] != k:
                self.samples.append((k, r))
            if k == self.warm_k:
                self.marks["warmup"] = r
            if k == self.mid_k:
                self.marks["middle"] = r
            if k % self.every == 0 or k in (self.warm_k, self.mid_k):
                el = time.perf_counter() - self.t0
                log(f"{self.name}: {k}/{self.n} frames, {el:.0f} s, RSS {r:.0f} MiB, load {load1()}")

    def finish(self, **extra) -> dict:
        wall = time.perf_counter() - self.t0
        end = rss_mb()
        if not self.samples or self.samples[-1][0] != self.n:
            self.samples.append((self.n, end))
        m = {**self.marks, "end": end}
        m.setdefault("warmup", m["start"])
        m.setdefault("middle", m["warmup"])
        out = {
            "frames": self.n,
            "wall_s": round(wall, 1),
            "ms_per_frame": round(1e3 * wall / max(self.n, 1), 1),
            "load_avg_1m_start": self.load_start,
            "load_avg_1m_end": load1(),
            "warmup_frames": self.warm_k,
            "rss_mb": {k: m[k] for k in ("start", "warmup", "middle", "end")},
            "growth_after_warmup": round((m["end"] - m["warmup"]) / m["warmup"], 4),
            "growth_from_start": round((m["end"] - m["start"]) / m["start"], 4),
            "growth_second_half": round((m["end"] - m["middle"]) / m["middle"], 4),  # a leak grows here too, a plateau not
            "peak_rss_mb": hwm_mb() if self.hwm_reset else None,
            "rss_samples": [[k, r] for k, r in self.samples],
            **extra,
        }
        log(f"{self.name}: done, {out['wall_s']} s, RSS {m['start']:.0f} -> {m['warmup']:.0f} (warm-up) -> "
            f"{m['middle']:.0f} -> {m['end']:.0f} MiB, growth after warm-up {100 * out['growth_after_warmup']:+.1f} %")
        return out


class ProbedFrames(list):
    """Per-frame detections that report to a :class:`Probe` as the tracker reads them
    (``run_tracking`` iterates them once, frame by frame: reading frame k means k frames are done)."""

    probe: Probe | None = None

    def __iter__(self):
        for k, item in enumerate(list.__iter__(self)):
            if self.probe is not None and k > 0:
                self.probe.at(k)
            yield item


def long_sequence(frames: int, image_dir: Path, *, chunk: int, seed: int, width: int, height: int):
    """A ``frames`` long synthetic street: blocks of ``chunk`` frames, each rendered from its own
    seeded scenario (``make_scenario(seed + block)``) and moved along the road so the ego drives on."""
    from blinr.datasets.types import Sequence
    from blinr.frames import rigid_transform
    from blinr.synthetic import make_scenario, make_sequence

    out = []
    blocks = int(math.ceil(frames / chunk))
    for b in range(blocks):
        first = b * chunk
        sc = make_scenario(seed + b, frames=min(chunk, frames - first), width=width, height=height)
        sub = make_sequence(sc, image_dir / f"block{b:04d}")
        dx = sc.ego_speed * sc.dt * first
        shift = rigid_transform(np.eye(3), [dx, 0.0, 0.0])
        unshift = rigid_transform(np.eye(3), [-dx, 0.0, 0.0])
        for f in sub.frames:
            i = first + f.index
            cams = [dataclasses.replace(c, T_world_to_cam=c.T_world_to_cam @ unshift) for c in f.cameras]
            anns = [dataclasses.replace(a, box=a.box + np.array([dx, 0, 0, 0, 0, 0, 0])) for a in f.annotations]
            out.append(dataclasses.replace(f, index=i, timestamp=i * sc.dt, token=f"soak{seed}-{i:06d}", cameras=cams,
                                           T_ego_to_world=shift @ f.T_ego_to_world, annotations=anns))
        if (b + 1) % max(1, blocks // 10) == 0 or b + 1 == blocks:
            log(f"sequence: {len(out)}/{frames} frames rendered, RSS {rss_mb():.0f} MiB")
    return Sequence(name=f"soak-{seed}", frames=out)


def track_phase(name: str, method: str, sequence, detections, root: Path, warmup: float, fit_options: dict | None):
    from blinr.run import RunFolder
    from blinr.track.pipeline import default_preset, load_fitter, run_tracking, tracker_config_record

    preset = default_preset(method, "blinr")
    config = {"method": method, "preset": preset, "tracker_config": tracker_config_record(method, preset),
              "fit": fit_options, "frames": len(sequence.frames)}
    run = RunFolder.create(root / name, command="soak", config=config, dataset="blinr", sequence=sequence.name,
                           method=method, preset=preset, cameras=["CAM_FRONT"])
    fit_fn = load_fitter(fit_options, patch_dir=run.patches_dir) if method == "inr" else None
    dets = ProbedFrames(detections)
    dets.probe = probe = Probe(name, len(sequence.frames), warmup)
    result = run_tracking(sequence, dets, method=method, preset=preset, run=run, fit_fn=fit_fn)
    dets.probe = None
    rec = probe.finish(preset=preset, tracks=int(len({t.track_id for fr in result.reported for t in fr})))
    return rec, run.path, result.reported


def replay_phase(run_path: Path, out_dir: Path, frames: int, warmup: float) -> dict:
    import bpy  # noqa: F401 - imported before the phase starts: the phase measures the replay, not the import

    import blinr.blender.render as render_mod
    from blinr.blender.replay import render_replay

    probe = Probe("replay", frames, warmup)
    orig = render_mod.render_png
    done = {"k": 0}

    def counted(*a, **kw):  # the replay calls this once per frame; k frames are done when the (k+1)-th starts
        if done["k"] > 0:
            probe.at(done["k"])
        out = orig(*a, **kw)
        done["k"] += 1
        return out

    render_mod.render_png = counted
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)  # Blender prints every saved frame on stdout (C level): send it to stderr, keep stdout for the result
    try:
        res = render_replay(run_path, out_dir, max_frames=frames)
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        render_mod.render_png = orig
    return probe.finish(rendered=len(res["frames"]), problems=len(res["problems"]),
                        mp4_mb=round(Path(res["mp4"]).stat().st_size / 2**20, 2))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="60 frames, 30 replay frames (a few minutes)")
    ap.add_argument("--frames", type=int, default=None, help="tracked frames (default 1000; --quick 60)")
    ap.add_argument("--replay-frames", type=int, default=None, help="replayed frames (default 300; --quick 30)")
    ap.add_argument("--patch-size", type=int, default=32, help="fitter working resolution (FitConfig.patch_size; default 96)")
    ap.add_argument("--chunk", type=int, default=20, help="frames per synthetic scenario block")
    ap.add_argument("--size", default="480x270", help="image size WxH (blinr demo's default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warmup", type=float, default=0.1, help="fraction of each phase's frames counted as warm-up")
    ap.add_argument("--methods", default="inr,ab3dmot,replay", help="phases to run (replay needs inr)")
    ap.add_argument("--out", type=Path, default=None, help="keep everything here (default: a temporary folder)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    args = ap.parse_args(argv)
    rss_process_start = rss_mb()
    t_all = time.perf_counter()
    frames = args.frames or (60 if args.quick else 1000)
    replay_frames = min(args.replay_frames or (30 if args.quick else 300), frames)
    width, height = (int(v) for v in args.size.lower().split("x"))
    phases = [p.strip() for p in args.methods.split(",") if p.strip()]
    if "replay" in phases and "inr" not in phases:
        ap.error("--methods: replay renders the inr run; include inr")

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from blinr.detections.simulate import simulate_detections
    from blinr.fit import FitConfig
    from blinr.metrics.sequence import evaluate_sequence

    FitConfig(patch_size=args.patch_size)  # fails early on a bad size
    fit_options = {"patch_size": args.patch_size}
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="blinr-soak-")
        root = Path(tmp.name)
    else:
        root = args.out
        root.mkdir(parents=True, exist_ok=True)
    out: dict = {"benchmark": "soak", "frames": frames, "replay_frames": replay_frames if "replay" in phases else 0,
                 "image_size": [width, height], "chunk": args.chunk, "seed": args.seed, "warmup_fraction": args.warmup,
                 "settings": {"fit": {"patch_size": args.patch_size,
                                      "note": "FitConfig defaults otherwise (patch_size default 96)"},
                              "trackers": "default presets", "replay": "render_replay defaults (Cycles, 8 samples, 100 %)"},
                 "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "load_avg_1m_start": load1(),
                 "rss_process_start_mb": rss_process_start, "rss_after_imports_mb": rss_mb()}
    try:
        t0 = time.perf_counter()
        log(f"rendering a {frames}-frame synthetic sequence ({width}x{height}, blocks of {args.chunk})")
        seq = long_sequence(frames, root / "images", chunk=args.chunk, seed=args.seed, width=width, height=height)
        dets = simulate_detections(seq, seed=args.seed)
        out["sequence"] = {"wall_s": round(time.perf_counter() - t0, 1), "detections": int(sum(map(len, dets))),
                           "gt_instances": len({a.instance_id for f in seq.frames for a in f.annotations}),
                           "rss_mb": rss_mb()}
        reported, run_paths = {}, {}
        for name in ("inr", "ab3dmot"):
            if name in phases:
                log(f"{name}: tracking {frames} frames")
                out[name], run_paths[name], reported[name] = track_phase(
                    name, name, seq, dets, root, args.warmup, fit_options if name == "inr" else None)
        if "replay" in phases:
            log(f"replay: rendering {replay_frames} frames of the inr run")
            out["replay"] = replay_phase(run_paths["inr"], root / "replay", replay_frames, args.warmup)
        out["rss_process_end_mb"] = rss_mb()
        for name, rep in reported.items():
            m = evaluate_sequence(seq, rep)
            out[name]["metrics"] = {k: m[k] for k in ("amota", "mota", "recall", "ids") if k in m}
    finally:
        if tmp is not None:
            tmp.cleanup()
    done = [p for p in ("inr", "ab3dmot", "replay") if p in out]
    out["growth_after_warmup"] = {p: out[p]["growth_after_warmup"] for p in done}
    out["max_growth_after_warmup"] = max(out["growth_after_warmup"].values()) if done else None
    out["target_growth"] = 0.10
    out["target_met"] = bool(done) and out["max_growth_after_warmup"] <= 0.10
    out["total_wall_s"] = round(time.perf_counter() - t_all, 1)
    out["load_avg_1m_end"] = load1()
    for p in done:
        r = out[p]["rss_mb"]
        print(f"{p:8s} {out[p]['frames']:5d} frames {out[p]['wall_s']:8.1f} s {out[p]['ms_per_frame']:8.1f} ms/frame  RSS "
              f"{r['start']:.0f} / {r['warmup']:.0f} / {r['middle']:.0f} / {r['end']:.0f} MiB  "
              f"growth after warm-up {100 * out[p]['growth_after_warmup']:+.1f} %")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
