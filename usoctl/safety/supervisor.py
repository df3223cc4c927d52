"""The supervisor: every check between the controller and the robot, each returning a fault.

A check returns a :class:`FaultReport` (what happened, in words that name the joint, the value
and the limit) or ``None``; the loop (:mod:`usoctl.engine.loop`) ends the run at the first report,
in the defined safe state: the robot keeps the last verified command, nothing more is sent. The
checks of one tick, in the loop's order:

1. :meth:`Supervisor.check_start` (once, before the first command): the measured start lies
   within one velocity step of the margined joint limits, the tip at the program's start, and
   the blade outside the bone (the keep-out holds).
2. :meth:`Supervisor.count_step`: the controller's status (holds and shortened steps).
3. :meth:`Supervisor.check_command`: the last check before a command leaves: finite, inside
   the joint limits minus margin, the commanded blade inside every armed fixture (an
   independent check of the controller's verification, on the blade state the next tick
   starts from); after it left, :meth:`Supervisor.check_target`: the tip follows its target.
4. :meth:`Supervisor.check_measurement`: the measurement is finite and tracks the command.
5. :meth:`Supervisor.check_blade`: the measured (or estimated true) blade is inside every armed
   fixture within the cell's thresholds (``[supervisor]``); above the clearance plane, where it
   cannot touch the bone, inside the keep-out. A measured blade past a fixture by less than its
   threshold is no fault but a *tolerance breach* (the plan's tolerance left, the cell's hard
   allowance kept): the worst of each fixture and its tick are kept
   (:attr:`Supervisor.breach_excess`), the run goes on and never reports a plain "completed"
   (:func:`tolerance_breaches`). Stopping there would leave the blade in the bone mid-pass,
   where the command is still held inside every fixture; the allowance is the line where
   going on is no longer sound.
6. :meth:`Supervisor.check_stall`: the fixtures have not held the blade for too long.
7. :meth:`Supervisor.check_latency`: the tick answered within its period (realtime only).
8. :meth:`Supervisor.check_link` (a networked robot; in the loop right after 4, before the next
   command): the controller's connection quality, its safety state, messages lost or left
   unanswered; :meth:`Supervisor.check_force` (when the driver reports external joint torques):
   the blade force estimated from them.

Messages are formatted only when a check fails; the passing path computes numbers only.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..control.compiled import fixture_minima
from ..control.controller import StepStatus
from ..control.virtual_fixtures import (
    BoneKeepOut,
    DepthFloor,
    Fixture,
    LineCorridor,
    ObstacleClearance,
)
from ..drivers.base import LinkStatus
from ..drivers.fri.messages import Quality, SafetyState
from ..model.blade import BladeState
from ..model.cell import CellSpec, GuardSpec
from ..model.joint_limits import JointLimits
from ..model.kinematics import RobotModel
from .guard_kernels import (
    NOT_FINITE,
    any_nonzero,
    joint_guard,
    lowest_below,
    measured_is_commanded,
    tip_distance,
    tracking_guard,
)
from .guard_kernels import OK as GUARD_OK

#: Largest distance of the robot's tip from the program's planned start [m].
START_POSE_TOLERANCE = 1e-3
#: Round-off allowed on the joint limits of a command [rad].
JOINT_LIMIT_ROUNDOFF = 1e-12
#: [m or sin] A fixture margin below this counts as "the blade is on it" in a fault message.
BLOCKING_MARGIN = 1e-6
#: [rad] A joint this close to its limit minus margin counts as "at its limit" in messages.
BLOCKING_JOINT_MARGIN = 1e-3
#: A commanded blade may pass a fixture by at most this much [m or sin]: twice the
#: controller's verification tolerance (the rest is float round-off of an independent FK).
COMMAND_VIOLATION_TOLERANCE = 1e-9
#: [m] :math:`\lambda` of the damped pseudo-inverse of the blade force estimate (regularises
#: :math:`J J^T` near a singularity; the deflection compensator's value).
BLADE_FORCE_DAMPING = 1e-4
#: [m, or rad for an orientation fixture] A measured blade past a fixture by less than this
#: is on it (no tolerance breach): the resolution of a breach (a MuJoCo servo's lag, float
#: round-off of the estimate).
BREACH_RESOLUTION = 1e-6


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
    #: The commanded tip stayed too far from its target (out of reach, blocked).
    TARGET_NOT_FOLLOWED = "target_not_followed"
    #: Refused before the first command: the preflight found a tick that would fail.
    PLAN_REFUSED = "plan_refused"
    #: The operator aborted the run (Ctrl-C, SIGTERM, ``a``): retracted, then held.
    OPERATOR_ABORT = "operator_abort"
    #: Refused before the first command: the PC cannot answer the robot in time.
    TIMING_PREFLIGHT = "timing_preflight"
    #: The robot controller reports the connection quality FAIR: it still takes commands.
    QUALITY_FAIR = "quality_fair"
    #: The robot controller reports the connection quality POOR: it will not take commands.
    QUALITY_POOR = "quality_poor"
    #: The robot controller reports a safety stop (safety state not NORMAL).
    SAFETY_STOP = "safety_stop"
    #: Too many controller messages lost or left unanswered within the cell's window.
    MESSAGES_LOST = "messages_lost"
    #: The blade force estimated from the external joint torques is above the cell's limit.
    FORCE_LIMIT = "force_limit"
    #: Tracker in the loop: no tracker sample accepted for the fusion's ``lost_after``.
    TRACKER_LOST = "tracker_lost"
    #: Tracker in the loop: the tracker and the deflection estimate disagree (samples in a row
    #: beyond the gate); the compensation is withdrawn.
    TRACKER_DISAGREEMENT = "tracker_disagreement"


class Reaction(enum.Enum):
    """What the loop does on a fault."""

    #: Stop at once: the robot keeps the last verified command, nothing more moves.
    HOLD = "hold"
    #: Slow to rest on the path, retract along the normal out of the kerf (every fixture
    #: armed), then hold: for faults after which commanding is still sound.
    RETRACT = "retract"


#: The reaction to each fault (the README's fault table). Faults before the first command
#: (plan refused, timing preflight) have nothing to react with: HOLD.
REACTIONS: dict[Fault, Reaction] = {
    Fault.SOLVER_FAILURE: Reaction.HOLD,  # no verified command to move with
    Fault.TRACKING_ERROR: Reaction.HOLD,  # the robot does not go where commanded
    Fault.BAD_MEASUREMENT: Reaction.HOLD,  # cannot supervise a motion
    Fault.JOINT_LIMIT: Reaction.HOLD,  # the command was refused
    Fault.FIXTURE_VIOLATION: Reaction.HOLD,  # commanded: a defect; measured: not tracking
    Fault.STALLED: Reaction.RETRACT,  # the fixtures block the target; out along the normal
    Fault.LATE_TICKS: Reaction.HOLD,  # the PC cannot answer in time: no more motion
    Fault.DRIVER: Reaction.HOLD,  # the robot is lost
    Fault.TARGET_NOT_FOLLOWED: Reaction.RETRACT,  # out of reach or too fast: stop, retract
    Fault.OPERATOR_ABORT: Reaction.RETRACT,
    Fault.TIMING_PREFLIGHT: Reaction.HOLD,
    Fault.PLAN_REFUSED: Reaction.HOLD,
    Fault.QUALITY_FAIR: Reaction.RETRACT,  # commanding still possible: out before it is not
    Fault.QUALITY_POOR: Reaction.HOLD,  # the controller takes no more commands
    Fault.SAFETY_STOP: Reaction.HOLD,  # the controller brakes; nothing may move
    Fault.MESSAGES_LOST: Reaction.HOLD,  # the robot is not reliably reached
    Fault.FORCE_LIMIT: Reaction.RETRACT,  # the blade pushes too hard: out along the normal
    Fault.TRACKER_LOST: Reaction.RETRACT,  # the torque estimate still holds: out while it does
    Fault.TRACKER_DISAGREEMENT: Reaction.RETRACT,  # compensation withdrawn; out of the bone
}


@dataclass(frozen=True)
class FaultReport:
    """A fault and its human-readable detail."""

    fault: Fault
    message: str


@dataclass(frozen=True)
class SupervisorLimits:
    """Thresholds of the supervisor (the cell file's ``[supervisor]``, :meth:`from_cell`, plus
    the preflight's own).

    Attributes:
        tracking_error: Max |measured - commanded| per joint [rad].
        measured_fixture_violation: Max violation of a position fixture by the *measured*
            blade [m].
        measured_corridor: Max violation of the line corridor by the measured blade [m].
        measured_tilt: Max violation of an orientation fixture by the measured blade [rad].
        target_distance: Max distance of the commanded tip from its target [m] ...
        target_ticks: ... for more than this many consecutive ticks.
        stall_ticks: Consecutive controller holds before the run is stopped.
        late_ticks: Consecutive deadline misses before the run is stopped (realtime only).
        joint_contact: A command within this much of a margined joint limit is a fault [rad]
            (``None``: only past the limit; the preflight sets it).
        lost_messages: More controller messages than this lost or unanswered ...
        lost_window: ... within this long is a fault [s].
        blade_force: Largest estimated blade force [N] ...
        blade_force_ticks: ... for at most this many consecutive ticks.
        max_compensation: The commanded (not shifted) blade may be at most this far below the
            depth floor [m] (deflection compensation's hard limit).
        torque_missing_ticks: Consecutive ticks a driver that has reported external joint
            torques may leave them out before the run stops (the blade force and a deflection
            estimate would go unsupervised).
    """

    # The defaults are the cell file's (GuardSpec), in one place.
    tracking_error: float = GuardSpec.tracking_error
    measured_fixture_violation: float = GuardSpec.measured_violation
    measured_corridor: float = GuardSpec.measured_corridor
    measured_tilt: float = GuardSpec.measured_tilt
    target_distance: float = GuardSpec.target_distance
    target_ticks: int = GuardSpec.target_ticks
    stall_ticks: int = GuardSpec.stall_ticks
    late_ticks: int = GuardSpec.late_ticks
    joint_contact: float | None = None
    lost_messages: int = GuardSpec.lost_messages
    lost_window: float = GuardSpec.lost_window
    blade_force: float = GuardSpec.blade_force
    blade_force_ticks: int = GuardSpec.blade_force_ticks
    max_compensation: float = GuardSpec.max_compensation
    torque_missing_ticks: int = 10

    @classmethod
    def from_cell(cls, cell: CellSpec | GuardSpec) -> SupervisorLimits:
        """The thresholds of a cell file's ``[supervisor]``."""
        g = cell.guards if isinstance(cell, CellSpec) else cell
        return cls(
            tracking_error=g.tracking_error,
            measured_fixture_violation=g.measured_violation,
            measured_corridor=g.measured_corridor,
            measured_tilt=g.measured_tilt,
            target_distance=g.target_distance,
            target_ticks=g.target_ticks,
            stall_ticks=g.stall_ticks,
            late_ticks=g.late_ticks,
            lost_messages=g.lost_messages,
            lost_window=g.lost_window,
            blade_force=g.blade_force,
            blade_force_ticks=g.blade_force_ticks,
            max_compensation=g.max_compensation,
        )


class Supervisor:
    """The checks of one run, and the counters they keep.

    Args:
        robot: Kinematics (for the measured blade and the start pose).
        joint_limits: The controller's joint limits (margined positions, scaled velocities).
        fixtures: The controller's fixtures, in its order (the first ``active`` of them are
            armed at each check).
        dt: Control period [s].
        limits: Thresholds.
        realtime: Whether late ticks are faults (else only counted).

    Attributes:
        holds, shortened: Steps the controller held / shortened.
        first_hold, first_shortened: Tick of the first of them (-1: none).
        deadline_misses: Ticks whose reply latency exceeded ``dt``.
        floor_violation: Deepest excursion of a commanded blade corner below the (pass) floor
            [m] (0 when never; the fixtures on the deflection-compensated blade when
            compensating).
        measured_floor_violation: The same for the measured (estimated true) blade [m].
        joint_headroom: (n,) smallest distance of each commanded joint to its margined limit
            over the run [rad].
        measured_blade: Blade state at the measured joints (position only; shifted by the
            deflection estimate) after :meth:`check_blade`.
        floor_margin_measured: Floor margin of :attr:`measured_blade` [m] (inf without floor).
        blade_force: Latest blade force estimate :math:`|f|` [N] (:meth:`check_force`; 0 while
            the driver reports no external torques).
        max_blade_force: Its largest value over the run [N].
    """

    def __init__(
        self,
        robot: RobotModel,
        joint_limits: JointLimits,
        fixtures: Sequence[Fixture],
        dt: float,
        limits: SupervisorLimits | None = None,
        realtime: bool = False,
    ):
        self.robot = robot
        self.joint_limits = joint_limits
        self.fixtures = list(fixtures)
        self.floor = next((f for f in self.fixtures if isinstance(f, DepthFloor)), None)
        self.keep_out = next((f for f in self.fixtures if isinstance(f, BoneKeepOut)), None)
        self._keep_out_index = self.fixtures.index(self.keep_out) if self.keep_out else -1
        self._floor_index = self.fixtures.index(self.floor) if self.floor is not None else -1
        self.dt = float(dt)
        self.limits = limits or SupervisorLimits()
        self.realtime = realtime
        self.holds = 0
        self.shortened = 0
        self.steps = 0
        self.first_hold = self.first_shortened = -1
        self.deadline_misses = 0
        self.floor_violation = 0.0
        self.measured_floor_violation = 0.0
        self.joint_headroom = np.full(robot.nq, np.inf)
        self.measured_blade = robot.new_state()
        self.floor_margin_measured = np.inf
        self.floor_margin_commanded = np.inf
        self._shifted = robot.new_state()
        self._stall = 0
        self._late = 0
        self._far = 0
        self._period_ns = self.dt * 1e9
        # Compiled when every fixture is (the reference FixtureSet otherwise): same minima.
        self._set = fixture_minima(self.fixtures, robot.nq)
        self._minima = np.zeros(len(self.fixtures))
        self._minima_commanded = np.zeros(len(self.fixtures))
        #: Deepest the commanded (not shifted) blade went below the floor with deflection
        #: compensation on [m] (0 without it: then the commanded blade is the guarded one).
        self.command_below_floor = 0.0
        self._measured_limit = [self._measured_limit_of(f) for f in self.fixtures]
        self.blade_force = 0.0
        self.max_blade_force = 0.0
        #: Per fixture: the worst excursion of the measured (estimated true) blade past it
        #: within its threshold [m or rad] (0: none beyond :data:`BREACH_RESOLUTION`), and
        #: the tick of it (-1: none).
        self.breach_excess = np.zeros(len(self.fixtures))
        self.breach_tick = np.full(len(self.fixtures), -1, dtype=np.int64)
        self._force_high = 0  # consecutive ticks above the limit
        self._force_reported = False  # until the force is below the limit again
        #: Ticks with external joint torques to check the force from.
        self.torque_ticks = 0
        self._torque_missing = 0  # consecutive ticks without them since they were seen
        self._fair_reported = False  # until the quality is GOOD again
        self._JJt = np.zeros((3, 3))
        self._Jtau = np.zeros(3)
        # (lost + unanswered) messages at each of the last ticks of the window (a ring)
        self._lost_ring = [-1] * max(1, int(np.ceil(self.limits.lost_window / self.dt)))
        self._lost_at = 0

    def _measured_limit_of(self, fixture: Fixture) -> float:
        """The measured blade's allowed violation of ``fixture`` [m, or rad for orientation]."""
        if fixture.unit == "sin":
            return self.limits.measured_tilt
        if isinstance(fixture, LineCorridor):
            return self.limits.measured_corridor
        return self.limits.measured_fixture_violation

    # -- before the first command ------------------------------------------------------------

    def check_start(
        self, q_meas: np.ndarray, planned_tip: np.ndarray, active: int = 0
    ) -> FaultReport | None:
        """The robot may start here: near the limits at most one velocity step out, at the
        program's start pose, the blade inside the fixtures armed from the start.

        Args:
            q_meas: (n,) measured start configuration [rad].
            planned_tip: (3,) tip position the program starts from [m].
            active: Fixtures armed from the start (the first ones).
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
        state = self.robot.state(q_meas)
        for fixture in self.fixtures[:active]:
            margin = fixture.clearance_margin(state)
            if margin < 0.0 and isinstance(fixture, ObstacleClearance):
                body, inside = fixture.intrusion(state)
                return FaultReport(
                    Fault.FIXTURE_VIOLATION,
                    f"at the start the {body} is {inside}: move the robot clear of it or check "
                    "the scene",
                )
            if margin < 0.0:
                where = (
                    " (below the plan's surface plane plus its clearance, outside the kerf)"
                    if isinstance(fixture, BoneKeepOut)
                    else ""
                )
                return FaultReport(
                    Fault.FIXTURE_VIOLATION,
                    f"at the start the blade is {violation_words(fixture, -margin)} past the "
                    f"{fixture.name} fixture{where}, armed from the first tick: move the robot "
                    "clear of the bone or check the plan's surface",
                )
        return None

    # -- every tick --------------------------------------------------------------------------

    def count_step(self, status: StepStatus) -> None:
        """Count the controller's outcome (a hold extends the stall, anything else ends it)."""
        self.steps += 1
        if status == StepStatus.HOLD:
            if not self.holds:
                self.first_hold = self.steps - 1
            self.holds += 1
            self._stall += 1
        else:
            if status == StepStatus.SHORTENED:
                if not self.shortened:
                    self.first_shortened = self.steps - 1
                self.shortened += 1
            self._stall = 0

    def check_command(
        self,
        q_next: np.ndarray,
        state_next: BladeState,
        active: int,
        deflection: np.ndarray | None = None,
    ) -> FaultReport | None:
        """The last check before a command leaves.

        Args:
            q_next: (n,) the command [rad].
            state_next: Blade state at ``q_next`` (pose; the next tick starts from it).
            active: Fixtures armed this tick (the first ones).
            deflection: (3,) the controller's deflection estimate [m] (its fixtures act on the
                shifted blade), or ``None``.
        """
        contact = self.limits.joint_contact
        lim = self.joint_limits
        allowed = -JOINT_LIMIT_ROUNDOFF if contact is None else contact
        code = joint_guard(q_next, lim.lower, lim.upper, self.joint_headroom, allowed)
        if code == NOT_FINITE:
            return FaultReport(Fault.SOLVER_FAILURE, f"non-finite command {q_next}")
        if code != GUARD_OK:
            margins = lim.position_margins(q_next)
            j = code  # the joint with the smallest margin
            if contact is not None and margins[j] >= -JOINT_LIMIT_ROUNDOFF:
                near = (
                    lim.lower[j]
                    if q_next[j] - lim.lower[j] < lim.upper[j] - q_next[j]
                    else (lim.upper[j])
                )
                return FaultReport(
                    Fault.JOINT_LIMIT,
                    f"joint A{j + 1} reaches its limit: commanded {np.rad2deg(q_next[j]):.3f} deg,"
                    f" {np.rad2deg(margins[j]):.3f} deg from its limit minus margin "
                    f"{np.rad2deg(near):.3f} deg (allowed: at least "
                    f"{np.rad2deg(contact):.3f} deg from it)",
                )
            return FaultReport(
                Fault.JOINT_LIMIT,
                f"command of joint A{j + 1} = {np.rad2deg(q_next[j]):.3f} deg is "
                f"{np.rad2deg(-margins[j]):.4f} deg past its limit minus margin",
            )
        blade = state_next
        if deflection is not None and any_nonzero(deflection):
            blade = self._shifted
            blade.q[:] = state_next.q  # the arm's clearance fixtures read the joints
            blade.rotation[:] = state_next.rotation
            np.add(state_next.position, deflection, out=blade.position)
            fault = self._check_commanded_floor(state_next, active)
            if fault is not None:
                return fault
        minima = self._set.minima(blade, self._minima)
        if self._floor_index >= 0:
            self.floor_margin_commanded = float(minima[self._floor_index])
            if active > self._floor_index and -minima[self._floor_index] > self.floor_violation:
                self.floor_violation = float(-minima[self._floor_index])
        i = lowest_below(minima, active, COMMAND_VIOLATION_TOLERANCE)
        if i != GUARD_OK and isinstance(self.fixtures[i], ObstacleClearance):
            fixture = self.fixtures[i]
            body, inside = fixture.intrusion(blade)
            return FaultReport(Fault.FIXTURE_VIOLATION, f"the commanded {body} would be {inside}")
        if i != GUARD_OK:
            past = violation_words(self.fixtures[i], -minima[i])
            return FaultReport(
                Fault.FIXTURE_VIOLATION,
                f"the commanded blade would be {past} past the {self.fixtures[i].name} fixture",
            )
        return None

    def _check_commanded_floor(self, state_next: BladeState, active: int) -> FaultReport | None:
        """With deflection compensation, the fixtures guard the shifted (estimated true) blade;
        the commanded blade itself may be below the floor by at most ``max_compensation``."""
        if self._floor_index < 0 or active <= self._floor_index:
            return None
        minima = self._set.minima(state_next, self._minima_commanded)
        below = float(-minima[self._floor_index])
        self.command_below_floor = max(self.command_below_floor, below)
        if below > self.limits.max_compensation + COMMAND_VIOLATION_TOLERANCE:
            return FaultReport(
                Fault.FIXTURE_VIOLATION,
                f"the commanded blade would be {below * 1e3:.3f} mm below the depth floor "
                f"(deflection compensation may command at most "
                f"{self.limits.max_compensation * 1e3:g} mm below it: max_compensation_mm)",
            )
        return None

    def check_target(
        self,
        q_next: np.ndarray,
        state_next: BladeState,
        target: np.ndarray,
        active: int,
        q_prev: np.ndarray | None = None,
    ) -> FaultReport | None:
        """The commanded tip follows its target: not farther than ``target_distance`` for more
        than ``target_ticks`` ticks in a row (checked after the command left: the command is
        sound, the program is not being executed).

        Args:
            q_next: (n,) the command sent [rad].
            state_next: Blade state at it (its fixture margins computed by
                :meth:`check_command`).
            target: (4, 4) its tip target [m].
            active: Fixtures armed this tick.
            q_prev: (n,) the previous command [rad] (only for the words of a fault).
        """
        minima = self._minima
        distance = tip_distance(state_next.position, target)
        if distance > self.limits.target_distance:
            self._far += 1
            if self._far > self.limits.target_ticks:
                return FaultReport(
                    Fault.TARGET_NOT_FOLLOWED,
                    f"the tip is {distance * 1e3:.3f} mm from its target for {self._far} ticks "
                    f"(allowed {self.limits.target_distance * 1e3:g} mm for "
                    f"{self.limits.target_ticks} ticks): "
                    + self._what_blocks(q_next, q_prev, minima[:active]),
                )
        else:
            self._far = 0
        return None

    def _what_blocks(
        self, q_next: np.ndarray, q_prev: np.ndarray | None, minima: np.ndarray
    ) -> str:
        """Words for what keeps the tip from its target: fixtures, joint speeds, joint limits."""
        causes = []
        for fixture, margin in zip(self.fixtures, minima, strict=False):
            if margin < BLOCKING_MARGIN:
                causes.append(f"the blade is on the {fixture.name} fixture")
        lim = self.joint_limits
        if q_prev is not None:
            fast = np.abs(q_next - q_prev) >= 0.999 * lim.v_max * self.dt
            causes += [f"joint A{j + 1} at its velocity limit" for j in np.flatnonzero(fast)]
        near = lim.position_margins(q_next) < BLOCKING_JOINT_MARGIN
        causes += [f"joint A{j + 1} at its limit minus margin" for j in np.flatnonzero(near)]
        if not causes:
            return "the target is out of reach or moves faster than the arm can follow"
        return "; ".join(causes) + " (too fast for the arm here, out of reach, or blocked)"

    def check_measurement(self, q_meas: np.ndarray, q_cmd: np.ndarray) -> FaultReport | None:
        """The measurement is finite and within the tracking limit of the command."""
        code = tracking_guard(q_meas, q_cmd, self.limits.tracking_error)
        if code == NOT_FINITE:
            return FaultReport(Fault.BAD_MEASUREMENT, f"measured joints {q_meas}")
        if code != GUARD_OK:
            err = np.abs(q_meas - q_cmd)
            j = code  # the joint farthest from its command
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
        active: int,
    ) -> FaultReport | None:
        """The measured blade (shifted by the deflection estimate) is inside every armed
        fixture, within the cell's thresholds.

        Args:
            state_cmd: Blade state at the command just sent.
            q_meas: (n,) measured joints [rad].
            deflection: (3,) estimated true-minus-commanded tip offset [m].
            active: Fixtures armed (the first ones).
        """
        meas = self.measured_blade
        if measured_is_commanded(q_meas, state_cmd.q, deflection):
            # Ideal plant: the measured blade is the commanded one, checked before sending.
            meas.position[:] = state_cmd.position
            meas.rotation[:] = state_cmd.rotation
            self.floor_margin_measured = self.floor_margin_commanded
            return None
        self.robot.update_pose(q_meas, meas)
        meas.position += deflection  # guard the estimated true blade
        minima = self._set.minima(meas, self._minima)
        in_air = False
        if self.keep_out is not None:
            # The measured blade lags the commanded one: the distance to the keep-out's whole
            # allowed set, not to the mode chosen for the command.
            above, slot = self.keep_out.mode_margins(meas)
            minima[self._keep_out_index] = max(above, slot)
            in_air = above >= 0.0
        if self._floor_index >= 0:
            self.floor_margin_measured = float(minima[self._floor_index])
            if active > self._floor_index:
                self.measured_floor_violation = max(
                    self.measured_floor_violation, float(-minima[self._floor_index])
                )
        # Above the clearance plane (in_air) the blade cannot touch the bone: there (an elastic
        # arm sways in free air) only the keep-out and the arm's obstacle clearances are
        # supervised on the measured state.
        worst, worst_ratio, worst_margin = -1, 1.0, 0.0
        for i in range(active):
            fixture = self.fixtures[i]
            if (
                in_air
                and fixture is not self.keep_out
                and not isinstance(fixture, ObstacleClearance)
            ):
                continue
            margin = float(minima[i])
            limit = self._measured_limit[i]
            if fixture.unit == "sin":
                violation = float(np.arcsin(min(1.0, max(0.0, -margin))))
            else:
                violation = -margin
            if violation > worst_ratio * limit:  # the fixture crossed the most, for its limit
                worst, worst_ratio, worst_margin = i, violation / limit, margin
            elif violation > BREACH_RESOLUTION and violation > self.breach_excess[i]:
                self.breach_excess[i] = violation  # within the threshold: a breach
                self.breach_tick[i] = self.steps - 1
        if worst < 0:
            return None
        fixture = self.fixtures[worst]
        limit = self._measured_limit[worst]
        return FaultReport(
            Fault.FIXTURE_VIOLATION,
            f"the measured blade is {violation_words(fixture, -worst_margin)} past the "
            f"{fixture.name} fixture (allowed {violation_words(fixture, limit, angle=True)})",
        )

    def reset_progress_counters(self) -> None:
        """Forget consecutive holds and ticks off target (a retract starts afresh)."""
        self._stall = 0
        self._far = 0

    def check_stall(self) -> FaultReport | None:
        """The fixtures held the blade for more than ``stall_ticks`` consecutive ticks."""
        if self._stall > self.limits.stall_ticks:
            return FaultReport(
                Fault.STALLED,
                f"the fixtures held the blade for {self._stall} ticks: target unreachable",
            )
        return None

    def check_link(self, link: LinkStatus | None) -> FaultReport | None:
        """The robot controller's view of the session, after a measurement (before the next
        command leaves): safety state NORMAL, quality GOOD or better, at most
        ``lost_messages`` messages lost or unanswered within ``lost_window``.

        A safety stop, a POOR quality and lost messages come before a FAIR quality (their
        reactions hold; FAIR's retracts). FAIR is reported once until the quality is GOOD
        again, so that the retract it started is not held by its own cause.

        Args:
            link: The driver's :attr:`~usoctl.drivers.base.RobotDriver.link` (``None``: a
                plant, nothing to check).
        """
        if link is None:
            return None
        if link.safety_state != SafetyState.NORMAL:
            return FaultReport(
                Fault.SAFETY_STOP,
                f"the robot controller reports safety state {_name(SafetyState, link.safety_state)}"
                " (allowed: NORMAL): holding",
            )
        if link.quality < Quality.FAIR:
            return FaultReport(
                Fault.QUALITY_POOR,
                f"the robot controller reports connection quality {_name(Quality, link.quality)}"
                " (allowed: GOOD or EXCELLENT; it takes no commands below FAIR): holding",
            )
        ring, at = self._lost_ring, self._lost_at
        lost = link.lost + link.missed
        if ring[at] < 0:  # the first tick: the window starts here
            ring[:] = [lost] * len(ring)
        in_window = lost - ring[at]
        ring[at] = lost
        self._lost_at = (at + 1) % len(ring)
        if in_window > self.limits.lost_messages:
            return FaultReport(
                Fault.MESSAGES_LOST,
                f"{in_window} controller messages lost or unanswered within "
                f"{self.limits.lost_window * 1e3:g} ms (allowed {self.limits.lost_messages}; "
                f"{link.lost} lost, {link.missed} unanswered in all): holding",
            )
        if link.quality < Quality.GOOD:
            if not self._fair_reported:
                self._fair_reported = True
                return FaultReport(
                    Fault.QUALITY_FAIR,
                    f"the robot controller reports connection quality "
                    f"{_name(Quality, link.quality)} (allowed: GOOD or EXCELLENT): retracting "
                    "while it still takes commands",
                )
        else:
            self._fair_reported = False
        return None

    def check_torques_missing(self) -> FaultReport | None:
        """The driver reported no external joint torques this tick: a fault once it had
        reported them and has left them out for more than ``torque_missing_ticks``
        consecutive ticks (a driver that never reports them is not supervised by force)."""
        if self.torque_ticks == 0:
            return None
        self._torque_missing += 1
        if self._torque_missing <= self.limits.torque_missing_ticks:
            return None
        return FaultReport(
            Fault.BAD_MEASUREMENT,
            f"the robot stopped reporting external joint torques ({self._torque_missing} "
            f"ticks without them, allowed {self.limits.torque_missing_ticks}): the blade force "
            "and the deflection estimate would go unsupervised",
        )

    def check_force(self, state: BladeState, tau_ext: np.ndarray) -> FaultReport | None:
        r"""The blade force estimated from the external joint torques is within the limit.

        :math:`\tau_{ext} = J^T f` for a force :math:`f` at the blade tip (the linear rows of
        the tip Jacobian, :math:`J` (3, n)); its damped least-squares solution
        :math:`f = (J J^T + \lambda^2 I)^{-1} J \tau_{ext}`. More than ``blade_force`` for
        more than ``blade_force_ticks`` consecutive ticks is a fault, reported once until the
        force is below the limit again (the retract it starts pulls the blade out through the
        same bone).

        Args:
            state: Blade state whose Jacobian maps the torques (the command just sent: the
                measured joints are within the tracking limit of it).
            tau_ext: (n,) external joint torques [Nm].
        """
        J = state.jacobian[:3]
        A, b = self._JJt, self._Jtau
        np.matmul(J, J.T, out=A)
        A.flat[::4] += BLADE_FORCE_DAMPING**2
        np.matmul(J, tau_ext, out=b)
        # The 3 x 3 symmetric positive definite solve by its cofactors: a quarter of
        # np.linalg.solve's time (on the reply path every tick).
        (a, ab, ac), (_, e, ef), (_, _, i) = A.tolist()
        x, y, z = b.tolist()
        c0, c1, c2 = e * i - ef * ef, ef * ac - ab * i, ab * ef - e * ac
        det = a * c0 + ab * c1 + ac * c2
        fx = x * c0 + y * c1 + z * c2
        fy = x * c1 + y * (a * i - ac * ac) + z * (ac * ab - a * ef)
        fz = x * c2 + y * (ac * ab - a * ef) + z * (a * e - ab * ab)
        force = math.sqrt(fx * fx + fy * fy + fz * fz) / det
        if not math.isfinite(force):
            return FaultReport(Fault.BAD_MEASUREMENT, f"external joint torques {tau_ext}")
        self.torque_ticks += 1
        self._torque_missing = 0
        self.blade_force = force
        if force > self.max_blade_force:
            self.max_blade_force = force
        limit = self.limits.blade_force
        if force <= limit:
            self._force_high = 0
            self._force_reported = False
            return None
        self._force_high += 1
        if self._force_high > self.limits.blade_force_ticks and not self._force_reported:
            self._force_reported = True
            return FaultReport(
                Fault.FORCE_LIMIT,
                f"the estimated blade force is {force:.2f} N for {self._force_high} ticks "
                f"(allowed {limit:g} N for {self.limits.blade_force_ticks} ticks; from the "
                "external joint torques through the tip Jacobian): retracting",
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


def violation_words(fixture: Fixture, value: float, angle: bool = False) -> str:
    """A fixture violation in words: mm for position fixtures, deg for orientation ones."""
    if fixture.unit == "sin":
        deg = np.rad2deg(value if angle else np.arcsin(min(1.0, max(-1.0, value))))
        return f"{deg:.4f} deg"
    return f"{value * 1e3:.4f} mm"


def _name(kind: type[enum.IntEnum], value: int) -> str:
    """The name of an FRI enum value, or the number when the controller sent an unknown one."""
    try:
        return kind(value).name
    except ValueError:
        return str(value)
