"""Objects the tests share: the shipped cell, robot, default plan and joint limits.

Session-scoped: loading the robot model (URDF + tool) once per test worker keeps the suite fast.
Helpers that build scenes and short constraint sets are in ``tests/scenes.py``.
"""

from __future__ import annotations

import pytest

from usoctl.model.cell import CellSpec, load_cell
from usoctl.model.joint_limits import JointLimits
from usoctl.model.kinematics import RobotModel
from usoctl.plan import Plan, load_plan
from usoctl.runtime.cut import joint_limits


@pytest.fixture(scope="session")
def cell() -> CellSpec:
    """The shipped cell file (robots/cell.toml)."""
    return load_cell()


@pytest.fixture(scope="session")
def robot(cell: CellSpec) -> RobotModel:
    """The shipped LBR Med 14 with the shipped osteotome (Pinocchio)."""
    return RobotModel.load(cell)


@pytest.fixture(scope="session")
def default_plan() -> Plan:
    """The shipped default constraint set (the paper's task)."""
    return load_plan()


@pytest.fixture(scope="session")
def limits(robot: RobotModel, cell: CellSpec) -> JointLimits:
    """The cell's joint limits (margined positions, scaled velocities)."""
    return joint_limits(robot, cell)
