"""The public face of a cut: :class:`Cut` (build it, run it on a driver, or step it).

This is what ``usoctl`` exports (:mod:`usoctl`): a plan and a cell become a :class:`Cut`;
:meth:`Cut.run` runs it on a robot driver with the built-in loop (the command line's
``usoctl run``), :attr:`Cut.controller` steps it from the caller's own loop.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ..drivers.base import RobotDriver
from ..drivers.tracker import TrackerSource
from ..engine.loop import RunResult
from ..engine.measurement import DEFAULT_TRACKER_NOISE, MeasuredTracker
from ..engine.operator import RunRequests
from ..engine.step import Step
from ..errors import ConfigError, PreflightRefused
from ..estimation.compensation import DeflectionCompensator
from ..estimation.deflection_monitor import DeflectionMonitor
from ..estimation.servo_lag import ServoLag
from ..estimation.tracker_fusion import FusionSpec, TrackedDeflection
from ..model.cell import CellSpec, load_cell
from ..model.kinematics import RobotModel
from ..motion import CutProgram
from ..plan import Plan, load_plan
from ..safety.supervisor import Fault, SupervisorLimits
from .cut import ROBOTS, CutSetup, build_cut, make_driver
from .envelope import plan_envelope
from .run import run_cut
from .stepper import CutController


@dataclasses.dataclass(frozen=True)
class RunOutcome:
    """What :meth:`Cut.run` did.

    Attributes:
        result: The loop's :class:`~usoctl.engine.loop.RunResult` (counters, timing, fault).
        summary: The run summary (the paper's metrics on the measured tip, timing, faults;
            the ``summary.json`` of the run folder).
        log: The run folder (``None`` when the run was not logged to a folder of the caller).
    """

    result: RunResult
    summary: dict[str, Any]
    log: Path | None

    @property
    def completed(self) -> bool:
        """Whether the whole program ran without fault."""
        return self.result.completed

    @property
    def fault(self) -> Fault | None:
        """The fault that stopped the run (``None`` if none)."""
        return self.result.fault


class Cut:
    """One planned cut in one cell: fixtures, controller, motion program and supervisor.

    Build it with :meth:`from_plan`. Every :meth:`run` and every :attr:`controller` gets a
    freshly built controller and program of its own (the robot model is shared).

    Args:
        plan: The validated plan.
        cell: The cell.
        tick_s: Control period [s].
        backend: The QP backend name (``"compiled"``, the command line's default: the
            compiled tick; ``"daqp"``: the reference tick in Python; ``"mink"`` or
            ``"qpsolvers"``).
        solver: The qpsolvers solver for ``backend="qpsolvers"``.
        limits: Supervisor thresholds (``None``: the cell's ``[supervisor]``).
        compensation: The true blade's deflection estimate every run and controller of the
            cut gets (:data:`COMPENSATIONS`): ``"off"`` (none: the measured blade as the robot
            reports it), ``"monitor"`` (the measured blade shifted by the deflection the joint
            torques show; the command not shifted), ``"torque"`` (the command shifted by it),
            ``"tracker"`` (torques and the optical tracker fused: a tracker passed to
            :meth:`run`, or the tracked samples of each
            :class:`~usoctl.engine.measurement.Measurement` of a stepped run).
        stiffness: (n,) joint stiffness [N m/rad] (``usoctl identify`` measures it): required
            unless ``compensation`` is ``"off"``.
    """

    def __init__(
        self,
        plan: Plan,
        cell: CellSpec,
        tick_s: float = 1e-3,
        backend: str = "compiled",
        solver: str | None = None,
        limits: SupervisorLimits | None = None,
        compensation: str = "off",
        stiffness: npt.ArrayLike | None = None,
    ):
        self._plan = plan
        self._cell = cell
        self._tick_s = float(tick_s)
        self._backend = backend
        self._solver = solver
        self._limits = limits
        self.compensation = compensation
        self._stiffness = _stiffness(compensation, stiffness, cell.home.size)
        self._robot = RobotModel.load(cell, plan.tool)
        self._controller: CutController | None = None
        self._report: dict[str, Any] | None = None
        first = self._setup()  # validates the plan against the cell (fixtures, program)
        self.fixture_names: tuple[str, ...] = tuple(first.controller.fixture_names)
        #: Program duration [s] (without pauses or retracts).
        self.duration_s: float = first.program.duration

    @property
    def plan(self) -> Plan:
        """The validated plan."""
        return self._plan

    @property
    def cell(self) -> CellSpec:
        """The cell."""
        return self._cell

    @property
    def tick_s(self) -> float:
        """Control period [s]."""
        return self._tick_s

    @property
    def limits(self) -> SupervisorLimits | None:
        """Supervisor thresholds (``None``: the cell's)."""
        return self._limits

    @classmethod
    def from_plan(
        cls,
        plan: Plan | str | Path | None = None,
        cell: CellSpec | str | Path | None = None,
        *,
        tick_s: float = 1e-3,
        backend: str = "compiled",
        solver: str | None = None,
        limits: SupervisorLimits | None = None,
        compensation: str = "off",
        stiffness: npt.ArrayLike | None = None,
    ) -> Cut:
        """Build a cut from a plan (or a constraint-set file) and a cell (or a cell file).

        Args:
            plan: A :class:`~usoctl.plan.Plan`, a constraint-set TOML path, or ``None`` (the
                shipped default: the paper's task).
            cell: A :class:`~usoctl.model.cell.CellSpec`, a cell TOML path, or ``None`` (the
                shipped ``robots/cell.toml``).
            tick_s: Control period [s] (the robot's cycle).
            backend: The QP backend name (``"compiled"``: the command line's tick).
            solver: The qpsolvers solver for ``backend="qpsolvers"``.
            limits: Supervisor thresholds (``None``: the cell's).
            compensation: ``"off"``, ``"monitor"``, ``"torque"`` or ``"tracker"`` (the
                class's description).
            stiffness: (n,) joint stiffness [N m/rad], for any compensation but ``"off"``.

        Raises:
            UsoctlError: a bad file, value or plan (a subclass naming what and where).
        """
        if not isinstance(cell, CellSpec):
            cell = load_cell(cell)
        if not isinstance(plan, Plan):
            plan = load_plan(plan)
        return cls(
            plan,
            cell,
            tick_s=tick_s,
            backend=backend,
            solver=solver,
            limits=limits,
            compensation=compensation,
            stiffness=stiffness,
        )

    def _setup(self) -> CutSetup:
        return build_cut(
            self._plan,
            self._cell,
            self._tick_s,
            self._backend,
            robot=self._robot,
            solver=self._solver,
        )

    def _envelope(self, setup: CutSetup) -> dict[str, Any]:
        """The envelope report for ``setup`` (a fresh setup of this cut), rehearsed once.

        The rehearsal is a function of the plan, cell, tick, backend and limits alone, all
        fixed for a :class:`Cut`: every controller of the cut gets the first one's report, and
        the program it chose (the blade turned or not).
        """
        if self._report is None:
            self._report = plan_envelope(setup, self._limits)
        elif self._report["blade_turned"] != setup.program.blade_turned:
            robot = setup.robot
            setup.program = CutProgram(
                setup.plan,
                robot.tip_pose(setup.cell.home),
                robot.tool,
                blade_turned=bool(self._report["blade_turned"]),
            )
        return copy.deepcopy(self._report)

    @property
    def home(self) -> np.ndarray:
        """(n,) the configuration every run starts from (the cell's home) [rad]."""
        home: np.ndarray = self.cell.home.copy()
        return home

    @property
    def joints(self) -> int:
        """Number of robot joints."""
        return int(self._robot.nq)

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        """(3,) the blade tip at joints ``q`` (n,), robot base frame [m]."""
        tip: np.ndarray = self._robot.tip_pose(np.asarray(q, dtype=float))[:3, 3].copy()
        return tip

    def check(self) -> dict[str, Any]:
        """Rehearse the whole program on the kinematic model (``usoctl check``).

        Returns:
            The envelope report: ``passed``, ``refusal`` (one message naming the phase, time
            and reason), ``min_fixture_margin``, ``joint_headroom_deg``, ``blade_turned``...
            Rehearsed once per cut (the same inputs give the same rehearsal): the first
            :meth:`check` or controller preflight computes it, the later ones reuse it.
        """
        return self._envelope(self._setup())

    @property
    def controller(self) -> CutController:
        """The cut's controller for the caller's own loop (built on first use).

        ``step = cut.controller.update(measurement)`` (or ``update(measured_q, t)``) returns the
        command, a status and the
        fixture margins (:class:`~usoctl.engine.step.Step`); call
        ``cut.controller.preflight()`` first to rehearse the program before connecting.
        :meth:`new_controller` starts another run.
        """
        if self._controller is None:
            self._controller = self.new_controller()
        return self._controller

    def new_controller(self, realtime: bool = True, compensator: Any = None) -> CutController:
        """A fresh controller for another stepped run (it becomes :attr:`controller`).

        Args:
            realtime: Whether late ticks are faults (else only counted).
            compensator: The run's deflection estimate (``None``: the cut's
                ``compensation``; with ``"tracker"`` it reads the tracked samples of each
                :class:`~usoctl.engine.measurement.Measurement`).
        """
        if compensator is None:
            compensator = self._compensator(None)
        self._controller = CutController(
            self._setup(),
            self._limits,
            realtime=realtime,
            envelope=self._envelope,
            compensator=compensator,
        )
        return self._controller

    def _compensator(self, tracker: TrackerSource | None) -> Any:
        """The estimate of the cut's ``compensation`` (``None`` for ``"off"``)."""
        kind, k = self.compensation, self._stiffness
        if kind == "off" or k is None:
            return None
        if kind == "monitor":
            return self.deflection_monitor(k)
        if kind == "torque":
            return self.torque_compensation(k)
        return self.tracked_deflection(tracker, k)

    def driver(
        self,
        kind: str = "kinematic",
        port: int = 30200,
        host: str = "0.0.0.0",
        fri_version: str = "2.5",
    ) -> RobotDriver:
        """A shipped robot driver for this cut: ``"kinematic"`` (measured = commanded),
        ``"mujoco"`` (servo dynamics) or ``"fri"`` (a KUKA controller, real or ``usoctl
        sim-robot``, on UDP ``host:port`` speaking FRI ``fri_version``).

        Raises:
            ConfigError: an unknown kind.
        """
        if kind not in ROBOTS:
            raise ConfigError(f"unknown robot {kind!r}; allowed: {', '.join(ROBOTS)}")
        return make_driver(kind, self._setup(), port=port, host=host, fri_version=fri_version)

    def run(
        self,
        driver: RobotDriver | str = "kinematic",
        log: str | Path | None = None,
        on_tick: Callable[[Step], None] | None = None,
        realtime: bool = False,
        operator: bool = False,
        compensator: Any = None,
        tracker: TrackerSource | None = None,
        requests: RunRequests | None = None,
    ) -> RunOutcome:
        """Run the cut on a robot with the built-in loop (what ``usoctl run`` does).

        In order: the envelope rehearsal, real-time scheduling (the cell's ``[timing]``), the
        timing preflight of a networked robot, the loop, the summary. A refusal before motion
        is an outcome, not an exception (fault ``plan_refused`` or ``timing_preflight``,
        nothing commanded).

        Args:
            driver: A :class:`~usoctl.drivers.base.RobotDriver`, or the name of a shipped one
                (:meth:`driver`).
            log: The run folder to write (``ticks.bin``, ``ticks.json``, ``summary.json``);
                ``None``: a temporary one, removed after the summary is computed.
            on_tick: Called with every sent tick's :class:`~usoctl.engine.step.Step` (one
                object filled in place; copy what you keep), off the robot's reply path:
                keep it short. An exception in it ends the run (hold, fault
                ``driver_error``).
            realtime: Pace the ticks to the wall clock (late ticks are then faults).
            operator: Let the operator's signals and keys pause, resume and abort.
            compensator: The true blade's deflection estimate (:meth:`tracked_deflection`: the
                tracker in the loop); its fixtures then guard the estimated true blade, the
                commanded one its own limit below the floor. :meth:`deflection_monitor`: the
                supervisor guards the true blade the joint torques show, the command is not
                shifted. :meth:`torque_compensation`: the command shifted by the torques'
                estimate. ``None``: the cut's ``compensation`` (none for ``"off"``: the
                measured blade as the robot reports it).
            tracker: The optical tracker of a ``"tracker"`` compensation (required for it).
            requests: Pause, resume and abort from your own code, any thread, while the run
                goes (:class:`~usoctl.engine.operator.RunRequests`; the operator's state
                machine, without signals).

        Raises:
            ConfigError: a ``"tracker"`` compensation without a ``tracker``.
        """
        if compensator is None and self.compensation != "off":
            if self.compensation == "tracker" and tracker is None:
                raise ConfigError(
                    "Cut.run: compensation 'tracker' needs the tracker (tracker=...: a "
                    "TrackerSource); allowed without one: 'off', 'monitor', 'torque'"
                )
            compensator = self._compensator(tracker)
        robot = self.driver(driver) if isinstance(driver, str) else driver
        options = (on_tick, realtime, operator)
        if log is not None:
            return self._run(robot, Path(log), options, True, compensator, requests)
        with tempfile.TemporaryDirectory(prefix="usoctl-run-") as folder:
            return self._run(robot, Path(folder), options, False, compensator, requests)

    def tracked_deflection(
        self,
        tracker: TrackerSource | None,
        stiffness: np.ndarray,
        spec: FusionSpec | None = None,
        tracker_noise: float = DEFAULT_TRACKER_NOISE,
        servo_lag: ServoLag | None = None,
    ) -> TrackedDeflection:
        """The tracker in the loop for this cut (:mod:`usoctl.estimation.tracker_fusion`), for
        :meth:`run`'s or :meth:`new_controller`'s ``compensator``.

        Args:
            tracker: Your tracker (``poll(out)`` -> the sample's age [s] or NaN; ``noise``);
                ``None``: the tracked samples of each
                :class:`~usoctl.engine.measurement.Measurement` of a stepped run.
            stiffness: (n,) the joint stiffness [Nm/rad] (``usoctl identify`` measures it).
            spec: Filter settings (``None``: the defaults).
            tracker_noise: Per-axis noise of the measurements' samples, RMS [m] (without
                ``tracker``).
            servo_lag: The joints' servo lag term (:class:`~usoctl.estimation.servo_lag.ServoLag`
                of your robot's servo gains; ``None``: none).

        The floor's normal, the cut's direction (a straight cut), the tick and the commanded
        blade's limit below the floor (``max_compensation_mm`` of the cell, or of
        :attr:`limits`) come from this cut.
        """
        limits = self._limits or SupervisorLimits.from_cell(self._cell)
        return TrackedDeflection.for_plan(
            self._robot,
            self._plan,
            stiffness,
            tracker if tracker is not None else MeasuredTracker(tracker_noise),
            self._tick_s,
            limits.max_compensation,
            spec,
            servo_lag=servo_lag,
        )

    def torque_compensation(
        self,
        stiffness: np.ndarray,
        filter_time: float = 0.0,
        servo_lag: ServoLag | None = None,
        release_filter: float | None = None,
        command_lag: float = 0.0,
    ) -> DeflectionCompensator:
        """The command shifted by the deflection the joint torques show
        (:mod:`usoctl.estimation.compensation`), for :meth:`run`'s or :meth:`new_controller`'s
        ``compensator``; the commanded blade is held to the cell's ``max_compensation_mm``
        below the floor.

        Args:
            stiffness: (n,) the joint stiffness [Nm/rad] (``usoctl identify`` measures it).
            filter_time: Low-pass of the estimate [s].
            servo_lag: The joints' servo lag term (:class:`~usoctl.estimation.servo_lag.ServoLag`
                of your robot's servo gains; ``None``: none).
            release_filter: The normal component's faster low-pass [s] (``None``: none).
            command_lag: How long your robot takes to move the blade after a command [s] (its
                servo's lag plus the command delay): the shift drops while the planned motion
                slows (:func:`~usoctl.estimation.compensation.slowdown_scale`; 0: not).
        """
        limits = self._limits or SupervisorLimits.from_cell(self._cell)
        return DeflectionCompensator.for_plan(
            self._robot,
            self._plan,
            stiffness,
            self._tick_s,
            limits.max_compensation,
            filter_time,
            servo_lag=servo_lag,
            release_filter=release_filter,
            command_lag=command_lag,
        )

    def deflection_monitor(
        self, stiffness: np.ndarray, filter_time: float = 0.0
    ) -> DeflectionMonitor:
        """The true blade guarded without compensation
        (:mod:`usoctl.estimation.deflection_monitor`), for :meth:`run`'s ``compensator``: the
        measured blade shifted by the deflection the joint torques show, the command not
        shifted.

        Args:
            stiffness: (n,) the joint stiffness [Nm/rad] (``usoctl identify`` measures it).
            filter_time: Low-pass [s] of an estimate from external torques (a robot that does
                not report the springs' own torque, as over FRI).
        """
        return DeflectionMonitor(self._robot, stiffness, dt=self._tick_s, filter_time=filter_time)

    def _run(
        self,
        robot: RobotDriver,
        folder: Path,
        options: tuple[Callable[[Step], None] | None, bool, bool],
        keep: bool,
        compensator: Any = None,
        requests: RunRequests | None = None,
    ) -> RunOutcome:
        on_tick, realtime, operator = options
        summary: dict[str, Any]
        try:
            result, summary = run_cut(
                self._setup(),
                robot,
                folder,
                realtime=realtime,
                limits=self._limits,
                operator=operator,
                on_tick=on_tick,
                compensator=compensator,
                requests=requests,
            )
        except PreflightRefused as e:
            summary = json.loads((folder / "summary.json").read_text())
            fault = Fault(summary["fault"])
            result = RunResult(fault=fault, fault_message=str(e))
        return RunOutcome(result, summary, folder if keep else None)


#: What :class:`Cut`'s ``compensation`` allows.
COMPENSATIONS = ("off", "monitor", "torque", "tracker")


def _stiffness(compensation: str, stiffness: npt.ArrayLike | None, nq: int) -> np.ndarray | None:
    """The joint stiffness a compensation needs, checked (``None`` for ``"off"``).

    Raises:
        ConfigError: an unknown compensation, or stiffness missing or not ``nq`` values > 0.
    """
    if compensation not in COMPENSATIONS:
        raise ConfigError(
            f"compensation {compensation!r} not allowed; allowed: {', '.join(COMPENSATIONS)}"
        )
    if stiffness is None:
        if compensation != "off":
            raise ConfigError(
                f"compensation {compensation!r} needs the joint stiffness (stiffness=...: "
                f"{nq} values [N m/rad], e.g. from usoctl identify)"
            )
        return None
    k = np.asarray(stiffness, dtype=float)
    if k.shape != (nq,) or not np.all(np.isfinite(k)) or not np.all(k > 0):
        raise ConfigError(f"stiffness {k.tolist()!r}: allowed {nq} finite values > 0 [N m/rad]")
    return k
