"""Paired A/B benchmarks against another checkout (e.g. a worktree of the base commit): load that tree's copy of
a module beside this tree's, with its ``import diffrender`` resolved to that tree's diffrender
(:func:`load_from_tree`), or that tree's whole packages, swapped in while its code runs (:func:`load_tree_packages`,
:func:`tree_modules`)."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType


def _load(name: str, path: Path, package: bool = False) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path, submodule_search_locations=[str(path.parent)] if package else None)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while it executes
    spec.loader.exec_module(mod)
    return mod


def load_from_tree(tree: str, relpath: str, name: str) -> ModuleType:
    """``tree``/``relpath`` as module ``name``; while it loads, ``diffrender`` is ``tree``'s (its own name in
    ``sys.modules`` afterwards: ``diffrender_ab``); this tree's diffrender and ``sys.path`` are restored after.
    Its other imports (``blinr``, ...) resolve to this tree's."""
    dr_init, target = Path(tree) / "diffrender" / "__init__.py", Path(tree) / relpath
    if not (dr_init.is_file() and target.is_file()):
        raise SystemExit(f"--ab: {tree} has no diffrender/__init__.py or {relpath}")

    def ours() -> list[str]:
        return [k for k in sys.modules if k == "diffrender" or k.startswith("diffrender.")]

    saved, path = {k: sys.modules.pop(k) for k in ours()}, list(sys.path)
    try:
        if "diffrender_ab" in sys.modules:
            sys.modules["diffrender"] = sys.modules["diffrender_ab"]
        else:
            sys.modules["diffrender"] = _load("diffrender", dr_init, package=True)
        return _load(name, target)
    finally:
        sys.modules["diffrender_ab"] = sys.modules["diffrender"]
        for k in ours():
            del sys.modules[k]
        sys.modules.update(saved)
        sys.path[:] = path  # a benchmark script puts its own tree first


def _modules_of(packages: tuple[str, ...]) -> dict[str, ModuleType]:
    return {k: v for k, v in sys.modules.items() if k.split(".")[0] in packages}


def load_tree_packages(tree: str, imports: tuple[str, ...], packages: tuple[str, ...] = ("blinr", "diffrender")) -> dict:
    """Import ``imports`` (e.g. ``blinr.fit``) from ``tree`` under their own names, with every module of ``packages``
    from that tree; returns those modules (name -> module) and puts this tree's back. Run the other tree's code
    inside :func:`tree_modules` of the result, so that its imports at call time resolve to its own modules too."""
    if not (Path(tree) / packages[0]).is_dir():
        raise SystemExit(f"--ab: {tree} has no {packages[0]}/")
    saved, path = _modules_of(packages), list(sys.path)
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(Path(tree).resolve()))
    try:
        for name in imports:
            importlib.import_module(name)
        return _modules_of(packages)
    finally:
        for k in _modules_of(packages):
            del sys.modules[k]
        sys.modules.update(saved)
        sys.path[:] = path


@contextmanager
def tree_modules(modules: dict[str, ModuleType], packages: tuple[str, ...] = ("blinr", "diffrender")) -> Iterator[None]:
    """While inside, ``sys.modules`` holds ``modules`` (from :func:`load_tree_packages`) for ``packages``."""
    saved = _modules_of(packages)
    for k in saved:
        del sys.modules[k]
    sys.modules.update(modules)
    try:
        yield
    finally:
        for k in _modules_of(packages):
            del sys.modules[k]
        sys.modules.update(saved)
