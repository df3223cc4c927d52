"""The control loop and its supervisor.

One tick: sample the motion target for the next tick, let the controller compute the next
verified joint command from the current command, check every limit, send it to the driver,
read the measured joints back, log the tick. The supervisor turns any fault into a defined
safe state (:attr:`SafeState.HOLD`: the robot is kept at the last verified command and the run
ends) and records it; nothing unverified is ever sent.
"""

from __future__ import annotations

import enum
import gc
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from .controller import DiffIKController, StepStatus
from .drivers.base import RobotDriver
from .errors import SolverError
from .fixtures import DepthFloor
from .kinematics import RobotModel
from .motion import CutProgram, Phase
from .runlog import TickLogWriter

#: Largest distance of the robot's tip from the program's planned start [m].
START_POSE_TOLERANCE = 1e-3


class Fault(enum.Enum):
    """Why the supervisor stopped a run."""

    SOLVER_FAILURE = "solver_failure"
    TRACKING_ERROR = "tracking_error"
    BAD_MEASUREMENT = "bad_measurement"
    JOINT_LIMIT = "joint_limit"
    FIXTURE_VIOLATION = "fixture_violation"
    STALLED = "stalled"
    LATE_TICKS = "late_ticks"
    DRIVER = "driver_error"


@dataclass(frozen=True)
class SupervisorLimits:
    """Thresholds of the supervisor.

    Attributes:
        tracking_error: Max |measured - commanded| per joint [rad].
        measured_fixture_violation: Max violation of a fixture by the *measured* blade [m].
        stall_ticks: Consecutive controller holds before the run is stopped.
        late_ticks: Consecutive deadline misses before the run is stopped (realtime only).
    """

    tracking_error: float = np.deg2rad(1.0)
    measured_fixture_violation: float = 1e-4
    stall_ticks: int = 200
    late_ticks: int = 10


@dataclass
class RunResult:
    """What a run did.

    Attributes:
        completed: True when the whole program ran without fault.
        fault: The fault that stopped the run (``None`` if none).
        fault_message: Human-readable detail.
        ticks: Ticks executed.
        tick_ns: (ticks,) compute time of each tick [ns].
        deadline_misses: Ticks whose compute time exceeded ``dt``.
        shortened, holds: Steps the controller shortened / held to respect the fixtures.
        min_margins: Smallest nonlinear margin of each fixture over the commanded states.
        floor_violation: Deepest excursion of a blade corner below the floor, commanded or
            measured [m] (0 when never).
    """

    completed: bool = False
    fault: Fault | None = None
    fault_message: str = ""
    ticks: int = 0
    tick_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    deadline_misses: int = 0
    shortened: int = 0
    holds: int = 0
    min_margins: dict[str, float] = field(default_factory=dict)
    floor_violation: float = 0.0


class ControlLoop:
    """Runs a :class:`CutProgram` through a controller on a robot driver.

    Args:
        robot: Kinematics.
        controller: The QP controller (its fixtures are armed from the first insertion on).
        driver: The robot (simulated plant or FRI).
        program: The timed targets.
        log: Tick log writer (``None``: no log).
        limits: Supervisor thresholds.
        realtime: Pace ticks to the wall clock (else run as fast as possible).
        progress: Callback ``progress(t_s, duration_s, phase)`` called about every 0.5 s of
            program time (outside the timed part of the tick).
    """

    def __init__(
        self,
        robot: RobotModel,
        controller: DiffIKController,
        driver: RobotDriver,
        program: CutProgram,
        log: TickLogWriter | None = None,
        limits: SupervisorLimits | None = None,
        realtime: bool = False,
        progress=None,
    ):
        self.robot = robot
        self.controller = controller
        self.driver = driver
        self.program = program
        self.log = log
        self.limits = limits or SupervisorLimits()
        self.realtime = realtime
        self.progress = progress
        self.floor = next((f for f in controller.fixtures if isinstance(f, DepthFloor)), None)
        #: Test hook: called at the start of every tick with the tick index (fault injection).
        self.before_tick = None
        #: Optional deflection compensator: ``update(state_cmd, q_meas, driver, deflection)``
        #: is called after every measurement and fills the controller's ``deflection`` (3,) [m]
        #: in place (see :attr:`usoctl.controller.DiffIKController.deflection`).
        self.compensator = None

    def run(self, q_start: np.ndarray) -> RunResult:
        robot, ctrl, drv, prog = self.robot, self.controller, self.driver, self.program
        dt = ctrl.dt
        n_ticks = int(np.ceil(prog.duration / dt)) + 1
        result = RunResult(tick_ns=np.zeros(n_ticks, dtype=np.int64))
        # Collect and freeze before the robot connects: a collection during the first cycles
        # takes 8-14 ms and would miss 1 ms replies.
        gc.collect()
        gc.freeze()
        try:
            q_meas = drv.start(np.asarray(q_start, dtype=float))
        except Exception as e:  # connection or protocol failure: nothing was commanded
            return self._refuse_start(result, Fault.DRIVER, f"{type(e).__name__}: {e}")
        q_cmd = q_meas.copy()
        # A start farther outside the margined limits than one velocity step cannot be
        # recovered by the controller: refuse it before anything is commanded.
        out_by = -ctrl.limits.position_margins(q_meas) - ctrl.limits.v_max * dt
        if np.any(out_by > 0.0):
            j = int(np.argmax(out_by))
            return self._refuse_start(
                result,
                Fault.JOINT_LIMIT,
                f"start position of joint A{j + 1} = {np.rad2deg(q_meas[j]):.3f} deg is outside "
                f"[{np.rad2deg(ctrl.limits.lower[j]):.3f}, {np.rad2deg(ctrl.limits.upper[j]):.3f}]"
                f" deg (limits minus margin) by more than one velocity step",
            )
        # The program was planned from a start pose: a robot elsewhere would be pulled there.
        start_tip = robot.tip_pose(q_meas)[:3, 3]
        planned = prog.segments[0].start
        off = float(np.linalg.norm(start_tip - planned))
        if off > START_POSE_TOLERANCE:
            return self._refuse_start(
                result,
                Fault.JOINT_LIMIT,
                f"the robot's tip is {off * 1e3:.2f} mm from the planned start pose (allowed "
                f"{START_POSE_TOLERANCE * 1e3:g} mm): move it to the cell's home configuration",
            )
        q_next = np.zeros_like(q_cmd)
        state = robot.state(q_cmd)
        meas_state = robot.new_state()
        target = np.eye(4)
        n_fix = len(ctrl.fixtures)
        min_margins = np.full(n_fix, np.inf)
        slices = ctrl._slices
        lim = self.limits
        stall = late = 0
        progress_every = max(1, int(0.5 / dt))
        gc_was_enabled = gc.isenabled()
        # The log writer thread needs the GIL for a moment every block: with the default 5 ms
        # switch interval it falls behind a loop that runs faster than real time.
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(2e-4)
        gc.disable()
        t_wall0 = time.perf_counter_ns()
        # Tick time = the reply latency: from the moment the last measurement arrived to the
        # moment the next command left (for FRI, receive to send; waiting is not counted).
        t_recv = t_wall0
        try:
            for k in range(n_ticks):
                if self.before_tick is not None:
                    self.before_tick(k)
                t_next = (k + 1) * dt
                phase, pass_index = prog.sample(t_next, target)
                if phase >= Phase.INSERT and not ctrl.armed:
                    ctrl.armed = True
                try:
                    status = ctrl.update(state, target, q_next)
                except SolverError as e:
                    self._fault(result, Fault.SOLVER_FAILURE, str(e))
                    break
                if status == StepStatus.HOLD:
                    result.holds += 1
                    stall += 1
                elif status == StepStatus.SHORTENED:
                    result.shortened += 1
                    stall = 0
                else:
                    stall = 0
                # Last check before the command leaves: finite and inside the joint limits.
                if not np.all(np.isfinite(q_next)):
                    self._fault(result, Fault.SOLVER_FAILURE, f"non-finite command {q_next}")
                    break
                jm = ctrl.limits.position_margins(q_next)
                if np.any(jm < -1e-12):
                    j = int(np.argmin(jm))
                    self._fault(
                        result,
                        Fault.JOINT_LIMIT,
                        f"command of joint A{j + 1} = {np.rad2deg(q_next[j]):.3f} deg is "
                        f"{np.rad2deg(-jm[j]):.4f} deg past its limit minus margin",
                    )
                    break
                try:
                    drv.command(q_next, dt)
                    latency = time.perf_counter_ns() - t_recv
                    drv.measured(q_meas)
                    t_recv = time.perf_counter_ns()
                except Exception as e:  # a driver fault must end in the safe state too
                    self._fault(result, Fault.DRIVER, f"{type(e).__name__}: {e}")
                    break
                q_cmd[:] = q_next
                robot.update(q_cmd, state)
                if ctrl.armed:
                    m = ctrl.last_margins
                    for i, rows in enumerate(slices):
                        v = m[rows].min()
                        if v < min_margins[i]:
                            min_margins[i] = v
                # Supervise the measurement.
                if not np.all(np.isfinite(q_meas)):
                    self._fault(result, Fault.BAD_MEASUREMENT, f"measured joints {q_meas}")
                    break
                err = np.abs(q_meas - q_cmd)
                if np.any(err > lim.tracking_error):
                    j = int(np.argmax(err))
                    self._fault(
                        result,
                        Fault.TRACKING_ERROR,
                        f"joint A{j + 1} measured {np.rad2deg(err[j]):.3f} deg from its "
                        f"command (limit {np.rad2deg(lim.tracking_error):.3f} deg)",
                    )
                    break
                if self.compensator is not None:
                    self.compensator.update(state, q_meas, drv, ctrl.deflection)
                floor_meas = np.inf
                if self.floor is not None:
                    floor_cmd = self.floor.margins(state).min()
                    if np.array_equal(q_meas, q_cmd) and not ctrl.deflection.any():
                        meas_state.position[:] = state.position  # ideal plant: no second FK
                        floor_meas = floor_cmd
                    else:
                        robot.update_pose(q_meas, meas_state)
                        meas_state.position += ctrl.deflection  # guard the estimated true blade
                        floor_meas = self.floor.margins(meas_state).min()
                    worst = -min(floor_cmd, floor_meas)
                    if worst > result.floor_violation:
                        result.floor_violation = worst
                    if ctrl.armed and -floor_meas > lim.measured_fixture_violation:
                        self._fault(
                            result,
                            Fault.FIXTURE_VIOLATION,
                            f"measured blade corner {(-floor_meas) * 1e3:.4f} mm below the floor",
                        )
                        break
                if stall > lim.stall_ticks:
                    self._fault(
                        result,
                        Fault.STALLED,
                        f"the fixtures held the blade for {stall} ticks: target unreachable",
                    )
                    break
                late_tick = latency > dt * 1e9
                if late_tick:
                    result.deadline_misses += 1
                if self.realtime:
                    late = late + 1 if late_tick else 0
                    if late > lim.late_ticks:
                        self._fault(result, Fault.LATE_TICKS, f"{late} consecutive late ticks")
                        break
                # Like every fault above, the tick that faulted is neither counted nor logged.
                result.tick_ns[k] = latency
                result.ticks = k + 1
                if self.log is not None:
                    self._log_row(
                        t_next,
                        phase,
                        pass_index,
                        status,
                        latency,
                        q_cmd,
                        q_meas,
                        target,
                        state,
                        meas_state,
                        floor_meas,
                    )
                if self.progress is not None and k % progress_every == 0:
                    self.progress(t_next, prog.duration, phase)
                if self.realtime:
                    deadline = t_wall0 + int((k + 1) * dt * 1e9)
                    t_wait = time.perf_counter_ns()
                    while time.perf_counter_ns() < deadline:
                        pass
                    t_recv += max(0, time.perf_counter_ns() - t_wait)  # waiting is not latency
                if phase == Phase.DONE:
                    result.completed = True
                    break
        finally:
            sys.setswitchinterval(switch_interval)
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            drv.stop()
        result.tick_ns = result.tick_ns[: result.ticks]
        names = [f.name for f in ctrl.fixtures]
        result.min_margins = {
            name: float(v) for name, v in zip(names, min_margins, strict=True) if np.isfinite(v)
        }
        return result

    def _refuse_start(self, result: RunResult, fault: Fault, message: str) -> RunResult:
        self._fault(result, fault, message)
        gc.unfreeze()
        self.driver.stop()
        result.tick_ns = result.tick_ns[:0]
        return result

    def _fault(self, result: RunResult, fault: Fault, message: str) -> None:
        # Safe state: the driver keeps the last verified command (nothing new is sent).
        result.fault = fault
        result.fault_message = message
        result.completed = False

    def _log_row(
        self,
        t,
        phase,
        pass_index,
        status,
        tick_ns,
        q_cmd,
        q_meas,
        target,
        state,
        meas_state,
        floor_meas,
    ) -> None:
        row = self.log.row()
        n = q_cmd.size
        row[0], row[1], row[2], row[3], row[4] = t, phase, pass_index, status, tick_ns * 1e-3
        i = 5
        row[i : i + n] = q_cmd
        i += n
        row[i : i + n] = q_meas
        i += n
        row[i : i + 3] = target[:3, 3]
        row[i + 3 : i + 6] = state.position
        row[i + 6 : i + 9] = meas_state.position if self.floor is not None else state.position
        i += 9
        m = self.controller.last_margins
        for j, rows in enumerate(self.controller._slices):
            row[i + j] = m[rows].min() if self.controller.armed else np.nan
        i += len(self.controller._slices)
        row[i] = floor_meas
