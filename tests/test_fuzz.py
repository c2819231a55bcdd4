"""Fuzzing the input readers (#13): nuScenes detection results, blinr sequence folders, KITTI labels.

Property: a reader either returns well-formed output (finite boxes and numbers, the declared
types) or raises its documented input error -- ``DetectionFileError`` / ``SequenceFormatError`` /
``KittiFormatError`` (ValueError subclasses, which ``blinr.cli`` turns into a clean
``blinr: error:`` line) or an ``OSError`` -- with the file named in its message. Any other
exception (TypeError, OverflowError, RecursionError, a bare ValueError, ...) is an escape: a bug.

Inputs come from scratch (bytes, text, JSON trees, documents of the right top-level shape) and,
mostly, from mutating a valid file: fields dropped, renamed, duplicated or replaced (wrong types,
NaN / inf / huge / negative numbers, wrong list lengths, unicode), subtrees copied elsewhere,
then possibly re-encoded, truncated at a random byte or given non-UTF-8 bytes.

``test_fuzz_reader`` (slow) runs hypothesis for ``BLINR_FUZZ_SECONDS`` seconds in all (default
600), split evenly over the three readers, and reports the inputs tried per reader.
``test_regression`` pins every escape the fuzzing found (fast, in the default suite).
"""

from __future__ import annotations

import copy
import functools
import json
import logging
import math
import os
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from blinr.datasets.kitti import KittiFormatError, read_label_file, write_kitti_labels
from blinr.datasets.sequence import SequenceFormatError, read_sequence, write_sequence
from blinr.datasets.types import Annotation, Detection, Frame, Sequence
from blinr.detections.io import DetectionFileError, detection_json, read_detection_results
from blinr.scene import Camera

FUZZ_SECONDS = float(os.environ.get("BLINR_FUZZ_SECONDS", "600"))
DET, SEQ, KITTI = READERS = ("detections", "sequence", "kitti")


# ------------------------------------------------------------------------------- valid inputs


def _camera(image_path: Path | None = None) -> Camera:
    return Camera("front", [[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]], np.eye(4), 128, 96, image_path)


def _sequence(image_dir: Path | None = None) -> Sequence:
    frames = []
    for i in range(3):
        cam = _camera(image_dir / f"{i:06d}.png" if image_dir else None)
        anns = [
            Annotation(np.array([10.0 + i, 2.0, 0.8, 4.2, 1.8, 1.5, 0.1]), "car", "7", 12, 4, "vehicle.car"),
            Annotation(np.array([20.0, -3.0, 0.9, 0.6, 0.6, 1.7, -2.0]), "pedestrian", "9", -1, 2),
        ]
        frames.append(Frame(i, 0.5 * i, f"sample-{i}", [cam], np.eye(4), anns[: 1 + (i != 1)]))
    return Sequence("fuzz", frames)


SEQUENCE = _sequence()  # the sequence the detection-results files are read for


def _known_token(token: str) -> bool:
    """A database that knows tokens of other scenes: ``other-...``."""
    return token.startswith("other-")


def _detections() -> list[list[Detection]]:
    d0 = Detection(np.array([10.0, 2.0, 0.8, 4.2, 1.8, 1.5, 0.1]), 0.9, "car", np.array([1.0, 0.5]), "front")
    d1 = Detection(np.array([25.0, -1.0, 0.7, 4.0, 1.9, 1.4, 3.0]), 0.3, "truck")
    return [[d0, d1], [], [d0]]


@functools.cache
def valid_detection_doc() -> dict[str, Any]:
    dets = _detections()
    results = {f.token: [detection_json(f.token, d) for d in ds] for f, ds in zip(SEQUENCE.frames, dets, strict=True)}
    results["other-0"] = [detection_json("other-0", dets[0][1])]  # a sample of another scene: skipped
    return {"meta": {"use_camera": True, "use_lidar": False}, "results": results}


@functools.cache
def valid_sequence_doc() -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "seq"
        write_sequence(folder, _sequence(folder / "images" / "front"), _detections(), extra={"seed": 3})
        doc = json.loads((folder / "sequence.json").read_text())
    doc["frames"][1].pop("detections")  # a frame without detections given
    doc["frames"][2]["cameras"][0]["image_path"] = None
    return doc


@functools.cache
def valid_kitti_text() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        text = write_kitti_labels(Path(tmp) / "0000.txt", SEQUENCE).read_text()
    return (
        text
        + "1 -1 DontCare -1 -1 -10.000000 100.0 120.0 150.0 180.0 -1 -1 -1 -1000 -1000 -1000 -10\n"
        + "\n"
        + "2 3 Cyclist 0.5 1 0.2 10.0 20.0 30.0 40.0 1.7 0.6 1.8 -2.0 1.6 12.0 0.3 0.75\n"
    )


# ----------------------------------------------------------------------------- JSON encoding


class Raw:
    """JSON text inserted verbatim (numbers Python cannot write, deep nesting)."""

    def __init__(self, text: str) -> None:
        self.text = text

    def __repr__(self) -> str:
        return f"Raw({self.text[:40]!r}{'...' if len(self.text) > 40 else ''})"


class Dup:
    """A JSON object written with its pairs as given: duplicate keys."""

    def __init__(self, pairs: list[tuple[str, Any]]) -> None:
        self.pairs = pairs

    def __repr__(self) -> str:
        return f"Dup({self.pairs!r})"


def encode(obj: Any, ascii_only: bool = True) -> str:
    if isinstance(obj, Raw):
        return obj.text
    if isinstance(obj, (dict, Dup)):
        pairs = obj.pairs if isinstance(obj, Dup) else obj.items()
        return "{" + ", ".join(f"{json.dumps(str(k), ensure_ascii=ascii_only)}: {encode(v, ascii_only)}" for k, v in pairs) + "}"
    if isinstance(obj, list):
        return "[" + ", ".join(encode(v, ascii_only) for v in obj) + "]"
    return json.dumps(obj, ensure_ascii=ascii_only)


# ------------------------------------------------------------------------------- strategies

RAW_JSON = [
    Raw("1e999"),
    Raw("-1e999"),
    Raw("NaN"),
    Raw("Infinity"),
    Raw("-Infinity"),
    Raw("-0"),
    Raw("1e-400"),
    Raw("9" * 5000),  # more digits than Python converts to int
    Raw("1" + "0" * 400),  # an int too large for a float
    Raw("[" * 5000 + "]" * 5000),  # deeper than the JSON parser recurses
    Raw("[" * 40 + "1" + "]" * 40),  # deeper than numpy's dimension limit
]
EXTREMES = [1.7e308, -1.7e308, 1e308, -1e308, 1e200, -1e200, 1e155, 5e-324]
HUGE_INTS = [10**309, -(10**309), 2**1024, 2**63, -(2**63) - 1]
ODD_STRINGS = [
    "",
    " ",
    "nan",
    "inf",
    "1e999",
    "1.5",
    "0x10",
    "1_000",
    "\u0661\u0662",  # Arabic-Indic digits
    "\x00",
    "\ud800",  # a lone surrogate
    "\u00e9t\u00e9",
    "\U0001f697",
    "\u202e",
    "car",
    "sample-0",
    "sample-1",
    "sample-2",
    "other-1",
    "unknown",
    "blinr-sequence",
    "blinr-synth",
    "/abs/path.png",
    "../x.png",
    "a" * 3000,
]
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(-3, 3),
    st.sampled_from(HUGE_INTS),
    st.floats(),
    st.sampled_from([0.0, -0.0, 1e-320, 1e-12, 1e154, 1e308, -1e308, math.nan, math.inf, -math.inf]),
    st.text(max_size=12),
    st.sampled_from(ODD_STRINGS),
    st.sampled_from(RAW_JSON),
)
json_trees = st.recursive(
    scalars, lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c, max_size=5), max_leaves=12
)
numbers = st.one_of(st.floats(), st.integers(), st.sampled_from([0, -1, 1e308, 1e154, math.inf, math.nan]))
number_lists = st.lists(numbers, max_size=8)
matrices = st.lists(st.lists(numbers, max_size=5), max_size=5)
values = st.one_of(scalars, number_lists, matrices, json_trees, st.just([]), st.just({}))

KITTI_TOKENS = [
    "nan",
    "-nan",
    "inf",
    "-inf",
    "Infinity",
    "1e999",
    "-1e999",
    "1e308",
    "-1e308",
    "1.7e308",
    "-1.7e308",
    "1e-320",
    "0",
    "-0",
    "-1",
    "1_0",
    "0x1f",
    "1.5e",
    "++1",
    "abc",
    "Car",
    "DontCare",
    "car",
    "\u0661\u0662",
    "9" * 5000,
    "9" * 400,
    "\u00e9",
    "\x00",
    "\u00a0",
    "\U0001f697",
]
kitti_tokens = st.one_of(
    st.sampled_from(KITTI_TOKENS),
    st.floats().map(repr),
    st.integers().map(str),
    st.integers(-3, 30).map(str),
    st.text(max_size=6),
)
LINE_ENDS = ["\n", "\r\n", "\r", "\x0b", "\x0c", "\x1c", "\x85", "\u2028"]


def _nodes(obj: Any, path: tuple = ()) -> list[tuple[tuple, Any]]:
    out = [(path, obj)]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _nodes(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _nodes(v, (*path, i))
    return out


def _get(obj: Any, path: tuple) -> Any:
    for k in path:
        obj = obj[k]
    return obj


def mutate_tree(data: st.DataObject, doc: Any) -> Any:
    """1-4 structural mutations of a JSON document (a copy)."""
    doc = copy.deepcopy(doc)
    for _ in range(data.draw(st.integers(1, 4), label="n_mutations")):
        nodes = _nodes(doc)
        if data.draw(st.booleans(), label="containers only"):
            nodes = [n for n in nodes if isinstance(n[1], (dict, list))] or nodes
        path, node = data.draw(st.sampled_from(nodes), label="node")
        op = data.draw(
            st.sampled_from(
                ["replace", "delete", "rename", "dup_key", "copy", "resize", "wrap", "unwrap", "number", "extreme", "string"]
            ),
            label="op",
        )
        new: Any = node
        if op == "replace":
            new = data.draw(values, label="value")
        elif op == "delete" and path:
            parent = _get(doc, path[:-1])
            del parent[path[-1]]
            continue
        elif op == "rename" and path and isinstance(_get(doc, path[:-1]), dict):
            parent = _get(doc, path[:-1])
            keys = [str(k) for _, n in _nodes(doc) if isinstance(n, dict) for k in n]
            key = data.draw(st.sampled_from(keys) | st.sampled_from(ODD_STRINGS) | st.text(max_size=8), label="key")
            items = [(key if k == path[-1] else k, v) for k, v in parent.items()]
            parent.clear()
            parent.update(items)
            continue
        elif op == "dup_key" and isinstance(node, dict) and node:
            key = data.draw(st.sampled_from(list(node)), label="key")
            twin = data.draw(values | st.just(copy.deepcopy(node[key])), label="twin")
            pairs = list(node.items())
            pairs.insert(data.draw(st.integers(0, len(pairs)), label="at"), (key, twin))
            new = Dup(pairs)
        elif op == "copy":
            new = copy.deepcopy(data.draw(st.sampled_from(_nodes(doc)), label="source")[1])
        elif op == "resize" and isinstance(node, list):
            how = data.draw(st.sampled_from(["empty", "drop", "extend", "repeat"]), label="how")
            if how == "empty":
                new = []
            elif how == "drop" and node:
                new = node[:-1]
            elif how == "extend":
                new = [*node, data.draw(values if not node else st.just(copy.deepcopy(node[-1])) | values, label="extra")]
            elif how == "repeat" and node:
                new = node * data.draw(st.integers(2, 30), label="times")
        elif op == "wrap":
            new = data.draw(st.sampled_from([[node], {"x": node}]), label="wrapper")
        elif op == "unwrap" and isinstance(node, (dict, list)) and node:
            new = data.draw(st.sampled_from(list(node.values()) if isinstance(node, dict) else node), label="child")
        elif op == "number":
            new = data.draw(numbers | st.sampled_from(HUGE_INTS) | st.sampled_from(RAW_JSON[:9]), label="number")
        elif op == "extreme" and isinstance(node, list):  # every element near the float limit: overflows downstream
            new = [data.draw(st.sampled_from(EXTREMES), label="extreme") for _ in node]
        elif op == "string":
            new = data.draw(st.just(str(node)) | st.sampled_from(ODD_STRINGS) | st.text(max_size=12), label="string")
        if not path:
            doc = new
        else:
            _get(doc, path[:-1])[path[-1]] = new
    return doc


def mutate_bytes(data: st.DataObject, raw: bytes) -> bytes:
    """0-3 byte-level mutations: truncation, replaced / inserted / deleted / duplicated bytes."""
    for _ in range(data.draw(st.sampled_from([0] * 6 + [1, 1, 2, 3]), label="n_byte_mutations")):
        pos = data.draw(st.integers(0, len(raw)), label="pos")
        op = data.draw(st.sampled_from(["truncate", "replace", "insert", "delete", "duplicate"]), label="byte op")
        if op == "truncate":
            raw = raw[:pos]
        elif op == "replace" and pos < len(raw):
            raw = raw[:pos] + bytes([data.draw(st.integers(0, 255), label="byte")]) + raw[pos + 1 :]
        elif op == "insert":
            ins = data.draw(
                st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x00", b"\xef\xbb\xbf", b"\x80\x80"])
                | st.binary(min_size=1, max_size=4),
                label="inserted",
            )
            raw = raw[:pos] + ins + raw[pos:]
        elif op in ("delete", "duplicate"):
            end = data.draw(st.integers(pos, min(len(raw), pos + 64)), label="end")
            raw = raw[:pos] + (raw[pos:end] * 2 if op == "duplicate" else b"") + raw[end:]
    return raw


def encode_text(data: st.DataObject, text: str) -> bytes:
    enc = data.draw(st.sampled_from(["utf-8"] * 14 + ["utf-8-sig", "utf-16", "latin-1", "surrogatepass"]), label="encoding")
    if enc == "surrogatepass":  # lone surrogates written as (invalid) UTF-8
        return text.encode("utf-8", "surrogatepass")
    return text.encode(enc, "replace" if enc == "latin-1" else "surrogatepass")


DET_FIELDS = [
    "translation",
    "size",
    "rotation",
    "velocity",
    "detection_name",
    "detection_score",
    "attribute_name",
    "sample_token",
    "camera",
]
FRAME_FIELDS = ["index", "timestamp", "token", "T_ego_to_world", "cameras", "annotations", "detections"]
OBJ_FIELDS = [
    "name",
    "K",
    "T_world_to_cam",
    "width",
    "height",
    "image_path",
    "box",
    "label",
    "instance_id",
    "score",
    "num_pts",
    "visibility",
    "camera",
]


def _shaped_detection_doc(data: st.DataObject) -> Any:
    entry = st.dictionaries(st.sampled_from(DET_FIELDS), values, max_size=9)
    tokens = st.sampled_from([f.token for f in SEQUENCE.frames] + ["other-1", "nope"]) | st.text(max_size=6)
    return {
        "meta": data.draw(values, label="meta"),
        "results": data.draw(st.dictionaries(tokens, st.lists(entry, max_size=3) | values, max_size=4), label="results"),
    }


def _shaped_sequence_doc(data: st.DataObject) -> Any:
    obj = st.dictionaries(st.sampled_from(OBJ_FIELDS), values, max_size=8)
    frame = st.dictionaries(st.sampled_from(FRAME_FIELDS), values | st.lists(obj, max_size=2), max_size=7)
    return {
        "format": "blinr-sequence",
        "format_version": data.draw(values, label="version"),
        "frames": data.draw(st.lists(frame, max_size=3), label="frames"),
    }


def json_input(data: st.DataObject, valid: dict[str, Any], shaped: Callable[[st.DataObject], Any]) -> tuple[str, bytes]:
    """(how it was made, file bytes) for a JSON reader."""
    mode = data.draw(st.sampled_from(["mutated"] * 6 + ["valid", "bytes", "json tree", "shaped"]), label="mode")
    if mode == "bytes":
        return mode, data.draw(st.binary(max_size=200), label="bytes")
    doc = {"valid": valid, "json tree": None, "shaped": None, "mutated": None}[mode]
    if mode == "mutated":
        doc = mutate_tree(data, valid)
    elif mode == "json tree":
        doc = data.draw(json_trees, label="tree")
    elif mode == "shaped":
        doc = shaped(data)
    text = encode(doc, ascii_only=data.draw(st.booleans(), label="ascii"))
    return mode, mutate_bytes(data, encode_text(data, text)) if mode != "valid" else text.encode()


def kitti_input(data: st.DataObject) -> tuple[str, bytes]:
    mode = data.draw(st.sampled_from(["mutated"] * 6 + ["valid", "bytes", "text", "lines"]), label="mode")
    if mode == "valid":
        return mode, valid_kitti_text().encode()
    if mode == "bytes":
        return mode, data.draw(st.binary(max_size=300), label="bytes")
    if mode == "text":
        return mode, mutate_bytes(data, encode_text(data, data.draw(st.text(max_size=200), label="text")))
    if mode == "lines":
        line = st.lists(kitti_tokens, min_size=14, max_size=20).map(" ".join)
        text = "\n".join(data.draw(st.lists(line, max_size=4), label="lines"))
        return mode, mutate_bytes(data, encode_text(data, text))
    lines = [ln.split(" ") for ln in valid_kitti_text().split("\n")]
    for _ in range(data.draw(st.integers(1, 4), label="n_mutations")):
        op = data.draw(
            st.sampled_from(
                [
                    "token",
                    "token",
                    "token",
                    "del token",
                    "dup token",
                    "ins token",
                    "del line",
                    "dup line",
                    "swap",
                    "merge",
                    "new line",
                    "extreme",
                ]
            ),
            label="op",
        )
        i = data.draw(st.integers(0, len(lines) - 1), label="line") if lines else 0
        if not lines:
            lines.append([])
        ln = lines[i]
        j = data.draw(st.integers(0, max(len(ln) - 1, 0)), label="token")
        if op == "token" and ln:
            ln[j] = data.draw(kitti_tokens, label="new token")
        elif op == "del token" and ln:
            del ln[j]
        elif op == "dup token" and ln:
            ln.insert(j, ln[j])
        elif op == "ins token":
            ln.insert(j, data.draw(kitti_tokens, label="new token"))
        elif op == "del line":
            del lines[i]
        elif op == "dup line":
            lines.insert(i, list(ln))
        elif op == "swap":
            k = data.draw(st.integers(0, len(lines) - 1), label="other line")
            lines[i], lines[k] = lines[k], lines[i]
        elif op == "merge" and i + 1 < len(lines):
            lines[i : i + 2] = [lines[i] + lines[i + 1]]
        elif op == "extreme" and len(ln) > 3:  # numbers near the float limit (overflow in the box conversion)
            for k in data.draw(st.lists(st.integers(3, len(ln) - 1), min_size=1, max_size=4), label="fields"):
                ln[k] = repr(data.draw(st.sampled_from(EXTREMES), label="extreme"))
        elif op == "new line":
            lines.insert(i, data.draw(st.lists(kitti_tokens, min_size=15, max_size=19), label="line tokens"))
    sep = data.draw(st.sampled_from(LINE_ENDS[:1] * 8 + LINE_ENDS), label="line end")
    tok_sep = data.draw(st.sampled_from([" "] * 8 + ["\t", "  ", "\u3000", "\x1f"]), label="token separator")
    text = sep.join(tok_sep.join(ln) for ln in lines)
    return mode, mutate_bytes(data, encode_text(data, text))


# ------------------------------------------------------------------------- output well-formed


def _finite(a: Any, shape: tuple[int, ...]) -> bool:
    a = np.asarray(a)
    return a.shape == shape and a.dtype.kind == "f" and bool(np.isfinite(a).all())


def check_detection(d: Any) -> None:
    assert isinstance(d, Detection)
    assert _finite(d.box, (7,)) and (d.box[3:6] > 0).all(), d.box
    assert isinstance(d.score, float) and math.isfinite(d.score), d.score
    assert isinstance(d.label, str), d.label
    assert d.velocity is None or _finite(d.velocity, (2,)), d.velocity
    assert d.camera is None or isinstance(d.camera, str), d.camera


def check_annotation(a: Any) -> None:
    assert isinstance(a, Annotation)
    assert _finite(a.box, (7,)) and (a.box[3:6] > 0).all(), a.box
    assert isinstance(a.label, str) and isinstance(a.instance_id, str) and isinstance(a.category, str)
    assert isinstance(a.num_pts, int) and isinstance(a.visibility, int)


def check_detection_results(out: Any) -> None:
    per_frame, meta = out
    assert isinstance(meta, dict) and len(per_frame) == len(SEQUENCE.frames)
    for dets in per_frame:
        for d in dets:
            check_detection(d)


def check_sequence(out: Any) -> None:
    seq, dets = out
    assert isinstance(seq, Sequence) and isinstance(seq.name, str)
    assert dets is None or len(dets) == len(seq.frames)
    for f in seq.frames:
        assert isinstance(f.index, int) and isinstance(f.token, str)
        assert isinstance(f.timestamp, float) and math.isfinite(f.timestamp)
        assert _finite(f.T_ego_to_world, (4, 4))
        for c in f.cameras:
            assert isinstance(c, Camera) and isinstance(c.name, str)
            assert isinstance(c.width, int) and isinstance(c.height, int)
            assert c.image_path is None or isinstance(c.image_path, Path)
        for a in f.annotations:
            check_annotation(a)
    for frame_dets in dets or []:
        for d in frame_dets:
            check_detection(d)


def check_labels(out: Any) -> None:
    assert isinstance(out, dict)
    for frame, anns in out.items():
        assert isinstance(frame, int)
        for a in anns:
            check_annotation(a)
            assert all(math.isfinite(v) for v in (a.extra["truncated"], a.extra["alpha"], *a.extra["bbox"]))


# --------------------------------------------------------------------------------- the property


def _read(reader: str, folder: Path, content: bytes) -> tuple[Path, Callable[[], Any], Callable[[Any], None], type[Exception]]:
    """Write ``content`` as the reader's input file; (its path, the read, the output check, the input error)."""
    if reader == "detections":
        path = folder / "detections.json"
        path.write_bytes(content)
        return (
            path,
            lambda: read_detection_results(path, SEQUENCE, known_token=_known_token),
            check_detection_results,
            DetectionFileError,
        )
    if reader == "sequence":
        path = folder / "seq" / "sequence.json"
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(content)
        return path, lambda: read_sequence(path.parent), check_sequence, SequenceFormatError
    path = folder / "0000.txt"
    path.write_bytes(content)
    return path, lambda: read_label_file(path), check_labels, KittiFormatError


def outcome(reader: str, folder: Path, content: bytes) -> str:
    """'ok' or 'error' (the documented input error, naming the file); anything else raises."""
    path, read, check, error = _read(reader, folder, content)
    try:
        out = read()
    except (error, OSError) as exc:
        assert str(path) in str(exc), f"{type(exc).__name__} does not name the file: {exc}"
        return "error"
    check(out)
    return "ok"


def draw_input(reader: str, data: st.DataObject) -> tuple[str, bytes]:
    if reader == "detections":
        return json_input(data, valid_detection_doc(), _shaped_detection_doc)
    if reader == "sequence":
        return json_input(data, valid_sequence_doc(), _shaped_sequence_doc)
    return kitti_input(data)


FUZZ_SETTINGS = settings(
    deadline=None,
    database=None,
    phases=(Phase.generate, Phase.shrink),
    suppress_health_check=list(HealthCheck),
    print_blob=True,
)


def fuzz(reader: str, folder: Path, seconds: float) -> Counter:
    """Run hypothesis on ``reader`` for about ``seconds``; counts of inputs per outcome and mode."""
    stats: Counter = Counter()
    deadline = time.monotonic() + seconds

    def one(data: st.DataObject) -> None:
        mode, content = draw_input(reader, data)
        result = outcome(reader, folder, content)
        stats["inputs"] += 1
        stats[result] += 1
        stats[f"{mode}/{result}"] += 1

    # hypothesis runs in batches sized to the time left (a time check inside the test would make
    # its data generation depend on external state); readers' log lines are silenced meanwhile
    logger = logging.getLogger("blinr")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        batch = 20
        while True:
            t0, n0 = time.monotonic(), stats["inputs"]
            settings(FUZZ_SETTINGS, max_examples=batch)(given(st.data())(one))()
            rate = (stats["inputs"] - n0) / max(time.monotonic() - t0, 1e-3)
            left = deadline - time.monotonic()
            if left <= 0 or rate * left < 1:
                return stats
            batch = int(max(1, min(rate * min(5.0, left), 5000)))
    finally:
        logger.setLevel(level)


@pytest.mark.slow
@pytest.mark.parametrize("reader", READERS)
def test_fuzz_reader(reader, tmp_path, record_property, capsys):
    seconds = FUZZ_SECONDS / len(READERS)
    t0 = time.monotonic()
    stats = fuzz(reader, tmp_path, seconds)
    wall = time.monotonic() - t0
    record_property("inputs", stats["inputs"])
    record_property("wall_s", round(wall, 1))
    with capsys.disabled():
        modes = ", ".join(f"{k} {v}" for k, v in sorted(stats.items()) if "/" in k)
        print(
            f"\nfuzz {reader}: {stats['inputs']} inputs in {wall:.0f} s: {stats['ok']} read, {stats['error']} refused ({modes})"
        )
    assert stats["inputs"] >= (200 if seconds >= 10 else 20)
    assert stats["ok"] > 0 and stats["error"] > 0  # the valid file reads, and the fuzzing reaches the checks


# --------------------------------------------------------------------------------- regressions


def _json_case(valid: Callable[[], dict[str, Any]], path: tuple, value: Any) -> Callable[[], bytes]:
    """The valid document with the node at ``path`` set to ``value``, as file bytes."""

    def build() -> bytes:
        doc = copy.deepcopy(valid())
        _get(doc, path[:-1])[path[-1]] = value
        return encode(doc).encode("utf-8", "surrogatepass")

    return build


def _det(path: tuple, value: Any) -> Callable[[], bytes]:
    return _json_case(valid_detection_doc, ("results", "sample-0", 0, *path), value)


def _seq(path: tuple, value: Any) -> Callable[[], bytes]:
    return _json_case(valid_sequence_doc, path, value)


def _kitti_line(**fields: str) -> bytes:
    names = ["frame", "id", "type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l", "x", "y", "z", "ry"]
    values = dict(zip(names, "0 7 Car 0 0 0.1 1 2 3 4 1.5 1.6 4.0 1.0 1.6 10.0 0.2".split(), strict=True))
    return " ".join({**values, **fields}.values()).encode()


F0 = ("frames", 0)
C0 = (*F0, "cameras", 0)
A0 = (*F0, "annotations", 0)
D0 = (*F0, "detections", 0)
NESTED = b'{"format": "blinr-sequence", "frames": [' * 700 + b"]}" * 700
# (id, what escaped before the fix, reader, file bytes or a function making them, what the error must match;
# None: the file reads into well-formed output)
CASES = [
    ("det-translation-int-big", "OverflowError", DET, _det(("translation",), [10**400, 0, 0]), "'translation' must be numbers"),
    ("det-score-int-too-big", "OverflowError", DET, _det(("detection_score",), 10**400), "'detection_score' must be a number"),
    ("det-velocity-int-too-big", "OverflowError", DET, _det(("velocity",), [-(10**400), 0]), "'velocity' must be numbers"),
    ("det-rotation-nan-yaw", "NaN yaw returned", DET, _det(("rotation",), [1e200, 0, 0, 1e200]), "'rotation' out of range"),
    ("det-rotation-huge-norm", "OverflowError", DET, _det(("rotation",), [1e200, 0, 0, 0]), None),
    ("det-camera-number", "camera 5 returned", DET, _det(("camera",), 5), "'camera' must be a camera name"),
    ("det-json-nested", "RecursionError", DET, b"[" * 5000 + b"]" * 5000, "nested too deeply"),
    ("det-json-int-digits", "bare ValueError", DET, b'{"results": ' + b"9" * 5000 + b"}", "not valid JSON"),
    ("seq-version-null", "TypeError", SEQ, _seq(("format_version",), None), "'format_version' must be an integer"),
    ("seq-version-text", "bare ValueError", SEQ, _seq(("format_version",), "x"), "'format_version' must be an integer"),
    ("seq-version-inf", "OverflowError", SEQ, _seq(("format_version",), math.inf), "'format_version' must be an integer"),
    ("seq-frame-number", "TypeError", SEQ, _seq(("frames",), [0]), r"frames\[0\]: expected an object"),
    ("seq-frame-string", "TypeError", SEQ, _seq(("frames",), ["index timestamp token"]), r"frames\[0\]: expected an object"),
    ("seq-timestamp-list", "TypeError", SEQ, _seq((*F0, "timestamp"), []), "'timestamp' must be a number"),
    ("seq-timestamp-text", "bare ValueError", SEQ, _seq((*F0, "timestamp"), "x"), "'timestamp' must be a number"),
    ("seq-timestamp-int-too-big", "OverflowError", SEQ, _seq((*F0, "timestamp"), 10**400), "'timestamp' must be a number"),
    ("seq-index-list", "TypeError", SEQ, _seq((*F0, "index"), [1]), "'index' must be an integer"),
    ("seq-index-text", "bare ValueError", SEQ, _seq((*F0, "index"), "x"), "'index' must be an integer"),
    ("seq-cameras-number", "TypeError", SEQ, _seq((*F0, "cameras"), 1e308), "'cameras' must be a list of objects"),
    ("seq-camera-number", "AttributeError", SEQ, _seq((*F0, "cameras"), [1.0]), "'cameras' must be a list of objects"),
    ("seq-width-list", "TypeError", SEQ, _seq((*C0, "width"), []), "'width' must be an integer"),
    ("seq-height-inf", "OverflowError", SEQ, _seq((*C0, "height"), math.inf), "'height' must be an integer"),
    ("seq-image-path-number", "TypeError", SEQ, _seq((*C0, "image_path"), 5), "'image_path' must be a string"),
    ("seq-K-int-too-big", "OverflowError", SEQ, _seq((*C0, "K", 0), [10**400, 0, 0]), "'K' must be numbers"),
    ("seq-T-ego-int-too-big", "OverflowError", SEQ, _seq((*F0, "T_ego_to_world", 0), [10**400, 0, 0, 0]), "'T_ego_to_world'"),
    ("seq-annotation-number", "TypeError", SEQ, _seq((*F0, "annotations"), [3]), "'annotations' must be a list of objects"),
    ("seq-annotations-string", "AttributeError", SEQ, _seq((*F0, "annotations"), "ab"), "'annotations' must be a list"),
    ("seq-num-pts-list", "TypeError", SEQ, _seq((*A0, "num_pts"), []), "'num_pts' must be an integer"),
    ("seq-num-pts-text", "bare ValueError", SEQ, _seq((*A0, "num_pts"), "x"), "'num_pts' must be an integer"),
    ("seq-visibility-inf", "OverflowError", SEQ, _seq((*A0, "visibility"), -math.inf), "'visibility' must be an integer"),
    ("seq-detection-number", "AttributeError", SEQ, _seq((*F0, "detections"), [3]), "'detections' must be a list of objects"),
    ("seq-detections-object", "AttributeError", SEQ, _seq((*F0, "detections"), {"a": 1}), "'detections' must be a list"),
    ("seq-score-list", "TypeError", SEQ, _seq((*D0, "score"), []), "'score' must be a number"),
    ("seq-score-text", "bare ValueError", SEQ, _seq((*D0, "score"), "x"), "'score' must be a number"),
    ("seq-score-null", "TypeError", SEQ, _seq((*D0, "score"), None), "'score' missing or not finite"),
    ("seq-det-camera-number", "camera 5 returned", SEQ, _seq((*D0, "camera"), 5), "'camera' must be a string or null"),
    ("seq-json-nested", "RecursionError", SEQ, NESTED, "nested too deeply"),
    ("kitti-not-utf8", "UnicodeDecodeError without the file", KITTI, b"0 7 Car 0 0 0.1 \xff\xfe 1 2\n", "not UTF-8 text"),
    ("kitti-box-overflow", "NaN box returned", KITTI, _kitti_line(h="1.7e308", y="-1.7e308"), "out of range"),
]  # fmt: skip
REGRESSIONS = [pytest.param(*case[2:], id=case[0]) for case in CASES]


@pytest.mark.parametrize("reader, content, match", REGRESSIONS)
def test_regression(reader, content, match, tmp_path):
    """Inputs the fuzzing found escaping a reader (or read into NaN boxes): each now raises the reader's input error
    naming the file and the field, or (match None) reads into well-formed output."""
    data = content() if callable(content) else content
    if match is None:
        assert outcome(reader, tmp_path, data) == "ok"
        return
    path, read, _, error = _read(reader, tmp_path, data)
    with pytest.raises(error, match=match) as exc:
        read()
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("reader", READERS)
def test_valid_inputs_read(reader, tmp_path):
    """The fuzzing's seed files are valid."""
    content = {
        "detections": lambda: encode(valid_detection_doc()).encode(),
        "sequence": lambda: encode(valid_sequence_doc()).encode(),
        "kitti": lambda: valid_kitti_text().encode(),
    }[reader]()
    assert outcome(reader, tmp_path, content) == "ok"
