"""The cell file (``robots/cell.toml``): robot and tool files, home pose, guards, timing."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Table, load_toml, shown
from ..resources import robot_file


@dataclass(frozen=True)
class TimingSpec:
    """The cell's ``[timing]``: the FRI timing preflight and real-time scheduling.

    Attributes:
        preflight_s: Before the first command over FRI, the client answers the controller
            this long (in controller time: ``preflight_s / period`` messages), each reply after
            one rehearsed control tick, and measures its reply latency [s]; 0 skips it.
        max_reply_p99_share: The cut is refused when the p99 of those reply latencies exceeds
            this share of the send period, in (0, 1].
        rt_priority: SCHED_FIFO priority asked for the control thread (0: do not ask).
        cpus: CPUs to pin the control thread to (empty: do not pin).
        fri_fast_codec: The FRI client decodes and encodes at the offsets learnt from the first
            message (``usoctl.drivers.fri.fast_codec``); False: the full codec every cycle.
    """

    preflight_s: float = 2.0
    max_reply_p99_share: float = 0.5
    rt_priority: int = 0
    cpus: tuple[int, ...] = ()
    fri_fast_codec: bool = True


@dataclass(frozen=True)
class GuardSpec:
    """The cell's ``[supervisor]``: thresholds of the run's supervisor (all optional).

    Attributes:
        tracking_error: Max |measured - commanded| per joint [rad].
        measured_violation: Max violation of the keep-out or the floor by the measured (or
            estimated true) blade [m].
        measured_corridor: Max violation of the line corridor by the measured blade [m] (the
            elastic arm's lateral sway in free air; in the bone the keep-out's slot applies).
        measured_tilt: Max violation of the orientation fixture by the measured blade [rad].
        target_distance: The commanded tip may lag its target by at most this much ...
        target_ticks: ... for at most this many consecutive ticks.
        stall_ticks: Consecutive controller holds before the run is stopped.
        late_ticks: Consecutive late replies before the run is stopped (real time only).
        lost_messages: More controller messages than this lost or left unanswered (FRI) ...
        lost_window: ... within this long is a fault (``messages_lost``, hold) [s].
        blade_force: Largest blade force estimated from the external joint torques the
            driver reports (FRI ``externalTorque``), :math:`|f|` with
            :math:`J^T f = \tau_{ext}` [N] ...
        blade_force_ticks: ... for at most this many consecutive ticks (``force_limit``,
            retract).
        max_compensation: The commanded blade's own hard limit below the depth floor [m]: to
            put a blade that the cutting force pushes up by d at the floor, deflection
            compensation commands d deeper; never more than this (the estimate is clamped to
            it, counted, and a command deeper than the floor by more is a fault).
    """

    tracking_error: float = float(np.deg2rad(1.0))
    measured_violation: float = 1e-4
    measured_corridor: float = 2.5e-4
    measured_tilt: float = float(np.deg2rad(0.5))
    target_distance: float = 1e-3
    target_ticks: int = 50
    stall_ticks: int = 200
    late_ticks: int = 10
    lost_messages: int = 10
    lost_window: float = 0.1
    blade_force: float = 20.0
    blade_force_ticks: int = 3
    max_compensation: float = 2.5e-4


@dataclass(frozen=True)
class CellSpec:
    """The simulated (or real) cell around the robot.

    Attributes:
        urdf: Robot URDF path.
        mjcf: Robot MJCF path.
        tool: Tool file path.
        home: (7,) start configuration [rad].
        joint_limit_margin: Margin kept from each joint position limit [rad].
        velocity_scale: Factor on the datasheet joint velocity limits, in (0, 1].
        servo_bandwidth_hz: MuJoCo plant position-servo natural frequency [Hz].
        servo_damping_ratio: MuJoCo plant servo damping ratio [-].
        timing: FRI timing preflight and real-time scheduling (``[timing]``, optional).
        guards: Supervisor thresholds (``[supervisor]``, optional).
        generator_output: The controller's boolean output that switches the ultrasonic
            generator over FRI, ``"IOGroupName.IOName"`` (``[generator] fri_output``; ``""``:
            a simulated generator).
        source: File the spec was read from.
    """

    urdf: Path
    mjcf: Path
    tool: Path
    home: np.ndarray
    joint_limit_margin: float
    velocity_scale: float
    servo_bandwidth_hz: float
    servo_damping_ratio: float
    timing: TimingSpec = field(default_factory=TimingSpec)
    source: str = ""
    guards: GuardSpec = field(default_factory=GuardSpec)
    generator_output: str = ""


def _resolve(base: Path, name: str) -> Path:
    path = Path(name)
    if not path.is_absolute():
        path = base / path
    return path


def load_cell(path: str | Path | None = None) -> CellSpec:
    """Read a cell file; ``None`` reads the shipped ``robots/cell.toml``.

    Relative file names inside the cell file are relative to the cell file's folder.
    """
    path = Path(path) if path is not None else robot_file("cell.toml")
    root = Table(load_toml(path), str(path))
    robot = root.table("robot")
    base = path.parent
    urdf = _resolve(base, robot.string("urdf"))
    mjcf = _resolve(base, robot.string("mjcf"))
    tool = _resolve(base, robot.string("tool"))
    home = np.deg2rad(robot.vector("home_deg", 7))
    margin = np.deg2rad(robot.number("joint_limit_margin_deg", ge=0.0, le=20.0))
    vscale = robot.number("velocity_scale", gt=0.0, le=1.0)
    robot.finish()
    mj = root.table("mujoco")
    bandwidth = mj.number("servo_bandwidth_hz", gt=0.0, le=200.0)
    damping = mj.number("servo_damping_ratio", gt=0.0, le=5.0)
    mj.finish()
    timing = _timing(root.table("timing", required=False))
    guards = _guards(root.table("supervisor", required=False))
    generator = root.table("generator", required=False)
    generator_output = generator.string("fri_output", "")
    if generator_output and not re.fullmatch(r"[A-Za-z_][\w]*\.[A-Za-z_][\w]*", generator_output):
        raise generator.error(
            "fri_output",
            f"value {shown(generator_output)} not allowed; write 'IOGroupName.IOName' (letters, "
            "digits, '_'), or '' for a simulated generator",
        )
    generator.finish()
    root.finish()
    for key, file in (("robot.urdf", urdf), ("robot.mjcf", mjcf), ("robot.tool", tool)):
        try:
            exists = file.is_file()
        except OSError as e:  # a name too long for the file system
            raise root.error(key, f"file {shown(str(file), 300)}: {e.strerror}") from e
        if not exists:
            raise root.error(key, f"file {shown(str(file), 300)} does not exist")
    return CellSpec(
        urdf,
        mjcf,
        tool,
        home,
        margin,
        vscale,
        bandwidth,
        damping,
        timing,
        str(path),
        guards,
        generator_output,
    )


def _count(table: Table, key: str, default: int, le: float) -> int:
    value = table.number(key, default, ge=1.0, le=le)
    if value != int(value):
        raise table.error(key, f"value {value:g} not allowed; must be an integer")
    return int(value)


def _guards(table: Table) -> GuardSpec:
    """The optional ``[supervisor]`` table (every key optional, defaults of :class:`GuardSpec`)."""
    d = GuardSpec()
    guards = GuardSpec(
        tracking_error=np.deg2rad(
            table.number("tracking_error_deg", np.rad2deg(d.tracking_error), gt=0.0, le=10.0)
        ),
        measured_violation=table.number(
            "measured_violation_mm", d.measured_violation * 1e3, gt=0.0, le=2.0
        )
        * 1e-3,
        measured_corridor=table.number(
            "measured_corridor_mm", d.measured_corridor * 1e3, gt=0.0, le=2.0
        )
        * 1e-3,
        measured_tilt=np.deg2rad(
            table.number("measured_tilt_deg", np.rad2deg(d.measured_tilt), gt=0.0, le=5.0)
        ),
        target_distance=table.number("target_distance_mm", d.target_distance * 1e3, gt=0.0, le=50.0)
        * 1e-3,
        target_ticks=_count(table, "target_distance_ticks", d.target_ticks, 10000),
        stall_ticks=_count(table, "stall_ticks", d.stall_ticks, 100000),
        late_ticks=_count(table, "late_ticks", d.late_ticks, 1000),
        lost_messages=_count(table, "lost_messages", d.lost_messages, 100000),
        lost_window=table.number("lost_window_ms", d.lost_window * 1e3, gt=0.0, le=60000.0) * 1e-3,
        blade_force=table.number("blade_force_n", d.blade_force, gt=0.0, le=500.0),
        blade_force_ticks=_count(table, "blade_force_ticks", d.blade_force_ticks, 10000),
        max_compensation=table.number(
            "max_compensation_mm", d.max_compensation * 1e3, ge=0.0, le=2.0
        )
        * 1e-3,
    )
    table.finish()
    return guards


def _timing(table: Table) -> TimingSpec:
    """The optional ``[timing]`` table (every key optional, defaults of :class:`TimingSpec`)."""
    d = TimingSpec()
    preflight = table.number("preflight_s", d.preflight_s, ge=0.0, le=60.0)
    share = table.number("max_reply_p99_share", d.max_reply_p99_share, gt=0.0, le=1.0)
    priority = table.number("rt_priority", d.rt_priority, ge=0.0, le=99.0)
    if priority != int(priority):
        raise table.error("rt_priority", f"value {priority:g} not allowed; must be an integer")
    cpus = table.value("cpus") if table.has("cpus") else []
    table.allow("cpus")
    if not isinstance(cpus, list) or any(
        isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 4095 for c in cpus
    ):
        raise table.error("cpus", f"expected a list of CPU numbers in [0, 4095], got {shown(cpus)}")
    fast = table.value("fri_fast_codec") if table.has("fri_fast_codec") else d.fri_fast_codec
    table.allow("fri_fast_codec")
    if not isinstance(fast, bool):
        raise table.error("fri_fast_codec", f"expected true or false, got {shown(fast)}")
    table.finish()
    return TimingSpec(preflight, share, int(priority), tuple(cpus), fast)
