"""Bench cell files (``robots/bench_cell_default.toml``, ``robots/bench_cell_stress.toml``).

A bench cell is the realistic simulated cell of the offline speed sweep: FRI timing, the
joint servo, the elastic joints, the tool mass, the cutting force, the optical tracker, the
calibration error and the deflection-compensation switch. Every value of the shipped files
carries its source or is labelled an assumption. Files are read strictly with
:class:`usoctl.config.Table` (types, ranges, unknown keys refused).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Table, load_toml
from ..errors import ConfigError
from ..model.cell import CellSpec, load_cell
from ..resources import robot_file

#: Names accepted by :func:`resolve_bench_cell` besides a file path.
SHIPPED = {"default": "bench_cell_default.toml", "stress": "bench_cell_stress.toml"}


@dataclass(frozen=True)
class FriSpec:
    """FRI timing: send period [s], command delay [cycles], delay jitter (+-) [s]."""

    period: float
    delay_cycles: int
    jitter: float


@dataclass(frozen=True)
class ServoSpec:
    """Motor-side 2nd-order servo: ``kp`` (7,) [1/s^2] (wn = sqrt(kp)), damping ratio."""

    kp: np.ndarray
    zeta: float


@dataclass(frozen=True)
class JointSpec:
    """Elastic joints: nominal stiffness (7,) [Nm/rad], spread of the true stiffness (+-,
    fraction), spring damping ratio, torque limits (7,) [Nm]."""

    stiffness: np.ndarray
    stiffness_spread: float
    damping_ratio: float
    torque_limit: np.ndarray


@dataclass(frozen=True)
class CuttingSpec:
    """Cutting force model (see :mod:`usoctl.sim.cutting_force`); SI units."""

    gain: float  # [N]
    ref_depth: float  # [m]
    ref_speed: float  # [m/s]
    speed_exponent: float
    normal_ratio: float
    noise: float  # RMS fraction
    noise_bandwidth: float  # [Hz]
    density_amplitude: float
    density_patch: float  # [m]
    spike_gain: float
    spike_rate: float  # [Hz]
    spike_duration: float  # [s]


@dataclass(frozen=True)
class TrackerSpec:
    """Optical tracker: rate [Hz], latency [s], per-axis noise RMS [m], bias norm [m],
    dropout fraction."""

    rate: float
    latency: float
    noise: float
    bias: float
    dropout: float


@dataclass(frozen=True)
class CalibrationSpec:
    """Calibration error of the tracked measurement: tip offset [m], base registration
    translation [m] and rotation [rad]."""

    tip_offset: float
    base_translation: float
    base_rotation: float


@dataclass(frozen=True)
class CompensationSpec:
    """Deflection compensation switch, low-pass time constant [s] (0: no filter), the
    compensator's joint stiffness (7,) [Nm/rad] (``[compensation] stiffness_nm_rad``, e.g.
    identified by ``usoctl identify``; ``None``: the nominal ``[joints]`` stiffness) and
    whether the compensating modes also shift the command by the servos' lag across the
    motion (``servo_lag``, :class:`usoctl.estimation.servo_lag.ServoLag`); the torque mode's
    faster low-pass of the normal component [s] (``release_ms``, ``None``: none)."""

    enabled: bool
    filter_time: float
    stiffness: np.ndarray | None = None
    servo_lag: bool = False
    release_time: float | None = None


@dataclass(frozen=True)
class BenchCell:
    """One bench cell (all values SI)."""

    name: str
    cell: CellSpec
    fri: FriSpec
    servo: ServoSpec
    joints: JointSpec
    tool_mass: float
    cutting: CuttingSpec
    tracker: TrackerSpec
    calibration: CalibrationSpec
    compensation: CompensationSpec
    source: str = ""

    @property
    def compensation_stiffness(self) -> np.ndarray:
        """(7,) joint stiffness the compensator uses [Nm/rad]: the identified one of
        ``[compensation] stiffness_nm_rad`` when the file has it, else the nominal one."""
        k = self.compensation.stiffness
        return (self.joints.stiffness if k is None else k).copy()

    def replace(self, **changes) -> BenchCell:
        """A copy with some top-level fields changed (e.g. ``fri=...``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-able parameters in file units (mm, ms, deg), as written in the file."""
        f, s, j, c, t, k, m = (
            self.fri,
            self.servo,
            self.joints,
            self.cutting,
            self.tracker,
            self.calibration,
            self.compensation,
        )
        return {
            "name": self.name,
            "source": self.source,
            "fri": {
                "period_ms": f.period * 1e3,
                "delay_cycles": f.delay_cycles,
                "jitter_ms": f.jitter * 1e3,
            },
            "servo": {"kp": s.kp.tolist(), "zeta": s.zeta},
            "joints": {
                "stiffness_nm_rad": j.stiffness.tolist(),
                "stiffness_spread": j.stiffness_spread,
                "damping_ratio": j.damping_ratio,
                "torque_limit_nm": j.torque_limit.tolist(),
            },
            "tool": {"mass_kg": self.tool_mass},
            "cutting": {
                "gain_n": c.gain,
                "ref_depth_mm": c.ref_depth * 1e3,
                "ref_speed_mm_s": c.ref_speed * 1e3,
                "speed_exponent": c.speed_exponent,
                "normal_ratio": c.normal_ratio,
                "noise": c.noise,
                "noise_bandwidth_hz": c.noise_bandwidth,
                "density_amplitude": c.density_amplitude,
                "density_patch_mm": c.density_patch * 1e3,
                "spike_gain": c.spike_gain,
                "spike_rate_hz": c.spike_rate,
                "spike_duration_ms": c.spike_duration * 1e3,
            },
            "tracker": {
                "rate_hz": t.rate,
                "latency_ms": t.latency * 1e3,
                "noise_mm": t.noise * 1e3,
                "bias_mm": t.bias * 1e3,
                "dropout": t.dropout,
            },
            "calibration": {
                "tip_offset_mm": k.tip_offset * 1e3,
                "base_mm": k.base_translation * 1e3,
                "base_deg": float(np.rad2deg(k.base_rotation)),
            },
            "compensation": {
                "enabled": m.enabled,
                "filter_ms": m.filter_time * 1e3,
                "max_compensation_mm": self.cell.guards.max_compensation * 1e3,
                "servo_lag": m.servo_lag,
                **({} if m.release_time is None else {"release_ms": m.release_time * 1e3}),
                **({} if m.stiffness is None else {"stiffness_nm_rad": m.stiffness.tolist()}),
            },
        }


def _positive_vector(t: Table, key: str, le: float) -> np.ndarray:
    v = t.vector(key, 7)
    if np.any(v <= 0.0) or np.any(v > le):
        raise t.error(key, f"values {v.tolist()} not allowed; each must be in (0, {le:g}]")
    return v


def _bool(t: Table, key: str, default: bool) -> bool:
    raw = t.data.get(key, default)
    t.allow(key)
    if not isinstance(raw, bool):
        raise t.error(key, f"expected true or false, got {raw!r}")
    return raw


def load_bench_cell(path: str | Path) -> BenchCell:
    """Read and validate a bench cell file."""
    path = Path(path)
    root = Table(load_toml(path), str(path))
    name, cell = _read_base_cell(root, path)
    fri = _read_fri(root)
    s = root.table("servo")
    servo = ServoSpec(_positive_vector(s, "kp", 1e6), s.number("zeta", gt=0.0, le=5.0))
    s.finish()
    joints = _read_joints(root)
    tl = root.table("tool")
    tool_mass = tl.number("mass_kg", gt=0.01, le=10.0)
    tl.finish()
    cutting = _read_cutting(root)
    tracker = _read_tracker(root)
    calibration = _read_calibration(root)
    compensation, cell = _read_compensation(root, cell)
    root.finish()
    return BenchCell(
        name=name,
        cell=cell,
        fri=fri,
        servo=servo,
        joints=joints,
        tool_mass=tool_mass,
        cutting=cutting,
        tracker=tracker,
        calibration=calibration,
        compensation=compensation,
        source=str(path),
    )


def _read_base_cell(root: Table, path: Path) -> tuple[str, CellSpec]:
    """``[cell]``: the bench cell's name and the cell file it builds on (robot, tool, home)."""
    c = root.table("cell")
    name = c.string("name")
    base = c.string("base_cell", default="cell.toml")
    c.finish()
    base_path = Path(base)
    if not base_path.is_absolute():
        base_path = path.parent / base_path
    if not base_path.is_file():
        raise root.error("cell.base_cell", f"file {str(base_path)!r} does not exist")
    return name, load_cell(base_path)


def _read_fri(root: Table) -> FriSpec:
    """``[fri]``: period [s], command delay [cycles] and its jitter [s]."""
    f = root.table("fri")
    period = f.number("period_ms", gt=0.0, le=100.0) * 1e-3
    delay = f.number("delay_cycles", ge=0.0, le=100.0)
    if delay != int(delay):
        raise f.error("delay_cycles", f"value {delay:g} must be a whole number of cycles")
    jitter = f.number("jitter_ms", ge=0.0, le=100.0) * 1e-3
    f.finish()
    if jitter > period * max(int(delay), 1):
        raise root.error("fri.jitter_ms", f"jitter {jitter * 1e3:g} ms must not exceed the delay")
    return FriSpec(period, int(delay), jitter)


def _read_joints(root: Table) -> JointSpec:
    """``[joints]``: nominal stiffness, its spread, spring damping, torque limits."""
    j = root.table("joints")
    stiffness = _positive_vector(j, "stiffness_nm_rad", 1e8)
    spread = j.number("stiffness_spread", ge=0.0, lt=1.0)
    damping = j.number("damping_ratio", ge=0.0, le=2.0)
    torque_limit = _positive_vector(j, "torque_limit_nm", 1e4)
    j.finish()
    return JointSpec(stiffness, spread, damping, torque_limit)


def _read_cutting(root: Table) -> CuttingSpec:
    """``[cutting]``: the cutting-force model's parameters (SI)."""
    k = root.table("cutting")
    cutting = CuttingSpec(
        gain=k.number("gain_n", ge=0.0, le=1000.0),
        ref_depth=k.number("ref_depth_mm", gt=0.0, le=100.0) * 1e-3,
        ref_speed=k.number("ref_speed_mm_s", gt=0.0, le=100.0) * 1e-3,
        speed_exponent=k.number("speed_exponent", ge=0.0, le=3.0),
        normal_ratio=k.number("normal_ratio", ge=0.0, le=10.0),
        noise=k.number("noise", ge=0.0, le=1.0),
        noise_bandwidth=k.number("noise_bandwidth_hz", gt=0.0, le=1000.0),
        density_amplitude=k.number("density_amplitude", ge=0.0, lt=1.0),
        density_patch=k.number("density_patch_mm", gt=0.0, le=1000.0) * 1e-3,
        spike_gain=k.number("spike_gain", ge=0.0, le=100.0),
        spike_rate=k.number("spike_rate_hz", ge=0.0, le=100.0),
        spike_duration=k.number("spike_duration_ms", ge=0.0, le=1000.0) * 1e-3,
    )
    k.finish()
    if cutting.spike_rate > 0 and cutting.spike_duration * cutting.spike_rate > 1.0:
        raise root.error("cutting.spike_duration_ms", "spikes longer than their period")
    return cutting


def _read_tracker(root: Table) -> TrackerSpec:
    """``[tracker]``: rate, latency, noise, bias, dropout (SI)."""
    t = root.table("tracker")
    tracker = TrackerSpec(
        rate=t.number("rate_hz", gt=0.0, le=10000.0),
        latency=t.number("latency_ms", ge=0.0, le=1000.0) * 1e-3,
        noise=t.number("noise_mm", ge=0.0, le=10.0) * 1e-3,
        bias=t.number("bias_mm", ge=0.0, le=10.0) * 1e-3,
        dropout=t.number("dropout", ge=0.0, lt=1.0),
    )
    t.finish()
    return tracker


def _read_calibration(root: Table) -> CalibrationSpec:
    """``[calibration]``: the calibration errors of the simulated cell (SI)."""
    b = root.table("calibration")
    calibration = CalibrationSpec(
        tip_offset=b.number("tip_offset_mm", ge=0.0, le=10.0) * 1e-3,
        base_translation=b.number("base_mm", ge=0.0, le=10.0) * 1e-3,
        base_rotation=np.deg2rad(b.number("base_deg", ge=0.0, le=5.0)),
    )
    b.finish()
    return calibration


def _read_compensation(root: Table, cell: CellSpec) -> tuple[CompensationSpec, CellSpec]:
    """``[compensation]``: the compensator's settings, and the cell with this bench cell's own
    ``max_compensation_mm`` when it gives one."""
    m = root.table("compensation")
    compensation = CompensationSpec(
        enabled=_bool(m, "enabled", False),
        filter_time=m.number("filter_ms", ge=0.0, le=10000.0) * 1e-3,
        stiffness=(
            _positive_vector(m, "stiffness_nm_rad", 1e8) if m.has("stiffness_nm_rad") else None
        ),
        servo_lag=_bool(m, "servo_lag", False),
        release_time=(
            m.number("release_ms", ge=0.0, le=10000.0) * 1e-3 if m.has("release_ms") else None
        ),
    )
    if compensation.release_time is not None and compensation.release_time > (
        compensation.filter_time
    ):
        raise m.error("release_ms", "must not exceed filter_ms (it is the faster low-pass)")
    if m.has("max_compensation_mm"):
        # This cell's own limit of the commanded blade below the floor (its compliance and
        # forces): replaces the base cell's [supervisor] max_compensation_mm.
        limit = m.number("max_compensation_mm", ge=0.0, le=2.0) * 1e-3
        cell = dataclasses.replace(
            cell, guards=dataclasses.replace(cell.guards, max_compensation=limit)
        )
    m.allow("stiffness_nm_rad")  # optional; known, so that a wrong unit is named as such
    m.finish()
    return compensation, cell


def resolve_bench_cell(name_or_path: str | Path) -> BenchCell:
    """``--cell default|stress|FILE``: a shipped cell by name, else a file path."""
    key = str(name_or_path)
    if key in SHIPPED:
        return load_bench_cell(robot_file(SHIPPED[key]))
    path = Path(key)
    if not path.is_file():
        raise ConfigError(
            f"bench cell {key!r} is neither one of {sorted(SHIPPED)} nor an existing file"
        )
    return load_bench_cell(path)


_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\"' ]+?)\s*\]\s*(#.*)?$")
_STIFFNESS_LINE = re.compile(r"^\s*stiffness_nm_rad\s*=")
_BASE_CELL_LINE = re.compile(r"^\s*base_cell\s*=")
#: First line of the comment :func:`with_compensation_stiffness` writes (and replaces).
IDENTIFIED_MARK = "# Identified by usoctl identify"


def _blocks(lines: list[str]) -> dict[str, tuple[int, int]]:
    """Table name -> (header line, end line) (end exclusive) of a TOML text's top tables."""
    heads = [(i, m.group(1)) for i, line in enumerate(lines) if (m := _HEADER.match(line))]
    return {
        name: (i, heads[k + 1][0] if k + 1 < len(heads) else len(lines))
        for k, (i, name) in enumerate(heads)
    }


def _toml_string(text: str) -> str:
    return f"'{text}'" if "'" not in text and "\n" not in text else json.dumps(text)


def with_compensation_stiffness(
    bench: BenchCell, stiffness: np.ndarray, comment: list[str], out_dir: str | Path
) -> str:
    """The text of ``bench``'s file with ``[compensation] stiffness_nm_rad`` set.

    The file's text is kept (comments included); an earlier ``stiffness_nm_rad`` (and the
    comment a previous :func:`with_compensation_stiffness` wrote above it) is replaced; the
    ``[cell] base_cell`` is made absolute when the new file goes to another folder, so that
    it names the same cell file.

    Args:
        bench: A bench cell read from a file (:attr:`BenchCell.source`).
        stiffness: (7,) the compensator's stiffness [Nm/rad], > 0.
        comment: Comment lines (without ``#``) written above the key.
        out_dir: Folder of the new file.

    Raises:
        ConfigError: the source file cannot be read, or has no ``[compensation]`` table.
    """
    source = Path(bench.source)
    try:
        lines = source.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read the bench cell file: {e}", path=str(source)) from e
    k = np.asarray(stiffness, dtype=float)
    if k.shape != (7,) or not np.all(np.isfinite(k) & (k > 0.0)):
        raise ConfigError(f"stiffness {k.tolist()} not allowed; need 7 values > 0 Nm/rad")
    blocks = _blocks(lines)
    if "compensation" not in blocks:
        raise ConfigError("no [compensation] table", path=str(source))
    start, end = blocks["compensation"]
    kept: list[str] = []
    i = start + 1
    while i < end:
        line = lines[i]
        if line.startswith(IDENTIFIED_MARK):
            while i < end and lines[i].startswith("#"):  # the comment written last time
                i += 1
            continue
        if _STIFFNESS_LINE.match(line):
            # A value over several lines ends at the line that closes the array.
            while i < end and "]" not in lines[i].split("#")[0]:
                i += 1
            i += 1
            continue
        kept.append(line)
        i += 1
    while kept and not kept[-1].strip():
        kept.pop()
    values = ", ".join(repr(round(float(v), 1)) for v in k)
    new = [*kept, *(f"# {c}".rstrip() for c in comment), f"stiffness_nm_rad = [{values}]", ""]
    lines = lines[: start + 1] + new + lines[end:]
    out_dir = Path(out_dir).resolve()
    if source.parent.resolve() != out_dir and "cell" in (blocks := _blocks(lines)):
        base = bench.cell.source or str(source.parent / "cell.toml")
        entry = f"base_cell = {_toml_string(str(Path(base).resolve()))}"
        start, end = blocks["cell"]
        for j in range(start + 1, end):
            if _BASE_CELL_LINE.match(lines[j]):
                lines[j] = entry
                break
        else:
            lines.insert(start + 1, entry)
    return "\n".join(lines).rstrip("\n") + "\n"
