"""The cell file (``robots/cell.toml``): which robot and tool files, home pose, guard settings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Table, load_toml
from ..resources import robot_file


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
    source: str = ""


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
    root.finish()
    for key, file in (("robot.urdf", urdf), ("robot.mjcf", mjcf), ("robot.tool", tool)):
        if not file.is_file():
            raise root.error(key, f"file {str(file)!r} does not exist")
    return CellSpec(urdf, mjcf, tool, home, margin, vscale, bandwidth, damping, str(path))
