"""Objects the tests share: the shipped cell, robot, default plan and joint limits.

Session-scoped: loading the robot model (URDF + tool) once per test worker keeps the suite fast.
Helpers that build scenes and short constraint sets are in ``tests/scenes.py``.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

from usoctl.model.cell import CellSpec, load_cell
from usoctl.model.joint_limits import JointLimits
from usoctl.model.kinematics import RobotModel
from usoctl.plan import Plan, load_plan
from usoctl.runtime.cut import joint_limits

#: CI (``.ci/run``: ``HYPOTHESIS_PROFILE=ci``) runs the properties on fixed pseudo-random examples,
#: so that a hand-in is judged by a run that repeats; a local run explores new examples each time
#: (and a failing one found there becomes an ``@example``).
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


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


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--busy-core",
        action="store_true",
        help="run a busy-loop process pinned to CPU 0 for the whole session (a loaded machine)",
    )


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the tick's kernels once here, so that the test workers and the runs started in
    subprocesses load them from numba's cache instead of each compiling them."""
    if not hasattr(session.config, "workerinput"):  # the main process, not an xdist worker
        from usoctl.runtime.warmup import compile_kernels

        compile_kernels(ticks=400)


def pytest_configure(config: pytest.Config) -> None:
    # Only the controlling process starts the load (not every xdist worker).
    if config.getoption("--busy-core") and not hasattr(config, "workerinput"):
        import subprocess
        import sys

        from usoctl.realtime import pin_process

        load = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        pin_process(load.pid, {0})  # if refused, it still loads one core
        config._busy_core = load  # type: ignore[attr-defined]


def pytest_unconfigure(config: pytest.Config) -> None:
    load = getattr(config, "_busy_core", None)
    if load is not None:
        load.kill()
        load.wait()
