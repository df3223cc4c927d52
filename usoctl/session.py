"""Assemble and run a whole cut: plan + cell -> controller, motion, driver, loop, metrics."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cell import CellSpec, load_cell
from .controller import DiffIKController
from .drivers import KinematicPlant
from .drivers.base import RobotDriver
from .fixtures import JointLimits, fixtures_for_plan
from .kinematics import RobotModel
from .loop import ControlLoop, RunResult, SupervisorLimits
from .metrics import compute_metrics
from .motion import CutProgram
from .plan import Plan
from .runlog import TickLogWriter, read_log, tick_columns


@dataclass
class CutSetup:
    """Everything a run needs, built from a plan and a cell."""

    plan: Plan
    cell: CellSpec
    robot: RobotModel
    controller: DiffIKController
    program: CutProgram


def build_cut(
    plan: Plan,
    cell: CellSpec | None = None,
    tick_s: float = 1e-3,
    backend: str = "daqp",
    robot: RobotModel | None = None,
) -> CutSetup:
    """Build the robot model, fixtures, controller and motion program for ``plan``."""
    cell = cell or load_cell()
    robot = robot or RobotModel.load(cell, plan.tool)
    fixtures = fixtures_for_plan(plan, robot.tool)
    limits = JointLimits(
        robot.q_lower, robot.q_upper, cell.joint_limit_margin, robot.v_max * cell.velocity_scale
    )
    controller = DiffIKController(robot, fixtures, limits, tick_s, cell.home, backend=backend)
    program = CutProgram(plan, robot.tip_pose(cell.home))
    return CutSetup(plan, cell, robot, controller, program)


def make_driver(
    kind: str,
    setup: CutSetup,
    port: int = 30200,
    host: str = "0.0.0.0",
    fri_version: str = "2.5",
) -> RobotDriver:
    """The robot: ``kinematic`` (measured = commanded), ``mujoco`` (servo dynamics) or ``fri``
    (a KUKA controller, real or ``usoctl sim-robot``, on UDP ``host:port``)."""
    if kind == "kinematic":
        return KinematicPlant(setup.robot.nq)
    if kind == "mujoco":
        from .drivers.mujoco_plant import MujocoPlant

        return MujocoPlant(setup.cell, setup.robot.tool)
    if kind == "fri":
        from .drivers.fri import FriDriver

        return FriDriver(setup.controller.limits, host=host, port=port, version=fri_version)
    raise ValueError(f"unknown robot {kind!r}; allowed: 'kinematic', 'mujoco', 'fri'")


def new_run_folder(root: str | Path = "runs") -> Path:
    """A new, unique folder under ``root`` named after the local time."""
    root = Path(root)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for i in range(1000):
        folder = root / (stamp if i == 0 else f"{stamp}-{i}")
        try:
            folder.mkdir(parents=True, exist_ok=False)
            return folder
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot make a new run folder under {root}")


def run_cut(
    setup: CutSetup,
    driver: RobotDriver,
    log_folder: Path,
    realtime: bool = False,
    progress=None,
    limits: SupervisorLimits | None = None,
    loop_hook=None,
) -> tuple[RunResult, dict]:
    """Run the cut, write the log and summary, return the result and the summary dict."""
    ctrl = setup.controller
    columns = tick_columns(setup.robot.nq, [f.name for f in ctrl.fixtures])
    meta = {"plan": setup.plan.summary_dict(), "tick_s": ctrl.dt, "robot": driver.name}
    log = TickLogWriter(log_folder, columns, meta=meta)
    loop = ControlLoop(
        setup.robot, ctrl, driver, setup.program, log, limits, realtime=realtime, progress=progress
    )
    loop.before_tick = loop_hook
    try:
        result = loop.run(setup.cell.home)
    finally:
        log.close()
    summary = summarize(setup, result, log_folder)
    if hasattr(driver, "timing"):
        summary["fri"] = {**driver.timing(), "events": [text for _, text in driver.events]}
    (log_folder / "summary.json").write_text(json.dumps(summary, indent=1))
    return result, summary


def trial_metrics(setup: CutSetup, log_folder: Path):
    """The paper's metrics of a logged run, on the measured tip track.

    Returns:
        (t_s (N,), tip_mm (N, 3) base frame, plan_frame_mm (4, 4), :class:`CutMetrics`).
    """
    plan = setup.plan
    ticks = read_log(log_folder)
    tip_mm = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
    frame_mm = plan.plan_frame.copy()
    frame_mm[:3, 3] *= 1e3
    metrics = compute_metrics(
        ticks["t_s"], tip_mm, frame_mm, plan.length * 1e3, plan.target_depth * 1e3
    )
    return ticks["t_s"], tip_mm, frame_mm, metrics


def summarize(setup: CutSetup, result: RunResult, log_folder: Path) -> dict:
    """The run summary: the paper's metrics on the measured tip track, timing, faults."""
    plan = setup.plan
    _, _, _, metrics = trial_metrics(setup, log_folder)
    tick_us = result.tick_ns * 1e-3
    summary = {
        "completed": result.completed,
        "fault": result.fault.value if result.fault else None,
        "fault_message": result.fault_message,
        **metrics.to_dict(),
        "floor_violation_mm": result.floor_violation * 1e3,
        "passes": setup.program.passes,
        "ticks": result.ticks,
        "tick_ms": setup.controller.dt * 1e3,
        "tick_us": {
            "median": float(np.median(tick_us)) if tick_us.size else None,
            "p99": float(np.percentile(tick_us, 99)) if tick_us.size else None,
            "max": float(tick_us.max()) if tick_us.size else None,
        },
        "deadline_misses": result.deadline_misses,
        "steps_shortened": result.shortened,
        "steps_held": result.holds,
        "min_fixture_margin": result.min_margins,
        "program_duration_s": setup.program.duration,
        "log": str(log_folder),
        "plan": plan.summary_dict(),
    }
    return summary
