"""The one control tick: every entry point steps this engine, and only this engine.

``usoctl run``'s loop (:class:`~.loop.ControlLoop`), the public stepped
controller (:class:`~usoctl.runtime.stepper.CutController`) and, through the loop, the
envelope rehearsal (:mod:`.envelope`) own the robot's I/O and the clock; the sequence of a tick
and its checks are here, once. The shape is Pinocchio's ``Model`` / ``Data`` split: the built
cut (plan, cell, fixtures, limits, controller, program: :class:`~usoctl.runtime.cut.CutSetup`)
is constant; a :class:`TickEngine` is the state of one run over it.

A tick has two halves around the robot's I/O:

1. :meth:`TickEngine.command`: sample the target (the procedure: paused, resumed, aborted on
   request); on a change of phase or pass, the fixture schedule arms the fixtures and moves the
   pass floor; the controller computes the next verified command from the current one; the
   blade state at it is computed and the supervisor checks the command (finite, inside the
   margined joint limits, the commanded blade inside every armed fixture). Only a command
   that passed leaves the process.
2. After it was sent, :meth:`TickEngine.commit`: the tip following its target is checked (a
   retract when not), the command becomes the current one, the step (:class:`~.step.Step`)
   and the fixture minima are filled.
3. :meth:`TickEngine.supervise`, with the measurement of that command: finite and tracking;
   the robot controller's view of the session (quality, safety state, lost messages); the
   blade force from the external joint torques, or torques that went missing; the deflection
   estimate (when compensating or monitoring) and its faults; the measured (estimated true)
   blade inside every armed fixture; stalls; the reply latency. These come before the next
   command is computed.

Every fault is a :class:`~usoctl.safety.supervisor.FaultReport` whose reaction
(:data:`~usoctl.safety.supervisor.REACTIONS`) the engine applies: a *retract* fault starts the
procedure's retract (the run goes on, every fixture armed, and ends in that fault once held);
a *hold* fault is returned and ends the run, the last verified command held. Nothing here
allocates per tick, formats text on a fault-free tick or does file I/O.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..control.controller import DiffIKController
from ..control.virtual_fixtures import (
    BoneKeepOut,
    DepthFloor,
    LineCorridor,
)
from ..drivers.base import LinkStatus
from ..errors import SolverError
from ..model.kinematics import RobotModel
from ..motion import CutProgram, Phase
from ..safety.arming import FixtureSchedule
from ..safety.supervisor import (
    REACTIONS,
    Fault,
    FaultReport,
    Reaction,
    Supervisor,
    SupervisorLimits,
)
from .procedure import Procedure, ProcedureState
from .step import Step, TickStatus

#: [m] A run whose commanded blade went deeper than this below a floor never completes.
FLOOR_VIOLATION_LIMIT = 1e-9


class TorqueSource(Protocol):
    """Where the engine reads the joint torques of a measurement (a robot driver has both)."""

    def external_torque(self, out: np.ndarray) -> bool:
        """Fill ``out`` (n,) with the external joint torques [N m]; False when not reported."""
        ...

    def deflecting_torque(self, out: np.ndarray) -> bool:
        """Fill ``out`` (n,) with the springs' own torque [N m]; False when not reported."""
        ...


class NoTorques:
    """A :class:`TorqueSource` that reports no torques (a plain joint measurement)."""

    def external_torque(self, out: np.ndarray) -> bool:
        return False

    def deflecting_torque(self, out: np.ndarray) -> bool:
        return False


class TickEngine:
    """The state of one run over a built cut, stepped one tick at a time.

    Args:
        robot: Kinematics.
        controller: The QP controller (its fixtures are armed by a :class:`FixtureSchedule`).
        program: The timed targets.
        limits: Supervisor thresholds.
        realtime: Whether late ticks are faults (else only counted).

    Attributes:
        supervisor: The run's checks and counters.
        schedule: Arms the fixtures and moves the pass floor.
        procedure: The procedure's states (pause, resume, abort requests go here; safe from a
            signal handler or another thread).
        compensator: The deflection estimate (set by :meth:`start`; ``None``: none).
        q_cmd: (n,) the current (last verified) command [rad].
        q_next: (n,) the command :meth:`command` computed [rad] (to send).
        state: Blade state at :attr:`q_cmd`.
        target: (4, 4) this tick's tip target pose.
        step: The tick as a caller sees it (filled in place by :meth:`commit`).
        status: The controller's step status of this tick.
        min_margins: (fixtures,) smallest margin of each fixture over the commands.
        tick: Index of the current tick (-1 before the first).
        phase, pass_index: Of this tick's target.
        active: Fixtures armed this tick (the first ones).
    """

    def __init__(
        self,
        robot: RobotModel,
        controller: DiffIKController,
        program: CutProgram,
        limits: SupervisorLimits | None = None,
        realtime: bool = False,
    ):
        self.robot = robot
        self.controller = controller
        self.program = program
        self.dt = controller.dt
        self.supervisor = Supervisor(
            robot, controller.limits, controller.fixtures, controller.dt, limits, realtime
        )
        self.schedule = FixtureSchedule(controller, program.plan)
        self.procedure = Procedure(program, controller.dt)
        self.compensator = None
        nq = robot.nq
        self.q_cmd = np.zeros(nq)
        self.q_next = np.zeros(nq)
        self.tau = np.zeros(nq)
        self.state = robot.new_state()
        self.state_next = robot.new_state()
        self.target = np.eye(4)
        self.step = Step.empty(nq, controller.fixture_names)
        self.status = 0
        self.min_margins = np.full(len(controller.fixtures), np.inf)
        self.tick = -1
        self.phase, self.pass_index = Phase.APPROACH, -1
        self.active = 0
        self._last_phase, self._last_pass = -1, -2
        self.retract_fault: FaultReport | None = None
        self._retract_at: tuple[int, Phase] | None = None

    # -- before the first command ------------------------------------------------------------

    def start(
        self, q_meas: np.ndarray, link: LinkStatus | None = None, compensator=None
    ) -> FaultReport | None:
        """Check the robot's measured start; begin the run from it (``None``: accepted).

        Args:
            q_meas: (n,) measured start joints [rad] (the cell's home).
            link: The robot controller's view of the session (networked robots).
            compensator: The deflection estimate of the run (reset to its prior here).
        """
        if q_meas.shape != self.q_cmd.shape or not np.all(np.isfinite(q_meas)):
            return FaultReport(
                Fault.BAD_MEASUREMENT,
                f"measured start joints {q_meas}: expected {self.q_cmd.size} finite values",
            )
        ctrl, sup = self.controller, self.supervisor
        refusal = sup.check_start(q_meas, self.program.segments[0].start, ctrl.start_fixtures)
        refusal = refusal or sup.check_link(link)
        if refusal is not None:
            return refusal
        self.compensator = compensator
        if compensator is not None:
            compensator.reset()  # a run starts from its prior, not the last run's state
        self.q_cmd[:] = q_meas
        self.robot.update(self.q_cmd, self.state)
        return None

    # -- every tick --------------------------------------------------------------------------

    def react(self, report: FaultReport | None) -> FaultReport | None:
        """Apply a fault's reaction: a retract fault starts the retract (``None``: the run goes
        on); a hold fault, or a second fault while retracting, is returned (the run ends)."""
        if report is None:
            return None
        proc = self.procedure
        retracting = proc.state in (ProcedureState.ABORTING, ProcedureState.RETRACTING)
        if REACTIONS[report.fault] is Reaction.RETRACT and not retracting:
            if self.retract_fault is None:
                self.retract_fault = report
                self._retract_at = (self.tick, self.phase)
            proc.request_abort(report.fault.value)
            self.supervisor.reset_progress_counters()
            return None
        return report

    def command(self) -> FaultReport | None:
        """Step 1: the target, the fixture schedule, the verified step and its checks.

        On ``None`` :attr:`q_next` holds the verified command to send.
        """
        self.tick += 1
        proc, ctrl, sup = self.procedure, self.controller, self.supervisor
        self.phase, self.pass_index = phase, pass_index = proc.sample(self.target)
        if proc.state == ProcedureState.HELD:  # retracted, or an emergency hold
            return self.retract_fault or FaultReport(
                Fault.OPERATOR_ABORT,
                f"aborted by the operator ({proc.abort_reason or 'hold'}): "
                + ", then ".join(f"{s} ({why})" for _, s, why in proc.transitions[-2:]),
            )
        if phase != self._last_phase or pass_index != self._last_pass:
            self._last_phase, self._last_pass = phase, pass_index
            fault = self.schedule.update(phase, pass_index, self.state)
            if fault is not None:
                return fault
        try:
            self.status = ctrl.update(self.state, self.target, self.q_next, self.state_next)
        except SolverError as e:
            return FaultReport(Fault.SOLVER_FAILURE, str(e))
        sup.count_step(self.status)
        self.active = ctrl.qp.active_fixtures
        return sup.check_command(self.q_next, self.state_next, self.active, ctrl.deflection)

    @property
    def cutting(self) -> bool:
        """Whether the ultrasonic generator is to be on with this tick's command (inserting or
        cutting while the procedure runs)."""
        phase = self.phase
        return self.procedure.moving_on and (phase == Phase.INSERT or phase == Phase.CUT)

    def commit(self) -> FaultReport | None:
        """Step 2, after the command was sent: the target check, the command becomes the
        current one, the step and the fixture minima are filled.

        Returns:
            A hold fault of the target check (the run ends after this tick), else ``None``.
        """
        sup, ctrl = self.supervisor, self.controller
        fault = self.react(
            sup.check_target(self.q_next, self.state_next, self.target, self.active, self.q_cmd)
        )
        self.state, self.state_next = self.state_next, self.state
        self.q_cmd[:] = self.q_next
        step = self.step
        step.tick, step.t = self.tick, (self.tick + 1) * self.dt
        step.status = TickStatus(int(self.status))
        step.phase, step.pass_index, step.procedure = (
            self.phase,
            self.pass_index,
            self.procedure.state,
        )
        step.command[:] = self.q_next
        step.target[:] = self.target[:3, 3]
        step.tip[:] = self.state.position
        step.generator_on = self.cutting
        step.deflection[:] = ctrl.deflection
        ctrl.fixture_margins(step.margins)
        np.fmin(self.min_margins, step.margins, out=self.min_margins)
        return fault

    def supervise(
        self,
        q_meas: np.ndarray,
        link: LinkStatus | None,
        torques: TorqueSource,
        latency_ns: int | None,
    ) -> FaultReport | None:
        """Step 3: the measurement of the command just sent, before the next is computed.

        Args:
            q_meas: (n,) measured joints [rad].
            link: The robot controller's view of the session (``None``: a plant, no link).
            torques: Where the joint torques of this measurement are read.
            latency_ns: This tick's reply latency [ns] (``None``: not checked here).

        Returns:
            A hold fault (the run ends), else ``None`` (a retract fault started the retract).
        """
        sup, ctrl, state = self.supervisor, self.controller, self.state
        fault = sup.check_measurement(q_meas, self.q_cmd) or self.react(sup.check_link(link))
        if fault is not None:
            return fault
        if torques.external_torque(self.tau):
            fault = self.react(sup.check_force(state, self.tau))
        else:
            fault = sup.check_torques_missing()
        if fault is not None:
            return fault
        blade_offset = ctrl.deflection
        compensator = self.compensator
        if compensator is not None:
            compensator.update(state, q_meas, torques, ctrl.deflection)
            fault = self.react(compensator.fault())
            if fault is not None:
                return fault
            if compensator.blade_offset is not None:
                blade_offset = compensator.blade_offset
        fault = sup.check_blade(state, q_meas, blade_offset, self.active) or self.react(
            sup.check_stall()
        )
        if fault is not None or latency_ns is None:
            return fault
        return sup.check_latency(latency_ns)

    @property
    def done(self) -> bool:
        """Whether the program ended (the last tick's target was the program's end)."""
        return self.procedure.state == ProcedureState.DONE

    # -- at the end --------------------------------------------------------------------------

    def completion_fault(self) -> FaultReport | None:
        """The fault that keeps a run that reached the program's end from "completed": a
        commanded blade that went below the floor (unreachable by construction: the
        supervisor stops a commanded crossing first; kept so that no path reports it)."""
        violation = self.supervisor.floor_violation
        if violation > FLOOR_VIOLATION_LIMIT:
            return FaultReport(
                Fault.FIXTURE_VIOLATION,
                f"the commanded blade went {violation * 1e3:.6f} mm below the floor",
            )
        return None

    def fault_place(self, report: FaultReport) -> tuple[int, Phase]:
        """The tick and phase a fault belongs to: a retract's fault, where it was found."""
        if report is self.retract_fault and self._retract_at is not None:
            return self._retract_at
        return self.tick, self.phase

    def fill_result(self, result) -> None:
        """Copy the run's counters into a :class:`~.loop.RunResult`."""
        sup = self.supervisor
        result.deadline_misses = sup.deadline_misses
        result.shortened, result.holds = sup.shortened, sup.holds
        result.first_shortened, result.first_hold = sup.first_shortened, sup.first_hold
        result.floor_violation = sup.floor_violation
        result.measured_floor_violation = sup.measured_floor_violation
        result.command_below_floor = sup.command_below_floor
        result.joint_headroom = sup.joint_headroom.copy()
        result.max_blade_force = sup.max_blade_force
        result.transitions = list(self.procedure.transitions)
        result.min_margins = {
            name: float(v)
            for name, v in zip(self.controller.fixture_names, self.min_margins, strict=True)
            if np.isfinite(v)
        }
        result.tolerance_breaches = tolerance_breaches(self.supervisor, self.blade_guarded)

    @property
    def blade_guarded(self) -> str:
        """Which blade the measurement checks guard: ``"measured"`` (as the robot reports
        it) or ``"estimated true"`` (shifted by the deflection estimate)."""
        if self.compensator is not None and self.compensator.blade_offset is not None:
            return "estimated true"
        return "measured"


def tolerance_breaches(supervisor: Supervisor, blade: str) -> list[dict]:
    """The supervisor's tolerance breaches: per fixture the measured blade went past (within
    its threshold), ``{"fixture", "concern", "blade", "excess", "unit", "tick"}``: the worst
    excursion past the fixture's boundary (the plan's tolerance) [m, or rad for
    ``"orientation"``] and its tick."""
    rows = []
    for i, fixture in enumerate(supervisor.fixtures):
        tick = int(supervisor.breach_tick[i])
        if tick < 0:
            continue
        rows.append(
            {
                "fixture": fixture.name,
                "concern": fixture_concern(fixture),
                "blade": blade,
                "excess": float(supervisor.breach_excess[i]),
                "unit": "rad" if fixture.unit == "sin" else "m",
                "tick": tick,
            }
        )
    return rows


def fixture_concern(fixture) -> str:
    """What a fixture holds, in the plan's words: ``"lateral"`` (the corridor),
    ``"depth"`` (the floor), ``"keep_out"`` (the bone outside the kerf), ``"orientation"``."""
    if isinstance(fixture, LineCorridor):
        return "lateral"
    if isinstance(fixture, DepthFloor):
        return "depth"
    if isinstance(fixture, BoneKeepOut):
        return "keep_out"
    return "orientation" if fixture.unit == "sin" else fixture.name
