"""Strict reading of TOML files (constraint sets, tool and cell files).

Every value is checked for type, range and unit; unknown keys are refused. Errors name the
file, the key, the value and what is allowed. Units live in the key names (``_mm``, ``_mm_s``,
``_deg``, ...): a key with the right stem but another unit suffix is reported as a wrong unit.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError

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


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning syntax errors into :class:`ConfigError` (with the line)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as e:
        raise ConfigError("file not found", path=str(path)) from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"not valid TOML: {e}", path=str(path)) from e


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
        return ConfigError(message, path=self.path, key=self._key(key))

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
                    f"wrong unit {other_unit or 'none'!r} in {other} = {self.data[other]!r}: "
                    f"write {key!r} (unit {unit.replace('_', '/') or 'none'})",
                )
        if default is not _REQUIRED:
            return default
        raise self.error(key, "missing required key")

    def table(self, key: str, required: bool = True) -> Table:
        raw = self._raw(key, _REQUIRED if required else {})
        if not isinstance(raw, dict):
            raise self.error(key, f"expected a table, got {type(raw).__name__} {raw!r}")
        return Table(raw, self.path, self._key(key))

    def string(self, key: str, default: Any = None, choices: Iterable[str] | None = None) -> str:
        raw = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(raw, str):
            raise self.error(key, f"expected a string, got {raw!r}")
        if choices is not None and raw not in choices:
            raise self.error(key, f"value {raw!r} not allowed; allowed: {sorted(choices)}")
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
            raise self.error(key, f"expected a number, got {raw!r}")
        value = float(raw)
        self._check_range(key, value, gt, ge, le, lt)
        return value

    def _check_range(self, key, value, gt, ge, le, lt) -> None:
        _, unit = _unit_stem(key)
        u = f" {unit.replace('_', '/')}" if unit else ""
        if not math.isfinite(value):
            raise self.error(key, f"value {value!r} is not finite")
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
            raise self.error(key, f"expected a list of {size} numbers, got {raw!r}")
        arr = np.array(raw, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.error(key, f"value {raw!r} has non-finite entries")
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
                    f"wrong unit {unit or 'none'!r} in {key} = {value!r}: write {used!r} "
                    f"(unit {used_unit.replace('_', '/') or 'none'})",
                )
        what = "table" if isinstance(value, dict) else f"key (value {value!r})"
        raise self.error(key, f"unknown {what}; allowed here: {sorted(self._used)}")


class _Required:
    def __repr__(self) -> str:
        return "<required>"


_REQUIRED: Any = _Required()
