#!/usr/bin/env python3
"""List the functions longer than a limit of code lines (issue #17: short functions with one phase each).

A code line is a source line holding at least one token that is neither a comment nor a docstring
(``tokenize``); blank lines, comment lines and docstrings (the first string statement of a module, class
or function, found with ``ast``) do not count. A function's lines are those of its whole definition,
decorators and nested functions included. Scope: ``blinr/``, ``diffrender/``, ``blender_addon/``.

    python .ci/function_lengths.py [--limit 80] [--all]

prints one ``path:line qualified.name code_lines`` row per function over the limit (``--all``: every
function, longest first) and exits 1 when a function over the limit is not in :data:`ALLOWED`, or an entry
of :data:`ALLOWED` is no longer over it. ``tests/test_function_lengths.py`` runs it in the suite.
"""

from __future__ import annotations

import argparse
import ast
import io
import sys
import tokenize
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCOPE = ("blinr", "diffrender", "blender_addon")
LIMIT = 80
# "path::qualified.name" -> why it must stay long. Empty: no function needs to.
ALLOWED: dict[str, str] = {}
_NOT_CODE = {
    tokenize.COMMENT,
    tokenize.NL,
    tokenize.NEWLINE,
    tokenize.INDENT,
    tokenize.DEDENT,
    tokenize.ENCODING,
    tokenize.ENDMARKER,
}


@dataclass(frozen=True)
class FunctionLength:
    """One function: file (relative to the repository root), first line, qualified name, code lines."""

    path: str
    line: int
    name: str
    code_lines: int

    @property
    def key(self) -> str:
        return f"{self.path}::{self.name}"


def _docstring_lines(tree: ast.AST) -> set[int]:
    """Line numbers covered by docstrings (module, class and function ones)."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                lines.update(range(first.lineno, first.end_lineno + 1))
    return lines


def code_lines(source: str) -> set[int]:
    """Line numbers of ``source`` that hold code: a token other than a comment, and outside docstrings."""
    docs = _docstring_lines(ast.parse(source))
    lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type in _NOT_CODE:
            continue
        lines.update(n for n in range(tok.start[0], tok.end[0] + 1) if n not in docs)
    return lines


def function_lengths(path: Path, root: Path = ROOT) -> list[FunctionLength]:
    """Every function (methods and nested functions included) of one file with its code-line count."""
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source, filename=str(path))
    code = code_lines(source)
    rel = path.relative_to(root).as_posix()
    out: list[FunctionLength] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                start = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                n = sum(1 for ln in range(start, child.end_lineno + 1) if ln in code)
                out.append(FunctionLength(rel, child.lineno, prefix + child.name, n))
                visit(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(tree, "")
    return out


def scan(root: Path = ROOT, scope: tuple[str, ...] = SCOPE) -> list[FunctionLength]:
    """All functions of the Python files under ``scope`` (folders of ``root``), longest first."""
    rows = [row for folder in scope for path in sorted((root / folder).rglob("*.py")) for row in function_lengths(path, root)]
    return sorted(rows, key=lambda r: (-r.code_lines, r.path, r.line))


def problems(rows: list[FunctionLength], limit: int = LIMIT, allowed: dict[str, str] | None = None) -> list[str]:
    """Functions over ``limit`` that are not in ``allowed`` (default :data:`ALLOWED`), and entries of
    ``allowed`` that are not (or no longer) over it."""
    allowed = ALLOWED if allowed is None else allowed
    over = {r.key: r for r in rows if r.code_lines > limit}
    out = [f"{r.path}:{r.line} {r.name} has {r.code_lines} code lines (limit {limit})"
           for k, r in over.items() if k not in allowed]
    out += [f"allow-list entry {k} is not over the limit any more: remove it" for k in allowed if k not in over]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=LIMIT)
    ap.add_argument("--all", action="store_true", help="list every function, longest first")
    args = ap.parse_args(argv)
    rows = scan()
    for r in rows:
        if args.all or r.code_lines > args.limit:
            note = "  (allowed)" if r.key in ALLOWED else ""
            print(f"{r.path}:{r.line} {r.name} {r.code_lines}{note}")
    bad = problems(rows, args.limit)
    for line in bad:
        print(line, file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
