"""Issue #17: no function in blinr/, diffrender/, blender_addon/ over 80 code lines (``.ci/function_lengths.py``)."""

from __future__ import annotations

import importlib.util
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("function_lengths", ROOT / ".ci" / "function_lengths.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass resolves annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_no_function_is_over_the_limit_outside_the_allow_list():
    fl = _script()
    assert fl.LIMIT == 80
    assert fl.problems(fl.scan()) == []
    assert fl.ALLOWED == {}  # no function needs to stay long


def test_code_lines_leave_out_docstrings_comments_and_blank_lines(tmp_path):
    """A multi-line statement counts each of its lines; a multi-line string that is not a docstring counts too."""
    fl = _script()
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "m.py").write_text(
        textwrap.dedent('''\
        """Module docstring."""


        @staticmethod
        def f(a,
              b):
            """Docstring
            over lines.
            """
            # a comment

            x = (a +  # trailing comment
                 b)
            s = """not a
            docstring"""

            def g():
                """Only a docstring."""
                return 1
            return x, s, g


        class C:
            """Class docstring."""

            def m(self):
                return 2
        ''')
    )
    rows = {r.name: r.code_lines for r in fl.scan(tmp_path, ("pkg",))}
    # f: decorator, 2 signature lines, 2 for x, 2 for s, def g, return 1, return x -> 10
    assert rows == {"f": 10, "f.g": 2, "C.m": 2}
    big = [fl.FunctionLength("pkg/m.py", 1, "f", 81)]
    listed = {"pkg/m.py::f": "why"}
    assert fl.problems(big, allowed={}) == ["pkg/m.py:1 f has 81 code lines (limit 80)"]
    assert fl.problems(big, allowed=listed) == []
    assert fl.problems([], allowed=listed) == ["allow-list entry pkg/m.py::f is not over the limit any more: remove it"]
