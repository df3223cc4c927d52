"""The built-in loop: the robot's I/O, the clock, the log and the generator around the one
tick (:class:`~.tick.TickEngine`, which the public stepped controller runs too).

One tick ``k`` (program time :math:`t = (k + 1) dt`); 1 to 3 are the engine's
:meth:`~.tick.TickEngine.command` and the send, 4 begins with its
:meth:`~.tick.TickEngine.commit`, 5 is its :meth:`~.tick.TickEngine.supervise`:

1. sample the target (:mod:`.procedure`: the cut program, paused, resumed or aborted on
   request); the fixture schedule (:mod:`usoctl.safety.arming`) arms the procedure's fixtures
   at the first insertion and moves the pass floor (the bone keep-out is armed from the first tick);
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

The reply latency of a tick is the time from the measurement (5 of the previous tick) to the command
leaving (3): steps 5's checks, 1, 2, 3; everything in step 4 is off that path. Every fault ends in
the defined state chosen for it (:data:`~usoctl.safety.supervisor.REACTIONS`): *hold* (the run ends,
the driver keeps the last verified command) or *retract* (the procedure slows to rest, retracts
along the normal with every fixture armed, then holds). Nothing unverified is ever sent; the
ultrasonic generator is on only during the insertion and the cut while the procedure runs, and off
at any end. Every tick whose command was sent is logged, also the one that faulted (with NaN for a
measurement that never came).
"""

from __future__ import annotations

import gc
import sys
import time
from collections.abc import Callable

import numpy as np

from ..control.controller import DiffIKController
from ..drivers.base import RobotDriver
from ..drivers.generator import Generator, SimulatedGenerator
from ..model.kinematics import RobotModel
from ..motion import CutProgram, Phase
from ..records.result import TICK_STAGES, RunResult
from ..records.runlog import TickLogWriter, TickRecord
from ..safety.supervisor import Fault, FaultReport, SupervisorLimits
from .step import Step
from .tick import FLOOR_VIOLATION_LIMIT, TickEngine

__all__ = ["FLOOR_VIOLATION_LIMIT", "TICK_STAGES", "ControlLoop", "RunResult"]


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
        #: The one tick (:mod:`.tick`): its supervisor, fixture schedule and procedure are
        #: this loop's (pause / resume / abort requests go to :attr:`procedure`, see
        #: :mod:`.procedure`; safe to call from a signal handler or another thread).
        self.engine = TickEngine(robot, controller, program, limits, realtime)
        self.supervisor = self.engine.supervisor
        self.schedule = self.engine.schedule
        self.procedure = self.engine.procedure
        self._record: TickRecord | None = None
        self._row_pending = False
        self._measured = True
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
        #: (:class:`usoctl.estimation.compensation.DeflectionCompensator`,
        #: :class:`usoctl.estimation.tracker_fusion.TrackedDeflection`; or
        #: :class:`usoctl.estimation.deflection_monitor.DeflectionMonitor`, which leaves
        #: ``deflection`` at zero and only shifts the measured blade).
        self.compensator = None

    def run(self, q_start: np.ndarray) -> RunResult:
        """Run the program from the robot's start; always ends with ``driver.stop()``."""
        drv, prog, engine = self.driver, self.program, self.engine
        dt = self.controller.dt
        n_ticks = int(np.ceil(prog.duration / dt)) + 1  # grows if the procedure pauses
        result = RunResult(
            tick_ns=np.zeros(n_ticks, dtype=np.int64),
            tick_cpu_ns=np.zeros(n_ticks, dtype=np.int64),
            tick_stages_ns=np.zeros((n_ticks, len(TICK_STAGES)), dtype=np.int64),
        )
        # Collect and freeze before the robot connects: a collection during the first cycles
        # takes 8-14 ms and would miss 1 ms replies.
        gc.collect()
        gc.freeze()
        try:
            q_meas = drv.start(np.asarray(q_start, dtype=float))
        except Exception as e:  # connection or protocol failure: nothing was commanded
            return self._refuse_start(result, FaultReport(Fault.DRIVER, f"{type(e).__name__}: {e}"))
        refusal = engine.start(q_meas, drv.link, self.compensator)
        if refusal is not None:
            return self._refuse_start(result, refusal)
        gc_was_enabled = gc.isenabled()
        # The log writer thread needs the GIL for a moment every block: with the default 5 ms
        # switch interval it falls behind a loop that runs faster than real time.
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(2e-4)
        gc.disable()
        fault: FaultReport | None = None
        off_error = ""
        try:
            fault = self._ticks(result, q_meas)
        finally:
            k = engine.tick
            try:
                link = drv.link
                if link is not None and not link.commanding:
                    self.generator.session_lost((k + 1) * dt)  # the controller switched it off
                self.generator.off((k + 1) * dt)  # on any end: fault, abort, exception
            except Exception as e:  # keep the run's own outcome; say that the off failed
                off_error = f"; switching the generator off failed: {type(e).__name__}: {e}"
            sys.setswitchinterval(switch_interval)
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            if self._row_pending and self._record is not None:
                self._finish_row(self._record, q_meas, self._measured)
            drv.stop()
        if off_error:
            fault = fault or FaultReport(Fault.DRIVER, off_error[2:])
            if fault.message != off_error[2:]:
                fault = FaultReport(fault.fault, fault.message + off_error)
        return self._result(result, fault)

    def _ticks(self, result: RunResult, q_meas: np.ndarray) -> FaultReport | None:
        """The ticks until the run ends: the engine's halves around the robot's I/O, the
        timing, the log and the callbacks; returns the fault that ended it (``None``:
        completed)."""
        drv, engine = self.driver, self.engine
        link, dt = drv.link, self.controller.dt
        record = self._record = TickRecord(self.robot.nq, self.controller.fixture_names)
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
        self._row_pending = False
        self._measured = True  # whether q_meas holds the measurement of the pending row
        k = -1
        while True:
            k += 1
            if k == result.tick_ns.size:  # a pause or a retract: more ticks than planned
                self._grow(result)
            if self.before_tick is not None:
                self.before_tick(k)
            t_next = (k + 1) * dt
            fault = engine.command()
            if fault is not None:
                return fault
            t_solved = clock()
            fault = self._send(t_next)
            if fault is not None:
                return fault
            t_sent = clock()
            latency = t_sent - t_arrival
            result.tick_ns[k] = latency
            result.ticks = k + 1  # a tick counts once its command is sent
            result.tick_cpu_ns[k] = cpu_clock() - cpu_recv
            stages = result.tick_stages_ns[k]
            stages[0], stages[1], stages[2], stages[3] = (
                receive_ns,
                measurement_ns,
                t_solved - t_free,
                t_sent - t_solved,
            )
            # -- off the reply path: the robot moves, the next measurement is not due yet.
            fault = self._off_path(record, q_meas, k, t_next, latency)
            if fault is not None:
                return fault
            # -- the next measurement, and its supervision (on the reply path again).
            try:
                drv.measured(q_meas)
            except Exception as e:
                return FaultReport(Fault.DRIVER, f"{type(e).__name__}: {e}")
            self._measured = True
            t_recv = clock()
            t_arrival = drv.last_receive_ns or t_recv
            receive_ns = t_recv - t_arrival
            cpu_recv = cpu_clock()
            fault = engine.supervise(q_meas, link, drv, latency)
            if fault is not None:
                return fault
            t_free = clock()
            measurement_ns = t_free - t_recv
            if self.realtime:
                waited, cpu_waited = _wait_until(t_wall0 + int((k + 1) * dt * 1e9), t_free)
                t_arrival += waited  # waiting is not latency
                t_free += waited
                cpu_recv += cpu_waited
            if engine.done:
                return None

    def _off_path(
        self, record: TickRecord, q_meas: np.ndarray, k: int, t_next: float, latency_ns: int
    ) -> FaultReport | None:
        """After the command left: the engine's commit, the log row, progress and the
        caller's callback. A target fault ends the run only after this tick's row is begun
        (its command was sent, so it is logged); so does an exception in the callback."""
        engine = self.engine
        step = engine.step
        target_fault = engine.commit()
        step.generator_on = self.generator.is_on
        if self.log is not None:
            self._begin_row(record, q_meas, t_next, latency_ns)
        if target_fault is not None:
            return target_fault
        if self.progress is not None and k % max(1, int(0.5 / self.controller.dt)) == 0:
            self.progress(engine.procedure.tau, self.program.duration, step.phase)
        if self.on_tick is not None:
            try:
                self.on_tick(step)
            except Exception as e:  # the caller's code: end in the safe state too
                return FaultReport(Fault.DRIVER, f"on_tick callback: {type(e).__name__}: {e}")
        return None

    def _send(self, t_next: float) -> FaultReport | None:
        """The generator switched for this command, then the command sent (a fault of either
        ends the run: nothing more is sent)."""
        engine, generator = self.engine, self.generator
        cutting = engine.cutting
        if cutting != generator.is_on:
            try:
                generator.switch(cutting, t_next)
            except Exception as e:  # the generator's output is lost: stop here
                return FaultReport(
                    Fault.DRIVER, f"generator {generator.name}: {type(e).__name__}: {e}"
                )
        try:
            self.driver.command(engine.q_next, self.controller.dt)
        except Exception as e:  # a driver fault must end in the safe state too
            return FaultReport(Fault.DRIVER, f"{type(e).__name__}: {e}")
        return None

    def _begin_row(
        self, record: TickRecord, q_meas: np.ndarray, t_next: float, latency_ns: int
    ) -> None:
        """Log the pending row (its measurement came) and begin this tick's (off the reply
        path: the robot moves)."""
        step = self.engine.step
        if self._row_pending:
            self._finish_row(record, q_meas, self._measured)
        record.set_header(
            t_next, step.phase, step.pass_index, self.engine.status, latency_ns * 1e-3
        )
        record.set_procedure(self.engine.procedure.state, self.generator.is_on)
        record.q_cmd[:] = step.command
        record.target[:] = step.target
        record.tip_cmd[:] = step.tip
        record.margins[:] = step.margins
        self._row_pending, self._measured = True, False

    def _result(self, result: RunResult, fault: FaultReport | None) -> RunResult:
        """The run's outcome: the fault and where it was, the counters, trimmed buffers."""
        engine, generator = self.engine, self.generator
        dt = self.controller.dt
        result.completed = fault is None
        if fault is not None:
            self._fault(result, fault)
            tick, fault_phase = engine.fault_place(fault)
            result.fault_tick = tick
            result.fault_time = (tick + 1) * dt
            result.fault_phase = fault_phase
        engine.fill_result(result)
        result.generator_switchings = list(generator.switchings)
        result.generator_notes = list(generator.notes)
        result.tick_ns = result.tick_ns[: result.ticks]
        result.tick_cpu_ns = result.tick_cpu_ns[: result.ticks]
        result.tick_stages_ns = result.tick_stages_ns[: result.ticks]
        if result.completed:
            late = engine.completion_fault()
            if late is not None:
                self._fault(result, late)
        return result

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


def _wait_until(deadline_ns: int, since_ns: int) -> tuple[int, int]:
    """Busy-wait to ``deadline_ns`` (``time.perf_counter_ns``); the wall time since
    ``since_ns`` and the thread CPU time spent waiting [ns]."""
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    cpu_start = cpu_clock()
    while clock() < deadline_ns:
        pass
    return clock() - since_ns, cpu_clock() - cpu_start
