"""The README's Python example runs as printed (a new user copies it first)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(marker: str) -> str:
    m = re.search(rf"<!-- {marker} -->\n```python\n(.*?)```", README.read_text(), re.S)
    assert m, f"README.md: no python block after <!-- {marker} -->"
    return m.group(1)


def test_python_example_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code = compile(_block("python-example"), "README.md (python-example)", "exec")
    namespace: dict = {}
    exec(code, namespace)  # our own README, not a user's file
    lines = capsys.readouterr().out.strip().splitlines()
    fits, result = namespace["fits"], namespace["result"]
    assert len(lines) == len(fits) + 1 and any(f.fitted for f in fits)
    fitted = [f for f in fits if f.fitted]
    # a fit returns its best iterate: never worse than where it started (under the same objective), and says so
    printed = [tuple(map(float, m)) for m in re.findall(r"loss ([\d.]+) -> ([\d.]+)", "\n".join(lines))]
    assert len(printed) == len(fits) and all(b <= a for a, b in printed), printed
    assert all(f.losses[-1] <= f.start_loss + 1e-6 and 0 <= f.best_step <= len(f.losses) - 1 for f in fitted)
    assert sum(f.losses[-1] < f.start_loss for f in fitted) >= len(fitted) / 2  # most fits move
    assert len(result.reported) == 3 and result.reported[-1], "tracks in the last frame"
    assert len(list((tmp_path / "example_images").glob("*.png"))) == 3


def test_box_layout_in_the_readme_is_the_one_frames_defines():
    from blinr.frames import BOX7_FIELDS

    layouts = re.findall(r"BOX7[^(\n]*\(([^)]*)\)", README.read_text())
    assert layouts, "README.md names no BOX7 layout"
    for text in layouts:
        assert tuple(re.split(r"[,\s]+", text.strip())) == BOX7_FIELDS, text


def test_readme_names_the_data_variable_the_tests_read():
    conftest = (README.parent / "tests" / "conftest.py").read_text()
    variables = set(re.findall(r"os\.environ\.get\(\"(\w+)\"", conftest))
    assert variables == {"BLINR_SHARED_DATA"}
    text = README.read_text()
    assert all(f"`{v}`" in text for v in variables) and "../shared/data" in text
