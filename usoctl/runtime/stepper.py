"""The cut controller for a caller's own loop: one :meth:`CutController.update` per tick.

The caller owns the robot interface and the clock; every tick it passes the measured joints
and the tick's time and sends the returned :attr:`~usoctl.runtime.step.Step.command`. The
tick sequence and the checks are those of the built-in loop (:mod:`.loop`), in its order:

1. before the first command: the envelope rehearsal of the whole program
   (:func:`~usoctl.runtime.envelope.plan_envelope`; :meth:`CutController.preflight` runs it
   ahead of time, else the first :meth:`~CutController.update` does), then the start checks
   (:meth:`~usoctl.runtime.supervisor.Supervisor.check_start`); a refusal is
   :attr:`~usoctl.runtime.step.TickStatus.REFUSED`, nothing commanded;
2. from the second tick on, the measurement of the previous command: finite and tracking
   (``check_measurement``), the measured blade inside every armed fixture (``check_blade``),
   stalls, and the tick's time (below);
3. the target (the procedure: pause, resume, abort), the fixture schedule, the controller's
   verified step, the command checks (``check_command``, then ``check_target``).

A fault is a status, never an exception: :attr:`~usoctl.runtime.step.TickStatus.FAULT` with the
:class:`~usoctl.runtime.supervisor.Fault` and its words, and the command to hold (the last
verified one). A fault whose reaction is a retract (:data:`~.supervisor.REACTIONS`: a stall,
a target not followed, an abort) first retracts along the normal with every fixture armed,
tick by tick, then ends in FAULT. Once ended, every further call returns the same step.

Time: ``t`` is the measurement's time on the caller's clock [s] (e.g. ``k * dt``, or the
robot's timestamp); ticks are ``dt`` apart. A tick more than half a period late counts as a
deadline miss, and with ``realtime`` more than the cell's ``late_ticks`` misses in a row are a
fault (:attr:`~usoctl.runtime.supervisor.Fault.LATE_TICKS`); the procedure advances one tick per
call whatever the gap (a late tick moves the robot slower, never faster). A tick less than half
a period after the previous one (a time that does not advance; it would move the robot faster
than its velocity limits) is a fault (:attr:`~usoctl.runtime.supervisor.Fault.BAD_MEASUREMENT`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from ..errors import SolverError
from ..motion import Phase
from .arming import FixtureSchedule
from .cut import CutSetup
from .envelope import plan_envelope
from .loop import FLOOR_VIOLATION_LIMIT, RunResult
from .procedure import Procedure, ProcedureState
from .step import Step, TickStatus
from .supervisor import REACTIONS, Fault, FaultReport, Reaction, Supervisor, SupervisorLimits


class CutController:
    """Steps a built cut tick by tick from the caller's loop, with every check of the run.

    Args:
        setup: The cut (:func:`usoctl.runtime.cut.build_cut`); its controller, fixtures and
            program are this controller's own from now on (build one setup per run).
        limits: Supervisor thresholds (``None``: the cell's ``[supervisor]``).
        realtime: Whether late ticks are faults (else only counted).
        envelope: The envelope rehearsal of ``setup`` (``None``:
            :func:`~usoctl.runtime.envelope.plan_envelope` with ``limits``).

    Attributes:
        dt: Control period [s].
        fixture_names: Names of the fixtures, in the order of :attr:`Step.margins`.
        home: (n,) the configuration the program starts from (the cell's home) [rad].
    """

    def __init__(
        self,
        setup: CutSetup,
        limits: SupervisorLimits | None = None,
        realtime: bool = True,
        envelope: Callable[[CutSetup], dict[str, Any]] | None = None,
    ):
        self._setup = setup
        self._envelope = envelope
        self._limits = limits if limits is not None else SupervisorLimits.from_cell(setup.cell)
        self._realtime = realtime
        ctrl = setup.controller
        self.dt = ctrl.dt
        self.fixture_names: tuple[str, ...] = tuple(ctrl.fixture_names)
        self.home = setup.cell.home.copy()
        self._report: dict[str, Any] | None = None
        self._procedure: Procedure | None = None
        self._supervisor: Supervisor | None = None
        self._schedule: FixtureSchedule | None = None
        nq = setup.robot.nq
        self._step = Step.empty(nq, self.fixture_names)
        self._q_cmd = np.zeros(nq)
        self._q_next = np.zeros(nq)
        self._state = setup.robot.new_state()
        self._state_next = setup.robot.new_state()
        self._target = np.eye(4)
        self._min_margins = np.full(len(self.fixture_names), np.inf)
        self._k = -1
        self._tick_index = 0
        self._t0 = 0.0
        self._last_phase, self._last_pass = -1, -2
        self._retract_fault: FaultReport | None = None
        self._retract_at: tuple[int, Phase] | None = None
        self._result = RunResult()

    # -- before the first command ------------------------------------------------------------

    def preflight(self) -> dict[str, Any]:
        """Rehearse the whole program (the envelope preflight), once; return its report.

        Slow (a fraction of the program's duration): call it before connecting to a robot
        with a watchdog, so that the first :meth:`update` is a normal tick. When only the
        blade turned 180 deg about its axis is accepted, the program becomes that one.
        """
        if self._report is None:
            if self._envelope is not None:
                self._report = self._envelope(self._setup)
            else:
                self._report = plan_envelope(self._setup, self._limits)
        return self._report

    @property
    def procedure(self) -> Procedure:
        """The procedure's states: :meth:`~Procedure.request_pause`, ``request_resume``,
        ``request_abort(reason)`` (safe from another thread; effective next tick).

        Raises:
            RuntimeError: before the first :meth:`update` (nothing to pause yet).
        """
        if self._procedure is None:
            raise RuntimeError("the procedure starts with the first update()")
        return self._procedure

    @property
    def step(self) -> Step:
        """The last step returned (updated in place every tick)."""
        return self._step

    # -- every tick --------------------------------------------------------------------------

    def update(self, measured_q: npt.ArrayLike, t: float) -> Step:
        """One tick: check the measurement, compute and check the next command.

        Args:
            measured_q: (n,) measured joint positions [rad] (first call: the robot's start,
                which must be the cell's home, :attr:`home`).
            t: The measurement's time on the caller's clock [s].

        Returns:
            The tick's :class:`~usoctl.runtime.step.Step` (the same object every tick, filled
            in place): send ``step.command``; ``step.ended``: the run is over.
        """
        step = self._step
        if step.status.ended:
            return step
        q_meas = np.asarray(measured_q, dtype=float)
        if self._supervisor is None:
            return self._start(q_meas, float(t))
        fault = self._check_measurement(q_meas, float(t))
        if fault is not None:
            return self._end(TickStatus.FAULT, fault)
        proc = self.procedure
        if proc.state == ProcedureState.DONE:
            return self._done()
        return self._command()

    def _start(self, q_meas: np.ndarray, t: float) -> Step:
        setup = self._setup
        report = self.preflight()
        if not report["passed"]:
            self._q_cmd[:] = q_meas if q_meas.shape == self._q_cmd.shape else np.nan
            return self._end(
                TickStatus.REFUSED,
                FaultReport(Fault.PLAN_REFUSED, f"plan refused before motion: {report['refusal']}"),
            )
        ctrl = setup.controller
        self._supervisor = Supervisor(
            setup.robot, ctrl.limits, ctrl.fixtures, ctrl.dt, self._limits, self._realtime
        )
        self._schedule = FixtureSchedule(ctrl, setup.plan)
        self._procedure = Procedure(setup.program, ctrl.dt)
        if q_meas.shape != self._q_cmd.shape or not np.all(np.isfinite(q_meas)):
            self._q_cmd[:] = np.nan
            return self._end(
                TickStatus.REFUSED,
                FaultReport(
                    Fault.BAD_MEASUREMENT,
                    f"measured start joints {q_meas}: expected {self._q_cmd.size} finite values",
                ),
            )
        if not math.isfinite(t):
            return self._end(
                TickStatus.REFUSED,
                FaultReport(Fault.BAD_MEASUREMENT, f"tick time t = {t!r} s is not finite"),
            )
        self._q_cmd[:] = q_meas
        refusal = self._supervisor.check_start(
            q_meas, setup.program.segments[0].start, ctrl.start_fixtures
        )
        if refusal is not None:
            return self._end(TickStatus.REFUSED, refusal)
        self._t0 = t
        self._tick_index = 0
        setup.robot.update(q_meas, self._state)
        return self._command()

    def _check_measurement(self, q_meas: np.ndarray, t: float) -> FaultReport | None:
        """The measurement of the last command, and the tick's time (step 2)."""
        sup, ctrl = self._supervisor, self._setup.controller
        assert sup is not None
        if q_meas.shape != self._q_cmd.shape:
            return FaultReport(
                Fault.BAD_MEASUREMENT,
                f"measured joints of shape {q_meas.shape}; expected ({self._q_cmd.size},)",
            )
        fault = sup.check_measurement(q_meas, self._q_cmd)
        if fault is not None:
            return fault
        active = ctrl.qp.active_fixtures
        fault = sup.check_blade(self._state, q_meas, ctrl.deflection, active) or self._react(
            sup.check_stall()
        )
        if fault is not None:
            return fault
        index = (t - self._t0) / self.dt if math.isfinite(t) else math.nan
        if not index > self._tick_index + 0.5:  # NaN too
            return FaultReport(
                Fault.BAD_MEASUREMENT,
                f"tick time t = {t!r} s does not advance (the previous tick was at "
                f"{self._t0 + self._tick_index * self.dt:.6f} s; ticks are {self.dt:g} s apart)",
            )
        ticks = round(index)
        late = index - self._tick_index > 1.5
        self._tick_index = max(ticks, self._tick_index + 1)
        return sup.check_latency(int(2 * sup.dt * 1e9) if late else 0)

    def _react(self, report: FaultReport | None) -> FaultReport | None:
        """A fault whose reaction is a retract starts one (the run goes on); else it ends the
        run (returned). A second one while retracting ends it (as the loop's)."""
        if report is None:
            return None
        proc, sup = self.procedure, self._supervisor
        assert sup is not None
        retracting = proc.state in (ProcedureState.ABORTING, ProcedureState.RETRACTING)
        if REACTIONS[report.fault] is Reaction.RETRACT and not retracting:
            if self._retract_fault is None:
                self._retract_fault = report
                self._retract_at = (self._k, self._step.phase)
            proc.request_abort(report.fault.value)
            sup.reset_progress_counters()
            return None
        return report

    def _command(self) -> Step:
        """Step 3: the target, the fixture schedule, the verified step and its checks."""
        setup, proc, sup, schedule = (
            self._setup,
            self.procedure,
            self._supervisor,
            self._schedule,
        )
        assert sup is not None and schedule is not None
        ctrl, step = setup.controller, self._step
        self._k += 1
        k = self._k
        target, q_next, state, state_next = (
            self._target,
            self._q_next,
            self._state,
            self._state_next,
        )
        phase, pass_index = proc.sample(target)
        step.phase, step.pass_index, step.procedure = phase, pass_index, proc.state
        if proc.state == ProcedureState.HELD:  # retracted, or an emergency hold
            return self._end(
                TickStatus.FAULT,
                self._retract_fault
                or FaultReport(
                    Fault.OPERATOR_ABORT,
                    f"aborted by the operator ({proc.abort_reason or 'hold'}): "
                    + ", then ".join(f"{s} ({why})" for _, s, why in proc.transitions[-2:]),
                ),
            )
        if phase != self._last_phase or pass_index != self._last_pass:
            self._last_phase, self._last_pass = phase, pass_index
            fault = schedule.update(phase, pass_index, state)
            if fault is not None:
                return self._end(TickStatus.FAULT, fault)
        try:
            status = ctrl.update(state, target, q_next)
        except SolverError as e:
            return self._end(TickStatus.FAULT, FaultReport(Fault.SOLVER_FAILURE, str(e)))
        sup.count_step(status)
        setup.robot.update(q_next, state_next)
        active = ctrl.qp.active_fixtures
        fault = sup.check_command(q_next, state_next, active, ctrl.deflection)
        if fault is not None:
            return self._end(TickStatus.FAULT, fault)
        # The command is verified: from here on it is the one to send (also on a fault below,
        # which the loop meets after sending it).
        self._state, self._state_next = state_next, state
        self._q_cmd[:] = q_next
        step.tick, step.t = k, (k + 1) * self.dt
        step.command[:] = q_next
        step.target[:] = target[:3, 3]
        step.tip[:] = state_next.position
        step.generator_on = proc.moving_on and (phase == Phase.INSERT or phase == Phase.CUT)
        ctrl.fixture_margins(step.margins)
        np.fmin(self._min_margins, step.margins, out=self._min_margins)
        step.status = TickStatus(int(status))
        self._result.ticks = k + 1
        fault = self._react(sup.check_target(q_next, state_next, target, active, state.q))
        if fault is not None:
            return self._end(TickStatus.FAULT, fault)
        return step

    def _done(self) -> Step:
        sup = self._supervisor
        assert sup is not None
        if sup.floor_violation > FLOOR_VIOLATION_LIMIT:  # as the loop: never "completed"
            return self._end(
                TickStatus.FAULT,
                FaultReport(
                    Fault.FIXTURE_VIOLATION,
                    f"the commanded blade went {sup.floor_violation * 1e3:.6f} mm below the floor",
                ),
            )
        self._result.completed = True
        return self._end(TickStatus.DONE, None)

    def _end(self, status: TickStatus, report: FaultReport | None) -> Step:
        """End the run: the command stays the last verified one (or the measured start)."""
        step = self._step
        step.status = status
        step.command[:] = self._q_cmd
        step.generator_on = False
        if self._procedure is not None:
            step.procedure = self._procedure.state
        if report is not None:
            step.fault, step.message = report.fault, report.message
            self._result.fault, self._result.fault_message = report.fault, report.message
            tick, phase = (
                self._retract_at
                if report is self._retract_fault and self._retract_at is not None
                else (self._k, step.phase)
            )
            self._result.fault_tick = tick
            self._result.fault_time = (tick + 1) * self.dt
            self._result.fault_phase = phase
        else:
            step.message = "program end"
        return step

    # -- after the run -----------------------------------------------------------------------

    def result(self) -> RunResult:
        """What the run did so far (the counters of :class:`~usoctl.runtime.loop.RunResult`;
        no tick timing: the caller's loop owns the clock)."""
        result, sup = self._result, self._supervisor
        if sup is not None:
            result.deadline_misses = sup.deadline_misses
            result.shortened, result.holds = sup.shortened, sup.holds
            result.first_shortened, result.first_hold = sup.first_shortened, sup.first_hold
            result.floor_violation = sup.floor_violation
            result.measured_floor_violation = sup.measured_floor_violation
            result.joint_headroom = sup.joint_headroom.copy()
        if self._procedure is not None:
            result.transitions = list(self._procedure.transitions)
        result.min_margins = {
            name: float(v)
            for name, v in zip(self.fixture_names, self._min_margins, strict=True)
            if np.isfinite(v)
        }
        return result

    @property
    def report(self) -> dict[str, Any] | None:
        """The envelope rehearsal's report (``None`` before :meth:`preflight`)."""
        return self._report
