"""A past run read back from its folder: the tick log (a torn tail dropped), the plan rebuilt
from the log's header, the summary; every malformed value refused in words that name the file,
the key and what is allowed.

A run folder is what :class:`~usoctl.records.runlog.TickLogWriter` leaves (``ticks.json``: the
columns, the run's plan, ``tick_s``, the robot; ``ticks.bin``: one float64 row per tick) and,
when the run ended, ``summary.json``. ``usoctl replay``, ``usoctl report``, ``usoctl analyze``
and ``usoctl export`` read runs through it.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import shown
from ..errors import DataError
from ..geometry.path import SurfacePath
from ..plan import LENGTH_MM, WORKSPACE_MM, Plan, Speeds, Tolerances
from .runlog import read_log_checked

__all__ = [
    "REQUIRED_COLUMNS",
    "RunFolder",
    "is_run_folder",
    "json_float",
    "json_reason",
    "plan_from_log_header",
    "read_json_object",
    "read_run_folder",
]

#: Columns replay needs in a tick log (``state`` and ``generator`` are used when present).
REQUIRED_COLUMNS = ("t_s", "phase", "pass", "tip_meas_x_m", "tip_meas_y_m", "tip_meas_z_m")
_LOG_HELP = "a run folder written by usoctl run --log (ticks.json, ticks.bin)"


@dataclass(frozen=True)
class RunFolder:
    """A past run read from its folder.

    Attributes:
        folder: The run folder.
        ticks: Column name -> (N,) array of the whole rows of ``ticks.bin``.
        dropped_bytes: Bytes of a torn last row that were dropped (0: the file was whole).
        header: ``ticks.json`` (columns, ``plan``, ``tick_s``, ``robot``).
        plan: The run's plan, rebuilt from the header's ``plan``.
        summary: ``summary.json``, or ``None`` for a killed run.
    """

    folder: Path
    ticks: dict[str, np.ndarray]
    dropped_bytes: int
    header: dict[str, Any]
    plan: Plan
    summary: dict[str, Any] | None

    @property
    def killed(self) -> bool:
        """Whether the run ended without writing its summary."""
        return self.summary is None

    @property
    def completed(self) -> bool:
        """Whether the run completed (its summary says so)."""
        return self.summary is not None and self.summary.get("completed") is True

    @property
    def last_t_s(self) -> float | None:
        """Program time of the last whole row [s], or ``None`` for an empty log."""
        t = self.ticks["t_s"]
        return float(t[-1]) if t.size else None


def is_run_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding a tick log header (``ticks.json``)."""
    try:
        return Path(path).is_dir() and (Path(path) / "ticks.json").is_file()
    except OSError:  # a name too long for the file system: no folder
        return False


def read_json_object(path: Path, what: str) -> dict[str, Any]:
    """A JSON file that must hold an object.

    Raises:
        DataError: the file is unreadable, not UTF-8 JSON or not a JSON object (naming it and
            ``what`` is allowed).
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as e:
        raise DataError(f"{path}: {json_reason(e)}; allowed: {what}") from e
    if not isinstance(data, dict):
        raise DataError(f"{path}: not a JSON object; allowed: {what}")
    return data


def json_reason(e: BaseException) -> str:
    """Why a JSON file could not be read, in a few words (``e`` from reading or decoding)."""
    if isinstance(e, OSError):
        return f"cannot read the file: {e.strerror or type(e).__name__}"
    if isinstance(e, UnicodeDecodeError):
        return f"not UTF-8 text: byte {e.object[e.start : e.start + 1]!r} at offset {e.start}"
    if isinstance(e, json.JSONDecodeError):
        return f"not valid JSON: {e}"
    if isinstance(e, RecursionError):
        return "not valid JSON: arrays or objects nested too deeply"
    # int() of a number of more digits than sys.get_int_max_str_digits()
    return f"not valid JSON: a number of more than {sys.get_int_max_str_digits()} digits"


def json_float(v: Any) -> float | None:
    """``v`` as a float if it is a finite JSON number (not a bool, not beyond a float)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        x = float(v)
    except OverflowError:  # an integer beyond +-1.8e308
        return None
    return x if math.isfinite(x) else None


def _number(table: dict[str, Any], key: str, where: str, positive: bool = False) -> float:
    v = table.get(key)
    x = json_float(v)
    if x is None or (positive and x <= 0):
        raise DataError(
            f"{where}: {key} = {shown(v)}; allowed: a finite number{' > 0' if positive else ''}"
        )
    return x


def _vector(table: dict[str, Any], key: str, where: str) -> np.ndarray:
    v = table.get(key)
    if not (isinstance(v, list) and len(v) == 3 and all(json_float(x) is not None for x in v)):
        raise DataError(f"{where}: {key} = {shown(v)}; allowed: three finite numbers")
    return np.array(v, dtype=float)


def _table(table: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    v = table.get(key)
    if not isinstance(v, dict):
        raise DataError(f"{where}: {key} = {shown(v)}; allowed: a table (JSON object)")
    return v


def plan_from_log_header(header: dict[str, Any], path: str | Path) -> Plan:
    """The plan of a run, rebuilt from its log header's ``plan`` (``Plan.summary_dict``).

    Args:
        header: ``ticks.json`` as a dict.
        path: The header's file (for messages).

    Returns:
        The :class:`~usoctl.plan.Plan` in SI units (``tool`` is ``None``: only its name is
        logged).

    Raises:
        DataError: the header holds no plan, or a value of it is missing or malformed (naming
            the file, the key and what is allowed).
    """
    where = f"{path}: plan"
    meta = header.get("plan")
    if not isinstance(meta, dict):
        raise DataError(
            f"{path}: no plan in the header; allowed: the header of a run written by usoctl run"
        )
    entry, end, normal = _logged_line(meta, where)
    sp, tol = _table(meta, "speeds", where), _table(meta, "tolerances", where)
    speeds = _logged_speeds(sp, f"{where}.speeds")
    tolerances = _logged_tolerances(tol, f"{where}.tolerances")
    curved = _logged_path(meta, where)
    return Plan(
        path=curved,
        name=str(meta.get("name", "")),
        source=str(meta.get("source", "")),
        entry=entry,
        end=end,
        normal=normal,
        target_depth=_number(meta, "target_depth_mm", where, positive=True) / 1e3,
        pass_depth=_number(meta, "pass_depth_mm", where, positive=True) / 1e3,
        approach_height=_number(meta, "approach_height_mm", where, positive=True) / 1e3,
        speeds=speeds,
        tolerances=tolerances,
    )


def _logged_line(meta: dict[str, Any], where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The logged plan's line: entry [m], end [m] (within the workspace) and unit normal,
    making a line of non-zero length across the normal, at most the constraint sets' bound.

    Raises:
        DataError: naming the key and what is allowed.
    """
    points = {key: _vector(meta, key, where) for key in ("entry_mm", "end_mm")}
    for key, point in points.items():
        if not np.all(np.abs(point) <= WORKSPACE_MM):
            raise DataError(
                f"{where}: {key} = {shown(meta[key])}; allowed: every coordinate within "
                f"-{WORKSPACE_MM:g} to {WORKSPACE_MM:g} mm of the robot base"
            )
    entry, end = points["entry_mm"] / 1e3, points["end_mm"] / 1e3
    normal = _vector(meta, "normal", where)
    scale = float(np.max(np.abs(normal)))
    normal = normal / scale if scale > 0.0 else normal  # its norm neither over- nor underflows
    norm = float(np.linalg.norm(normal))
    d = end - entry
    along = d - (d @ normal) * normal / norm**2 if norm > 0 else d
    length_mm = float(np.linalg.norm(along)) * 1e3
    if norm == 0.0 or length_mm <= 1e-6:
        raise DataError(
            f"{where}: entry_mm, end_mm and normal make no line; allowed: a line of non-zero "
            "length across a non-zero normal"
        )
    if length_mm > LENGTH_MM["le"]:
        raise DataError(
            f"{where}: entry_mm, end_mm and normal make a line {length_mm:g} mm long; allowed: "
            f"at most {LENGTH_MM['le']:g} mm (the constraint sets' bound)"
        )
    return entry, end, normal / norm


def _logged_speeds(sp: dict[str, Any], where: str) -> Speeds:
    """The logged plan's speeds [m/s], acceleration [m/s^2] and jerk [m/s^3], each > 0."""
    return Speeds(
        *(
            _number(sp, key, where, positive=True) / 1e3
            for key in (
                "approach_mm_s",
                "insertion_mm_s",
                "cutting_mm_s",
                "retraction_mm_s",
                "max_acceleration_mm_s2",
                "max_jerk_mm_s3",
            )
        )
    )


def _logged_tolerances(tol: dict[str, Any], where: str) -> Tolerances:
    """The logged plan's tolerances [m], [rad] (surface clearance and end overrun when
    logged, else the defaults)."""
    return Tolerances(
        lateral=_number(tol, "lateral_mm", where, positive=True) / 1e3,
        floor_margin=_number(tol, "floor_margin_mm", where) / 1e3,
        orientation=math.radians(_number(tol, "orientation_deg", where, positive=True)),
        **{
            name: _number(tol, f"{name}_mm", where) / 1e3
            for name in ("surface_clearance", "end_overrun")
            if f"{name}_mm" in tol
        },
    )


def _logged_path(meta: dict[str, Any], where: str) -> SurfacePath | None:
    """The curved path of a logged plan (``plan.path.stations_mm`` / ``normals``), if any."""
    logged = meta.get("path")
    if logged is None:
        return None
    try:
        stations = np.array(logged["stations_mm"], dtype=float) / 1e3
        normals = np.array(logged["normals"], dtype=float)
        ok = (
            stations.ndim == 2
            and stations.shape[1:] == (3,)
            and normals.shape == stations.shape
            and 2 <= len(stations) <= 1_000_000
            and np.all(np.isfinite(stations))
            and np.all(np.isfinite(normals))
            and np.all(np.abs(stations) <= WORKSPACE_MM / 1e3)
            and np.all(np.linalg.norm(normals, axis=1) > 0.5)
        )
        if ok:
            return SurfacePath(stations, normals)
        problem = "not (N, 3) finite stations within the workspace with unit normals"
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        problem = f"{type(e).__name__}: {e}"
    raise DataError(
        f"{where}.path: {problem}; allowed: the stations_mm and normals usoctl run logs"
    )


def read_run_folder(path: str | Path) -> RunFolder:
    """Read a run folder: its tick log (a torn tail dropped), plan and summary.

    Raises:
        DataError: ``path`` is not a run folder, or a file of it is malformed (naming the
            file and what is allowed).
    """
    folder = Path(path)
    try:
        if not folder.is_dir():
            what = "does not exist" if not folder.exists() else "is a file, not a folder"
            raise DataError(f"{shown(path, 120)}: {what}; allowed: {_LOG_HELP}")
        for name in ("ticks.json", "ticks.bin"):
            if not (folder / name).is_file():
                raise DataError(
                    f"{shown(path, 120)}: not a run folder: no {name}; allowed: {_LOG_HELP}"
                )
    except OSError as e:  # a name too long for the file system
        raise DataError(f"{shown(path, 120)}: {e.strerror}; allowed: {_LOG_HELP}") from e
    header = read_json_object(folder / "ticks.json", "a tick log header written by usoctl run")
    ticks, dropped = read_log_checked(folder)
    missing = [c for c in REQUIRED_COLUMNS if c not in ticks]
    if missing:
        raise DataError(
            f"{folder / 'ticks.json'}: no column {', '.join(missing)}; allowed: the tick log "
            "of usoctl run"
        )
    bad = np.flatnonzero(~np.isfinite(ticks["t_s"]))
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"{folder / 'ticks.bin'}: row {i + 1}: t_s = {float(ticks['t_s'][i])!r}; allowed: "
            "a finite program time [s] in every row (the tick log of usoctl run)"
        )
    plan = plan_from_log_header(header, folder / "ticks.json")
    summary = None
    if (folder / "summary.json").exists():
        summary = read_json_object(folder / "summary.json", "the summary written by usoctl run")
        _check_summary(summary, folder / "summary.json")
    return RunFolder(folder, ticks, dropped, header, plan, summary)


def _check_summary(summary: dict[str, Any], path: Path) -> None:
    """Refuse a ``summary.json`` whose keys replay reads have the wrong type.

    Raises:
        DataError: naming the file, the key, its value and what is allowed.
    """
    expected: dict[str, tuple[type | tuple[type, ...], str]] = {
        "completed": (bool, "true or false"),
        "fault": ((str, type(None)), "a fault name or null"),
        "fault_message": ((str, type(None)), "a string"),
        "procedure": (list, "a list of state changes"),
    }
    for key, (kind, allowed) in expected.items():
        if key in summary and not isinstance(summary[key], kind):
            raise DataError(f"{path}: {key} = {shown(summary[key])}; allowed: {allowed}")
    for i, p in enumerate(summary.get("procedure") or []):
        if not (isinstance(p, dict) and isinstance(p.get("state"), str)):
            raise DataError(
                f"{path}: procedure[{i}] = {shown(p)}; allowed: an object with the state's name "
                '("state"), its time ("t_s") and "reason"'
            )
