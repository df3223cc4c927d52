"""Strict reading of TOML files (constraint sets, tool and cell files).

Every value is checked for type, range and unit; unknown keys are refused. Errors name the
file, the key, the value and what is allowed. Units live in the key names (``_mm``, ``_mm_s``,
``_deg``, ...): a key with the right stem but another unit suffix is reported as a wrong unit.
"""

from __future__ import annotations

import math
import stat
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError
from .transforms import check_rigid

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

UNIT_SUFFIXES = (
    "_mm_s3",
    "_mm_s2",
    "_mm_s",
    "_mm",
    "_m_s3",
    "_m_s2",
    "_m_s",
    "_m",
    "_deg_s",
    "_deg",
    "_rad_s",
    "_rad",
    "_ms",
    "_s",
    "_kg",
    "_cm",
    "_um",
    "_in",
)


def _unit_stem(key: str) -> tuple[str, str]:
    for suffix in UNIT_SUFFIXES:
        if key.endswith(suffix):
            return key[: -len(suffix)], suffix[1:]
    return key, ""


MAX_FILE_BYTES = 1 << 20
"""[bytes] Largest TOML file read: constraint sets, tool, cell and calibration files are a few
kB, so anything larger is not one of them (and is not read into memory)."""

_UTF8_BOM = b"\xef\xbb\xbf"
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")
_FILE_KIND = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a named pipe"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)
_ALLOWED = "expected a UTF-8 TOML text file"


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file: UTF-8 text (a leading UTF-8 byte-order mark is skipped).

    Every TOML reader (constraint sets, tool, cell and calibration files) goes through here,
    so each gets the same checks of the file itself, before any key is read.

    Args:
        path: The file.

    Returns:
        The parsed document.

    Raises:
        ConfigError: naming the file (no key, except for an integer too large for a float):
            it does not exist, is not a regular file (a directory, a device, a pipe), cannot
            be read (permissions, I/O error), is larger than :data:`MAX_FILE_BYTES`, is not
            UTF-8 text (UTF-16, binary data, invalid bytes) or not valid TOML (with the line).
    """
    path = Path(path)
    name = str(path)
    text = _decode(_read_bytes(path, name), name)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"not valid TOML: {e}", path=name) from e
    except RecursionError as e:
        raise ConfigError("not valid TOML: arrays or tables nested too deeply", path=name) from e
    except ValueError as e:  # int() of more digits than sys.get_int_max_str_digits()
        raise ConfigError(
            f"not valid TOML: an integer of more than {sys.get_int_max_str_digits()} digits; "
            f"allowed: numbers within +-{sys.float_info.max:.3g}",
            path=name,
        ) from e
    _check_integers(data, name, "")
    return data


def _read_bytes(path: Path, name: str) -> bytes:
    """The bytes of a regular file of at most :data:`MAX_FILE_BYTES` (errors name it)."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError as e:
        raise ConfigError(f"file not found; {_ALLOWED}", path=name) from e
    except OSError as e:
        raise ConfigError(f"cannot read the file: {_os_reason(e)}", path=name) from e
    except ValueError as e:  # a zero byte in the name
        raise ConfigError(f"not a file name: {e}; {_ALLOWED}", path=shown(name)) from e
    for is_kind, kind in _FILE_KIND:
        if is_kind(mode):  # a pipe or a device could block or never end: not even opened
            raise ConfigError(f"is {kind}, not a file; {_ALLOWED}", path=name) from None
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)  # /proc files have st_size 0: count what is read
    except OSError as e:
        raise ConfigError(f"cannot read the file: {_os_reason(e)}", path=name) from e
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(
            f"file larger than {MAX_FILE_BYTES} bytes; {_ALLOWED} (a few kB)", path=name
        )
    return raw


def _os_reason(e: OSError) -> str:
    return e.strerror or type(e).__name__


def _decode(raw: bytes, name: str) -> str:
    """``raw`` as UTF-8 text without a leading byte-order mark (errors name the file)."""
    if raw.startswith(_UTF16_BOMS):
        raise ConfigError(f"is UTF-16 text (byte-order mark {raw[:2]!r}); {_ALLOWED}", path=name)
    if raw.startswith(_UTF8_BOM):
        raw = raw[len(_UTF8_BOM) :]
    if b"\x00" in raw:
        # UTF-16 without a byte-order mark: ASCII characters with a zero byte every other byte.
        even, odd = raw[0::2], raw[1::2]
        if raw and max(even.count(0), odd.count(0)) >= 0.4 * (len(raw) / 2):
            raise ConfigError(
                f"looks like UTF-16 text (every other byte is zero); {_ALLOWED}", path=name
            )
        raise ConfigError(f"is binary data (has zero bytes); {_ALLOWED}", path=name)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        column = e.start - (raw.rfind(b"\n", 0, e.start) + 1) + 1
        raise ConfigError(
            f"not UTF-8 text: byte {raw[e.start : e.start + 1]!r} at line {line}, column "
            f"{column} is not valid UTF-8; {_ALLOWED}",
            path=name,
        ) from e


def _check_integers(value: Any, path: str, key: str) -> None:
    """Refuse integers too large for a float anywhere in a parsed document (naming the key)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_integers(v, path, f"{key}.{k}" if key else k)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_integers(v, path, f"{key}[{i}]")
    elif isinstance(value, int) and not isinstance(value, bool):
        try:
            float(value)
        except OverflowError as e:
            raise ConfigError(_too_large(value), path=path, key=printable_key(key)) from e


def _too_large(value: float) -> str:
    """The message for an integer too large for a float (``value`` is an int)."""
    return (
        f"value {shown(value)} is too large: an integer of {len(str(abs(value)))} digits; "
        f"allowed: numbers within +-{sys.float_info.max:.3g}"
    )


def _as_float(value: int) -> float:
    """``float(value)``, or inf for an integer too large for a float."""
    try:
        return float(value)
    except OverflowError:
        return math.inf


def shown(value: Any, limit: int = 80) -> str:
    """``repr(value)`` for a message, shortened when longer than ``limit`` characters."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[: limit - 20]}...{text[-12:]} ({len(text)} characters)"


def printable_key(key: str) -> str:
    """``key`` for a message: as it is, or quoted and escaped (``repr``) if it holds a line
    break, a control character or white space at an end, or is empty; shortened when long."""
    if key and key.isprintable() and key.strip() == key:
        return key if len(key) <= 80 else shown(key)
    return shown(key)


class Table:
    """One TOML table being read: typed getters that remember which keys were used.

    Args:
        data: The table's dict.
        path: File the table comes from (for messages).
        name: Dotted name of the table (``""`` for the root).
    """

    def __init__(self, data: dict[str, Any], path: str, name: str = ""):
        self.data = data
        self.path = path
        self.name = name
        self._used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.name}.{key}" if self.name else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(message, path=self.path, key=printable_key(self._key(key)))

    def has(self, key: str) -> bool:
        return key in self.data

    def allow(self, *keys: str) -> None:
        """Declare optional keys as known (for :meth:`finish`) without reading them."""
        self._used.update(keys)

    def value(self, key: str) -> Any:
        """The raw value of a required key (for types without a getter; validate it!)."""
        return self._raw(key, _REQUIRED)

    def _raw(self, key: str, default: Any) -> Any:
        self._used.add(key)
        if key in self.data:
            return self.data[key]
        stem, unit = _unit_stem(key)
        for other in self.data:
            other_stem, other_unit = _unit_stem(other)
            if other_stem == stem and other != key:
                raise self.error(
                    other,
                    f"wrong unit {other_unit or 'none'!r} in {printable_key(other)} = "
                    f"{shown(self.data[other])}: "
                    f"write {key!r} (unit {unit.replace('_', '/') or 'none'})",
                )
        if default is not _REQUIRED:
            return default
        raise self.error(key, "missing required key")

    def table(self, key: str, required: bool = True) -> Table:
        raw = self._raw(key, _REQUIRED if required else {})
        if not isinstance(raw, dict):
            raise self.error(key, f"expected a table, got {type(raw).__name__} {shown(raw)}")
        return Table(raw, self.path, self._key(key))

    def string(self, key: str, default: Any = None, choices: Iterable[str] | None = None) -> str:
        raw = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(raw, str):
            raise self.error(key, f"expected a string, got {shown(raw)}")
        if choices is not None and raw not in choices:
            raise self.error(key, f"value {shown(raw)} not allowed; allowed: {sorted(choices)}")
        return raw

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        lt: float | None = None,
    ) -> float:
        """A finite float within bounds (``gt`` < x, ``ge`` <= x, x <= ``le``, x < ``lt``)."""
        raw = self._raw(key, _REQUIRED if default is None else default)
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise self.error(key, f"expected a number, got {shown(raw)}")
        try:
            value = float(raw)
        except OverflowError as e:
            raise self.error(key, _too_large(raw)) from e
        self._check_range(key, value, gt, ge, le, lt)
        return value

    def _check_range(self, key, value, gt, ge, le, lt) -> None:
        _, unit = _unit_stem(key)
        u = f" {unit.replace('_', '/')}" if unit else ""
        if not math.isfinite(value):
            raise self.error(key, f"value {value!r} is not finite; allowed: a finite number")
        if gt is not None and not value > gt:
            raise self.error(key, f"value {value:g}{u} not allowed; must be > {gt:g}{u}")
        if ge is not None and not value >= ge:
            raise self.error(key, f"value {value:g}{u} not allowed; must be >= {ge:g}{u}")
        if le is not None and not value <= le:
            raise self.error(key, f"value {value:g}{u} not allowed; must be <= {le:g}{u}")
        if lt is not None and not value < lt:
            raise self.error(key, f"value {value:g}{u} not allowed; must be < {lt:g}{u}")

    def vector(self, key: str, size: int, default: Any = None) -> np.ndarray:
        """A list of ``size`` finite numbers, as a float array."""
        raw = self._raw(key, _REQUIRED if default is None else default)
        if (
            not isinstance(raw, list)
            or len(raw) != size
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in raw)
        ):
            raise self.error(key, f"expected a list of {size} numbers, got {shown(raw)}")
        for v in raw:
            if isinstance(v, int) and not math.isfinite(_as_float(v)):
                raise self.error(key, _too_large(v))
        arr = np.array(raw, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.error(
                key,
                f"value {raw!r} has non-finite entries; allowed: finite numbers (a literal "
                "beyond +-1.8e308, such as 1e400, reads as inf)",
            )
        return arr

    def finish(self) -> None:
        """Refuse keys that no getter asked for (naming the key and its value)."""
        unknown = sorted(set(self.data) - self._used)
        if not unknown:
            return
        key = unknown[0]
        value = self.data[key]
        stem, unit = _unit_stem(key)
        for used in sorted(self._used):
            used_stem, used_unit = _unit_stem(used)
            if used_stem == stem and unit != used_unit:
                raise self.error(
                    key,
                    f"wrong unit {unit or 'none'!r} in {printable_key(key)} = {shown(value)}: "
                    f"write {used!r} "
                    f"(unit {used_unit.replace('_', '/') or 'none'})",
                )
        what = "table" if isinstance(value, dict) else f"key (value {shown(value)})"
        raise self.error(key, f"unknown {what}; allowed here: {sorted(self._used)}")


def rigid_matrix(t: Table, key: str) -> np.ndarray:
    """The rigid 4x4 pose at required ``key`` of ``t`` (translation [mm]), checked
    (:func:`usoctl.transforms.check_rigid`); a calibration or a registration file's matrix.

    Raises:
        ConfigError: naming the file, the key and the value.
    """
    raw = t.value(key)
    if (
        not isinstance(raw, list)
        or len(raw) != 4
        or any(not isinstance(row, list) or len(row) != 4 for row in raw)
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for row in raw for v in row)
    ):
        raise t.error(key, f"expected a 4x4 list of numbers (mm), got {shown(raw)}")
    try:
        return check_rigid(raw, key)
    except ValueError as e:
        raise t.error(key, str(e)) from e


def provenance(t: Table) -> tuple[dict[str, float], dict[str, str]]:
    """The optional ``[.residuals]`` (name -> number >= 0) and ``[.inputs]`` (file name ->
    ``"sha256:..."``) tables of a calibration or a registration file."""
    residuals: dict[str, float] = {}
    inputs: dict[str, str] = {}
    if t.has("residuals"):
        res = t.table("residuals")
        for key in list(res.data):
            residuals[key] = res.number(key, ge=0.0)
        res.finish()
    else:
        t.allow("residuals")
    if t.has("inputs"):
        inp = t.table("inputs")
        for key in list(inp.data):
            inputs[key] = inp.string(key)
        inp.finish()
    else:
        t.allow("inputs")
    return residuals, inputs


class _Required:
    def __repr__(self) -> str:
        return "<required>"


_REQUIRED: Any = _Required()
