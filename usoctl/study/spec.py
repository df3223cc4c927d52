"""The study file: the distributions of plans, cells and faults, the number of runs, the seed.

Read strictly (:class:`usoctl.config.Table`): units are part of the key names, unknown keys and
tables are refused, a range is ``[low, high]`` with ``low <= high`` inside the key's bounds, a
list of choices is not empty and holds only allowed names. Every error names the file, the key
and what is allowed. The shipped default is ``usoctl/study/default_study.toml``
(:func:`default_study_file`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import Table, load_toml, shown
from ..errors import ConfigError

#: Shapes of a plan, kinds of cell, true-blade estimates and faults a study may draw.
SHAPES = ("straight", "curved")
CELL_KINDS = ("kinematic", "elastic")
COMPENSATIONS = ("monitor", "tracker")
FAULTS = (
    "none",
    "packet_loss",
    "command_loss",
    "command_delay",
    "late_ticks",
    "stiff_spot",
    "connection_lost",
    "operator_pause",
    "operator_abort",
)
#: Faults of the operator: stepped from the study's own loop (:mod:`usoctl.study.stepped`).
OPERATOR_FAULTS = ("operator_pause", "operator_abort")


@dataclass(frozen=True)
class Range:
    """A closed range ``[low, high]`` drawn uniformly (whole numbers when ``integer``)."""

    low: float
    high: float
    integer: bool = False


@dataclass(frozen=True)
class PlanSpace:
    """Distributions of the plans (file units: mm, mm/s, deg)."""

    shapes: tuple[str, ...]
    length_mm: Range
    depth_mm: Range
    passes: Range
    cutting_mm_s: Range
    insertion_mm_s: Range
    heading_deg: Range
    tilt_deg: Range
    offset_mm: Range
    surface_height_mm: Range
    lateral_mm: Range
    curved_lateral_mm: Range
    bend_mm: Range


@dataclass(frozen=True)
class CellSpace:
    """Distributions of the cells."""

    kinds: tuple[str, ...]
    bench_cell: str
    stiffness_error: Range
    tracker_noise_mm: Range
    tracker_dropout: Range
    calibration_mm: Range
    compensation: tuple[str, ...]


@dataclass(frozen=True)
class FaultMix:
    """The fault drawn for a case (weights by name) and each fault's parameters."""

    weights: dict[str, float]
    loss_fraction: Range
    delay_ticks: Range
    late_count: Range
    late_ms: Range
    stiff_gain: Range
    lost_at: Range
    operator_at: Range
    pause_s: Range


@dataclass(frozen=True)
class Study:
    """A validated study file.

    Attributes:
        name: Free text.
        source: The file it was read from.
        runs: Number of cases.
        seed: The study's seed.
        tick_s: Control tick [s].
        plan, cell, faults: The distributions.
        digest: SHA-256 of the file's bytes (a results folder belongs to one study file).
    """

    name: str
    source: str
    runs: int
    seed: int
    tick_s: float
    plan: PlanSpace
    cell: CellSpace
    faults: FaultMix
    digest: str = dataclasses.field(default="", compare=False)


def default_study_file() -> Path:
    """The shipped default study file."""
    return Path(__file__).with_name("default_study.toml")


def _range(t: Table, key: str, lo: float, hi: float, *, integer: bool = False) -> Range:
    """A ``[low, high]`` range inside ``[lo, hi]`` (``lo`` excluded when it is 0 and the
    quantity must be positive: pass ``lo`` slightly above)."""
    raw = t.value(key)
    kind = "whole numbers" if integer else "numbers"
    allowed = f"allowed: [low, high] of {kind}, {lo:g} <= low <= high <= {hi:g}"
    if (
        not isinstance(raw, list)
        or len(raw) != 2
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in raw)
    ):
        raise t.error(key, f"value {shown(raw)} is not a range; {allowed}")
    low, high = float(raw[0]), float(raw[1])
    if integer and (low != int(low) or high != int(high)):
        raise t.error(key, f"value {shown(raw)} is not whole; {allowed}")
    if low > high:
        raise t.error(key, f"range {shown(raw)} is empty (low > high); {allowed}")
    if low < lo or high > hi:
        raise t.error(key, f"range {shown(raw)} out of bounds; {allowed}")
    return Range(low, high, integer)


def _positive_range(t: Table, key: str, hi: float) -> Range:
    r = _range(t, key, 0.0, hi)
    if r.low <= 0.0:
        raise t.error(key, f"range [{r.low:g}, {r.high:g}] not allowed; must be > 0 and <= {hi:g}")
    return r


def _choices(t: Table, key: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    raw = t.value(key)
    what = f"allowed: a non-empty list of {list(allowed)}"
    if not isinstance(raw, list) or not raw:
        raise t.error(key, f"value {shown(raw)} not allowed; {what}")
    for v in raw:
        if v not in allowed:
            raise t.error(key, f"choice {shown(v)} not allowed; {what}")
    return tuple(raw)


def _read_plan(t: Table) -> PlanSpace:
    space = PlanSpace(
        shapes=_choices(t, "shapes", SHAPES),
        length_mm=_positive_range(t, "length_mm", 100.0),
        depth_mm=_positive_range(t, "depth_mm", 10.0),
        passes=_range(t, "passes", 1, 4, integer=True),
        cutting_mm_s=_positive_range(t, "cutting_mm_s", 20.0),
        insertion_mm_s=_positive_range(t, "insertion_mm_s", 10.0),
        heading_deg=_range(t, "heading_deg", -180.0, 180.0),
        tilt_deg=_range(t, "tilt_deg", 0.0, 30.0),
        offset_mm=_range(t, "offset_mm", -100.0, 100.0),
        surface_height_mm=_range(t, "surface_height_mm", 0.0, 400.0),
        lateral_mm=_positive_range(t, "lateral_mm", 2.0),
        curved_lateral_mm=_positive_range(t, "curved_lateral_mm", 2.0),
        bend_mm=_range(t, "bend_mm", 0.0, 5.0),
    )
    t.finish()
    return space


def _bench_cell(t: Table, folder: Path) -> str:
    """``bench_cell``: a shipped bench cell's name, or a file (relative to the study file),
    read once here so that a bad one is refused before any case runs."""
    from ..sim.bench_cell import SHIPPED, resolve_bench_cell

    name = t.string("bench_cell", "default")
    if name not in SHIPPED:
        path = Path(name) if Path(name).is_absolute() else folder / name
        if not path.is_file():
            raise t.error(
                "bench_cell",
                f"value {shown(name)} not allowed; allowed: {sorted(SHIPPED)} or a bench cell "
                "file (relative to the study file)",
            )
        name = str(path)
    try:
        resolve_bench_cell(name)
    except ConfigError as e:
        raise t.error("bench_cell", f"the bench cell {shown(name)} is refused: {e}") from e
    return name


def _read_cell(t: Table, folder: Path) -> CellSpace:
    space = CellSpace(
        kinds=_choices(t, "kinds", CELL_KINDS),
        bench_cell=_bench_cell(t, folder),
        stiffness_error=_range(t, "stiffness_error", 0.0, 0.9),
        tracker_noise_mm=_range(t, "tracker_noise_mm", 0.0, 1.0),
        tracker_dropout=_range(t, "tracker_dropout", 0.0, 0.9),
        calibration_mm=_range(t, "calibration_mm", 0.0, 2.0),
        compensation=_choices(t, "compensation", COMPENSATIONS),
    )
    t.finish()
    return space


def _read_faults(t: Table) -> FaultMix:
    weights = {name: t.number(name, 0.0, ge=0.0, le=1e6) for name in FAULTS}
    if not any(weights.values()):
        raise t.error(
            FAULTS[0],
            f"every fault weight is 0; allowed: weights >= 0 of {FAULTS}, at least one > 0",
        )
    mix = FaultMix(
        weights=weights,
        loss_fraction=_range(t, "loss_fraction", 0.0, 0.5),
        delay_ticks=_range(t, "delay_ticks", 1, 10, integer=True),
        late_count=_range(t, "late_count", 1, 50, integer=True),
        late_ms=_range(t, "late_ms", 0.0, 100.0),
        stiff_gain=_range(t, "stiff_gain", 1.0, 100.0),
        lost_at=_range(t, "lost_at", 0.0, 1.0),
        operator_at=_range(t, "operator_at", 0.0, 1.0),
        pause_s=_range(t, "pause_s", 0.0, 10.0),
    )
    t.finish()
    return mix


def _whole(t: Table, key: str, ge: int, le: int) -> int:
    raw = t.value(key)
    if isinstance(raw, bool) or not isinstance(raw, int):
        raise t.error(
            key, f"value {shown(raw)} not allowed; allowed: a whole number in [{ge}, {le}]"
        )
    if not ge <= raw <= le:
        raise t.error(key, f"value {raw} not allowed; allowed: a whole number in [{ge}, {le}]")
    return int(raw)


def load_study(path: str | Path | None = None) -> Study:
    """Read and validate a study file (``None``: the shipped default).

    Raises:
        ConfigError: the file cannot be read, or a key is unknown, missing or out of range
            (the message names the file, the key and what is allowed).
    """
    path = Path(path) if path is not None else default_study_file()
    data: dict[str, Any] = load_toml(path)
    root = Table(data, str(path))
    s = root.table("study")
    name = s.string("name", "study")
    runs = _whole(s, "runs", 1, 10_000_000)
    seed = _whole(s, "seed", 0, 2**63 - 1)
    tick_s = s.number("tick_ms", ge=1.0, le=10.0) * 1e-3
    s.finish()
    study = Study(
        name=name,
        source=str(path),
        runs=runs,
        seed=seed,
        tick_s=tick_s,
        plan=_read_plan(root.table("plan")),
        cell=_read_cell(root.table("cell"), path.parent),
        faults=_read_faults(root.table("faults")),
        digest=hashlib.sha256(path.read_bytes()).hexdigest(),
    )
    root.finish()
    return study


def with_runs(study: Study, runs: int) -> Study:
    """The same study with another number of cases (cases are a function of the index, so
    the first ``runs`` are those of any longer study)."""
    if runs < 1:
        raise ConfigError(f"runs {runs} not allowed; allowed: a whole number >= 1")
    return dataclasses.replace(study, runs=int(runs))
