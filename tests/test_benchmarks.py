"""Benchmark scripts degrade gracefully: a peer that cannot run is skipped with one line, not a crash."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture()
def fake_mitsuba(tmp_path, monkeypatch):
    """A mitsuba whose LLVM variant kills the interpreter the way a missing libllvm does."""
    for name, body in {
        "drjit": "",
        "mitsuba": ("import os, sys\n"
                    "def set_variant(name):\n"
                    "    sys.stderr.write('LLVM ERROR: libLLVM.so.19: cannot open shared object file\\n')\n"
                    "    sys.stderr.flush()\n"
                    "    os.abort()\n"),
    }.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(body)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    return tmp_path


def test_raster_mitsuba_without_llvm_is_skipped_with_one_line(fake_mitsuba, capsys):
    raster = _load("raster")
    reason = raster.mitsuba_unusable()
    assert reason is not None and "llvm_ad_rgb" in reason and "LLVM ERROR" in reason
    assert raster.mitsuba_b1(1) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mitsuba peer skipped:")


def test_raster_mitsuba_missing_is_named(tmp_path, monkeypatch):
    if importlib.util.find_spec("mitsuba") is not None:
        pytest.skip("mitsuba is installed here")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    assert _load("raster").mitsuba_unusable() == "mitsuba is not installed"

