"""The supervisor: every check between the controller and the robot, each returning a fault.

A check returns a :class:`FaultReport` (what happened, in words that name the joint, the value
and the limit) or ``None``; the loop (:mod:`.loop`) ends the run at the first report, in the
defined safe state: the robot keeps the last verified command, nothing more is sent. The checks
of one tick, in the loop's order:

1. :meth:`Supervisor.check_start` (once, before the first command): the measured start lies
   within one velocity step of the margined joint limits and the tip at the program's start.
2. :meth:`Supervisor.count_step`: the controller's status (holds and shortened steps).
3. :meth:`Supervisor.check_command`: the last check before a command leaves: finite and inside
   the joint limits minus margin.
4. :meth:`Supervisor.check_measurement`: the measurement is finite and tracks the command.
5. :meth:`Supervisor.check_blade`: the measured (or estimated true) blade is above the floor,
   with the deepest excursion of either blade recorded as :attr:`Supervisor.floor_violation`.
6. :meth:`Supervisor.check_stall`: the fixtures have not held the blade for too long.
7. :meth:`Supervisor.check_latency`: the tick answered within its period (realtime only).

Messages are formatted only when a check fails; the passing path computes numbers only.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from ..control.controller import StepStatus
from ..control.virtual_fixtures import DepthFloor
from ..model.blade import BladeState
from ..model.joint_limits import JointLimits
from ..model.kinematics import RobotModel

#: Largest distance of the robot's tip from the program's planned start [m].
START_POSE_TOLERANCE = 1e-3
#: Round-off allowed on the joint limits of a command [rad].
JOINT_LIMIT_ROUNDOFF = 1e-12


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
    #: Refused before the first command: the PC cannot answer the robot in time.
    TIMING_PREFLIGHT = "timing_preflight"


@dataclass(frozen=True)
class FaultReport:
    """A fault and its human-readable detail."""

    fault: Fault
    message: str


@dataclass(frozen=True)
class SupervisorLimits:
    """Thresholds of the supervisor.

    Attributes:
        tracking_error: Max |measured - commanded| per joint [rad].
        measured_fixture_violation: Max violation of a fixture by the *measured* blade [m].
        stall_ticks: Consecutive controller holds before the run is stopped.
        late_ticks: Consecutive deadline misses before the run is stopped (realtime only).
    """

    tracking_error: float = float(np.deg2rad(1.0))
    measured_fixture_violation: float = 1e-4
    stall_ticks: int = 200
    late_ticks: int = 10


class Supervisor:
    """The checks of one run, and the counters they keep.

    Args:
        robot: Kinematics (for the measured blade and the start pose).
        joint_limits: The controller's joint limits (margined positions, scaled velocities).
        floor: The depth floor fixture (``None``: no floor to guard).
        dt: Control period [s].
        limits: Thresholds.
        realtime: Whether late ticks are faults (else only counted).

    Attributes:
        holds, shortened: Steps the controller held / shortened.
        deadline_misses: Ticks whose reply latency exceeded ``dt``.
        floor_violation: Deepest excursion of a blade corner below the floor, commanded or
            measured [m] (0 when never).
        measured_blade: Blade state at the measured joints (position only; shifted by the
            deflection estimate) after :meth:`check_blade`; the commanded one without a floor.
        floor_margin_measured: Floor margin of :attr:`measured_blade` [m] (inf without floor).
    """

    def __init__(
        self,
        robot: RobotModel,
        joint_limits: JointLimits,
        floor: DepthFloor | None,
        dt: float,
        limits: SupervisorLimits | None = None,
        realtime: bool = False,
    ):
        self.robot = robot
        self.joint_limits = joint_limits
        self.floor = floor
        self.dt = float(dt)
        self.limits = limits or SupervisorLimits()
        self.realtime = realtime
        self.holds = 0
        self.shortened = 0
        self.deadline_misses = 0
        self.floor_violation = 0.0
        self.measured_blade = robot.new_state()
        self.floor_margin_measured = np.inf
        self._stall = 0
        self._late = 0
        self._period_ns = self.dt * 1e9

    # -- before the first command ------------------------------------------------------------

    def check_start(self, q_meas: np.ndarray, planned_tip: np.ndarray) -> FaultReport | None:
        """The robot may start here: near the limits at most one velocity step out, at the
        program's start pose.

        Args:
            q_meas: (n,) measured start configuration [rad].
            planned_tip: (3,) tip position the program starts from [m].
        """
        lim = self.joint_limits
        # Farther outside the margined limits than one velocity step cannot be recovered by
        # the controller: refuse before anything is commanded.
        out_by = -lim.position_margins(q_meas) - lim.v_max * self.dt
        if np.any(out_by > 0.0):
            j = int(np.argmax(out_by))
            return FaultReport(
                Fault.JOINT_LIMIT,
                f"start position of joint A{j + 1} = {np.rad2deg(q_meas[j]):.3f} deg is outside "
                f"[{np.rad2deg(lim.lower[j]):.3f}, {np.rad2deg(lim.upper[j]):.3f}]"
                f" deg (limits minus margin) by more than one velocity step",
            )
        # The program was planned from a start pose: a robot elsewhere would be pulled there.
        off = float(np.linalg.norm(self.robot.tip_pose(q_meas)[:3, 3] - planned_tip))
        if off > START_POSE_TOLERANCE:
            return FaultReport(
                Fault.JOINT_LIMIT,
                f"the robot's tip is {off * 1e3:.2f} mm from the planned start pose (allowed "
                f"{START_POSE_TOLERANCE * 1e3:g} mm): move it to the cell's home configuration",
            )
        return None

    # -- every tick --------------------------------------------------------------------------

    def count_step(self, status: StepStatus) -> None:
        """Count the controller's outcome (a hold extends the stall, anything else ends it)."""
        if status == StepStatus.HOLD:
            self.holds += 1
            self._stall += 1
        else:
            if status == StepStatus.SHORTENED:
                self.shortened += 1
            self._stall = 0

    def check_command(self, q_next: np.ndarray) -> FaultReport | None:
        """The last check before a command leaves: finite and inside the margined limits."""
        if not np.all(np.isfinite(q_next)):
            return FaultReport(Fault.SOLVER_FAILURE, f"non-finite command {q_next}")
        margins = self.joint_limits.position_margins(q_next)
        if np.any(margins < -JOINT_LIMIT_ROUNDOFF):
            j = int(np.argmin(margins))
            return FaultReport(
                Fault.JOINT_LIMIT,
                f"command of joint A{j + 1} = {np.rad2deg(q_next[j]):.3f} deg is "
                f"{np.rad2deg(-margins[j]):.4f} deg past its limit minus margin",
            )
        return None

    def check_measurement(self, q_meas: np.ndarray, q_cmd: np.ndarray) -> FaultReport | None:
        """The measurement is finite and within the tracking limit of the command."""
        if not np.all(np.isfinite(q_meas)):
            return FaultReport(Fault.BAD_MEASUREMENT, f"measured joints {q_meas}")
        err = np.abs(q_meas - q_cmd)
        if np.any(err > self.limits.tracking_error):
            j = int(np.argmax(err))
            return FaultReport(
                Fault.TRACKING_ERROR,
                f"joint A{j + 1} measured {np.rad2deg(err[j]):.3f} deg from its "
                f"command (limit {np.rad2deg(self.limits.tracking_error):.3f} deg)",
            )
        return None

    def check_blade(
        self,
        state_cmd: BladeState,
        q_meas: np.ndarray,
        deflection: np.ndarray,
        armed: bool,
    ) -> FaultReport | None:
        """The measured blade (shifted by the deflection estimate) stays above the floor.

        Records the deepest excursion of the commanded or measured blade in
        :attr:`floor_violation` (armed or not); a fault only while the fixtures are armed.

        Args:
            state_cmd: Blade state at the command just sent.
            q_meas: (n,) measured joints [rad].
            deflection: (3,) estimated true-minus-commanded tip offset [m].
            armed: Whether the fixtures are armed.
        """
        meas = self.measured_blade
        if self.floor is None:
            meas.position[:] = state_cmd.position
            return None
        floor_cmd = self.floor.margins(state_cmd).min()
        if np.array_equal(q_meas, state_cmd.q) and not deflection.any():
            meas.position[:] = state_cmd.position  # ideal plant: no second FK
            floor_meas = floor_cmd
        else:
            self.robot.update_pose(q_meas, meas)
            meas.position += deflection  # guard the estimated true blade
            floor_meas = self.floor.margins(meas).min()
        self.floor_margin_measured = floor_meas
        worst = -min(floor_cmd, floor_meas)
        if worst > self.floor_violation:
            self.floor_violation = worst
        if armed and -floor_meas > self.limits.measured_fixture_violation:
            return FaultReport(
                Fault.FIXTURE_VIOLATION,
                f"measured blade corner {(-floor_meas) * 1e3:.4f} mm below the floor",
            )
        return None

    def check_stall(self) -> FaultReport | None:
        """The fixtures held the blade for more than ``stall_ticks`` consecutive ticks."""
        if self._stall > self.limits.stall_ticks:
            return FaultReport(
                Fault.STALLED,
                f"the fixtures held the blade for {self._stall} ticks: target unreachable",
            )
        return None

    def check_latency(self, latency_ns: int) -> FaultReport | None:
        """Count a reply later than the period; in realtime mode, too many in a row is a fault."""
        late = latency_ns > self._period_ns
        if late:
            self.deadline_misses += 1
        if self.realtime:
            self._late = self._late + 1 if late else 0
            if self._late > self.limits.late_ticks:
                return FaultReport(Fault.LATE_TICKS, f"{self._late} consecutive late ticks")
        return None
