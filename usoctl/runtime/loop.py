"""The control loop: one short tick sequence around the supervisor's checks.

One tick ``k`` (program time :math:`t = (k + 1) dt`):

1. sample the target (:mod:`.procedure`: the cut program, paused, resumed or aborted on
   request); the fixture schedule (:mod:`.arming`) arms the procedure's fixtures at the first
   insertion and moves the pass floor (the bone keep-out is armed from the first tick);
2. the controller computes the next verified command from the current one
   (:meth:`~usoctl.control.controller.DiffIKController.update`);
3. the blade state at the command is computed (kinematics + Jacobian: the next tick starts
   from it) and the supervisor checks the command (finite, inside the margined joint limits,
   the commanded blade inside every armed fixture, the tip following its target); it is sent;
4. work that can wait is done now, while the robot moves and before the next measurement is
   awaited: the log row of the previous tick is completed and this tick's is begun, the
   per-fixture minimum margins are updated, progress is reported;
5. the measured joints are read (for FRI: the next monitoring message, blocking) and the
   supervisor checks the measurement, the robot controller's view of the session (networked
   robots: quality, safety state, lost messages), the blade force estimated from the external
   joint torques (when the driver reports them), the measured blade against every armed
   fixture, stalls and the reply latency. These come before the next command leaves.

The reply latency of a tick is the time from the measurement (5 of the previous tick) to the
command leaving (3): steps 5's checks, 1, 2, 3; everything in step 4 is off that path. Every
fault ends in the defined state chosen for it (:data:`~.supervisor.REACTIONS`): *hold* (the run
ends, the driver keeps the last verified command) or *retract* (the procedure slows to rest,
retracts along the normal with every fixture armed, then holds). Nothing unverified is ever
sent; the ultrasonic generator is on only during the insertion and the cut while the
procedure runs, and off at any end. Every tick whose command was sent is logged, also the one
that faulted (with NaN for a measurement that never came).
"""

from __future__ import annotations

import gc
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..control.controller import DiffIKController
from ..drivers.base import RobotDriver
from ..drivers.generator import Generator, SimulatedGenerator
from ..errors import SolverError
from ..model.kinematics import RobotModel
from ..motion import CutProgram, Phase
from .arming import FixtureSchedule
from .procedure import Procedure, ProcedureState
from .runlog import TickLogWriter, TickRecord
from .step import Step, TickStatus
from .supervisor import REACTIONS, Fault, FaultReport, Reaction, Supervisor, SupervisorLimits

#: [m] A run whose commanded blade went deeper than this below a floor never completes.
FLOOR_VIOLATION_LIMIT = 1e-9
#: Stages of a tick's reply latency, in :attr:`RunResult.tick_stages_ns` column order.
TICK_STAGES = ("receive", "measurement", "controller", "command")


@dataclass
class RunResult:
    """What a run did.

    Attributes:
        completed: True when the whole program ran without fault.
        fault: The fault that stopped the run (``None`` if none).
        fault_message: Human-readable detail.
        ticks: Ticks executed.
        tick_ns: (ticks,) reply latency of each tick [ns]: from the measurement's arrival (for
            FRI the datagram, stamped by the driver) to the command sent.
        tick_cpu_ns: (ticks,) CPU time the loop's thread used from the driver's return of the
            measurement to the command sent [ns]; the rest of that span it was not running
            (preempted, or waiting for the GIL).
        tick_stages_ns: (ticks, 4) the latency split into :data:`TICK_STAGES` [ns]: the
            driver reading the measurement (FRI: decoding the message), supervising it (and
            the next blade state), the controller (target and step), checking and sending the
            command.
        deadline_misses: Ticks whose latency exceeded ``dt``.
        shortened, holds: Steps the controller shortened / held to respect the fixtures.
        first_shortened, first_hold: Tick of the first of them (-1: none).
        min_margins: Smallest nonlinear margin of each fixture over the commanded states.
        floor_violation: Deepest excursion of a commanded blade corner below its pass floor
            [m] (0 when never; a run with more than :data:`FLOOR_VIOLATION_LIMIT` never
            completes).
        measured_floor_violation: The same for the measured (estimated true) blade [m].
        command_below_floor: With deflection compensation, the deepest the commanded (not
            shifted) blade went below the floor [m]: at most the cell's
            ``max_compensation_mm`` (0 without compensation).
        joint_headroom: (n,) smallest distance of each commanded joint to its margined limit
            [rad].
        fault_tick, fault_time, fault_phase: Tick, tick time [s] and phase of the fault.
        transitions: ``(tick time [s], state, reason)`` of the procedure's state changes.
        generator_switchings: ``(tick time [s], on)`` of the generator (a simulated one).
        generator_notes: ``(tick time [s], text)`` of the generator beyond its switchings
            (``"off (session lost)"``: the controller switched its output off itself).
        max_blade_force: Largest blade force estimated from the external joint torques [N]
            (0 when the driver reports none).
    """

    completed: bool = False
    fault: Fault | None = None
    fault_message: str = ""
    ticks: int = 0
    tick_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tick_cpu_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tick_stages_ns: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=np.int64))
    deadline_misses: int = 0
    shortened: int = 0
    holds: int = 0
    min_margins: dict[str, float] = field(default_factory=dict)
    floor_violation: float = 0.0
    measured_floor_violation: float = 0.0
    command_below_floor: float = 0.0
    joint_headroom: np.ndarray = field(default_factory=lambda: np.zeros(0))
    first_shortened: int = -1
    first_hold: int = -1
    fault_tick: int = -1
    fault_time: float = 0.0
    fault_phase: Phase | None = None
    transitions: list[tuple[float, str, str]] = field(default_factory=list)
    generator_switchings: list[tuple[float, bool]] = field(default_factory=list)
    generator_notes: list[tuple[float, str]] = field(default_factory=list)
    max_blade_force: float = 0.0


class ControlLoop:
    """Runs a :class:`~usoctl.motion.CutProgram` through a controller on a robot driver.

    Args:
        robot: Kinematics.
        controller: The QP controller (its fixtures are armed by a :class:`FixtureSchedule`).
        driver: The robot (simulated plant or FRI).
        program: The timed targets.
        log: Tick log writer (``None``: no log); its columns are
            ``tick_columns(robot.nq, controller.fixture_names)``.
        limits: Supervisor thresholds.
        realtime: Pace ticks to the wall clock (else run as fast as possible); late ticks are
            then faults.
        progress: Callback ``progress(t_s, duration_s, phase)`` called about every 0.5 s of
            program time (off the reply path).
        generator: The ultrasonic generator (``None``: a simulated one).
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
        progress: Callable[[float, float, Phase], None] | None = None,
        generator: Generator | None = None,
    ):
        self.robot = robot
        self.controller = controller
        self.driver = driver
        self.program = program
        self.log = log
        self.realtime = realtime
        self.progress = progress
        self.supervisor = Supervisor(
            robot, controller.limits, controller.fixtures, controller.dt, limits, realtime=realtime
        )
        self.schedule = FixtureSchedule(controller, program.plan)
        #: The procedure's states (pause / resume / abort requests go here, see
        #: :mod:`.procedure`; safe to call from a signal handler or another thread).
        self.procedure = Procedure(program, controller.dt)
        #: The ultrasonic generator, on only during the insertion and the cut while the
        #: procedure runs (:mod:`usoctl.drivers.generator`).
        self.generator: Generator = generator if generator is not None else SimulatedGenerator()
        #: Test hook: called at the start of every tick with the tick index (fault injection).
        self.before_tick: Callable[[int], None] | None = None
        #: Called with every sent tick's :class:`~.step.Step` (one object, filled in place),
        #: off the reply path; an exception in it ends the run as a driver fault (hold).
        self.on_tick: Callable[[Step], None] | None = None
        #: Optional reader of the tick rows (e.g. :class:`usoctl.live.handover.LatestRow`):
        #: ``append(row)`` is called with every completed log row, right after the log's, so
        #: it must copy into preallocated memory and never wait.
        self.tap = None
        #: Optional deflection compensator: ``update(state_cmd, q_meas, driver, deflection)``
        #: is called after every measurement and fills the controller's ``deflection`` (3,) [m]
        #: in place (see :attr:`usoctl.control.controller.DiffIKController.deflection`); then
        #: ``fault()`` (a :class:`FaultReport` or ``None``) gets the supervisor's reaction, and
        #: the measured blade is guarded shifted by ``blade_offset`` (``None``: by the
        #: controller's ``deflection``)
        #: (:class:`usoctl.runtime.compensation.DeflectionCompensator`,
        #: :class:`usoctl.runtime.tracker_fusion.TrackedDeflection`; or
        #: :class:`usoctl.runtime.deflection_monitor.DeflectionMonitor`, which leaves
        #: ``deflection`` at zero and only shifts the measured blade).
        self.compensator = None

    def run(self, q_start: np.ndarray) -> RunResult:
        """Run the program from the robot's start; always ends with ``driver.stop()``."""
        ctrl, drv, prog, sup = self.controller, self.driver, self.program, self.supervisor
        proc, generator = self.procedure, self.generator
        dt = ctrl.dt
        n_ticks = int(np.ceil(prog.duration / dt)) + 1  # grows if the procedure pauses
        result = RunResult(
            tick_ns=np.zeros(n_ticks, dtype=np.int64),
            tick_cpu_ns=np.zeros(n_ticks, dtype=np.int64),
            tick_stages_ns=np.zeros((n_ticks, len(TICK_STAGES)), dtype=np.int64),
        )
        schedule = self.schedule
        # Collect and freeze before the robot connects: a collection during the first cycles
        # takes 8-14 ms and would miss 1 ms replies.
        gc.collect()
        gc.freeze()
        try:
            q_meas = drv.start(np.asarray(q_start, dtype=float))
        except Exception as e:  # connection or protocol failure: nothing was commanded
            return self._refuse_start(result, FaultReport(Fault.DRIVER, f"{type(e).__name__}: {e}"))
        link = drv.link
        refusal = sup.check_start(q_meas, prog.segments[0].start, ctrl.start_fixtures)
        refusal = refusal or sup.check_link(link)
        if refusal is not None:
            return self._refuse_start(result, refusal)
        if self.compensator is not None:
            self.compensator.reset()  # a run starts from its prior, not the last run's state
        q_cmd = q_meas.copy()
        q_next = np.zeros_like(q_cmd)
        tau_ext = np.zeros_like(q_cmd)
        state = self.robot.state(q_cmd)
        state_next = self.robot.new_state()
        target = np.eye(4)
        record = TickRecord(self.robot.nq, ctrl.fixture_names)
        min_margins = np.full(len(ctrl.fixtures), np.inf)
        progress_every = max(1, int(0.5 / dt))
        on_tick = self.on_tick
        tick_step = Step.empty(self.robot.nq, ctrl.fixture_names)
        gc_was_enabled = gc.isenabled()
        # The log writer thread needs the GIL for a moment every block: with the default 5 ms
        # switch interval it falls behind a loop that runs faster than real time.
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(2e-4)
        gc.disable()
        clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
        t_wall0 = clock()
        # t_arrival: when the last measurement arrived (the driver's stamp, else t_recv: when
        # the driver returned it); waiting for it is not latency. t_free: when it was
        # supervised (the start of the controller stage).
        t_arrival = t_recv = t_free = t_wall0
        cpu_recv = cpu_clock()
        receive_ns = measurement_ns = 0
        # The record holds a sent tick's command half whose measurement half is still in the
        # buffers (q_meas, the supervisor's measured blade): completed and logged after the
        # next command left, or when the run ends.
        row_pending = False
        measured = True  # whether q_meas holds the measurement of the pending row's command
        fault: FaultReport | None = None
        # The fault whose reaction is a retract (the run ends with it once held), its tick and
        # phase.
        retract_fault: FaultReport | None = None
        retract_at: list[Any] = []
        off_error = ""

        def react(report: FaultReport | None) -> FaultReport | None:
            """A fault whose reaction is a retract starts one (the run goes on); else it stops
            the run (returned). A second one while retracting holds."""
            nonlocal retract_fault
            if report is None:
                return None
            retracting = proc.state in (ProcedureState.ABORTING, ProcedureState.RETRACTING)
            if REACTIONS[report.fault] is Reaction.RETRACT and not retracting:
                if retract_fault is None:
                    retract_fault = report
                    retract_at[:] = [k, phase]
                proc.request_abort(report.fault.value)
                sup.reset_progress_counters()
                return None
            return report

        last_phase, last_pass = -1, -2
        phase = Phase.APPROACH
        k = -1
        try:
            while True:
                k += 1
                if k == result.tick_ns.size:  # a pause or a retract: more ticks than planned
                    self._grow(result)
                if self.before_tick is not None:
                    self.before_tick(k)
                t_next = (k + 1) * dt
                phase, pass_index = proc.sample(target)
                if proc.state == ProcedureState.HELD:  # retracted, or an emergency hold
                    fault = retract_fault or FaultReport(
                        Fault.OPERATOR_ABORT,
                        f"aborted by the operator ({proc.abort_reason or 'hold'}): "
                        + ", then ".join(f"{s} ({why})" for _, s, why in proc.transitions[-2:]),
                    )
                    break
                if phase != last_phase or pass_index != last_pass:
                    last_phase, last_pass = phase, pass_index
                    fault = schedule.update(phase, pass_index, state)
                    if fault is not None:
                        break
                try:
                    status = ctrl.update(state, target, q_next)
                except SolverError as e:
                    fault = FaultReport(Fault.SOLVER_FAILURE, str(e))
                    break
                sup.count_step(status)
                self.robot.update(q_next, state_next)
                t_solved = clock()
                active = ctrl.qp.active_fixtures
                fault = sup.check_command(q_next, state_next, active, ctrl.deflection)
                if fault is not None:
                    break
                cutting = proc.moving_on and (phase == Phase.INSERT or phase == Phase.CUT)
                if cutting != generator.is_on:
                    try:
                        generator.switch(cutting, t_next)
                    except Exception as e:  # the generator's output is lost: stop here
                        fault = FaultReport(
                            Fault.DRIVER, f"generator {generator.name}: {type(e).__name__}: {e}"
                        )
                        break
                try:
                    drv.command(q_next, dt)
                except Exception as e:  # a driver fault must end in the safe state too
                    fault = FaultReport(Fault.DRIVER, f"{type(e).__name__}: {e}")
                    break
                t_sent = clock()
                latency = t_sent - t_arrival
                result.tick_ns[k] = latency
                result.ticks = k + 1  # a tick counts once its command is sent
                # A target fault ends the run only after this tick's row is begun: its command
                # was sent, so it is logged.
                target_fault = react(sup.check_target(q_next, state_next, target, active, state.q))
                result.tick_cpu_ns[k] = cpu_clock() - cpu_recv
                stages = result.tick_stages_ns[k]
                stages[0], stages[1], stages[2], stages[3] = (
                    receive_ns,
                    measurement_ns,
                    t_solved - t_free,
                    t_sent - t_solved,
                )
                # -- off the reply path: the robot moves, the next measurement is not due yet.
                state, state_next = state_next, state
                q_cmd[:] = q_next
                if self.log is not None:
                    if row_pending:
                        self._finish_row(record, q_meas, measured)
                    record.set_header(t_next, phase, pass_index, status, latency * 1e-3)
                    record.set_procedure(proc.state, generator.is_on)
                    record.q_cmd[:] = q_next
                    record.target[:] = target[:3, 3]
                    record.tip_cmd[:] = state.position
                    row_pending, measured = True, False
                margins = ctrl.fixture_margins(record.margins)
                np.fmin(min_margins, margins, out=min_margins)
                if target_fault is not None:
                    fault = target_fault
                    break
                if self.progress is not None and k % progress_every == 0:
                    self.progress(proc.tau, prog.duration, phase)
                if on_tick is not None:
                    self._fill_step(tick_step, k, t_next, status, phase, pass_index, q_next)
                    tick_step.target[:] = target[:3, 3]
                    tick_step.tip[:] = state.position
                    tick_step.margins[:] = margins
                    tick_step.generator_on = generator.is_on
                    try:
                        on_tick(tick_step)
                    except Exception as e:  # the caller's code: end in the safe state too
                        fault = FaultReport(
                            Fault.DRIVER, f"on_tick callback: {type(e).__name__}: {e}"
                        )
                        break
                # -- the next measurement, and its supervision (on the reply path again).
                try:
                    drv.measured(q_meas)
                except Exception as e:
                    fault = FaultReport(Fault.DRIVER, f"{type(e).__name__}: {e}")
                    break
                measured = True
                t_recv = clock()
                t_arrival = drv.last_receive_ns or t_recv
                receive_ns = t_recv - t_arrival
                cpu_recv = cpu_clock()
                fault = sup.check_measurement(q_meas, q_cmd) or react(sup.check_link(link))
                if fault is not None:
                    break
                if drv.external_torque(tau_ext):
                    fault = react(sup.check_force(state, tau_ext))
                else:
                    fault = sup.check_torques_missing()
                if fault is not None:
                    break
                blade_offset = ctrl.deflection
                if self.compensator is not None:
                    self.compensator.update(state, q_meas, drv, ctrl.deflection)
                    fault = react(self.compensator.fault())
                    if fault is not None:
                        break
                    if self.compensator.blade_offset is not None:
                        blade_offset = self.compensator.blade_offset
                fault = (
                    sup.check_blade(state, q_meas, blade_offset, active)
                    or react(sup.check_stall())
                    or sup.check_latency(latency)
                )
                if fault is not None:
                    break
                t_free = clock()
                measurement_ns = t_free - t_recv
                if self.realtime:
                    deadline = t_wall0 + int((k + 1) * dt * 1e9)
                    cpu_wait = cpu_clock()
                    while clock() < deadline:
                        pass
                    waited = clock() - t_free
                    t_arrival += waited  # waiting is not latency
                    t_free += waited
                    cpu_recv += cpu_clock() - cpu_wait
                if proc.state == ProcedureState.DONE:
                    result.completed = True
                    break
        finally:
            try:
                if link is not None and not link.commanding:
                    generator.session_lost((k + 1) * dt)  # the controller switched it off
                generator.off((k + 1) * dt)  # on any end: fault, abort, exception
            except Exception as e:  # keep the run's own outcome; say that the off failed
                off_error = f"; switching the generator off failed: {type(e).__name__}: {e}"
            sys.setswitchinterval(switch_interval)
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            if row_pending:
                self._finish_row(record, q_meas, measured)
            drv.stop()
        if off_error:
            fault = fault or FaultReport(Fault.DRIVER, off_error[2:])
            if fault.message != off_error[2:]:
                fault = FaultReport(fault.fault, fault.message + off_error)
        if fault is not None:
            self._fault(result, fault)
            tick, fault_phase = retract_at if fault is retract_fault and retract_at else (k, phase)
            result.fault_tick = tick
            result.fault_time = (tick + 1) * dt
            result.fault_phase = fault_phase
        result.transitions = list(proc.transitions)
        result.generator_switchings = list(generator.switchings)
        result.generator_notes = list(generator.notes)
        result.max_blade_force = sup.max_blade_force
        result.tick_ns = result.tick_ns[: result.ticks]
        result.tick_cpu_ns = result.tick_cpu_ns[: result.ticks]
        result.tick_stages_ns = result.tick_stages_ns[: result.ticks]
        result.deadline_misses = sup.deadline_misses
        result.shortened, result.holds = sup.shortened, sup.holds
        result.first_shortened, result.first_hold = sup.first_shortened, sup.first_hold
        result.floor_violation = sup.floor_violation
        result.measured_floor_violation = sup.measured_floor_violation
        result.command_below_floor = sup.command_below_floor
        result.joint_headroom = sup.joint_headroom.copy()
        result.min_margins = {
            name: float(v)
            for name, v in zip(ctrl.fixture_names, min_margins, strict=True)
            if np.isfinite(v)
        }
        if result.completed and result.floor_violation > FLOOR_VIOLATION_LIMIT:
            # Unreachable by construction (the supervisor stops a commanded crossing first);
            # kept so that no code path can report such a run as completed.
            self._fault(
                result,
                FaultReport(
                    Fault.FIXTURE_VIOLATION,
                    f"the commanded blade went {result.floor_violation * 1e3:.6f} mm below "
                    "the floor",
                ),
            )
        return result

    def _fill_step(
        self,
        step: Step,
        k: int,
        t: float,
        status: int,
        phase: Phase,
        pass_index: int,
        q_next: np.ndarray,
    ) -> None:
        """The header and command of the :class:`~.step.Step` handed to :attr:`on_tick`."""
        step.tick, step.t, step.status = k, t, TickStatus(int(status))
        step.phase, step.pass_index, step.procedure = phase, pass_index, self.procedure.state
        step.command[:] = q_next

    @staticmethod
    def _grow(result: RunResult) -> None:
        """Double the per-tick buffers (a pause or a retract made the run longer; rare)."""
        n = result.tick_ns.size
        result.tick_ns = np.concatenate([result.tick_ns, np.zeros(n, dtype=np.int64)])
        result.tick_cpu_ns = np.concatenate([result.tick_cpu_ns, np.zeros(n, dtype=np.int64)])
        result.tick_stages_ns = np.concatenate(
            [result.tick_stages_ns, np.zeros_like(result.tick_stages_ns)]
        )

    def _finish_row(self, record: TickRecord, q_meas: np.ndarray, measured: bool) -> None:
        """Complete the pending row with the measurement half and hand it to the log."""
        sup = self.supervisor
        if measured:
            record.q_meas[:] = q_meas
            record.tip_meas[:] = sup.measured_blade.position
            record.set_floor_margin(sup.floor_margin_measured)
        else:  # the run ended before this command's measurement came
            record.q_meas[:] = np.nan
            record.tip_meas[:] = np.nan
            record.set_floor_margin(np.nan)
        assert self.log is not None
        self.log.append(record.values)
        if self.tap is not None:
            self.tap.append(record.values)

    def _refuse_start(self, result: RunResult, report: FaultReport) -> RunResult:
        self._fault(result, report)
        gc.unfreeze()
        self.driver.stop()
        result.tick_ns = result.tick_ns[:0]
        result.tick_cpu_ns = result.tick_cpu_ns[:0]
        result.tick_stages_ns = result.tick_stages_ns[:0]
        return result

    @staticmethod
    def _fault(result: RunResult, report: FaultReport) -> None:
        # Safe state: the driver keeps the last verified command (nothing new is sent).
        result.fault = report.fault
        result.fault_message = report.message
        result.completed = False
