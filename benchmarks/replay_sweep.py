"""Tracker settings replayed over `benchmarks/refine.py`'s fitted run folders: one row per set and setting.

Each setting is a JSON object of tracker overrides (what ``blinr track --tracker-set`` takes, e.g.
``'{"fusion": {"motion": {"min_obs": 3}}}'`` or ``'{"n_life_parked": 3}'``), applied on top of each set's preset
(``lidar`` for CenterPoint and the LiDAR-like sets, the default otherwise). The INR tracker is replayed over the stored
fits (no fitting: run ``refine.py`` once with the same ``--work`` first; a missing set is fitted, which takes minutes;
``NAME+vel`` sets are left out).
Reported per set and setting: the reported-box ratios of :mod:`blinr.metrics.boxes` (all, parked, moving, size),
AMOTA, AMOTP, IDS; then the mean over the sets, and the synthetic streets' rows pooled per error mode (their sets
are small: one median over all five seeds' rows). ``{}`` is today's defaults.

    python benchmarks/replay_sweep.py --work runs/refine --sets persistent:0,synth-iid:1 '{}' '{"n_life": 9}'

Prints a table and, as its last line, one JSON object: {"rows": [...], "mean": {...}, "pooled": {...}}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import refine  # noqa: E402

KEYS = ("all_ratio", "parked_ratio", "moving_ratio", "all_size_ratio", "amota", "amotp", "ids")


def sweep(sets: list[str], settings: list[dict], work: Path) -> dict:
    from blinr.metrics.boxes import reported_box_errors, summarise_box_errors

    rows, pooled_rows = [], {}
    for name in sets:
        seq, run, preset = (refine._synth_set if name.startswith("synth") else refine._nuscenes_set)(name, work)
        for i, over in enumerate(settings):
            reported, dets, _, _ = refine.replay(seq, run, "inr", preset, over)
            errors = reported_box_errors(seq, dets, reported)
            if name.startswith("synth"):
                pooled_rows.setdefault((i, name.split(":")[0]), []).extend(errors)
            m = {**summarise_box_errors(errors), **refine._metrics(seq, reported, not name.startswith("synth"))}
            rows.append({"set": name, "setting": i, **{k: m[k] for k in KEYS}})
            print(f"{name:20s} setting {i} " + " ".join(f"{k} {m[k]}" for k in KEYS), file=sys.stderr, flush=True)
    mean = {i: {k: float(np.mean([r[k] for r in rows if r["setting"] == i and r[k] is not None]))
                for k in KEYS if any(r[k] is not None for r in rows if r["setting"] == i)} for i in range(len(settings))}
    pooled = {f"{i}:{group}": {k: summarise_box_errors(e)[k] for k in KEYS[:4]} for (i, group), e in pooled_rows.items()}
    return {"settings": settings, "rows": rows, "mean": mean, "pooled": pooled}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("settings", nargs="*", default=["{}"], help="tracker overrides, one JSON object per setting")
    ap.add_argument("--sets", default=refine.DEFAULT_SETS, help="comma-separated refine.py sets (default: all)")
    ap.add_argument("--work", type=Path, default=refine.REPO / "runs" / "refine", help="refine.py's run folders")
    args = ap.parse_args()
    try:
        settings = [json.loads(s) for s in args.settings]
    except json.JSONDecodeError as exc:
        ap.error(f"a setting is not JSON: {exc}")
    if not all(isinstance(s, dict) for s in settings):
        ap.error("each setting must be a JSON object of tracker overrides")
    out = sweep([s for s in args.sets.split(",") if "+vel" not in s], settings, args.work)
    for i, s in enumerate(settings):
        print(f"mean, setting {i} {json.dumps(s)}: " + " ".join(f"{k} {v:.4f}" for k, v in out["mean"][i].items()),
              file=sys.stderr)
    for key, v in out["pooled"].items():
        print(f"pooled {key}: " + " ".join(f"{k} {x}" for k, x in v.items()), file=sys.stderr)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
