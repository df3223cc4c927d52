"""Fault injection: every supervisor fault ends a short run in the defined safe state.

Safe state (:mod:`usoctl.engine.loop`): the run stops (``completed`` False, the right
:class:`Fault`), nothing after the fault tick is commanded (the robot keeps the last verified
command), every tick whose command was sent is logged (the fault tick too, when its command had
left), nothing after it, and the tick log and ``summary.json`` are still written.

Faults are injected into the run itself (from its first tick, ``loop_hook``), after the
envelope preflight rehearsed the unmodified program.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest

from usoctl.control.backends import DaqpBackend
from usoctl.control.compiled import kernels
from usoctl.control.controller import VERIFY_TOLERANCE, StepStatus
from usoctl.control.qp import QPProblem
from usoctl.control.virtual_fixtures import DepthFloor
from usoctl.drivers import KinematicPlant
from usoctl.engine.loop import ControlLoop, RunResult
from usoctl.errors import PreflightRefused, SolverError
from usoctl.model.cell import load_cell
from usoctl.model.kinematics import RobotModel
from usoctl.motion import Phase
from usoctl.plan import Plan, load_plan
from usoctl.records.runlog import read_log
from usoctl.resources import default_constraint_set
from usoctl.runtime.cut import CutSetup, build_cut
from usoctl.runtime.run import run_cut
from usoctl.safety.supervisor import Fault, SupervisorLimits

#: Edits of the default constraint set for a short cut: 1 mm deep, 2 mm approach height,
#: fast (but allowed) speeds and limits. The line is set by :func:`short_plan`.
SHORT_EDITS = {
    "target_mm = 4.0": "target_mm = 1.0",
    "per_pass_mm = 4.0": "per_pass_mm = 1.0",
    "approach_height_mm = 10.0": "approach_height_mm = 2.0",
    "approach_mm_s = 20.0": "approach_mm_s = 50.0",
    "insertion_mm_s = 1.0": "insertion_mm_s = 5.0",
    "cutting_mm_s = 3.0": "cutting_mm_s = 10.0",
    "max_acceleration_mm_s2 = 50.0": "max_acceleration_mm_s2 = 200.0",
    "max_jerk_mm_s3 = 500.0": "max_jerk_mm_s3 = 5000.0",
}
SURFACE_Z_MM = 150.0
"""Height of the (horizontal) bone surface of the short cut [mm]."""


def short_line_mm() -> tuple[list[float], list[float]]:
    """Entry and end [mm] of a 10 mm line on the surface, below the home tip.

    The line runs along the home tip's x axis (projected on the horizontal surface), so that
    the approach needs little or no rotation whatever the cell's home: ~1 s of approach.
    """
    cell = load_cell()
    tip = RobotModel.load(cell).tip_pose(cell.home)
    x = tip[:3, 0].copy()
    x[2] = 0.0
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 0.1 else np.array([0.0, 1.0, 0.0])
    entry = tip[:3, 3] * 1e3 - 5.0 * x
    entry[2] = SURFACE_Z_MM
    end = entry + 10.0 * x
    return [round(float(v), 6) for v in entry], [round(float(v), 6) for v in end]


def short_plan(folder: Path) -> Plan:
    """Write the short constraint set (~3.6 s of program, ~1 s to run) into ``folder``.

    Args:
        folder: Where ``short.toml`` is written.

    Returns:
        The loaded (validated) plan.
    """
    text = default_constraint_set().read_text()
    entry, end = short_line_mm()
    edits = {
        "entry_mm = [550.0, -50.0, 150.0]": f"entry_mm = {entry}",
        "end_mm = [550.0, 50.0, 150.0]": f"end_mm = {end}",
        **SHORT_EDITS,
    }
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new, 1)
    path = folder / "short.toml"
    path.write_text(text)
    return load_plan(path)


def short_setup(
    folder: Path, home: np.ndarray | None = None, backend: str = "compiled"
) -> CutSetup:
    """The controller, program and robot of a short cut.

    Args:
        folder: Folder for the constraint file.
        home: Start configuration (7,) [rad]; ``None`` keeps the cell's home.
        backend: The controller backend (:func:`usoctl.control.backends.make_backend`).

    Returns:
        The cut setup.
    """
    cell = load_cell()
    if home is not None:
        cell = dataclasses.replace(cell, home=np.asarray(home, dtype=float))
    return build_cut(short_plan(folder), cell, backend=backend)


class RecordingPlant(KinematicPlant):
    """Kinematic plant that counts what it was sent and can inject driver faults.

    Args:
        nq: Number of joints.
        raise_on_command: Command index (0-based) whose ``command`` raises.
        raise_on_measured: Measurement index whose ``measured`` raises.
        nan_from: Measurement index from which joint A3 is reported as NaN.
        freeze_from: Measurement index from which the measurement stays frozen.
    """

    def __init__(
        self,
        nq: int = 7,
        raise_on_command: int | None = None,
        raise_on_measured: int | None = None,
        nan_from: int | None = None,
        freeze_from: int | None = None,
    ):
        super().__init__(nq)
        self.raise_on_command = raise_on_command
        self.raise_on_measured = raise_on_measured
        self.nan_from = nan_from
        self.freeze_from = freeze_from
        self.commands: list[np.ndarray] = []
        self.measurements = 0
        self.stopped = False
        self._frozen: np.ndarray | None = None

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        if self.raise_on_command is not None and len(self.commands) == self.raise_on_command:
            raise RuntimeError("FRI connection lost")
        super().command(q_cmd, dt)
        self.commands.append(q_cmd.copy())

    def measured(self, out: np.ndarray) -> np.ndarray:
        i = self.measurements
        self.measurements += 1
        if self.raise_on_measured is not None and i == self.raise_on_measured:
            raise OSError("measurement timeout")
        super().measured(out)
        if self.freeze_from is not None and i >= self.freeze_from:
            if self._frozen is None:
                self._frozen = out.copy()
            out[:] = self._frozen
        if self.nan_from is not None and i >= self.nan_from:
            out[2] = np.nan
        return out

    @property
    def q(self) -> np.ndarray:
        """Where the (ideal) robot is: the last command it accepted."""
        return self._q.copy()

    def stop(self) -> None:
        self.stopped = True


def run(
    setup: CutSetup,
    plant: RecordingPlant,
    folder: Path,
    **kwargs,
) -> tuple[RunResult, dict, dict[str, np.ndarray]]:
    """Run the cut through :func:`usoctl.runtime.run.run_cut` and read back log and summary.

    Returns:
        (result, summary dict read from ``summary.json``, tick log columns).
    """
    log = folder / "log"
    result, summary = run_cut(setup, plant, log, **kwargs)
    on_disk = json.loads((log / "summary.json").read_text())
    assert on_disk["completed"] == summary["completed"]
    return result, on_disk, read_log(log)


def q_cmd(ticks: dict[str, np.ndarray]) -> np.ndarray:
    """Commanded joints (N, 7) of a tick log."""
    return np.column_stack([ticks[f"q_cmd_{i + 1}"] for i in range(7)])


def q_meas(ticks: dict[str, np.ndarray]) -> np.ndarray:
    """Measured joints (N, 7) of a tick log."""
    return np.column_stack([ticks[f"q_meas_{i + 1}"] for i in range(7)])


def assert_safe_stop(
    result: RunResult,
    summary: dict,
    ticks: dict[str, np.ndarray],
    plant: RecordingPlant,
    fault: Fault,
    fault_tick: int,
    command_sent_at_fault: bool,
    dt: float,
) -> None:
    """Assert the defined safe state after a fault at tick ``fault_tick``.

    Args:
        result, summary, ticks: What the run returned / wrote.
        plant: The driver.
        fault: The expected fault.
        fault_tick: 0-based tick at which the fault was detected.
        command_sent_at_fault: Whether the fault tick's (verified) command had already been
            sent when the fault was detected (measurement and timing faults).
        dt: Tick period [s].
    """
    assert result.completed is False
    assert result.fault == fault, result.fault_message
    assert result.fault_message
    assert plant.stopped, "driver.stop() not called after the fault"
    sent = fault_tick + (1 if command_sent_at_fault else 0)
    # Nothing commanded past the fault tick.
    assert len(plant.commands) == sent
    assert result.ticks == sent
    # Every tick whose command was sent is logged, nothing after it.
    rows = ticks["t_s"].size
    assert rows == sent
    if rows:
        np.testing.assert_allclose(ticks["t_s"], dt * np.arange(1, rows + 1), rtol=0, atol=1e-12)
        # The logged commands are exactly what the robot received.
        np.testing.assert_array_equal(q_cmd(ticks), np.array(plant.commands[:rows]))
    # The summary is written and names the fault.
    assert summary["completed"] is False
    assert summary["fault"] == fault.value
    assert summary["fault_message"] == result.fault_message
    assert summary["ticks"] == result.ticks


@pytest.mark.parametrize("backend", ["compiled", "daqp"])
def test_solver_failure_at_tick_k(tmp_path: Path, backend: str):
    setup = short_setup(tmp_path, backend=backend)
    k = 150
    calls = [0]
    live: list[int] = []
    compiled = setup.controller._compiled
    assert (compiled is not None) == (backend == "compiled")
    if compiled is not None and compiled.workspace is None:  # (daqp.Model: a DAQP version
        real_compiled_solve = compiled.solve  # without a known struct layout)

        def failing_compiled_solve() -> np.ndarray:
            if live:
                calls[0] += 1
                if calls[0] == k + 1:
                    problem = setup.controller.qp.as_dict()
                    raise SolverError("DAQP failed with exit flag -1", problem)
            return real_compiled_solve()

        compiled.solve = failing_compiled_solve
    elif compiled is not None:  # the compiled tick solves in DAQP's C workspace, in its step
        real_step = compiled._step_kernel

        def failing_step(state, target, q_next):
            mode, status = real_step(state, target, q_next)
            if live:
                calls[0] += 1
                if calls[0] == k + 1:  # DAQP's report of an infeasible QP
                    compiled.workspace.exitflag[0] = -1
                    return mode, kernels.SOLVER_FAILED
            return mode, status

        compiled._step_kernel = failing_step
    else:
        real_solve = setup.controller.backend.solve

        def failing_solve(qp: QPProblem, state, target, out: np.ndarray) -> None:
            if live:
                calls[0] += 1
                if calls[0] == k + 1:
                    raise SolverError("injected DAQP failure", qp.as_dict())
            real_solve(qp, state, target, out)

        setup.controller.backend.solve = failing_solve
    plant = RecordingPlant()
    result, summary, ticks = run(setup, plant, tmp_path, loop_hook=live.append)
    assert_safe_stop(result, summary, ticks, plant, Fault.SOLVER_FAILURE, k, False, 1e-3)
    injected = "DAQP failed with exit flag -1" if compiled else "injected DAQP failure"
    assert injected in result.fault_message
    # The robot stays at the last verified command: measured = that command.
    np.testing.assert_array_equal(plant.q, plant.commands[-1])
    np.testing.assert_array_equal(q_meas(ticks)[-1], plant.commands[-1])
    # It had moved (the fault is not at the start pose).
    assert np.abs(plant.q - setup.cell.home).max() > 1e-4


def test_tracking_error_frozen_measurement(tmp_path: Path):
    setup = short_setup(tmp_path)
    freeze = 100
    plant = RecordingPlant(freeze_from=freeze)
    result, summary, ticks = run(setup, plant, tmp_path)
    fault_tick = result.ticks - 1  # its command had left
    assert fault_tick > freeze
    assert_safe_stop(result, summary, ticks, plant, Fault.TRACKING_ERROR, fault_tick, True, 1e-3)
    # The logged measurements are frozen from the freeze on, within the limit until the end.
    meas, cmd = q_meas(ticks), q_cmd(ticks)
    np.testing.assert_array_equal(meas[freeze:], np.broadcast_to(meas[freeze], meas[freeze:].shape))
    limit = SupervisorLimits().tracking_error
    assert np.abs(meas - cmd)[:-1].max() <= limit < np.abs(meas - cmd)[-1].max()
    # The command of the fault tick is the one that pushed the error past the limit.
    assert np.abs(plant.commands[-1] - meas[freeze]).max() > limit
    assert "measured" in result.fault_message and "limit" in result.fault_message


def test_bad_measurement_nan(tmp_path: Path):
    setup = short_setup(tmp_path)
    k = 80
    plant = RecordingPlant(nan_from=k)
    result, summary, ticks = run(setup, plant, tmp_path)
    assert_safe_stop(result, summary, ticks, plant, Fault.BAD_MEASUREMENT, k, True, 1e-3)
    # The fault tick is logged with the bad measurement it received.
    assert np.all(np.isfinite(q_meas(ticks)[:-1]))
    assert np.isnan(q_meas(ticks)[-1, 2]) and np.isfinite(q_meas(ticks)[-1, :2]).all()
    assert "nan" in result.fault_message.lower()


class TorquePlant(RecordingPlant):
    """Reports zero external joint torques on every tick except the ``missing`` ones."""

    def __init__(self, missing: range):
        super().__init__()
        self.missing = missing

    def external_torque(self, out: np.ndarray) -> bool:
        out[:] = 0.0
        return self.measurements - 1 not in self.missing  # this tick's measurement index


def test_torques_that_stop_coming_are_a_bad_measurement(tmp_path: Path):
    """A robot that reported external torques and then leaves them out: after
    ``torque_missing_ticks`` ticks without them the run holds (the blade force and a deflection
    estimate would be unsupervised); a shorter gap is ridden through."""
    setup = short_setup(tmp_path)
    allowed = SupervisorLimits().torque_missing_ticks
    k = 60
    plant = TorquePlant(range(k, 10**9))
    result, summary, ticks = run(setup, plant, tmp_path)
    assert_safe_stop(result, summary, ticks, plant, Fault.BAD_MEASUREMENT, k + allowed, True, 1e-3)
    assert "stopped reporting external joint torques" in result.fault_message

    gap = TorquePlant(range(k, k + allowed))
    result, _summary, _ticks = run(setup, gap, tmp_path / "gap")
    assert result.completed, result.fault_message


@pytest.mark.parametrize("where", ["command", "measured"])
def test_driver_exception(tmp_path: Path, where: str):
    setup = short_setup(tmp_path)
    k = 120
    if where == "command":
        plant = RecordingPlant(raise_on_command=k)
    else:
        plant = RecordingPlant(raise_on_measured=k)
    result, summary, ticks = run(setup, plant, tmp_path)
    # A failing command() accepted nothing; a failing measured() came after the command.
    assert_safe_stop(result, summary, ticks, plant, Fault.DRIVER, k, where == "measured", 1e-3)
    if where == "measured":  # logged without the measurement that never came
        assert np.all(np.isnan(q_meas(ticks)[-1]))
    expected = "RuntimeError: FRI connection lost" if where == "command" else "OSError"
    assert expected in result.fault_message
    if where == "command":
        np.testing.assert_array_equal(plant.q, q_cmd(ticks)[-1])


def _joint1_home(offset_rad: float) -> tuple[np.ndarray, float]:
    """The cell's home with joint A1 ``offset_rad`` below its margined lower limit.

    Returns:
        (home (7,) [rad], the margined lower limit of A1 [rad]).
    """
    cell = load_cell()
    robot = RobotModel.load(cell)
    lower = float(robot.q_lower[0] + cell.joint_limit_margin)
    home = cell.home.copy()
    home[0] = lower - offset_rad
    return home, lower


def loop_only(setup: CutSetup, plant: RecordingPlant) -> RunResult:
    """The control loop alone (no envelope preflight, no log), for the loop's own guards."""
    loop = ControlLoop(setup.robot, setup.controller, plant, setup.program, log=None)
    return loop.run(setup.cell.home)


def assert_refused_before_motion(setup: CutSetup, folder: Path, *words: str) -> dict:
    """``run_cut`` refuses ``setup`` in its envelope preflight: nothing commanded, exit as a
    :class:`PreflightRefused` naming ``words``; the summary is written. Returns it."""
    plant = RecordingPlant()
    with pytest.raises(PreflightRefused) as info:
        run_cut(setup, plant, folder / "refused")
    assert plant.commands == [] and plant.stopped
    for word in words:
        assert word in str(info.value)
    summary = json.loads((folder / "refused" / "summary.json").read_text())
    assert summary["completed"] is False and summary["fault"] == Fault.PLAN_REFUSED.value
    assert summary["envelope"]["passed"] is False and summary["ticks"] == 0
    return summary


def test_start_just_outside_the_joint_margin_comes_back_in_one_tick(tmp_path: Path):
    # Less than one velocity step outside the margin: the lower bound asks the step to come
    # back, within the velocity limit; the loop goes on (stopped here by a driver fault). The
    # envelope preflight refuses such a start (the joint is at its limit minus margin).
    assert load_cell().joint_limit_margin > 0  # otherwise there is no margin to start outside
    probe = short_setup(tmp_path)
    step = float(probe.controller.limits.v_max[0] * probe.controller.dt)
    home, lower = _joint1_home(0.5 * step)
    setup = short_setup(tmp_path, home)
    k = 40
    plant = RecordingPlant(raise_on_command=k)
    result = loop_only(setup, plant)
    assert result.fault == Fault.DRIVER and len(plant.commands) == k
    a1 = np.array(plant.commands)[:, 0]
    assert a1[0] >= lower - 1e-12, "first command still outside the joint margin"
    assert a1[0] - home[0] <= step + 1e-12, "came back faster than the velocity limit"
    assert np.all(a1 >= lower - 1e-12)
    assert_refused_before_motion(short_setup(tmp_path, home), tmp_path, "joint A1", "limit")


def test_start_far_outside_the_joint_margin_is_a_joint_limit_fault(tmp_path: Path):
    # More than a velocity step outside: no QP could bring the joint back in one tick, so the
    # supervisor refuses the start at tick 0, naming the joint, before anything is commanded;
    # run_cut's envelope preflight refuses it first.
    home, _ = _joint1_home(np.deg2rad(0.5))
    setup = short_setup(tmp_path, home)
    backend = setup.controller.backend
    calls = [0]
    real_solve = backend.solve

    def spy(qp: QPProblem, state, target, out: np.ndarray) -> None:
        calls[0] += 1
        real_solve(qp, state, target, out)

    backend.solve = spy
    plant = RecordingPlant()
    result = loop_only(setup, plant)
    assert result.fault == Fault.JOINT_LIMIT and result.ticks == 0 and calls[0] == 0
    assert "A1" in result.fault_message
    assert plant.commands == []
    np.testing.assert_array_equal(plant.q, home)  # never moved
    summary = assert_refused_before_motion(setup, tmp_path, "joint A1", "start position")
    assert (
        "0.000 s into the approach" in summary["fault_message"]
        or "t = 0" in (summary["fault_message"])
    )


def test_joint_limit_last_check_before_the_command(tmp_path: Path):
    # A (simulated) controller defect returns a command past the margined limit at tick k:
    # the loop's last check refuses to send it.
    setup = short_setup(tmp_path)
    ctrl = setup.controller
    real_update = ctrl.update
    lower = ctrl.limits.lower[0]
    k = 60
    calls = [0]

    def bad_update(state, target, q_next, next_state=None) -> StepStatus:
        status = real_update(state, target, q_next)
        if calls[0] == k:
            q_next[0] = lower - 1e-6
        calls[0] += 1
        if next_state is not None:
            setup.robot.update(q_next, next_state)
        return status

    ctrl.update = bad_update
    plant = RecordingPlant()
    result, summary, ticks = run(setup, plant, tmp_path)
    assert_safe_stop(result, summary, ticks, plant, Fault.JOINT_LIMIT, k, False, 1e-3)
    assert "A1" in result.fault_message
    assert np.all(np.array(plant.commands)[:, 0] >= lower)
    np.testing.assert_array_equal(plant.q, q_cmd(ticks)[-1])


def test_late_ticks_in_realtime_mode(tmp_path: Path):
    setup = short_setup(tmp_path)
    dt = setup.controller.dt
    first_late = 30

    def slow(k: int) -> None:
        if k >= first_late:
            time.sleep(2 * dt)

    plant = RecordingPlant()
    result, summary, ticks = run(setup, plant, tmp_path, realtime=True, loop_hook=slow)
    limit = SupervisorLimits().late_ticks
    fault_tick = ticks["t_s"].size - 1  # its command had left
    # Fault at the (limit + 1)-th consecutive late tick: first_late + limit unless the machine
    # was already late just before.
    assert first_late <= fault_tick <= first_late + limit
    assert_safe_stop(result, summary, ticks, plant, Fault.LATE_TICKS, fault_tick, True, dt)
    assert result.deadline_misses >= limit + 1
    late_rows = ticks["tick_us"][first_late:]
    assert np.all(late_rows > 2 * dt * 1e6 * 0.9)
    assert f"{limit + 1} consecutive late ticks" in result.fault_message


def test_late_ticks_are_only_counted_without_realtime(tmp_path: Path):
    setup = short_setup(tmp_path)
    dt = setup.controller.dt

    def slow(k: int) -> None:
        if 30 <= k < 50:
            time.sleep(2 * dt)

    k_stop = 70
    plant = RecordingPlant(raise_on_command=k_stop)
    result, summary, ticks = run(setup, plant, tmp_path, loop_hook=slow)
    assert_safe_stop(result, summary, ticks, plant, Fault.DRIVER, k_stop, False, dt)
    assert result.deadline_misses >= 20
    assert summary["deadline_misses"] == result.deadline_misses


def forced_holds(setup: CutSetup, first: int, last: int | None):
    """Make the controller HOLD (a target no step can reach) on ticks ``first`` .. ``last``."""
    ctrl = setup.controller
    real_update = ctrl.update
    calls = [0]

    def holding_update(state, target, q_next, next_state=None) -> StepStatus:
        i = calls[0]
        calls[0] += 1
        if i < first or (last is not None and i > last):
            return real_update(state, target, q_next, next_state)
        q_next[:] = state.q
        if next_state is not None:
            ctrl.robot.update(q_next, next_state)
        return StepStatus.HOLD

    ctrl.update = holding_update


def test_stall_retracts_and_a_second_stall_holds(tmp_path: Path):
    # The controller's HOLD outcome is forced from tick k on: after stall_ticks consecutive
    # holds the supervisor reacts with a retract (the run goes on, slowing down); the holds go
    # on, so the second stall holds the robot where it is.
    setup = short_setup(tmp_path)
    k, stall_ticks = 200, 20
    forced_holds(setup, k, None)
    plant = RecordingPlant()
    limits = SupervisorLimits(stall_ticks=stall_ticks)
    result, summary, ticks = run(setup, plant, tmp_path, limits=limits)
    fault_tick = k + 2 * (stall_ticks + 1) - 1
    # The held command (= the current one) of the fault tick was sent before the check.
    assert_safe_stop(result, summary, ticks, plant, Fault.STALLED, fault_tick, True, 1e-3)
    assert result.holds == 2 * (stall_ticks + 1)
    assert summary["steps_held"] == result.holds
    held = q_cmd(ticks)[k:]
    np.testing.assert_array_equal(held, np.broadcast_to(q_cmd(ticks)[k - 1], held.shape))
    np.testing.assert_array_equal(ticks["status"][k:], StepStatus.HOLD)
    assert [s for _, s, _ in result.transitions] == ["aborting"]
    assert result.transitions[0][0] == pytest.approx((k + stall_ticks + 2) * 1e-3)


def test_target_below_the_floor_stops_on_the_floor(tmp_path: Path):
    # During the cut the target is 5 mm below the floor. The QP rows keep the step on the floor
    # boundary (no step is held): the blade runs along the floor, never
    # below it, and the cut completes.
    setup = short_setup(tmp_path)
    plan, prog = setup.plan, setup.program
    real_sample = prog.sample
    below = plan.floor_depth - plan.target_depth + 5e-3

    def deep_sample(t: float, out: np.ndarray) -> tuple[Phase, int]:
        phase, pass_index = real_sample(t, out)
        if phase == Phase.CUT:
            out[:3, 3] -= below * plan.normal
        return phase, pass_index

    prog.sample = deep_sample
    plant = RecordingPlant()
    # With the cell's guards the run stops: the tip cannot follow a target 5 mm away.
    result, _, _ = run(setup, plant, tmp_path / "guarded")
    assert result.fault == Fault.TARGET_NOT_FOLLOWED, result.fault_message
    assert "from its target" in result.fault_message
    # Without that guard (target distance 10 mm) the blade runs along the floor to the end.
    setup = short_setup(tmp_path)
    plan, prog = setup.plan, setup.program
    real_sample = prog.sample
    prog.sample = deep_sample
    plant = RecordingPlant()
    limits = SupervisorLimits(target_distance=0.01)
    result, summary, ticks = run(setup, plant, tmp_path, limits=limits)
    assert result.completed, result.fault_message
    assert result.fault is None
    assert result.holds == 0
    # "Never below the floor" holds up to the controller's verification tolerance (1e-10 m):
    # a verified step may end a few 1e-11 m past a boundary it presses against.
    assert 0.0 <= result.floor_violation <= VERIFY_TOLERANCE
    assert summary["floor_violation_mm"] == pytest.approx(result.floor_violation * 1e3)
    assert result.min_margins["depth_floor"] >= -VERIFY_TOLERANCE
    cut = ticks["phase"] == Phase.CUT
    assert cut.sum() > 400
    target = np.column_stack([ticks[f"target_{a}_m"] for a in "xyz"])
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    target_depth = (plan.entry - target[cut]) @ plan.normal
    tip_depth = (plan.entry - tip) @ plan.normal
    np.testing.assert_allclose(target_depth, plan.target_depth + below, atol=1e-12)
    # Never below the floor (commanded and measured), but on it for the rest of the cut.
    assert np.nanmin(ticks["margin_depth_floor"]) >= -VERIFY_TOLERANCE
    assert np.min(ticks["floor_margin_meas_m"]) >= -VERIFY_TOLERANCE
    assert tip_depth.max() <= plan.floor_depth + VERIFY_TOLERANCE
    settled = np.flatnonzero(cut)[200:]
    assert np.abs(tip_depth[settled] - plan.floor_depth).max() < 1e-6


class OffsetPlant(RecordingPlant):
    """Kinematic plant whose measured joint A2 is offset from measurement ``start`` on.

    Args:
        start: First offset measurement (0-based).
        offset: Offset of A2 [rad] (positive tips the blade forward and down at home).
    """

    def __init__(self, start: int, offset: float):
        super().__init__()
        self.first = start
        self.offset = offset

    def measured(self, out: np.ndarray) -> np.ndarray:
        i = self.measurements
        super().measured(out)
        if i >= self.first:
            out[1] += self.offset
        return out


def test_measured_blade_below_the_floor(tmp_path: Path):
    # The measured A2 is 0.05 deg off (within the tracking limit) from 50 ticks into the cut:
    # the measured blade is ~0.47 mm below the floor, the supervisor stops on that tick.
    setup = short_setup(tmp_path)
    cut = next(s for s in setup.program.segments if s.phase == Phase.CUT)
    k = round(cut.t0 / setup.controller.dt) + 50
    offset = np.deg2rad(0.05)
    assert offset < SupervisorLimits().tracking_error
    plant = OffsetPlant(k, offset)
    result, summary, ticks = run(setup, plant, tmp_path)
    assert_safe_stop(result, summary, ticks, plant, Fault.FIXTURE_VIOLATION, k, True, 1e-3)
    assert result.measured_floor_violation > 1e-4 and result.floor_violation == 0.0
    assert summary["measured_floor_violation_mm"] == pytest.approx(
        result.measured_floor_violation * 1e3
    )
    assert "measured blade" in result.fault_message and "depth_floor" in result.fault_message
    # Up to the fault the measured blade was above the floor; the fault tick is logged.
    assert ticks["floor_margin_meas_m"][:-1].min() >= -VERIFY_TOLERANCE
    assert ticks["floor_margin_meas_m"][-1] < -1e-4


def test_daqp_infeasible_bounds_carry_the_problem():
    n, m = 7, 3
    qp = QPProblem(n, m)
    qp.H[:] = np.eye(n)
    qp.c[:] = np.arange(n, dtype=float)
    qp.lb[:] = -0.01
    qp.ub[:] = 0.01
    qp.lb[3], qp.ub[3] = 0.02, 0.01  # crossed bounds
    qp.G[:] = np.eye(m, n)
    qp.h[:] = 1.0
    qp.active_rows = m
    out = np.full(n, 7.0)
    with pytest.raises(SolverError) as info:
        DaqpBackend().solve(qp, None, None, out)
    problem = info.value.problem
    assert set(problem) == {"H", "c", "G", "h", "lb", "ub", "exitflag"}
    assert problem["exitflag"] < 1
    assert "exit flag" in str(info.value)
    for key in ("H", "c", "lb", "ub", "G", "h"):
        np.testing.assert_array_equal(
            problem[key], getattr(qp, key)[:m] if key in "Gh" else getattr(qp, key)
        )
    # A copy: reusing the buffers for the next tick does not change the reported problem.
    qp.lb[3] = -0.01
    assert problem["lb"][3] == 0.02
    np.testing.assert_array_equal(out, 7.0)  # no partial result written


def test_daqp_infeasible_rows_carry_the_problem():
    n = 2
    qp = QPProblem(n, 2)
    qp.H[:] = np.eye(n)
    qp.lb[:] = -1.0
    qp.ub[:] = 1.0
    # x0 <= -0.5 and -x0 <= -0.5 (x0 >= 0.5): infeasible.
    qp.G[:] = [[1.0, 0.0], [-1.0, 0.0]]
    qp.h[:] = [-0.5, -0.5]
    qp.active_rows = 2
    with pytest.raises(SolverError) as info:
        DaqpBackend().solve(qp, None, None, np.zeros(n))
    problem = info.value.problem
    assert problem["exitflag"] == -1
    np.testing.assert_array_equal(problem["G"], qp.G)
    np.testing.assert_array_equal(problem["h"], qp.h)
    # And the same problem with a feasible right-hand side solves.
    qp.h[:] = [0.5, 0.5]
    out = np.zeros(n)
    DaqpBackend().solve(qp, None, None, out)
    np.testing.assert_allclose(out, 0.0, atol=1e-12)


def test_the_tick_profile_splits_every_latency_into_its_stages(tmp_path: Path):
    # A tick made slow on purpose (a sleep in the controller stage) must be the worst one, and
    # show its time in that stage, off the CPU (the thread slept).
    setup = short_setup(tmp_path)
    slow_tick = 50

    def hook(k: int) -> None:
        if k == slow_tick:
            time.sleep(0.1)  # longer than a preemption on a loaded machine (load 6 on 2 cores)

    plant = RecordingPlant()
    result, summary, _ = run(setup, plant, tmp_path, loop_hook=hook)
    assert result.completed
    stages = result.tick_stages_ns
    assert stages.shape == (result.ticks, 4)
    np.testing.assert_array_equal(stages.sum(axis=1), result.tick_ns)
    assert np.all(stages[:, 0] == 0)  # the kinematic plant stamps no receive time
    # The thread's CPU time tracks the wall-clock span (typically within a microsecond; the
    # thread CPU clock of a virtual machine is off by up to ~0.1 ms now and then, and a
    # loaded machine preempts the loop: 5-6 us median measured at load 6 on 2 cores).
    assert np.median(np.abs(result.tick_cpu_ns - result.tick_ns)) <= 25_000
    profile = summary["tick_profile"]
    assert profile["stages"] == ["receive", "measurement", "controller", "command"]
    worst = profile["worst"]
    assert len(worst) == 10
    assert [w["latency_us"] for w in worst] == sorted(
        (w["latency_us"] for w in worst), reverse=True
    )
    top = worst[0]
    assert top["tick"] == slow_tick and top["t_s"] == pytest.approx((slow_tick + 1) * 1e-3)
    assert top["controller_us"] >= 100e3 and top["off_cpu_us"] >= 75e3
    assert top["latency_us"] == pytest.approx(
        sum(top[f"{s}_us"] for s in profile["stages"]), abs=1e-6
    )


def _deflected_run(tmp_path: Path, push_mm: float):
    """The short cut with the deflection estimate set to ``push_mm`` up along the normal from
    the first cutting tick on (what compensation does under a cutting force)."""
    setup = short_setup(tmp_path)
    dt = setup.controller.dt
    cut = next(s for s in setup.program.segments if s.phase == Phase.CUT)
    first = int(np.ceil(cut.t0 / dt)) + 5
    normal = setup.plan.plan_frame[:3, 2]

    def push(k: int) -> None:
        if k == first:
            setup.controller.deflection[:] = push_mm * 1e-3 * normal

    plant = RecordingPlant()
    return setup, run(setup, plant, tmp_path, loop_hook=push), plant


def test_compensation_commands_below_the_floor_within_its_limit(tmp_path: Path):
    # A blade pushed up by 0.2 mm is commanded 0.2 mm deeper: the commanded blade goes below
    # the floor (by 0.2 mm minus the floor margin), within the cell's 0.25 mm limit.
    push = 0.2
    setup, (result, summary, _), _ = _deflected_run(tmp_path, push)
    assert result.completed, result.fault_message
    margin = setup.plan.tolerances.floor_margin
    assert summary["command_below_floor_mm"] == pytest.approx(push - margin * 1e3, abs=0.02)
    assert summary["command_below_floor_mm"] <= 0.25


def test_compensation_past_its_limit_is_a_fixture_fault_never_a_deeper_command(tmp_path: Path):
    # 0.5 mm of push asks for a command 0.45 mm below the floor: more than the cell's
    # max_compensation_mm (0.25). The supervisor stops it before it leaves: hold.
    setup, (result, summary, _), plant = _deflected_run(tmp_path, 0.5)
    assert not result.completed and result.fault == Fault.FIXTURE_VIOLATION
    assert "max_compensation_mm" in result.fault_message
    assert summary["fault"] == "fixture_violation"
    # Every command sent kept the commanded blade within the limit (independent check).
    floor = next(f for f in setup.controller.fixtures if isinstance(f, DepthFloor))
    deepest = max(-floor.margins(setup.robot.state(q)).min() for q in plant.commands)
    assert deepest <= 0.25e-3 + 1e-9
