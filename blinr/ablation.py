"""The paper's Table 2 on our data: tracking with each loss / schedule variant of the fitter.

Each variant changes one thing of the default fit (``docs/benchmarks.md``, "Ablation"):

- ``full``: the defaults (perceptual term, colour pre-fit and colour term, L_embed, the ``blinr`` schedule);
- ``ir``: the paper's L_IR + L_embed in the paper's schedule (RGB + perceptual on every step, texture first);
- ``perceptual``: the perceptual term only (no RGB, no colour term or pre-fit, no L_embed);
- ``rgb``: the RGB term only (paper schedule so that it is on; no perceptual, colour or L_embed);
- ``no-schedule``: every parameter group at every step (schedule ``none``);
- ``no-embed``: the defaults without L_embed;
- ``no-fit``: no fitting: the tracker gets the detection boxes and no latents.

A variant is a list of ``blinr track`` arguments; each (variant, seed) is its own resumable run folder.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

_NO_EMBED = ["w_embed_shape=0", "w_embed_texture=0"]
_NO_COLOUR = ["w_colour=0", "prefit_iters=0"]

VARIANTS: dict[str, list[str]] = {
    "full": [],
    "ir": ["--fit-set", "preset=paper"],
    "perceptual": ["--fit-set", "w_rgb=0", *_NO_COLOUR, *_NO_EMBED],
    "rgb": ["--fit-set", "preset=paper", "w_perc=0", *_NO_COLOUR, *_NO_EMBED],
    "no-schedule": ["--fit-set", "preset=none"],
    "no-embed": ["--fit-set", *_NO_EMBED],
    "no-fit": ["--fit", "none"],
}
#: the paper's Table 2 (AMOTA, nuScenes val subset, GET3D prior) for the rows that have one
PAPER_AMOTA = {"full": 0.112, "no-embed": 0.103, "perceptual": 0.100, "no-schedule": 0.102}
KEYS = ("amota", "amotp", "mota", "recall", "ids")


def parse_variants(spec: str) -> list[str]:
    names = [v.strip() for v in spec.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names:
        raise ValueError(f"--variants: unknown {bad or names}; choose from {', '.join(VARIANTS)}")
    return names


def summarize(metrics: Mapping[str, Mapping[int, Mapping[str, Any]]]) -> dict[str, dict[str, Any]]:
    """variant -> seed -> metrics  =>  variant -> {key: mean, key_std: sample spread, n}."""
    out: dict[str, dict[str, Any]] = {}
    for variant, by_seed in metrics.items():
        row: dict[str, Any] = {"n": len(by_seed), "seeds": sorted(by_seed)}
        for k in KEYS:
            vals = [float(m[k]) for m in by_seed.values() if m.get(k) is not None]
            mean = sum(vals) / len(vals) if vals else math.nan
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
            row[k], row[f"{k}_std"] = mean, std
        out[variant] = row
    return out


def markdown_table(summary: Mapping[str, Mapping[str, Any]]) -> str:
    head = "| variant | AMOTA | AMOTP | MOTA | recall | IDS | paper AMOTA | runs |\n|---|---|---|---|---|---|---|---|\n"
    rows = []
    for v, r in summary.items():
        cells = [f"{r[k]:.3f} ± {r[k + '_std']:.3f}" for k in ("amota", "amotp", "mota", "recall")]
        cells.append(f"{r['ids']:.1f} ± {r['ids_std']:.1f}")
        paper = f"{PAPER_AMOTA[v]:.3f}" if v in PAPER_AMOTA else ("fails" if v == "rgb" else "-")
        rows.append(f"| {v} | " + " | ".join(cells) + f" | {paper} | {r['n']} |")
    return head + "\n".join(rows) + "\n"


def bar_chart_png(summary: Mapping[str, Mapping[str, Any]]) -> bytes:
    """AMOTA per variant with its spread (matplotlib)."""
    from blinr.overlay import png_figure

    names = list(summary)
    with png_figure((6, 3)) as (_, ax, out):
        ax.bar(names, [summary[n]["amota"] for n in names], yerr=[summary[n]["amota_std"] for n in names], capsize=3,
               color="#4a7")
        ax.set_ylabel("AMOTA")
        ax.set_title("fitter ablation (mean ± spread over seeds)", fontsize=9)
        ax.tick_params(axis="x", labelsize=8, rotation=20)
    return out["png"]


def read_metrics(run: Path, in_view_of=None) -> dict[str, Any]:
    """The devkit's metrics of a finished variant run; with ``in_view_of`` (the scene's Sequence, read with the
    run's cameras) those against the GT its cameras see (``metrics_in_view.json``, computed once): a
    CAM_FRONT run scored against the GT all around the car has recall < 0.1 and AMOTA 0 whatever it does."""
    p = run / "metrics.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: the run has no metrics (it did not finish?)")
    if in_view_of is None:
        return json.loads(p.read_text())
    q = run / "metrics_in_view.json"
    if q.is_file():
        return json.loads(q.read_text())
    from blinr.explain import load_records
    from blinr.io import atomic_write_json
    from blinr.metrics.sequence import evaluate_sequence, reported_from_records, restrict_to_view

    records = load_records(run)
    index = {f.token: f for f in in_view_of.frames}
    frames = sorted(i for i, r in records.items() if r["token"] in index)
    from blinr.datasets.types import Sequence

    seq = Sequence(in_view_of.name, [index[records[i]["token"]] for i in frames])
    m = evaluate_sequence(*restrict_to_view(seq, reported_from_records(records, frames)))
    atomic_write_json(q, m, indent=2)
    return m


def seeds_of(spec: str) -> Sequence[int]:
    try:
        seeds = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds: expected comma-separated integers, got {spec!r}") from None
    if not seeds:
        raise ValueError("--seeds: none given")
    return seeds
