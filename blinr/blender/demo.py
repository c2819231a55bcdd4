"""A tracked synthetic sequence, end to end, for docs and demos: ``blinr synth`` -> simulated
monocular detections (``blinr.detections.simulate``) -> tracker (``blinr.track.pipeline``) -> run
folder -> replay over the rendered photos.

    python -m blinr.blender.demo --seed 2 --frames 8 --out DIR [--method ab3dmot|inr]
    blender -b --python blinr/blender/demo.py -- --seed 2 --frames 8 --out DIR
"""

from __future__ import annotations

if __name__ == "__main__" and not __package__:
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from blinr.blender.util import run_job  # noqa: E402


def tracked_synth_replay(seed: int, frames: int, out: Path, *, method: str = "ab3dmot", width: int = 320, height: int = 240,
                         samples: int = 16, replay_samples: int = 16, layout: str | None = None, max_cars: int = 10) -> dict:
    from blinr.blender.replay import render_replay
    from blinr.blender.synth import render_sequence
    from blinr.blender.synth_format import read_sequence
    from blinr.detections.simulate import simulate_detections
    from blinr.run import RunFolder
    from blinr.track.pipeline import run_tracking

    out = Path(out)
    t0 = time.perf_counter()
    if not (out / "sequence" / "sequence.json").is_file():
        render_sequence(seed, frames, out / "sequence", width=width, height=height, samples=samples, layout=layout,
                        max_cars=max_cars)
    t_synth = time.perf_counter() - t0
    seq = read_sequence(out / "sequence")
    dets = simulate_detections(seq, seed=seed)
    run = RunFolder.create(out / "run", command="track sequence", config={"seed": seed, "frames": frames, "method": method},
                           dataset="blinr", sequence=seq.name, method=method, cameras=["front"])
    t1 = time.perf_counter()
    run_tracking(seq, dets, method=method, run=run)
    t_track = time.perf_counter() - t1
    t2 = time.perf_counter()
    rep = render_replay(out / "run", out / "replay", samples=replay_samples, photos=True, meshes=method == "inr",
                        generate=method == "inr")
    t_replay = time.perf_counter() - t2
    summary = {"seed": seed, "frames": frames, "method": method, "synth_s": t_synth, "track_s": t_track, "replay_s": t_replay,
               "mp4": str(rep["mp4"]), "blend": str(rep["blend"]), "problems": rep["problems"]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="blinr.blender.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--method", choices=("ab3dmot", "inr"), default="ab3dmot")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--layout", choices=("road", "parking"), default=None)
    args = ap.parse_args(argv)
    s = tracked_synth_replay(args.seed, args.frames, args.out, method=args.method, width=args.width, height=args.height,
                             samples=args.samples, replay_samples=args.samples, layout=args.layout)
    print(json.dumps(s))
    return 0


if __name__ == "__main__":
    sys.exit(run_job(main))
