"""``blinr ablate``: every variant is a valid fitter setting; the table's means and spreads; a run end to end."""

from __future__ import annotations

import json
import math

import pytest

from blinr.ablation import VARIANTS, markdown_table, parse_variants, summarize
from blinr.cli import main
from blinr.commands.track import parse_settings
from blinr.fit import FitConfig


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_is_a_valid_fitter_setting(variant):
    args = VARIANTS[variant]
    if "--fit-set" in args:
        items = args[args.index("--fit-set") + 1:]
        cfg = FitConfig(**parse_settings(items, "--fit-set"))
        assert cfg != FitConfig(), "a variant changes the fit"
    else:
        assert args in ([], ["--fit", "none"])


def test_summary_mean_and_spread():
    m = {"full": {0: {"amota": 0.5, "amotp": 1.0, "mota": 0.4, "recall": 0.6, "ids": 4},
                  1: {"amota": 0.7, "amotp": 1.2, "mota": 0.2, "recall": 0.8, "ids": 6}}}
    s = summarize(m)["full"]
    assert s["amota"] == pytest.approx(0.6) and s["amota_std"] == pytest.approx(math.sqrt(0.02)) and s["n"] == 2
    assert "| full | 0.600 ± 0.141 |" in markdown_table({"full": s}) and "0.112" in markdown_table({"full": s})
    with pytest.raises(ValueError, match="unknown"):
        parse_variants("full,bogus")


def test_ablate_runs_resumable_variants(nuscenes_scene_dir, tmp_path, capsys):
    argv = ["ablate", "nuscenes", "--dataroot", str(nuscenes_scene_dir), "--scene", "scene-0916", "--simulate",
            "--variants", "full,no-fit", "--seeds", "0", "--cameras", "CAM_FRONT", "--frames", "0:2", "--out", str(tmp_path)]
    assert main(argv) == 0
    out = json.loads((tmp_path / "ablation.json").read_text())
    assert set(out["summary"]) == {"full", "no-fit"} and (tmp_path / "ablation.png").stat().st_size > 1000
    assert "| no-fit |" in (tmp_path / "ablation.md").read_text()
    assert (tmp_path / "full" / "seed0" / "metrics_in_view.json").is_file()  # CAM_FRONT: scored against the GT it sees
    assert json.loads((tmp_path / "ablation.json").read_text())["scored_against"] == "GT in the cameras' view"
    cfg = json.loads((tmp_path / "no-fit" / "seed0" / "run.json").read_text())["config"]
    assert cfg["fit"] == "none"
    stamp = (tmp_path / "full" / "seed0" / "metrics.json").stat().st_mtime_ns
    assert main(argv) == 0  # a finished variant is not recomputed
    assert (tmp_path / "full" / "seed0" / "metrics.json").stat().st_mtime_ns == stamp
