"""No function in ``usoctl/`` is longer than :data:`MAX_LINES` lines (issue 24, item 8).

A function's length is counted from its ``def`` line to its last line (docstring, comments
and blank lines included, decorators not), for every function: module-level, methods and
nested functions, each named by its qualified name (``Class.method``, ``outer.inner``).
The functions still too long are listed in :data:`STILL_TOO_LONG` with the reason; a listed
function that is short by now (or gone) fails too, so that the list only shrinks.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "usoctl"
MAX_LINES = 80

#: The functions still longer than MAX_LINES ("path inside usoctl/::qualified name"), each with
#: why it is not split yet. Remove an entry when its function is split (the test says so).
STILL_TOO_LONG: dict[str, str] = {}


def function_lengths(root: Path = PACKAGE) -> dict[str, int]:
    """Every function under ``root``: ``"path::qualified name"`` -> its length [lines]."""
    lengths: dict[str, int] = {}

    def visit(node: ast.AST, where: str, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = prefix + child.name
                if not isinstance(child, ast.ClassDef):
                    assert child.end_lineno is not None
                    length = child.end_lineno - child.lineno + 1
                    key = f"{where}::{name}"
                    lengths[key] = max(length, lengths.get(key, 0))  # redefinitions: the longest
                visit(child, where, name + ".")
            else:
                visit(child, where, prefix)

    for path in sorted(root.rglob("*.py")):
        where = path.relative_to(root).as_posix()
        visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), where, "")
    return lengths


def test_the_walk_finds_functions_methods_and_nested_ones(tmp_path):
    (tmp_path / "m.py").write_text(
        "def short():\n    pass\n\n\n"
        "class C:\n    def method(self):\n" + "        x = 1\n" * 80 + "\n"
        "    @property\n    def prop(self):\n        def inner():\n            pass\n"
        "        return inner\n",
        encoding="utf-8",
    )
    assert function_lengths(tmp_path) == {
        "m.py::short": 2,
        "m.py::C.method": 81,
        "m.py::C.prop": 4,
        "m.py::C.prop.inner": 2,
    }


def test_no_function_in_usoctl_is_longer_than_80_lines():
    lengths = function_lengths()
    too_long = {key: n for key, n in lengths.items() if n > MAX_LINES and key not in STILL_TOO_LONG}
    assert not too_long, (
        f"functions longer than {MAX_LINES} lines (split them into pieces named for what they "
        "do): " + ", ".join(f"usoctl/{key} ({n} lines)" for key, n in sorted(too_long.items()))
    )


def test_the_list_of_functions_still_too_long_only_shrinks():
    lengths = function_lengths()
    stale = {key: lengths.get(key) for key in STILL_TOO_LONG if lengths.get(key, 0) <= MAX_LINES}
    assert not stale, "remove from STILL_TOO_LONG (short now, or gone): " + ", ".join(
        f"usoctl/{key} ({'gone' if n is None else f'{n} lines'})"
        for key, n in sorted(stale.items())
    )
