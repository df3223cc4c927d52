r"""Tracker in the loop: the true blade's deflection from joint torques and the optical tracker.

The joint-torque estimate of :mod:`.compensation` maps the external torques to a tip deflection
through the *nominal* joint stiffness; a real cell's stiffness is never known to better than a
few tens of percent, so that estimate is biased by as much. The optical tracker sees the true
tip, but late (tens of ms), noisy (0.05-0.15 mm per axis), slowly (20-60 Hz) and through a
registration that is itself off by a few tenths of a millimetre. :class:`TrackedDeflection`
fuses the two with a Kalman filter whose state is what is wrong with each, not the deflection
itself.

**Model.** With the joint compliance :math:`c_j = 1/k_j`, a tip force :math:`f` deflects the
joints by :math:`\Delta q_j = c_j g_j`, :math:`g = J^T \hat f` (the torques a tip force causes,
from the measured external torques as in :mod:`.compensation`), and the tip by

.. math::  \Delta x = J \Delta q = \sum_j J_{:,j}\, g_j\, c_j^0 (1 + s_j) = d_0 + A s,

where :math:`c^0` is the nominal compliance, :math:`d_0` the nominal (torque-only) estimate,
:math:`A_{:,j} = J_{:,j} g_j c_j^0` and :math:`s` (7,) the relative compliance error. A tracker
sample taken at :math:`t_s` measures

.. math::  z = p(t_s) + \Delta x(t_s) + b + \omega \times (p(t_s) - p_0) + R(t_s)\, c + v,
           \qquad v \sim N(0, \sigma^2 I),

with :math:`p` and :math:`R` the tip and tool orientation of the measured (motor-side) joints,
:math:`b` (3,) the tracker's offset in the base frame (bias, registration translation),
:math:`\omega` (3,) its small registration rotation about :math:`p_0` (the tip at the start) and
:math:`c` (3,) its tip calibration error in the tool frame (it turns with the tool: lumped into
:math:`b`, a tool that tilts or turns during the approach made the filter explain the change
with the compliance, which then went wrong by more than its own 4 sigma; seed 1321 of the
random-plan test). With :math:`y = z - p(t_s) - d_0(t_s)` the measurement is linear in the
state :math:`x = (s, b, \omega, c)` (16,): :math:`y = H x + v`,
:math:`H = [A(t_s), I_3, -[p(t_s) - p_0]_\times, R(t_s)]`. The filter:

- **prior** :math:`s \sim N(0, \sigma_s^2)` (the cell's stiffness uncertainty),
  :math:`b \sim N(0, \sigma_b^2)`, :math:`\omega \sim N(0, \sigma_\omega^2)`,
  :math:`c \sim N(0, \sigma_c^2)`; a random walk on each but :math:`c` (a calibration does
  not drift) every tick;
- **latency**: every tick's :math:`p`, :math:`d_0` and :math:`A` go into a ring buffer; a
  sample of age :math:`a` is compared with the buffer interpolated :math:`a` seconds back, so the
  tracker's delay does not bias the estimate however the force changes;
- **gating**: a sample whose innovation :math:`\nu = y - H\hat x` has a Mahalanobis distance
  :math:`\nu^T S^{-1} \nu > \gamma` (:math:`S = H P H^T + \sigma^2 I`; :math:`\gamma` the
  chi-square(3) quantile) is rejected (a jump); ``max_rejected`` rejected in a row is a
  disagreement between the tracker and the estimate;
- **estimate now**: :math:`\hat{\Delta x} = d_0 + A\hat s` with the current torques (the
  torque term follows the force at the tick rate; the tracker corrects its gain), and its
  covariance :math:`\Sigma = A P_{ss} A^T`.

Why this is unbiased whatever the stiffness error: the tracker's offset and registration are
states of their own, identified while the blade is in free air (:math:`A = 0`: every sample
measures :math:`b + \omega\times r` alone), so a tracker bias is not mistaken for a deflection;
the compliance error is identified from how the tracked deflection scales with the torques.
What a tip load does not excite stays at its prior, and its uncertainty is in :math:`\Sigma`.

**Which torques.** When the robot reports the springs' own torque
(:meth:`~usoctl.drivers.base.RobotDriver.deflecting_torque`: the joint torque sensors minus the
robot's gravity model), :math:`g = -\tau_d` and the torque term is the deflection the joints
have *now*, inertia included: the regressor is used as it is and the supervisor's estimate is
unfiltered (:attr:`TrackedDeflection.dynamic`). Otherwise the external torques give the static
deflection the tip force *will* cause: while a lightly damped arm rings, or a stick-slip
force swings within milliseconds, that is tens of percent off, so it is low-passed
(``torque_filter``) for the regressor and the supervisor alike. Measured in the stress cell
(1 mm/s, seed 1): the supervisor's estimate within 5 um of the true blade with the springs'
torque, up to 0.18 mm off with the external one during a stick-slip burst.

**What the supervisor guards**: the measured blade shifted by the estimate
(:attr:`TrackedDeflection.blade_offset`).

**What the controller gets** (written into its ``deflection``: the task and the fixtures act on
the commanded blade shifted by it), built from the tip force when the driver reports both
torques (``FusionSpec.command_from_force``: the springs' deflection lags the force), shaped for
what the arm can follow:

1. the estimate, shifted :math:`k\sigma_n` along the floor's normal :math:`n` toward the bone
   (:math:`\sigma_n^2 = n^T \Sigma n`, ``margin_sigmas`` = k): the fixtures guard the estimated
   true blade plus its uncertainty;
2. its normal component the lower of this and the same built on a faster low-pass of the
   torque terms (``release_filter``): a force drop lets the blade sink at once, a spike does
   not push the command down faster than the slow filter;
3. scaled by the commanded over the measured tip speed (at most 1): the command slows a servo
   lag before the blade, and the cutting force goes with the blade's speed, so the command
   rises before the force that pushed the blade up vanishes (at the end of an insertion or a
   cut), instead of leaving the blade below its target when it does;
   While the command leaves the bone along the normal faster than ``leave_speed`` (a
   retract), the shift ramps out at ``max_rate``: the force flips (it pulls the blade back),
   and a shift built for the cut moved the command sideways as it did, swinging the lightly
   damped arm out of the kerf (stress cell: the true blade 0.097 mm past the keep-out with it,
   0.07 mm without compensation). With a servo lag term (``servo_lag``) only the normal part
   ramps out: the command then moves across the line on purpose in the retract, and the
   in-plane estimate is the pull of the flipped force across it (default bench cell, 3 mm/s:
   the true blade at most 0.029 / 0.048 mm across the line at 4 / 8 mm, 0.033 / 0.058 mm with
   the whole shift ramped out);
4. without its component along the cut (``cut_direction``; along a curved path the tangent at
   the commanded tip's foot): the drag along the cut does not move the kerf, and a command that
   leads the blade by it lets the blade spring past the cut's end when the force goes; and
   without the deflection of the force across the kerf
   (:meth:`~.compensation.DeflectionCompensator.across_deflection`: a damper of the blade's
   sideways motion, which the shift would cancel), the compliance scaled as identified;
5. its normal component at most the cell's maximum compensation (the commanded blade's own
   limit below the floor) and its in-plane part at most ``max_lateral`` (the ticks limited are
   counted);
6. rate-limited (``max_rate``) when it would take the command deeper or sideways: the arm
   cannot follow a force spike, and a command that chases one moves the blade only after the
   spike ended. A shallower command is never delayed.

**Degraded and faulted.** No sample accepted for ``stale_after``: the estimate goes on from the
torques with the compliance identified so far, its uncertainty growing with the random walk
(:attr:`TrackedDeflection.degraded`); for ``lost_after``: a ``tracker_lost`` fault. A
disagreement: a ``tracker_disagreement`` fault, and the compensation is **withdrawn** (ramped to
zero at ``withdraw_rate``: without it the commanded blade is the guarded one, above the floor,
and a cutting force only pushes the true blade further up). Both faults retract (the loop's
reaction) and are reported once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..drivers.base import RobotDriver
from ..drivers.tracker import TrackerSource
from ..errors import ConfigError
from ..geometry.path import SurfacePath
from ..model.blade import BladeState
from ..model.cell import GuardSpec
from ..model.kinematics import RobotModel
from ..plan import Plan
from ..safety.supervisor import Fault, FaultReport
from .compensation import (
    DeflectionCompensator,
    across_kerf,
    ramp,
    springs_deflection,
)
from .cut_frame import CutDirections
from .servo_lag import ServoLag

#: Size of the filter's state: compliance errors (7), tracker offset (3), rotation (3).
_NS = 7
#: Slices of the state: compliance errors, tracker offset (base frame), registration rotation,
#: tip calibration offset (tool frame).
_OFF = slice(_NS, _NS + 3)
_ROT = slice(_NS + 3, _NS + 6)
_TIP = slice(_NS + 6, _NS + 9)
_N = _NS + 9


@dataclass(frozen=True)
class FusionSpec:
    """Settings of :class:`TrackedDeflection` (SI units).

    Attributes:
        torque_filter: First-order low-pass of the torque terms [s] (0: none): of the nominal
            estimate and of the regressor alike, so that the shift is smooth and the
            compliance is identified from the force changes the arm follows.
        release_filter: A faster low-pass of the torque terms [s] (at most ``torque_filter``):
            the output's normal component is the lower of the two estimates', so a falling
            push-out (a force drop) is followed at this speed and a spike at the slow one.
        compliance_prior: Std of the relative compliance error :math:`s` (the stiffness
            uncertainty of the cell: 0.5 covers a stiffness of nominal x (1 +- 0.4), i.e. a
            compliance of 0.71 to 1.67 times the nominal one, at 1.3 sigma).
        offset_prior: Std of the tracker's offset per axis [m].
        rotation_prior: Std of the registration rotation per axis [rad].
        tip_prior: Std of the tracker's tip calibration offset per axis [m], in the tool
            frame (it turns with the tool, unlike the base-frame offset; it does not
            drift).
        compliance_drift: Random walk of :math:`s` [1/sqrt(s)].
        offset_drift: Random walk of the offset [m/sqrt(s)].
        rotation_drift: Random walk of the rotation [rad/sqrt(s)].
        gate: Mahalanobis gate of a sample (chi-square(3) quantile; 16.27: 99.9 %).
        max_rejected: Rejected samples in a row that are a disagreement.
        stale_after: No accepted sample for this long: degraded (torques only) [s].
        lost_after: No accepted sample for this long: the ``tracker_lost`` fault [s].
        max_age: Oldest sample used [s] (older ones are counted and dropped).
        margin_sigmas: The floor guards the estimate this many sigmas deeper.
        withdraw_rate: Speed at which a withdrawn compensation ramps to zero [m/s].
        max_rate: Fastest change of the controller's shift [m/s] (the servo's reach: a
            force spike is not chased); a shallower command is not limited.
        speed_scaling: Scale the shift by the commanded over the measured tip speed.
        command_from_force: When the driver reports the springs' torque and the external
            torques, build the command's shift from the external ones (the tip force: the
            deflection it will cause), the regressors the tracker is matched with and the
            supervisor's estimate from the springs' (the deflection as it is). The springs'
            deflection lags the force by the arm's own response: at the end of an insertion
            the force vanishes with the blade's speed and the blade sinks before they show
            it (stress bench cell, 8 mm at 3 mm/s: the true blade 0.083 mm below the floor).
        speed_filter: Low-pass of the commanded and measured tip speeds [s].
        leave_speed: Commanded tip speed out of the bone along the normal above which the
            shift ramps out [m/s] (a retract; 0: never). Needs ``speed_scaling``.
        min_speed: Measured tip speed below which the speed scale uses this one [m/s].
    """

    torque_filter: float = 0.1
    release_filter: float = 0.03
    compliance_prior: float = 0.5
    offset_prior: float = 1e-3
    rotation_prior: float = math.radians(0.5)
    tip_prior: float = 0.3e-3
    compliance_drift: float = 0.002
    offset_drift: float = 2e-6
    rotation_drift: float = math.radians(0.001)
    gate: float = 16.27
    max_rejected: int = 10
    stale_after: float = 0.25
    lost_after: float = 1.0
    max_age: float = 0.5
    margin_sigmas: float = 2.0
    withdraw_rate: float = 1e-3
    max_rate: float = 2e-3
    speed_scaling: bool = True
    command_from_force: bool = True
    speed_filter: float = 0.03
    leave_speed: float = 0.5e-3
    min_speed: float = 1e-4

    def __post_init__(self) -> None:
        positive = (
            "compliance_prior",
            "offset_prior",
            "rotation_prior",
            "tip_prior",
            "gate",
            "max_age",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"tracker fusion {name} = {v!r}: must be finite and > 0")
        drifts = ("compliance_drift", "offset_drift", "rotation_drift")
        filters = ("torque_filter", "release_filter", "speed_filter")
        for name in (*drifts, *filters, "margin_sigmas", "min_speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"tracker fusion {name} = {v!r}: must be finite and >= 0")
        if not 0.0 < self.stale_after <= self.lost_after:
            raise ConfigError(
                f"tracker fusion stale_after {self.stale_after!r} s and lost_after "
                f"{self.lost_after!r} s: need 0 < stale_after <= lost_after"
            )
        if self.max_rejected < 1:
            raise ConfigError(f"tracker fusion max_rejected = {self.max_rejected!r}: need >= 1")
        if not (math.isfinite(self.max_rate) and self.max_rate > 0.0):
            raise ConfigError(f"tracker fusion max_rate = {self.max_rate!r}: need > 0 [m/s]")
        if not self.withdraw_rate > 0.0:
            raise ConfigError(f"tracker fusion withdraw_rate = {self.withdraw_rate!r}: need > 0")


def _checked_inputs(
    floor_normal: np.ndarray, tracker: TrackerSource, max_compensation: float, max_lateral: float
) -> np.ndarray:
    """The floor normal as an array, after the checks of :class:`TrackedDeflection`'s inputs.

    Raises:
        ConfigError: a normal not a finite non-zero (3,) vector, a tracker noise not finite
            and > 0, or a negative limit.
    """
    n = np.asarray(floor_normal, dtype=float)
    if n.shape != (3,) or not np.isfinite(n).all() or not np.linalg.norm(n) > 0.0:
        raise ConfigError(f"floor normal must be a finite non-zero (3,) vector, got {n!r}")
    if not (math.isfinite(tracker.noise) and tracker.noise > 0.0):
        raise ConfigError(f"tracker noise {tracker.noise!r} m: must be finite and > 0")
    if not (max_compensation >= 0.0 and max_lateral >= 0.0):
        raise ConfigError(
            f"max_compensation {max_compensation!r} m and max_lateral {max_lateral!r} m "
            "must be >= 0"
        )
    return n


class TrackedDeflection:
    """Deflection estimate from the joint torques and the tracker (module docstring).

    Installed as ``loop.compensator`` like :class:`~.compensation.DeflectionCompensator`.

    Args:
        robot_model: Kinematics (``nq``, ``new_state``, ``update_pose``).
        nominal_stiffness: (n,) the cell's joint stiffness [Nm/rad] (identified or nominal).
        tracker: The tracker source.
        floor_normal: (3,) unit normal of the depth floor, out of the bone (base frame).
        dt: Control period [s].
        spec: Filter settings.
        max_compensation: Largest normal component of the shift [m] (the commanded blade's
            limit below the floor, the cell's ``max_compensation_mm``).
        max_lateral: Largest in-plane component of the shift [m] (a bad reading cannot move
            the blade sideways by more).
        cut_direction: (3,) the cut's direction (base frame): the shift has no component
            along it (``None``: all three). The drag along the line does not move
            the kerf; compensated, it makes the command lead the blade, which springs past the
            line's end when the force goes at the end of the cut.
        cut_path: The cut path (``None``: the constant directions above). Along a curved one
            ``floor_normal`` and ``cut_direction`` are the path's normal and tangent at the
            foot of the commanded tip, every tick (:class:`~.cut_frame.CutDirections`; given,
            they are the entry's): the shift loses its component along the path there too.
        servo_lag: The joints' servo lag (:class:`~.servo_lag.ServoLag`; ``None``: none): its
            offset across the motion is added to the shaped shift, along the cut too, before
            the limits (not ramped out in a retract, where it is largest; withdrawn with the
            rest); with it a retract ramps out only the shift's normal part. Without its part
            along the cut the default cell's retract put the blade 9 um past the line's end
            (1.6 um past the kerf's start in the insertion with it).
    """

    def __init__(
        self,
        robot_model: RobotModel,
        nominal_stiffness: np.ndarray,
        tracker: TrackerSource,
        floor_normal: np.ndarray,
        dt: float,
        spec: FusionSpec | None = None,
        max_compensation: float = GuardSpec.max_compensation,
        max_lateral: float = 1e-3,
        cut_direction: np.ndarray | None = None,
        servo_lag: ServoLag | None = None,
        cut_path: SurfacePath | None = None,
    ):
        self.spec = spec = spec or FusionSpec()
        if servo_lag is not None and servo_lag.lag.shape != (int(robot_model.nq),):
            raise ConfigError(
                f"servo lag of {servo_lag.lag.size} joints for a {robot_model.nq}-joint arm"
            )
        #: The servo lag term of the shift (``None``: none).
        self.servo_lag = servo_lag
        self.torque = DeflectionCompensator(
            robot_model, nominal_stiffness, dt=dt, max_deflection=math.inf
        )
        #: The command's terms from the external torques (``FusionSpec.command_from_force``).
        self._force = DeflectionCompensator(
            robot_model, nominal_stiffness, dt=dt, max_deflection=math.inf
        )
        n = _checked_inputs(floor_normal, tracker, max_compensation, max_lateral)
        self.robot = robot_model
        self.tracker = tracker
        self.normal = n / np.linalg.norm(n)
        self._cut_directions(cut_direction, cut_path)
        self.dt = float(dt)
        self.max_compensation = float(max_compensation)
        self.max_lateral = float(max_lateral)
        ft = spec.torque_filter
        self.alpha = 1.0 if ft == 0.0 else dt / (ft + dt)
        rt = min(spec.release_filter, ft)
        self.alpha_release = 1.0 if rt == 0.0 else dt / (rt + dt)
        self._max_step = spec.max_rate * dt
        self._beta = dt / (spec.speed_filter + dt)
        self._p_cmd_prev = np.zeros(3)
        self._p_meas_prev = np.zeros(3)
        self._p_guarded_prev = np.zeros(3)
        self._across = np.zeros(3)
        self._dq_across = np.zeros(_NS)
        self._dq_across_raw = np.zeros(_NS)
        self._guarded = np.zeros(3)
        self.c0 = 1.0 / np.asarray(nominal_stiffness, dtype=float)
        self._meas = robot_model.new_state()
        self._filter_setup(spec, tracker.noise, dt)
        self.x = np.zeros(_N)
        self.P = self._P0.copy()
        self.reset()

    def _cut_directions(
        self, cut_direction: np.ndarray | None, cut_path: SurfacePath | None
    ) -> None:
        """The unit direction along the cut (``None``: all three kept) and, on a curved path,
        the path's directions at the commanded tip (:class:`~.cut_frame.CutDirections`)."""
        self.along = None
        if cut_direction is not None:
            a = np.asarray(cut_direction, dtype=float)
            a = a - (a @ self.normal) * self.normal
            if a.shape != (3,) or not np.isfinite(a).all() or not np.linalg.norm(a) > 1e-9:
                raise ConfigError(
                    f"cut direction must be a finite (3,) vector not along the floor normal, "
                    f"got {cut_direction!r}"
                )
            self.along = a / np.linalg.norm(a)
        self._directions = None
        if cut_path is not None and cut_path.curved:
            if self.along is None:
                raise ConfigError("a curved cut_path needs cut_direction")
            self._directions = CutDirections(cut_path)

    def _filter_setup(self, spec: FusionSpec, noise: float, dt: float) -> None:
        """The Kalman filter's noise, drift and prior matrices, its latency ring buffers and
        the per-tick buffers (nothing is allocated per tick)."""
        size = math.ceil(spec.max_age / dt) + 3
        self._ring_p = np.zeros((size, 3))
        self._ring_d0 = np.zeros((size, 3))
        self._ring_A = np.zeros((size, 3, _NS))
        self._ring_R = np.zeros((size, 3, 3))
        self._R = noise**2 * np.eye(3)
        q = np.zeros(_N)
        q[:_NS] = spec.compliance_drift**2
        q[_OFF] = spec.offset_drift**2
        q[_ROT] = spec.rotation_drift**2
        # q[_TIP] = 0: a tip calibration is fixed (a drift is the base offset's).
        self._Q_dt = q * dt
        self._P0 = np.diag(
            np.r_[
                np.full(_NS, spec.compliance_prior**2),
                np.full(3, spec.offset_prior**2),
                np.full(3, spec.rotation_prior**2),
                np.full(3, spec.tip_prior**2),
            ]
        )
        # Per-tick buffers.
        self._A = np.zeros((3, _NS))
        self._A_raw = np.zeros((3, _NS))
        self._A_force = np.zeros((3, _NS))
        self._d0 = np.zeros(3)
        self._A_fast = np.zeros((3, _NS))
        self._d0_fast = np.zeros(3)
        self._AP = np.zeros((3, _NS))
        self._cov = np.zeros((3, 3))
        self._est = np.zeros(3)
        self._est_now = np.zeros(3)
        self._out = np.zeros(3)
        self._z = np.zeros(3)
        self._H = np.zeros((3, _N))
        self._H[:, _OFF] = np.eye(3)  # the offset's block is constant

    # -- state --------------------------------------------------------------------------------

    @classmethod
    def for_plan(
        cls,
        robot_model: RobotModel,
        plan: Plan,
        stiffness: np.ndarray,
        tracker: TrackerSource,
        dt: float,
        max_compensation: float,
        spec: FusionSpec | None = None,
        servo_lag: ServoLag | None = None,
    ) -> TrackedDeflection:
        """The tracker in the loop of a cut: its floor's normal and its direction (along a
        curved path the local ones at the commanded tip, every tick), the tick [s] and the
        commanded blade's limit below the floor [m]; what
        :meth:`usoctl.Cut.tracked_deflection` and ``usoctl run --robot elastic
        --compensation tracker`` build."""
        frame = plan.plan_frame
        return cls(
            robot_model,
            stiffness,
            tracker,
            frame[:3, 2],
            dt=dt,
            spec=spec,
            max_compensation=max_compensation,
            cut_direction=frame[:3, 0],
            servo_lag=servo_lag,
            cut_path=plan.cut_path,
        )

    def reset(self) -> None:
        """Back to the prior (a new run)."""
        if self.servo_lag is not None:
            self.servo_lag.reset()
        self.x[:] = 0.0
        self.P[:] = self._P0
        self._k = 0  # ticks seen
        self._p0 = None
        self._t_accepted = 0.0
        self._rejected_run = 0
        self._fault: FaultReport | None = None
        self._reported = False
        self._withdraw = 1.0  # scale of the compensation (1: on; ramps to 0 when withdrawn)
        #: Samples used, rejected by the gate, dropped (NaN), too old.
        self.accepted = self.rejected = self.dropouts = self.too_old = 0
        #: Ticks whose output was limited (normal > max_compensation or lateral > max_lateral).
        self.clamped_ticks = 0
        #: No sample accepted for ``stale_after`` (the torques alone, with the compliance so far).
        self.degraded = False
        #: Ticks spent degraded.
        self.degraded_ticks = 0
        #: The compensation was withdrawn (a disagreement).
        self.withdrawn = False
        #: Std of the estimate along the floor normal [m], this tick.
        self.sigma_normal = 0.0
        #: Latest estimate of the true-minus-commanded tip (3,) [m] (before margin and limits):
        #: the supervisor's measured blade is shifted by it (:attr:`blade_offset`).
        self.estimate = self._est
        self.available = True
        #: The torques this tick were the springs' own (``deflecting_torque``), not the
        #: external ones.
        self.dynamic = False
        self._force_used = False
        self._v_cmd = self._v_meas = self._v_up = 0.0
        self._leave = 1.0
        #: Commanded over measured tip speed (at most 1) scaling the shift this tick.
        self.speed_scale = 1.0

    @property
    def blade_offset(self) -> np.ndarray:
        """Estimated true-minus-measured blade tip (3,) [m] for the supervisor's measured-blade
        checks: the estimate itself, not the controller's shift (which carries the margin, the
        limits and the rate limit of the command); unfiltered when the robot reports the
        springs' torque (:attr:`dynamic`)."""
        return self._est_now

    @property
    def blade_offset_covariance(self) -> np.ndarray:
        """Covariance (3, 3) [m^2] of :attr:`blade_offset`, from the compliance's this tick
        (through the springs' torque itself when :attr:`dynamic`); computed when read, never
        by the tick."""
        A = self._A_raw if self.dynamic else self._A
        return A @ self.P[:_NS, :_NS] @ A.T

    @property
    def covariance(self) -> np.ndarray:
        """Covariance (3, 3) [m^2] of :attr:`estimate` (from the compliance's, this tick)."""
        return self._cov

    @property
    def compliance_scale(self) -> np.ndarray:
        """Estimated true / nominal compliance per joint (7,)."""
        return 1.0 + self.x[:_NS]

    @property
    def tracker_offset(self) -> np.ndarray:
        """Estimated tracker offset (3,) [m]."""
        return self.x[_OFF]

    @property
    def tip_offset(self) -> np.ndarray:
        """Estimated tip calibration offset of the tracker (3,) [m], in the tool frame."""
        return self.x[_TIP]

    def report(self) -> dict:
        """For the run summary: the filter's counters and what it identified."""
        return {
            "kind": "tracker",
            "available": self.available,
            "dynamic": self.dynamic,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "dropouts": self.dropouts,
            "too_old": self.too_old,
            "degraded_ticks": self.degraded_ticks,
            "clamped_ticks": self.clamped_ticks,
            "withdrawn": self.withdrawn,
            "compliance_scale": self.compliance_scale.tolist(),
            "tracker_offset_mm": (self.tracker_offset * 1e3).tolist(),
            "tip_offset_mm": (self.tip_offset * 1e3).tolist(),
        }

    def fault(self) -> FaultReport | None:
        """A tracker fault detected since the last call (each reported once)."""
        if self._fault is not None and not self._reported:
            self._reported = True
            return self._fault
        return None

    # -- the loop hook ------------------------------------------------------------------------

    def update(
        self, state_cmd: BladeState, q_meas: np.ndarray, driver: RobotDriver, deflection
    ) -> None:
        """Loop hook (after every measurement): fill ``deflection`` (3,) [m] in place."""
        self._k += 1
        t = self._k * self.dt
        raw = self._torque_terms(state_cmd, driver)
        if raw is None:
            self.available = False
            return
        if self._directions is not None:  # the local normal, and along the cut normal to it
            assert self.along is not None
            self._directions.unit_into(state_cmd.position, self.normal, self.along, True)
        static = self._force_terms(state_cmd, driver) if self.dynamic else None
        self._force_used = static is not None
        meas = self._record(state_cmd, q_meas, raw, static)
        self._read_tracker(t)
        out = self._estimate(raw)
        if self.along is not None:
            self._leave_out_across(state_cmd, out)
        self._check_staleness(t)
        self._shape(out, state_cmd, meas, deflection)

    def _leave_out_across(self, state_cmd: BladeState, out: np.ndarray) -> None:
        """Take from the shift ``out`` the deflection of the force across the kerf (why:
        :meth:`~.compensation.DeflectionCompensator.across_deflection`), low-passed as the
        torque terms are and scaled by the identified compliance: the shift keeps the
        deflection the forces along the cut and the floor normal cause, across the kerf too."""
        torque, across = self.torque, self._across
        assert self.along is not None
        across_kerf(self.normal, self.along, across)
        if not self.dynamic:
            force = torque.force
        elif self._force_used:
            force = self._force.force
        else:
            force = torque.tip_force(state_cmd, torque.tau)
        dq = torque.across_deflection(state_cmd, force, across, self._dq_across_raw)
        filtered = self._dq_across
        if self._k == 1:
            filtered[:] = dq
        else:
            filtered += self.alpha * (dq - filtered)
        scaled = np.add(self.x[:_NS], 1.0, out=self._dq_across_raw)
        scaled *= filtered
        out -= state_cmd.jacobian[:3] @ scaled

    def _torque_terms(self, state_cmd: BladeState, driver: RobotDriver) -> np.ndarray | None:
        """The torque-only deflection (3,) [m] (``torque.dq`` its joint part), from the springs'
        own torque when the driver reports it, else from the external torques; ``None``: no
        torques this tick."""
        torque = self.torque
        J = state_cmd.jacobian[:3]
        if springs_deflection(driver, J, torque.inv_k, torque.tau, torque.dq, torque.raw):
            # The springs' own torque: the deflection they have now (inertia included).
            self.dynamic = True
            return torque.raw
        if driver.external_torque(torque.tau):
            # The tip force through the rigid model: the static deflection it would cause.
            self.dynamic = False
            return torque.estimate(state_cmd, torque.tau)  # torque.dq = c0 * J^T f
        return None

    def _force_terms(self, state_cmd: BladeState, driver: RobotDriver) -> np.ndarray | None:
        """The command's torque terms from the tip force (``FusionSpec.command_from_force``):
        the static deflection (3,) [m] the external torques show (``_force.dq`` its joint
        part), its regressor into ``_A_force``; ``None``: not asked for, or not reported."""
        force = self._force
        if not self.spec.command_from_force or not driver.external_torque(force.tau):
            return None
        raw = force.estimate(state_cmd, force.tau)
        np.multiply(state_cmd.jacobian[:3], force.dq, out=self._A_force)
        return raw

    def _record(
        self,
        state_cmd: BladeState,
        q_meas: np.ndarray,
        raw: np.ndarray,
        static: np.ndarray | None = None,
    ) -> BladeState:
        """The tick's regressors, low-passed, and the ring buffer the tracker's samples are
        compared with; the covariance's drift. The low-passed terms (the command's) come from
        ``static`` (:meth:`_force_terms`) when given, else from ``raw``. Returns the measured
        blade state."""
        np.multiply(state_cmd.jacobian[:3], self.torque.dq, out=self._A_raw)
        cmd_raw, A_cmd = (raw, self._A_raw) if static is None else (static, self._A_force)
        # Low-pass on the torque terms, the regressors and the output alike: the arm's springs
        # and servo do not follow force changes faster than this, and a regressor the tracked
        # deflection cannot follow would bias the identified compliance (errors in variables).
        d0, A, alpha = self._d0, self._A, self.alpha
        if self._k == 1:
            d0[:] = cmd_raw
            A[:] = A_cmd
        else:
            d0 += alpha * (cmd_raw - d0)
            A += alpha * (A_cmd - A)
        meas = self.robot.update_pose(q_meas, self._meas)
        if self._p0 is None:
            self._p0 = meas.position.copy()
        slot = self._k % self._ring_p.shape[0]
        self._ring_p[slot] = meas.position
        self._ring_R[slot] = meas.rotation
        # The regressor the tracked deflection follows: the springs' torque as it is, a static
        # estimate from the tip force low-passed.
        self._ring_d0[slot] = raw if self.dynamic else d0
        self._ring_A[slot] = self._A_raw if self.dynamic else A
        self.P.flat[:: _N + 1] += self._Q_dt
        # A faster low-pass of the same terms: where it puts the push-out lower, the output's
        # normal component follows it (a force drop: the command rises before the blade sinks).
        d0_fast, A_fast = self._d0_fast, self._A_fast
        beta = 1.0 if self._k == 1 else self.alpha_release
        d0_fast += beta * (cmd_raw - d0_fast)
        A_fast += beta * (A_cmd - A_fast)
        return meas

    def _estimate(self, raw: np.ndarray) -> np.ndarray:
        r"""The estimate now (:attr:`_est`; the supervisor's :attr:`_est_now`), its uncertainty
        along the floor normal (:attr:`sigma_normal`), and the shift before its shaping: the
        estimate, its normal part lowered to the fast low-pass's where that is lower, less
        ``margin_sigmas`` :math:`\sigma_n` (the :attr:`_out` buffer)."""
        A = self._A
        est = self._est
        np.matmul(A, self.x[:_NS], out=est)
        est += self._d0
        now = self._est_now  # the supervisor's: unfiltered from the springs' torque
        if self.dynamic:
            np.matmul(self._A_raw, self.x[:_NS], out=now)
            now += raw
        else:
            now[:] = est
        np.matmul(A, self.P[:_NS, :_NS], out=self._AP)
        np.matmul(self._AP, A.T, out=self._cov)
        n = self.normal
        self.sigma_normal = math.sqrt(max(float(n @ self._cov @ n), 0.0))
        out = self._out
        np.matmul(self._A_fast, self.x[:_NS], out=out)
        out += self._d0_fast
        fast_normal = float(out @ n)
        out[:] = est
        margin = self.spec.margin_sigmas * self.sigma_normal
        out += (min(fast_normal - float(est @ n), 0.0) - margin) * n
        return out

    def _shape(
        self, out: np.ndarray, state_cmd: BladeState, meas: BladeState, deflection: np.ndarray
    ) -> None:
        """The shift from the estimate ``out`` (changed): withdrawn while the tracker is lost,
        scaled by the speed, ramped out in a retract, without its part along the cut, the servo
        lag added, limited; ``deflection`` moves toward it at the rate limit."""
        spec, n = self.spec, self.normal
        if self.withdrawn:
            norm = float(np.sqrt(out @ out))
            if norm > 0.0:
                self._withdraw = max(0.0, self._withdraw - spec.withdraw_rate * self.dt / norm)
            out *= self._withdraw
        if spec.speed_scaling:
            out *= self._speed_scale(state_cmd.position, meas.position, deflection)
        if spec.leave_speed > 0.0:
            # Leaving the bone along the normal: the force flips (it now pulls the blade back)
            # and a shift built for the cut would move the command sideways as it does; the
            # shift ramps out at max_rate (and back in when the blade goes down again).
            leaving = self._v_up > spec.leave_speed
            self._leave = ramp(self._leave, leaving, self._max_step, float(np.sqrt(out @ out)))
            if self.servo_lag is None:
                out *= self._leave
            else:  # the normal part only (the servo lag term, module docstring)
                out -= (1.0 - self._leave) * float(out @ n) * n
        if self.along is not None:
            out -= float(out @ self.along) * self.along
        if self.servo_lag is not None:
            out += self._withdraw * self.servo_lag.update(state_cmd, deflection)
        self._limit(out)
        # Rate limit of a deeper command and of a sideways one: the arm cannot follow a force
        # spike, and a command that chases one moves the blade only after the spike ended. A
        # shallower command is never delayed.
        delta = np.subtract(out, deflection, out=out)
        step_n = float(delta @ n)
        delta -= step_n * n
        lateral = float(np.sqrt(delta @ delta))
        if lateral > self._max_step:
            delta *= self._max_step / lateral
        delta += min(step_n, self._max_step) * n
        deflection += delta

    # -- parts --------------------------------------------------------------------------------

    def _read_tracker(self, t: float) -> None:
        spec = self.spec
        z = self._z
        size = self._ring_p.shape[0]
        while True:
            age = self.tracker.poll(z)
            if not age == age:  # NaN: nothing new
                return
            if not np.isfinite(z).all():
                self.dropouts += 1
                continue
            back = age / self.dt
            if not 0.0 <= back <= min(self._k - 1, size - 3):
                self.too_old += 1
                continue
            # Interpolate the ring between the ticks around the sample's instant.
            i = int(back)
            w = back - i
            a, b = (self._k - i) % size, (self._k - i - 1) % size
            p = (1.0 - w) * self._ring_p[a] + w * self._ring_p[b]
            d0 = (1.0 - w) * self._ring_d0[a] + w * self._ring_d0[b]
            H = self._H
            H[:, :_NS] = (1.0 - w) * self._ring_A[a] + w * self._ring_A[b]
            r = p - self._p0
            # -[r]x omega = omega x r
            H[:, _ROT] = (
                (0.0, r[2], -r[1]),
                (-r[2], 0.0, r[0]),
                (r[1], -r[0], 0.0),
            )
            # The tip calibration error turns with the tool (the nearer tick's orientation).
            H[:, _TIP] = self._ring_R[a] if w < 0.5 else self._ring_R[b]
            y = z - p - d0
            nu = y - H @ self.x
            PHt = self.P @ H.T
            S = H @ PHt + self._R
            S_inv = np.linalg.inv(S)
            d2 = float(nu @ S_inv @ nu)
            if not d2 <= spec.gate:
                self.rejected += 1
                self._rejected_run += 1
                if self._rejected_run >= spec.max_rejected and self._fault is None:
                    self.withdrawn = True
                    self._fault = FaultReport(
                        Fault.TRACKER_DISAGREEMENT,
                        f"the tracker and the deflection estimate disagree: "
                        f"{self._rejected_run} samples in a row beyond the gate (last: "
                        f"{np.linalg.norm(nu) * 1e3:.3f} mm off, Mahalanobis distance^2 "
                        f"{d2:.1f} > {spec.gate:g}); compensation withdrawn",
                    )
                continue
            K = PHt @ S_inv
            self.x += K @ nu
            self.P -= K @ PHt.T
            self.P += self.P.T
            self.P *= 0.5
            self.accepted += 1
            self._rejected_run = 0
            self._t_accepted = t

    def _speed_scale(self, p_cmd: np.ndarray, p_meas: np.ndarray, shift: np.ndarray) -> float:
        r"""Commanded over measured tip speed, at most 1 (low-passed, ``speed_filter``); and
        the guarded blade's speed out of the bone (the retract's test, ``leave_speed``).

        A cutting force grows with the blade's speed and vanishes when it stops; the command
        slows down (at the end of a cut, of an insertion) a servo lag before the blade does,
        so the deflection it compensates is scaled down as the command slows, and the blade is
        not left below its target when the force goes. The linear ratio is an upper bound of
        the force's own decrease for any force law :math:`F \propto v^e`, :math:`e \le 1`.

        The retract is told from the guarded blade, the commanded tip shifted by the ``shift``
        it was commanded with (the planned motion), not from the commanded tip: that rises too
        when the shift's normal part shrinks (a force drop, followed at the release filter's
        pace), and taking that for a retract ramped the shift out mid-cut, which raised the
        command further (stress bench cell, 8 mm at 1 mm/s: the shift fell from 0.4 mm to
        0.03 mm and back within a second, twice in the second pass, and the arm swung the
        true blade out of the kerf).
        """
        guarded = np.add(p_cmd, shift, out=self._guarded)
        if self._k == 1:
            self._p_cmd_prev[:] = p_cmd
            self._p_meas_prev[:] = p_meas
            self._p_guarded_prev[:] = guarded
            return 1.0
        beta = self._beta
        v_cmd = float(np.linalg.norm(p_cmd - self._p_cmd_prev)) / self.dt
        v_meas = float(np.linalg.norm(p_meas - self._p_meas_prev)) / self.dt
        v_up = float((guarded - self._p_guarded_prev) @ self.normal) / self.dt
        self._v_up += beta * (v_up - self._v_up)
        self._p_cmd_prev[:] = p_cmd
        self._p_meas_prev[:] = p_meas
        self._p_guarded_prev[:] = guarded
        self._v_cmd += beta * (v_cmd - self._v_cmd)
        self._v_meas += beta * (v_meas - self._v_meas)
        self.speed_scale = min(1.0, self._v_cmd / max(self._v_meas, self.spec.min_speed))
        return self.speed_scale

    def _check_staleness(self, t: float) -> None:
        quiet = t - self._t_accepted
        self.degraded = quiet >= self.spec.stale_after
        if self.degraded:
            self.degraded_ticks += 1
        if quiet >= self.spec.lost_after and self._fault is None:
            self._fault = FaultReport(
                Fault.TRACKER_LOST,
                f"no tracker sample accepted for {quiet:.3f} s (allowed "
                f"{self.spec.lost_after:g} s; {self.dropouts} dropouts, {self.rejected} "
                f"rejected, {self.too_old} too old)",
            )

    def _limit(self, out: np.ndarray) -> None:
        """Normal component <= max_compensation, in-plane norm <= max_lateral (counted)."""
        n = self.normal
        normal = float(out @ n)
        lateral = out - normal * n
        lat = float(np.sqrt(lateral @ lateral))
        clamped = False
        if normal > self.max_compensation:
            normal = self.max_compensation
            clamped = True
        if lat > self.max_lateral:
            lateral *= self.max_lateral / lat
            clamped = True
        if clamped:
            self.clamped_ticks += 1
            np.multiply(n, normal, out=out)
            out += lateral
