"""The bad-input catalogue (docs/reliability.md): every case runs through the CLI as a user runs it.

Each case damages a copy of a small valid blinr sequence (3 frames, its images, a detection-results
file) and runs ``blinr track sequence``. The outcome is one of:

- ``error``: exit code 2, one ``blinr: error:`` line naming the file and the field, no traceback,
  and no ``tracking_results.json`` (nothing looks complete that is not);
- ``skip``: the run completes and a log line says what was skipped or repaired, and why.

docs/reliability.md lists the same table; ``test_catalogue_is_documented`` keeps the two in step.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from blinr.cli import main

DOC = Path(__file__).resolve().parents[1] / "docs" / "reliability.md"


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A valid sequence folder with images and ``dets.json`` (detection-results format)."""
    from blinr.datasets.sequence import write_sequence
    from blinr.detections.io import write_detection_results
    from blinr.detections.simulate import simulate_detections
    from blinr.synthetic import make_scenario, make_sequence

    root = tmp_path_factory.mktemp("bad_inputs_base")
    seq = make_sequence(make_scenario(0, frames=3, width=96, height=54), root / "images")
    dets = simulate_detections(seq, seed=0)
    write_sequence(root, seq, dets)
    write_detection_results(root / "dets.json", seq, dets)
    return root


@dataclass
class Inputs:
    """The damaged copy: ``seq`` (sequence folder), ``dets`` (detection-results file), ``out`` (run folder)."""

    seq: Path
    out: Path

    @property
    def dets(self) -> Path:
        return self.seq / "dets.json"

    def edit_json(self, path: Path, edit: Callable[[dict], None]) -> None:
        doc = json.loads(path.read_text())
        edit(doc)
        path.write_text(json.dumps(doc))

    def first_detection(self, edit: Callable[[dict], None]) -> None:
        def go(doc):
            tok = next(t for t, v in doc["results"].items() if v)
            edit(doc["results"][tok][0])

        self.edit_json(self.dets, go)

    def frame(self, k: int, edit: Callable[[dict], None]) -> None:
        self.edit_json(self.seq / "sequence.json", lambda doc: edit(doc["frames"][k]))

    def image(self, k: int) -> Path:
        return self.seq / json.loads((self.seq / "sequence.json").read_text())["frames"][k]["cameras"][0]["image_path"]


def _jpeg(inp: Inputs, k: int, damage: Callable[[bytes], bytes]) -> None:
    """Frame ``k``'s image as a JPEG, damaged."""
    src = inp.image(k)
    buf = src.with_suffix(".jpg")
    Image.open(src).convert("RGB").save(buf, quality=90)
    buf.write_bytes(damage(buf.read_bytes()))
    inp.frame(k, lambda f: f["cameras"][0].update(image_path=str(buf.relative_to(inp.seq))))


def _garble(data: bytes) -> bytes:
    return data[:2] + bytes((b * 7 + 13) % 256 for b in data[2:64]) + data[64:]


def _truncate(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _size(value):
    return lambda d: d.update(size=[value, d["size"][1], d["size"][2]])


def _behind_every_camera(inp: Inputs) -> None:
    """Every detection of frame 1 moved 20 m behind the camera."""
    doc = json.loads((inp.seq / "sequence.json").read_text())
    cam = doc["frames"][1]["cameras"][0]
    T = np.linalg.inv(np.asarray(cam["T_world_to_cam"]))  # camera -> world
    behind = (T @ np.array([0.0, 0.0, -20.0, 1.0]))[:3].tolist()

    def go(d):
        tok = doc["frames"][1]["token"]
        for det in d["results"][tok]:
            det["translation"] = [behind[0], behind[1], det["translation"][2]]

    inp.edit_json(inp.dets, go)


def _many(inp: Inputs) -> None:
    """2,000 car detections in frame 1, all in view (5-60 m ahead of the camera), scores 0.45-0.95."""
    rng = np.random.default_rng(0)
    doc = json.loads((inp.seq / "sequence.json").read_text())
    T = np.linalg.inv(np.asarray(doc["frames"][1]["cameras"][0]["T_world_to_cam"]))  # camera -> world

    def go(d):
        tok = doc["frames"][1]["token"]
        real = d["results"][tok]
        extra = []
        for _ in range(2000 - len(real)):
            depth = rng.uniform(5, 60)
            x, y, _z = (T @ np.array([rng.uniform(-0.5, 0.5) * depth, 0.5, depth, 1.0]))[:3]
            extra.append({**real[0], "translation": [float(x), float(y), real[0]["translation"][2]],
                          "detection_score": float(rng.uniform(0.45, 0.95))})
        d["results"][tok] = real + extra

    inp.edit_json(inp.dets, go)


def _no_cars(inp: Inputs) -> None:
    def go(doc):
        for dets in doc["results"].values():
            for d in dets:
                d["detection_name"] = "pedestrian"

    inp.edit_json(inp.dets, go)


def _duplicate_token(inp: Inputs) -> None:
    """The same sample token twice in 'results' (JSON keeps only the last one silently)."""
    text = inp.dets.read_text()
    doc = json.loads(text)
    tok, entries = next((t, v) for t, v in doc["results"].items() if v)
    inp.dets.write_text(text.replace('"results": {', '"results": {' + json.dumps(tok) + ": " + json.dumps(entries[:1]) + ", ", 1))


def _unsorted(inp: Inputs) -> None:
    def go(doc):
        a, b = doc["frames"][1], doc["frames"][2]
        a["timestamp"], b["timestamp"] = b["timestamp"], a["timestamp"]

    inp.edit_json(inp.seq / "sequence.json", go)


def _half_written_record(inp: Inputs) -> None:
    """A finished run whose frame 1 record was cut in half (a disk or copy failure: blinr writes atomically)."""
    assert main(_track(inp, "inr")) == 0
    rec = inp.out / "frames" / "000001.json"
    rec.write_bytes(rec.read_bytes()[:200])
    (inp.out / "tracking_results.json").unlink()


def _foreign_output(inp: Inputs) -> None:
    inp.out.mkdir()
    (inp.out / "notes.txt").write_text("my notes")


def _track(inp: Inputs, method: str) -> list[str]:
    return ["track", "sequence", "--path", str(inp.seq), "--detections", str(inp.dets), "--method", method,
            "--out", str(inp.out)]


@dataclass(frozen=True)
class Case:
    """One catalogue row: ``damage`` prepares the inputs; the CLI must give ``outcome`` with every ``says``
    pattern (regex) in its error line (``error``) or log (``skip``)."""

    name: str
    damage: Callable[[Inputs], None]
    outcome: str  # "error" | "skip"
    says: tuple[str, ...]
    method: str = "ab3dmot"


CASES = [
    Case("corrupt JPEG", lambda i: _jpeg(i, 1, _garble), "error", (r"000001\.jpg", "unreadable"), "inr"),
    Case("truncated JPEG", lambda i: _jpeg(i, 1, _truncate), "error", (r"000001\.jpg", "unreadable"), "inr"),
    Case("missing image", lambda i: i.image(1).unlink(), "error", (r"000001\.png", "not found"), "inr"),
    Case("image size not matching the calibration",
         lambda i: Image.open(i.image(1)).resize((64, 36)).save(i.image(1)), "error",
         (r"000001\.png", r"64x36 but the camera says 96x54"), "inr"),
    Case("truncated sequence JSON", lambda i: (i.seq / "sequence.json").write_bytes((i.seq / "sequence.json").read_bytes()[:500]),
         "error", (r"sequence\.json", "not valid JSON")),
    Case("non-UTF-8 sequence JSON", lambda i: (i.seq / "sequence.json").write_bytes(b'{"format": "\xff\xfe"}'),
         "error", (r"sequence\.json", "not valid JSON")),
    Case("truncated detections JSON", lambda i: i.dets.write_bytes(i.dets.read_bytes()[:300]),
         "error", (r"dets\.json", "not valid JSON")),
    Case("non-UTF-8 detections JSON", lambda i: i.dets.write_bytes(b'{"results": {"\xe9": []}}'),
         "error", (r"dets\.json", "not valid JSON")),
    Case("detections for unknown sample tokens",
         lambda i: i.edit_json(i.dets, lambda d: d["results"].update(nosuchtoken=[])), "error",
         (r"dets\.json", "'results'", "unknown sample token", "nosuchtoken")),
    Case("detections of another scene",
         lambda i: i.edit_json(i.dets, lambda d: d.update(results={f"other-{k}": v for k, v in d["results"].items()})),
         "error", (r"dets\.json", "another scene")),
    Case("duplicate sample tokens", _duplicate_token, "error", (r"dets\.json", "twice in one object")),
    Case("NaN size", lambda i: i.first_detection(_size(float("nan"))), "error", (r"dets\.json", "'size'", "not finite")),
    Case("infinite size", lambda i: i.first_detection(_size(float("inf"))), "error", (r"dets\.json", "'size'", "not finite")),
    Case("zero size", lambda i: i.first_detection(_size(0.0)), "error", (r"dets\.json", "'size'", "positive")),
    Case("negative size", lambda i: i.first_detection(_size(-1.5)), "error", (r"dets\.json", "'size'", "positive")),
    Case("zero quaternion", lambda i: i.first_detection(lambda d: d.update(rotation=[0, 0, 0, 0])), "error",
         (r"dets\.json", "'rotation'", "zero quaternion")),
    Case("non-unit quaternion", lambda i: i.first_detection(lambda d: d.update(rotation=[2 * v for v in d["rotation"]])),
         "skip", (r"dets\.json", "'rotation'", "not a unit quaternion", "normalised")),
    Case("boxes behind every camera", _behind_every_camera, "skip",
         (r"frame 1: \d+ detection\(s\) outside every camera's view are not tracked",), "inr"),
    Case("2,000 detections in one frame", _many, "skip", (r"frame 1: 2000 detections",), "inr"),
    Case("detections file with no cars", _no_cars, "skip", (r"dets\.json", "no detection of class 'car'")),
    Case("unsorted timestamps", _unsorted, "error", (r"sequence\.json", "timestamp", "not strictly increasing")),
    Case("singular K", lambda i: i.frame(1, lambda f: f["cameras"][0].update(K=[[100, 100, 48], [100, 100, 27], [0, 0, 1]])),
         "error", (r"sequence\.json", r"frames\[1\]\.cameras\[0\]", "'K'", "singular")),
    Case("half-written frame record", _half_written_record, "skip",
         (r"000001\.json", "unreadable", "recomputed", r"000001\.json\.corrupt"), "inr"),
    Case("existing output that is not a blinr run", _foreign_output, "error", ("not empty and has no run.json",)),
]


def _run(case: Case, base: Path, tmp_path: Path, caplog, capsys) -> tuple[int, str, str, Inputs]:
    inp = Inputs(seq=tmp_path / "seq", out=tmp_path / "run")
    shutil.copytree(base, inp.seq)
    case.damage(inp)
    capsys.readouterr()
    caplog.clear()
    with caplog.at_level(logging.INFO):
        rc = main(_track(inp, case.method))
    return rc, capsys.readouterr().err, caplog.text, inp


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_catalogue(case: Case, base, tmp_path, caplog, capsys):
    rc, err, logtext, inp = _run(case, base, tmp_path, caplog, capsys)
    assert "Traceback" not in err
    if case.outcome == "error":
        lines = [ln for ln in err.splitlines() if ln.startswith("blinr: error:")]
        assert rc == 2 and len(lines) == 1, err
        text = lines[0]
        assert not (inp.out / "tracking_results.json").exists(), "a failed run must not look complete"
    else:
        assert rc == 0, err
        text = logtext
        assert (inp.out / "tracking_results.json").is_file()
    for pattern in case.says:
        assert re.search(pattern, text), f"{pattern!r} not in: {text}"
    if case.name == "existing output that is not a blinr run":
        assert sorted(p.name for p in inp.out.iterdir()) == ["notes.txt"]


def test_half_written_record_is_recomputed_to_the_same_results(base, tmp_path, caplog, capsys):
    clean = Inputs(seq=tmp_path / "clean_seq", out=tmp_path / "clean_run")
    shutil.copytree(base, clean.seq)
    assert main(_track(clean, "inr")) == 0
    case = next(c for c in CASES if c.name == "half-written frame record")
    rc, _, _, inp = _run(case, base, tmp_path, caplog, capsys)
    assert rc == 0
    a = json.loads((clean.out / "tracking_results.json").read_text())["results"]
    b = json.loads((inp.out / "tracking_results.json").read_text())["results"]
    assert a == b
    assert (inp.out / "frames" / "000001.json.corrupt").is_file(), "the damaged record is kept, not deleted"


def _failing_disk(monkeypatch, err: int, after: int) -> None:
    """The output disk fails (``err``: ENOSPC full, EROFS read-only) from the ``after``-th atomic write on."""
    import blinr.io

    real = blinr.io.tempfile.mkstemp
    calls = {"n": 0}

    def mkstemp(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > after:
            raise OSError(err, os.strerror(err), str(kwargs.get("dir")))
        return real(*args, **kwargs)

    monkeypatch.setattr(blinr.io.tempfile, "mkstemp", mkstemp)


@pytest.mark.parametrize(("err", "after", "says"), [(errno.ENOSPC, 2, "No space left on device"),
                                                    (errno.EROFS, 0, "Read-only file system")],
                         ids=["full disk mid-run", "read-only output"])
def test_failing_output_disk(err, after, says, base, tmp_path, monkeypatch, capsys):
    inp = Inputs(seq=tmp_path / "seq", out=tmp_path / "run")
    shutil.copytree(base, inp.seq)
    _failing_disk(monkeypatch, err, after)
    rc = main(_track(inp, "ab3dmot"))
    err_text = capsys.readouterr().err
    lines = [ln for ln in err_text.splitlines() if ln.startswith("blinr: error:")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err_text, err_text
    assert says in lines[0] and str(inp.out) in lines[0], lines[0]
    assert not (inp.out / "tracking_results.json").exists()
    assert not list(inp.out.rglob("*.tmp")), "no temp files left behind"
    monkeypatch.undo()  # the disk has room again: the same command resumes and finishes
    assert main(_track(inp, "ab3dmot")) == 0
    clean = Inputs(seq=inp.seq, out=tmp_path / "clean")
    assert main(_track(clean, "ab3dmot")) == 0
    assert (inp.out / "tracking_results.json").read_bytes() == (clean.out / "tracking_results.json").read_bytes()


def test_catalogue_is_documented():
    """docs/reliability.md names every case of this file."""
    doc = DOC.read_text()
    for name in [c.name for c in CASES] + ["full disk mid-run", "read-only output"]:
        assert f"| {name} |" in doc, f"docs/reliability.md: no row for {name!r}"
