"""Comparing run folders file by file (for the determinism and kill-and-resume tests)."""

from __future__ import annotations

import fnmatch
import json
from pathlib import Path

#: file pattern -> the wall-clock keys it holds (they differ run to run; nothing else may)
TIME_FIELDS = {"run.json": ("created",), "timing/*.json": ("fit_s", "track_s", "joint_s")}


def run_folder_files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes) except hidden temp files of interrupted atomic writes;
    JSON files matching a :data:`TIME_FIELDS` pattern lose those keys and are compared parsed."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if not p.is_file() or p.name.startswith("."):
            continue
        drop = [k for pattern, keys in TIME_FIELDS.items() if fnmatch.fnmatch(rel, pattern) for k in keys]
        if drop:
            doc = json.loads(p.read_text())
            out[rel] = json.dumps({k: v for k, v in doc.items() if k not in drop}, sort_keys=True).encode()
        else:
            out[rel] = p.read_bytes()
    return out
