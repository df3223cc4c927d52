"""The cut controller for a caller's own loop: one :meth:`CutController.update` per tick.

The caller owns the robot interface and the clock; every tick it passes the measurement (a
:class:`~usoctl.engine.measurement.Measurement`: the joints and the time, and what else the
robot and the tracker report: external joint torques, the link's quality, tracked tip samples;
``update(q, t)`` is the short form of joints and time alone) and sends the returned
:attr:`~usoctl.engine.step.Step.command`. The tick is the built-in loop's
(:class:`~usoctl.engine.tick.TickEngine`: the same code, the same checks, in its order):

1. before the first command: the envelope rehearsal of the whole program
   (:func:`~usoctl.runtime.envelope.plan_envelope`; :meth:`CutController.preflight` runs it
   ahead of time, else the first :meth:`~CutController.update` does), then the start checks
   (:meth:`~usoctl.safety.supervisor.Supervisor.check_start`); a refusal is
   :attr:`~usoctl.engine.step.TickStatus.REFUSED`, nothing commanded;
2. from the second tick on, the measurement of the previous command
   (:meth:`~usoctl.engine.tick.TickEngine.supervise`): finite and tracking, the link (a
   lost link or a POOR quality holds, FAIR retracts), the blade force from the external
   torques (above the cell's limit: a retract) or torques that stopped coming, the deflection
   estimate of the compensation (``Cut.from_plan(..., compensation=...)``) and its faults,
   the measured (estimated true) blade inside every armed fixture, stalls, and the tick's time
   (below);
3. the target (the procedure: pause, resume, abort), the fixture schedule, the controller's
   verified step, the command checks (``check_command``, then ``check_target``).

A fault is a status, never an exception: :attr:`~usoctl.engine.step.TickStatus.FAULT` with the
:class:`~usoctl.safety.supervisor.Fault` and its words, and the command to hold (the last
verified one). A fault whose reaction is a retract (:data:`~usoctl.safety.supervisor.REACTIONS`:
a stall, a target not followed, an abort) first retracts along the normal with every fixture armed,
tick by tick, then ends in FAULT. Once ended, every further call returns the same step.

Time: ``t`` is the measurement's time on the caller's clock [s] (e.g. ``k * dt``, or the
robot's timestamp); ticks are ``dt`` apart. A tick more than half a period late counts as a
deadline miss, and with ``realtime`` more than the cell's ``late_ticks`` misses in a row are a
fault (:attr:`~usoctl.safety.supervisor.Fault.LATE_TICKS`); the procedure advances one tick per
call whatever the gap (a late tick moves the robot slower, never faster). A tick less than half
a period after the previous one (a time that does not advance; it would move the robot faster
than its velocity limits) is a fault (:attr:`~usoctl.safety.supervisor.Fault.BAD_MEASUREMENT`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from ..engine.loop import RunResult
from ..engine.measurement import Measurement, MeasurementInputs
from ..engine.procedure import Procedure
from ..engine.step import Step, TickStatus
from ..engine.tick import TickEngine
from ..safety.supervisor import Fault, FaultReport, SupervisorLimits
from .cut import CutSetup
from .envelope import plan_envelope


class CutController:
    """Steps a built cut tick by tick from the caller's loop, with every check of the run.

    Args:
        setup: The cut (:func:`usoctl.runtime.cut.build_cut`); its controller, fixtures and
            program are this controller's own from now on (build one setup per run).
        limits: Supervisor thresholds (``None``: the cell's ``[supervisor]``).
        realtime: Whether late ticks are faults (else only counted).
        envelope: The envelope rehearsal of ``setup`` (``None``:
            :func:`~usoctl.runtime.envelope.plan_envelope` with ``limits``).
        compensator: The deflection estimate of the run (``None``: none): what
            :meth:`usoctl.Cut.from_plan`'s ``compensation`` builds, or one of
            :meth:`usoctl.Cut.tracked_deflection`, :meth:`usoctl.Cut.torque_compensation`,
            :meth:`usoctl.Cut.deflection_monitor`. A tracker compensation built without a
            tracker reads the tracked samples of each :class:`Measurement`.

    Attributes:
        dt: Control period [s].
        fixture_names: Names of the fixtures, in the order of :attr:`Step.margins`.
        home: (n,) the configuration the program starts from (the cell's home) [rad].
        compensation: What the compensator is (``"off"``, ``"monitor"``, ``"torque"``,
            ``"tracker"``).
    """

    def __init__(
        self,
        setup: CutSetup,
        limits: SupervisorLimits | None = None,
        realtime: bool = True,
        envelope: Callable[[CutSetup], dict[str, Any]] | None = None,
        compensator: Any = None,
    ):
        self._setup = setup
        self._envelope = envelope
        self._limits = limits if limits is not None else SupervisorLimits.from_cell(setup.cell)
        self._realtime = realtime
        self._compensator = compensator
        self.compensation: str = compensation_kind(compensator)
        ctrl = setup.controller
        self.dt = ctrl.dt
        self.fixture_names: tuple[str, ...] = tuple(ctrl.fixture_names)
        self.home = setup.cell.home.copy()
        self._report: dict[str, Any] | None = None
        self._engine: TickEngine | None = None
        nq = setup.robot.nq
        self._inputs = MeasurementInputs(nq, getattr(compensator, "tracker", None))
        self._step = Step.empty(nq, self.fixture_names)
        self._tick_index = 0
        self._t0 = 0.0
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
        if self._engine is None:
            raise RuntimeError("the procedure starts with the first update()")
        return self._engine.procedure

    @property
    def step(self) -> Step:
        """The last step returned (updated in place every tick)."""
        return self._step

    # -- every tick --------------------------------------------------------------------------

    def update(self, measurement: Measurement | npt.ArrayLike, t: float | None = None) -> Step:
        """One tick: check the measurement, compute and check the next command.

        Args:
            measurement: The robot's :class:`Measurement`, or (short form) its (n,) measured
                joint positions [rad] with ``t`` (first call: the robot's start, which must be
                the cell's home, :attr:`home`).
            t: With joint positions: the measurement's time on the caller's clock [s].

        Returns:
            The tick's :class:`~usoctl.engine.step.Step` (the same object every tick, filled
            in place): send ``step.command``; ``step.ended``: the run is over.
        """
        step = self._step
        if step.status.ended:
            return step
        inputs = self._inputs
        refusal = inputs.load(measurement, t)
        engine = self._engine
        if engine is None:
            return self._start(refusal)
        fault = refusal or self._check_measurement(engine)
        if fault is not None:
            return self._end(TickStatus.FAULT, fault)
        if engine.done:
            return self._end_program(engine)
        return self._command(engine)

    def _start(self, refusal: FaultReport | None) -> Step:
        setup, inputs = self._setup, self._inputs
        report = self.preflight()
        q_meas = inputs.q
        if not report["passed"]:
            self._step.command[:] = q_meas if q_meas.shape == self._step.command.shape else np.nan
            return self._end(
                TickStatus.REFUSED,
                FaultReport(Fault.PLAN_REFUSED, f"plan refused before motion: {report['refusal']}"),
            )
        ctrl = setup.controller
        engine = self._engine = TickEngine(
            setup.robot, ctrl, setup.program, self._limits, self._realtime
        )
        if refusal is None and not math.isfinite(inputs.t):
            refusal = FaultReport(
                Fault.BAD_MEASUREMENT, f"tick time t = {inputs.t!r} s is not finite"
            )
        refusal = refusal or engine.start(q_meas, inputs.link, self._compensator)
        if refusal is not None:
            ok = q_meas.shape == engine.q_cmd.shape and np.all(np.isfinite(q_meas))
            self._step.command[:] = q_meas if ok else np.nan
            return self._end(TickStatus.REFUSED, refusal)
        self._t0 = inputs.t
        self._tick_index = 0
        return self._command(engine)

    def _check_measurement(self, engine: TickEngine) -> FaultReport | None:
        """The measurement of the last command, and the tick's time (step 2)."""
        inputs = self._inputs
        if inputs.q.shape != engine.q_cmd.shape:
            return FaultReport(
                Fault.BAD_MEASUREMENT,
                f"measured joints of shape {inputs.q.shape}; expected ({engine.q_cmd.size},)",
            )
        fault = engine.supervise(inputs.q, inputs.link, inputs, None)
        if fault is not None:
            return fault
        t = inputs.t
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
        return engine.supervisor.check_latency(int(2 * engine.dt * 1e9) if late else 0)

    def _command(self, engine: TickEngine) -> Step:
        """Step 3: the target, the fixture schedule, the verified step and its checks."""
        fault = engine.command()
        if fault is not None:
            return self._end(TickStatus.FAULT, fault)
        # The command is verified: from here on it is the one to send (also on a fault below,
        # which the loop meets after sending it).
        fault = engine.commit()
        self._step_from(engine.step)
        self._result.ticks = engine.tick + 1
        if fault is not None:
            return self._end(TickStatus.FAULT, fault)
        return self._step

    def _step_from(self, source: Step) -> None:
        """This controller's step from the engine's (the caller may hold it across ticks)."""
        step = self._step
        step.tick, step.t, step.status = source.tick, source.t, source.status
        step.phase, step.pass_index = source.phase, source.pass_index
        step.procedure, step.generator_on = source.procedure, source.generator_on
        step.command[:] = source.command
        step.margins[:] = source.margins
        step.target[:] = source.target
        step.tip[:] = source.tip
        step.deflection[:] = source.deflection

    def _end_program(self, engine: TickEngine) -> Step:
        fault = engine.completion_fault()  # as the loop: never "completed" past the floor
        if fault is not None:
            return self._end(TickStatus.FAULT, fault)
        self._result.completed = True
        return self._end(TickStatus.DONE, None)

    def _end(self, status: TickStatus, report: FaultReport | None) -> Step:
        """End the run: the command stays the last verified one (or the measured start)."""
        step, engine = self._step, self._engine
        step.status = status
        step.generator_on = False
        if engine is not None:
            step.procedure = engine.procedure.state
            if engine.tick >= 0 or status is not TickStatus.REFUSED:
                step.command[:] = engine.q_cmd
            step.phase, step.pass_index = engine.phase, engine.pass_index
        if report is not None:
            step.fault, step.message = report.fault, report.message
            self._result.fault, self._result.fault_message = report.fault, report.message
            tick, phase = engine.fault_place(report) if engine is not None else (-1, step.phase)
            self._result.fault_tick = tick
            self._result.fault_time = (tick + 1) * self.dt
            self._result.fault_phase = phase
        else:
            step.message = "program end"
        return step

    # -- after the run -----------------------------------------------------------------------

    def result(self) -> RunResult:
        """What the run did so far (the counters of :class:`~usoctl.engine.loop.RunResult`;
        no tick timing: the caller's loop owns the clock)."""
        result = self._result
        if self._engine is not None:
            self._engine.fill_result(result)
        return result

    def compensation_report(self) -> dict[str, Any] | None:
        """What the deflection estimate did (its ``report()``; ``None`` without one)."""
        comp = self._compensator
        return comp.report() if comp is not None else None

    @property
    def report(self) -> dict[str, Any] | None:
        """The envelope rehearsal's report (``None`` before :meth:`preflight`)."""
        return self._report


def compensation_kind(compensator: Any) -> str:
    """``"off"`` (none), or the compensator's report ``kind`` (``"monitor"``, ``"torque"``,
    ``"tracker"``)."""
    if compensator is None:
        return "off"
    return str(compensator.report().get("kind", type(compensator).__name__))
