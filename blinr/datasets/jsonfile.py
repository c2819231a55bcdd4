"""Reading a JSON input file with errors that name the file."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


class _DuplicateKey(Exception):
    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def read_json(path: str | os.PathLike, what: str, error: type[Exception] = ValueError) -> Any:
    """Parse ``path``; FileNotFoundError / ``error`` naming the file (and ``what`` it should be). A key given
    twice in one object is an error (plain JSON parsers keep the last one and drop the first silently)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"), object_pairs_hook=_no_duplicates)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: {what} not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: {what} is not valid JSON ({exc})") from None
    except RecursionError:
        raise error(f"{path}: {what} is not valid JSON (arrays / objects nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise error(f"{path}: {what} is not valid JSON ({exc})") from None
    except _DuplicateKey as exc:
        raise error(f"{path}: {what} holds the key {exc.key!r} twice in one object (which one is meant?)") from None
