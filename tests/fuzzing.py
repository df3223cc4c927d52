"""What the fuzz tests share (tests/test_fuzz_*.py): value strategies, mutators of valid
documents, a TOML writer and the checks of a refusal (typed, one short line, exit 2).

A fuzzed input must either be accepted or be refused with a subclass of
:class:`usoctl.errors.UsoctlError` whose message is ONE line naming the file or flag; through
the command line the refusal is exit 2 with one line on stderr and never a traceback.

``USOCTL_FUZZ_SCALE`` (an integer, default 1) multiplies every fuzz test's number of examples,
for a longer hunt than the suite's: ``USOCTL_FUZZ_SCALE=50 pytest tests/test_fuzz_*.py``.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as dt
import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from usoctl.cli import main
from usoctl.errors import UsoctlError

#: Longest refusal message accepted as "short" [characters] (the file's path included).
MAX_MESSAGE = 500

SCALE = max(1, int(os.environ.get("USOCTL_FUZZ_SCALE", "1")))


def fuzz_settings(examples: int) -> settings:
    """``settings`` of a fuzz test: ``examples`` x :data:`SCALE` examples, no deadline."""
    return settings(
        max_examples=examples * SCALE,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
        database=None,
    )


# -- values -----------------------------------------------------------------------------------


class Digits(str):
    """An integer literal of more digits than ``int()`` converts (``sys.int_info``'s limit),
    written as it is into a TOML or JSON file."""


HUGE_INTS = st.sampled_from([2**63, -(2**64), 10**308, 10**309, -(10**400), Digits("9" * 5000)])
SPECIAL_FLOATS = st.sampled_from(
    [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-300, -1.0]
)
NUMBERS = st.one_of(
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    SPECIAL_FLOATS,
    HUGE_INTS,
)
TEXT = st.text(max_size=12)
KEYS = st.one_of(
    st.sampled_from(["name", "x", "length_mm", "length_in", "mm", "", " ", "a.b", "_mm_s"]),
    st.text(max_size=8),
)

#: Scalars of TOML (also its dates and times).
TOML_SCALARS = st.one_of(
    NUMBERS,
    TEXT,
    st.booleans(),
    st.dates(),
    st.datetimes(),
    st.times(),
)
#: Scalars of JSON.
JSON_SCALARS = st.one_of(NUMBERS, TEXT, st.booleans(), st.none())


def nested(scalars: st.SearchStrategy) -> st.SearchStrategy:
    """Scalars, lists (also empty) and tables (also empty), nested a few levels."""
    return st.recursive(
        scalars,
        lambda children: st.one_of(
            st.lists(children, max_size=4),
            st.dictionaries(KEYS, children, max_size=3),
        ),
        max_leaves=6,
    )


TOML_VALUES = nested(TOML_SCALARS)
JSON_VALUES = nested(JSON_SCALARS)


def _near(value: Any) -> list[Any]:
    """Values close to ``value`` but likely wrong: its sign, scale, type and shape changed."""
    if isinstance(value, bool):
        return [not value, int(value), str(value)]
    if isinstance(value, Digits):
        return ["-" + value, value[:300], 0]
    if isinstance(value, int | float):
        if abs(value) > 1e300 or (isinstance(value, float) and not math.isfinite(value)):
            return [-value, 0.0, str(value), [value]]
        return [-value, value * 1e6, value + 1e-9, str(value), [value], int(value) * 10**400]
    if isinstance(value, str):
        return ["", value * 50, value + ".", " " + value, value.upper()]
    if isinstance(value, list):
        return [[], value[:-1], [*value, value[-1] if value else 0], [value], value[::-1]]
    if isinstance(value, dict):
        return [{}, [], list(value)]
    return [str(value)]


# -- mutating a document ----------------------------------------------------------------------


def _slots(doc: Any) -> list[tuple[Any, Any]]:
    """Every (container, key or index) of a nested document."""
    out: list[tuple[Any, Any]] = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append((doc, k))
            out += _slots(v)
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((doc, i))
            out += _slots(v)
    return out


@st.composite
def mutated(draw, base: dict[str, Any], values: st.SearchStrategy) -> dict[str, Any]:
    """``base`` with one to three edits: a value replaced (by a random or a nearly right
    one), a key deleted, a key added, a table's keys all dropped."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        slots = _slots(doc)
        if not slots:
            doc[draw(KEYS)] = draw(values)
            continue
        container, key = draw(st.sampled_from(slots))
        op = draw(st.sampled_from(["replace", "near", "near", "delete", "add", "clear"]))
        if op == "replace":
            container[key] = draw(values)
        elif op == "near":
            container[key] = draw(st.sampled_from(_near(container[key])))
        elif op == "delete":
            del container[key]
        elif op == "clear" and isinstance(container[key], dict | list):
            container[key].clear()
        elif isinstance(container, dict):
            container[draw(KEYS)] = draw(values)
        else:
            container.insert(key, draw(values))
    return doc


@st.composite
def byte_edits(draw, base: bytes) -> bytes:
    """``base`` with one to four random byte edits (insert, delete, overwrite, cut)."""
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, len(data)))
        op = draw(st.sampled_from(["insert", "delete", "overwrite", "cut"]))
        chunk = draw(st.binary(min_size=1, max_size=8))
        if op == "insert":
            data[at:at] = chunk
        elif op == "delete":
            del data[at : at + len(chunk)]
        elif op == "overwrite":
            data[at : at + len(chunk)] = chunk
        else:
            del data[at:]
    return bytes(data)


# -- writing TOML -----------------------------------------------------------------------------


def _toml_string(s: str) -> str:
    out = []
    for c in s:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def toml_value(v: Any) -> str:
    """``v`` as a TOML value (tables inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Digits):
        return str.__str__(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, dt.datetime | dt.date | dt.time):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_string(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_dumps(doc: dict[str, Any]) -> str:
    """A TOML document: the root's plain keys first, then one ``[table]`` per root table."""
    lines = [f"{_toml_string(k)} = {toml_value(v)}" for k, v in doc.items() if not _table(v)]
    for k, v in doc.items():
        if _table(v):
            lines.append(f"[{_toml_string(k)}]")
            lines += [f"{_toml_string(kk)} = {toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def _table(v: Any) -> bool:
    return isinstance(v, dict)


_DIGITS = "\x00digits\x00"


def json_dumps(doc: Any) -> str:
    """``json.dumps(doc)`` with every :class:`Digits` written as a number (NaN, Infinity as
    Python's json writes them)."""
    found: list[str] = []

    def mark(v: Any) -> Any:
        if isinstance(v, Digits):
            found.append(str.__str__(v))
            return _DIGITS
        if isinstance(v, dict):
            return {k: mark(x) for k, x in v.items()}
        if isinstance(v, list):
            return [mark(x) for x in v]
        return v

    text = json.dumps(mark(doc))
    for digits in found:
        text = text.replace(json.dumps(_DIGITS), digits, 1)
    return text


@st.composite
def toml_files(draw, base: dict[str, Any], text: str) -> bytes:
    """Bytes of a TOML file near ``base`` (whose file text is ``text``): the document with
    edited values and keys (mostly), its text with random byte edits, or random bytes."""
    kind = draw(st.sampled_from(["doc", "doc", "doc", "doc", "bytes", "random"]))
    if kind == "doc":
        return toml_dumps(draw(mutated(base, TOML_VALUES))).encode("utf-8")
    if kind == "bytes":
        return draw(byte_edits(text.encode("utf-8")))
    return draw(st.binary(max_size=200))


@st.composite
def json_files(draw, base: dict[str, Any]) -> bytes:
    """Bytes of a JSON file near ``base``: the document edited, its text with byte edits,
    deep nesting or a huge number, or random bytes."""
    kind = draw(st.sampled_from(["doc", "doc", "doc", "bytes", "odd", "random"]))
    if kind == "doc":
        return json_dumps(draw(mutated(base, JSON_VALUES))).encode("utf-8")
    if kind == "bytes":
        return draw(byte_edits(json.dumps(base).encode("utf-8")))
    if kind == "odd":
        return draw(
            st.sampled_from(
                [b"[" * 100_000, b'{"a":' * 50_000, b"1" * 5000, b"[]", b"null", b"", b"\xff\xfe"]
            )
        )
    return draw(st.binary(max_size=200))


# -- the checks -------------------------------------------------------------------------------


def check_message(error: BaseException, *names: str) -> str:
    """``error`` is a :class:`UsoctlError` with a short one-line message naming ``names``."""
    assert isinstance(error, UsoctlError), f"untyped {type(error).__name__}: {error}"
    message = str(error)
    assert len(message.splitlines()) == 1, message
    assert len(message) <= MAX_MESSAGE, f"{len(message)} characters: {message}"
    for name in names:
        assert name in message, (name, message)
    return message


def refusal(read: Callable[[], Any], *names: str) -> str | None:
    """``read()``: accepted (``None``) or refused with a checked message (the message)."""
    try:
        read()
    except UsoctlError as e:
        return check_message(e, *names)
    return None


class Accepted(Exception):
    """Raised in place of the work that follows a command's input checks (see
    :func:`stop_after_checks`)."""


@contextlib.contextmanager
def stop_after_checks(target: str) -> Iterator[None]:
    """Replace the function at ``target`` (``"module:name"``) by one raising
    :class:`Accepted`: a command whose input passed its checks stops there.

    A module first imported while the replacement is in place (``from .cut import build_cut``
    in ``usoctl.runtime.envelope``) binds it for good; on exit every such binding is put back,
    so no later test in the same process finds ``Accepted`` in its way.
    """
    import importlib

    import pytest

    module, name = target.split(":")
    owner = importlib.import_module(module)
    original = getattr(owner, name)

    def accepted(*args, **kwargs):
        raise Accepted

    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(owner, name, accepted)
            yield
    finally:
        for loaded in list(sys.modules.values()):
            namespace = getattr(loaded, "__dict__", None)
            if namespace is None:
                continue
            for key, value in list(namespace.items()):
                if value is accepted:
                    setattr(loaded, key, original)


def cli(capsys, argv: list[Any]) -> tuple[int | str, str, str]:
    """Run ``usoctl argv``: (exit code, or ``"accepted"`` (:class:`Accepted`), stdout,
    stderr).

    Checks: no traceback, and exit 2 comes with ONE line on stderr of at most
    :data:`MAX_MESSAGE` characters plus the command's prefix.
    """
    capsys.readouterr()
    code: int | str
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        assert isinstance(e.code, int), e.code
        code = e.code
    except Accepted:
        code = "accepted"
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out, captured.err
    if code == 2:
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1, captured.err
        assert len(lines[0]) <= MAX_MESSAGE + 60, f"{len(lines[0])} characters: {lines[0]}"
    return code, captured.out, captured.err


def write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


#: Cell texts that readers of CSV-like files meet: empty, non-finite, sentinel, odd numerals.
ODD_CELLS = st.sampled_from(
    [
        "",
        " ",
        "nan",
        "-inf",
        "1e400",
        "-3.697314E28",
        "OK",
        "MISSING",
        "Port 0x0C: x s/n:1",
        "1_000",
        "0x10",
        "\u0661\u0662",  # Arabic-Indic digits: float() and int() read them
        "9" * 5000,
        '"',
        "#",
        "=",
        "-0",
        "1e-320",
    ]
)


def _literal(v: Any) -> str:
    return str.__str__(v) if isinstance(v, Digits) else repr(v)


@st.composite
def text_edits(draw, base: str, sep: str) -> str:
    """``base`` (lines of ``sep``-separated cells) with one to four edits of cells and lines."""
    lines = [line.split(sep) for line in base.splitlines()]
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            lines.append([draw(TEXT)])
        i = draw(st.integers(0, len(lines) - 1))
        cells = lines[i]
        j = draw(st.integers(0, max(0, len(cells) - 1)))
        op = draw(
            st.sampled_from(
                ["cell", "cell", "odd", "odd", "number", "drop_cell", "add_cell", "drop_line",
                 "dup_line", "swap", "new_line"]
            )
        )  # fmt: skip
        if op in ("cell", "odd", "number") and cells:
            cells[j] = draw({"cell": TEXT, "odd": ODD_CELLS, "number": NUMBERS.map(_literal)}[op])
        elif op == "drop_cell" and cells:
            del cells[j]
        elif op == "add_cell":
            cells.insert(j, draw(st.one_of(ODD_CELLS, TEXT)))
        elif op == "drop_line":
            del lines[i]
        elif op == "dup_line":
            lines.insert(i, list(cells))
        elif op == "swap":
            k = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[k] = lines[k], lines[i]
        else:
            lines.insert(i, draw(st.lists(st.one_of(ODD_CELLS, TEXT), max_size=5)))
    return "\n".join(sep.join(cells) for cells in lines) + "\n"


@st.composite
def text_files(draw, base: str, sep: str) -> bytes:
    """Bytes of a text file near ``base``: cells and lines edited (mostly), byte edits,
    another encoding, or random bytes."""
    kind = draw(st.sampled_from(["text", "text", "text", "bytes", "utf16", "random"]))
    if kind == "text":
        return draw(text_edits(base, sep)).encode("utf-8")
    if kind == "bytes":
        return draw(byte_edits(base.encode("utf-8")))
    if kind == "utf16":
        return base.encode("utf-16")
    return draw(st.binary(max_size=200))
