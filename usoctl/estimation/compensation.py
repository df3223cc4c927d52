r"""Deflection compensation: keep the *true* blade on the line although the joints are elastic.

A real LBR's joints are elastic (harmonic drives): the few newtons of an ultrasonic blade push
the tip off by a tenth of a millimetre. The robot reports the external joint torques (FRI's
estimate :math:`\tau_{ext} = \tau_{msr} - \tau_{model}`, which at rest is :math:`-J^T f` for a
force :math:`f` on the blade). From them, every tick:

1. blade force, least squares through the tip's position Jacobian :math:`J` (3 x n) at the
   commanded configuration (a damped pseudo-inverse of :math:`J^T`):
   :math:`\hat f = -(J J^T + \lambda^2 I)^{-1} J \tau_{ext}`;
2. joint deflections from the *nominal* stiffness :math:`K` (the controller does not know the
   true one): :math:`\Delta q = K^{-1} J^T \hat f` (= :math:`-K^{-1}\tau_{ext}` projected on
   the torques a tip force can cause);
3. tip deflection :math:`\Delta x = J \Delta q` (true tip minus commanded tip, base frame),
   optionally low-pass filtered (first order, time constant ``filter_time``).

The command's shift is that of the force less its part across the kerf, :math:`a = n \times t`
for the floor normal :math:`n` and the cut's direction :math:`t`
(:meth:`DeflectionCompensator.across_deflection`: in the kerf that part is the walls' reaction
or the drag of the blade's own sideways motion, a damper the shift would cancel), without its
component along the cut, ramped out in a retract and scaled down while the planned motion slows
(:func:`slowdown_scale`); the supervisor's estimate is the whole force's.

:class:`DeflectionCompensator` writes :math:`\Delta x` into the controller's
:attr:`~usoctl.control.controller.DiffIKController.deflection`, so the task and the fixtures
act on the commanded blade shifted by it: the controller moves the command so that the
estimated true blade stays on the line and above the floor. The supervisor's measured blade is
shifted by :attr:`DeflectionCompensator.blade_offset`: the same estimate unclamped, or, when the
driver reports the springs' own torque, the deflection as it is,
:math:`-J K^{-1} \tau_{springs}`. Install it as
``loop.compensator`` (off unless installed; the bench cell's ``[compensation] enabled``
switches it in the bench).
"""

from __future__ import annotations

import math

import numpy as np

from ..drivers.base import RobotDriver
from ..errors import ConfigError
from ..geometry.path import SurfacePath
from ..model.blade import BladeState
from ..model.cell import GuardSpec
from ..model.kinematics import RobotModel
from ..plan import Plan
from .cut_frame import CutDirections
from .servo_lag import ServoLag


def springs_deflection(
    driver: RobotDriver,
    jacobian: np.ndarray,
    inv_k: np.ndarray,
    tau: np.ndarray,
    dq: np.ndarray,
    out: np.ndarray,
) -> bool:
    r"""The deflection the joints have now, from the springs' own torque, when the driver
    reports it (:meth:`~usoctl.drivers.base.RobotDriver.deflecting_torque`):
    :math:`\Delta q = -K^{-1} \tau_s`, :math:`\Delta x = J \Delta q`.

    Args:
        driver: The robot.
        jacobian: (3, n) tip position Jacobian at the commanded configuration.
        inv_k: (n,) joint compliance :math:`K^{-1}` [rad/Nm].
        tau: (n,) buffer, filled with :math:`\tau_s` [Nm].
        dq: (n,) buffer, filled with :math:`\Delta q` [rad].
        out: (3,) filled with :math:`\Delta x` [m] (true minus measured tip).

    Returns:
        False (nothing written but ``tau``) when the driver does not report the springs' torque.
    """
    if not driver.deflecting_torque(tau):
        return False
    np.multiply(tau, -inv_k, out=dq)
    np.matmul(jacobian, dq, out=out)
    return True


def ramp(value: float, down: bool, max_step: float, size: float) -> float:
    """A factor ``value`` of a shift of norm ``size`` [m], one tick toward 0 when ``down``,
    else toward 1 (clipped to [0, 1]), so that the shift changes by at most ``max_step`` [m]
    (at once when ``size`` is 0)."""
    step = max_step / size if size > 0.0 else 1.0
    return max(0.0, value - step) if down else min(1.0, value + step)


#: Planned speed added to both sides of :func:`slowdown_scale`'s ratio [m/s]: at rest the
#: scale returns to 1 (a static force stays compensated).
SLOWDOWN_MIN_SPEED = 1e-4


def slowdown_scale(v_plan: float, v_lagged: float) -> float:
    r"""The factor (at most 1) of the shift while the planned motion slows down:
    :math:`s = \min(1, (v + v_0) / (\bar v + v_0))`, :math:`v` the planned (guarded blade's)
    speed, :math:`\bar v` its first-order low-pass over the command's lag,
    :math:`v_0` = :data:`SLOWDOWN_MIN_SPEED`.

    The cutting force goes with the blade's speed, and the blade follows the plan a command
    lag late: when the plan slows (the end of an insertion, of a cut), the force the shift was
    built for has dropped by the time the command reaches the blade, which springs past its
    target unless the shift drops in time. The linear ratio is an upper bound of the force's
    own decrease for any force law :math:`F \propto v^e`, :math:`e \le 1`; it never
    deepens the command (:math:`s \le 1`). Stress bench cell, torque mode, 4 mm at 1 mm/s,
    seed 1: the true blade 0.063 mm below the floor at the first insertion's end without it,
    0.021 mm with it.
    """
    return min(1.0, (v_plan + SLOWDOWN_MIN_SPEED) / (v_lagged + SLOWDOWN_MIN_SPEED))


def across_kerf(normal: np.ndarray, along: np.ndarray, out: np.ndarray) -> np.ndarray:
    """The unit direction across the kerf, ``normal`` x ``along`` normalised, into ``out``."""
    out[0] = normal[1] * along[2] - normal[2] * along[1]
    out[1] = normal[2] * along[0] - normal[0] * along[2]
    out[2] = normal[0] * along[1] - normal[1] * along[0]
    out /= float(np.sqrt(out @ out))
    return out


def _unit_or_none(vector: np.ndarray | None, name: str) -> np.ndarray | None:
    """A copy of ``vector`` checked to be a (3,) unit vector (``None`` stays ``None``)."""
    if vector is None:
        return None
    v = np.asarray(vector, dtype=float)
    if v.shape != (3,) or not abs(float(np.linalg.norm(v)) - 1.0) < 1e-6:
        raise ConfigError(f"{name} must be a (3,) unit vector, got {v!r}")
    return v.copy()


def _release_gain(release_filter: float | None, filter_time: float, dt: float) -> float | None:
    """The per-tick gain of the release low-pass (``None``: none), checked <= filter_time."""
    if release_filter is None:
        return None
    if not 0.0 <= release_filter <= filter_time:
        raise ConfigError(
            f"release_filter {release_filter!r} s must be in [0, filter_time = {filter_time!r} s]"
        )
    return 1.0 if release_filter == 0.0 else dt / (release_filter + dt)


class DeflectionCompensator:
    r"""Estimates the true-blade deflection from the external joint torques.

    Args:
        robot_model: Kinematics (only its ``nq`` is used: the Jacobian comes with the state).
        nominal_stiffness: (n,) nominal joint stiffness [Nm/rad].
        dt: Control period [s] (for the filter).
        filter_time: Low-pass time constant [s]; 0 for none.
        damping: :math:`\lambda` of the damped pseudo-inverse [m] (regularises J J^T near
            singular poses; 1e-4 m is far below the LBR's ~1 m lever arms).
        max_deflection: Clamp of :math:`|\Delta x|` [m] (a bad torque reading cannot move the
            blade by more than this): the cell's ``max_compensation_mm``, the commanded
            blade's hard limit below the floor. The ticks it clamps are counted
            (:attr:`clamped_ticks`), never silent.
        floor_normal: (3,) unit normal of the depth floor, out of the bone (``None``: no
            retract ramp). With it, while the commanded tip leaves the bone along it faster
            than ``leave_speed`` (a retract; low-passed over ``speed_filter``), the shift ramps
            out at ``max_rate`` [m/s], and back in when the command goes down again: leaving
            the bone the force flips and pulls the blade back, and a shift built for the cut
            moves the command sideways as it does, swinging the elastic arm out of the kerf
            (default bench cell, 8 mm at 3 mm/s: the true blade 0.101 mm past the keep-out in
            the retract without the ramp).
        cut_direction: (3,) unit direction of a straight cut (``None``: keep every
            component): the shift's component along it is removed. The drag along the line
            does not move the kerf; compensated, the command leads the blade, and the blade
            springs past the line's end when the force goes (default bench cell, 8 mm at
            3 mm/s: 0.101 mm past the keep-out at the start of the last retract).
        leave_speed: [m/s], see ``floor_normal``.
        max_rate: [m/s], see ``floor_normal``.
        speed_filter: [s], see ``floor_normal``.
        release_filter: A faster low-pass [s] (at most ``filter_time``; ``None``: none, the
            normal component as filtered). With it and ``floor_normal``, the shift's normal
            component is the lower of the two filters' (the tracker filter's rule): a force
            drop lets the blade sink at once, so the command rises at the fast pace, while a
            spike pushes it down only at the slow one.
        cut_path: The cut path (``None``: the constant directions above). Along a curved one
            ``floor_normal`` and ``cut_direction`` are the path's normal and tangent at the
            foot of the commanded tip, every tick (:class:`~.cut_frame.CutDirections`; given,
            they are the entry's): the shift loses its component along the path there too
            (without: the S-curve's blade 0.057 mm past the path's end in the retract, torque
            mode, default bench cell).
        command_lag: How long a command takes to move the blade [s] (the joints' servo lag
            plus the command delay; 0: no slowdown scale): while the planned motion slows, the
            shift is scaled by :func:`slowdown_scale` (needs ``floor_normal``).
        servo_lag: The joints' servo lag (:class:`~.servo_lag.ServoLag`; ``None``: none): its
            offset across the motion is added to the shift after the retract ramp (the lag
            grows in the retract, where the force's shift ramps out), along the cut too (the
            blade late at the line's end), and the sum is held to ``max_deflection`` (counted
            as clamped). With it a retract ramps out only the shift's normal part (the command
            moves across the line on purpose then; default bench cell, 3 mm/s: the true blade
            at most 0.022 / 0.041 mm across the line at 4 / 8 mm, 0.033 / 0.058 mm with the
            whole shift ramped out).
    """

    def __init__(
        self,
        robot_model: RobotModel,
        nominal_stiffness: np.ndarray,
        dt: float = 1e-3,
        filter_time: float = 0.0,
        damping: float = 1e-4,
        max_deflection: float = GuardSpec.max_compensation,
        floor_normal: np.ndarray | None = None,
        leave_speed: float = 0.5e-3,
        max_rate: float = 2e-3,
        speed_filter: float = 0.03,
        cut_direction: np.ndarray | None = None,
        release_filter: float | None = None,
        servo_lag: ServoLag | None = None,
        cut_path: SurfacePath | None = None,
        command_lag: float = 0.0,
    ):
        n = int(robot_model.nq)
        k = np.asarray(nominal_stiffness, dtype=float)
        if k.shape != (n,) or np.any(~np.isfinite(k)) or np.any(k <= 0.0):
            raise ConfigError(f"nominal stiffness must be ({n},) positive [Nm/rad], got {k!r}")
        if not dt > 0.0 or filter_time < 0.0:
            raise ConfigError(f"need dt > 0 s and filter_time >= 0 s, got {dt!r}, {filter_time!r}")
        self.inv_k = 1.0 / k
        self.alpha = 1.0 if filter_time == 0.0 else dt / (filter_time + dt)
        self.alpha_release = _release_gain(release_filter, filter_time, dt)
        self._fast = np.zeros(3)
        self.damping2 = float(damping) ** 2
        if not max_deflection >= 0.0:
            raise ConfigError(f"max_deflection {max_deflection!r} m must be >= 0")
        self.max_deflection = float(max_deflection)
        self.normal = _unit_or_none(floor_normal, "floor_normal")
        if self.normal is not None and not (
            leave_speed > 0.0 and max_rate > 0.0 and speed_filter >= 0.0
        ):
            raise ConfigError(
                f"need leave_speed > 0, max_rate > 0 [m/s] and speed_filter >= 0 [s], got "
                f"{leave_speed!r}, {max_rate!r}, {speed_filter!r}"
            )
        self.along = _unit_or_none(cut_direction, "cut_direction")
        #: Along a curved path: the directions at the commanded tip, every tick (``None``:
        #: the constant ``floor_normal`` and ``cut_direction``).
        self._directions = self._path_directions(cut_path)
        self.leave_speed, self.max_rate = float(leave_speed), float(max_rate)
        self._beta = 1.0 if speed_filter == 0.0 else dt / (speed_filter + dt)
        self.dt = float(dt)
        if not (math.isfinite(command_lag) and command_lag >= 0.0):
            raise ConfigError(f"command_lag {command_lag!r} s must be finite and >= 0")
        self._gamma = 0.0 if command_lag == 0.0 else dt / (command_lag + dt)
        if servo_lag is not None and servo_lag.lag.shape != (n,):
            raise ConfigError(f"servo lag of {servo_lag.lag.size} joints for a {n}-joint arm")
        #: The servo lag term of the shift (``None``: none).
        self.servo_lag = servo_lag
        self._allocate(n)

    def _allocate(self, n: int) -> None:
        """The per-run state and the per-tick buffers (no allocation in the tick)."""
        #: The shift's retract ramp: 1 in the bone, 0 once ramped out.
        self.leave = 1.0
        #: The slowdown scale of the shift this tick (:func:`slowdown_scale`).
        self.slowdown = 1.0
        self._v_plan = 0.0
        self._v_lagged = 0.0
        self._filtered = np.zeros(3)
        self._p_prev = np.zeros(3)
        self._guarded = np.zeros(3)
        self._step_cmd = np.zeros(3)
        self._shift_prev = np.zeros(3)
        self._v_up = 0.0
        self._ticks = 0
        #: Ticks whose estimate was clamped to :attr:`max_deflection`.
        self.clamped_ticks = 0
        self.tau = np.zeros(n)
        #: Latest blade force estimate (3,) [N], base frame.
        self.force = np.zeros(3)
        #: Latest joint deflection estimate (n,) [rad].
        self.dq = np.zeros(n)
        #: Latest unfiltered tip deflection (3,) [m] (clamped to :attr:`max_deflection`).
        self.raw = np.zeros(3)
        #: The same before the clamp (3,) [m].
        self.unclamped = np.zeros(3)
        self._A = np.zeros((3, 3))
        self._across = np.zeros(3)
        self._dq_across = np.zeros(n)
        self.available = True
        # The supervisor's estimate: the springs' own torque when the driver reports it, else
        # the external-torque estimate filtered as the command's, never clamped.
        self._offset = np.zeros(3)
        self._tau_springs = np.zeros(n)
        self._dq_springs = np.zeros(n)
        #: The supervisor's estimate came from the springs' own torque this tick.
        self.dynamic = False

    @classmethod
    def for_plan(
        cls,
        robot_model: RobotModel,
        plan: Plan,
        stiffness: np.ndarray,
        dt: float,
        max_compensation: float,
        filter_time: float = 0.0,
        servo_lag: ServoLag | None = None,
        release_filter: float | None = None,
        command_lag: float = 0.0,
    ) -> DeflectionCompensator:
        """The compensator of a cut: its floor's normal and its direction (along a curved path
        the local ones at the commanded tip, every tick), the tick [s], the commanded blade's
        limit below the floor [m] (``max_compensation_mm``), the filters [s], the joints'
        servo lag and the command's lag [s] (``command_lag``); what
        :meth:`usoctl.Cut.torque_compensation` and ``usoctl run --robot elastic
        --compensation torque`` build."""
        frame = plan.plan_frame
        return cls(
            robot_model,
            stiffness,
            dt=dt,
            filter_time=filter_time,
            max_deflection=max_compensation,
            floor_normal=frame[:3, 2],
            cut_direction=frame[:3, 0],
            servo_lag=servo_lag,
            release_filter=release_filter,
            cut_path=plan.cut_path,
            command_lag=command_lag,
        )

    def reset(self) -> None:
        """A new run: no estimate, no counts."""
        if self.servo_lag is not None:
            self.servo_lag.reset()
        self.force[:] = 0.0
        self.dq[:] = 0.0
        self.raw[:] = 0.0
        self.unclamped[:] = 0.0
        self._offset[:] = 0.0
        self.dynamic = False
        self.leave = 1.0
        self.slowdown = 1.0
        self._v_plan = self._v_lagged = 0.0
        self._filtered[:] = 0.0
        self._v_up = 0.0
        self._ticks = 0
        self.clamped_ticks = 0
        self.available = True

    def tip_force(self, state: BladeState, tau: np.ndarray) -> np.ndarray:
        r"""The blade force (3,) [N] the joint torques ``tau`` show at ``state`` (the damped
        least squares :math:`\hat f = -(J J^T + \lambda^2 I)^{-1} J \tau`), into
        :attr:`force`."""
        J = state.jacobian[:3]
        A = self._A
        np.matmul(J, J.T, out=A)
        A.flat[::4] += self.damping2
        np.negative(np.linalg.solve(A, J @ tau), out=self.force)
        return self.force

    def across_deflection(
        self, state: BladeState, force: np.ndarray, across: np.ndarray, dq: np.ndarray
    ) -> np.ndarray:
        r"""The joint deflection (n,) [rad] the part of ``force`` [N] across the kerf causes,
        :math:`\Delta q_a = K^{-1} J^T a\,(a^T f)` for the unit ``across`` :math:`a`, into
        ``dq``.

        The command leaves this part out (:meth:`estimate`'s ``across``). In the kerf a force
        across it is the walls' reaction or, in the bench's force law (a drag against the blade's
        velocity), the drag of the blade's own sideways motion: a damper. Compensated, the
        command moves with that motion, i.e. cancels the damping: stress bench cell, 8 mm at
        1 mm/s, tracker mode, the sideways force swung +-10 to 50 N with the arm's ringing
        and the command with it, and the true blade left the kerf (0.14 mm across the line).
        The deflection across the kerf that the forces *along* the cut and the floor normal
        cause through the arm's compliance stays compensated.
        """
        J = state.jacobian[:3]
        np.matmul(across, J, out=dq)
        dq *= self.inv_k
        dq *= float(force @ across)
        return dq

    def estimate(
        self, state: BladeState, tau_ext: np.ndarray, across: np.ndarray | None = None
    ) -> np.ndarray:
        """Unfiltered tip deflection (3,) [m] for external torques ``tau_ext`` at ``state``,
        clamped to :attr:`max_deflection`; with ``across`` (a unit vector), that of the force
        less its part along it (the command's, :meth:`across_deflection`). :attr:`dq` and
        :attr:`unclamped` are the whole force's."""
        J = state.jacobian[:3]
        self.tip_force(state, tau_ext)
        np.multiply(self.inv_k, self.force @ J, out=self.dq)
        np.matmul(J, self.dq, out=self.unclamped)
        self.raw[:] = self.unclamped
        if across is not None:
            self.across_deflection(state, self.force, across, self._dq_across)
            self.raw -= J @ self._dq_across
        norm = float(np.sqrt(self.raw @ self.raw))
        if norm > self.max_deflection:
            self.raw *= self.max_deflection / norm if norm > 0.0 else 0.0
            self.clamped_ticks += 1
        return self.raw

    @property
    def blade_offset(self) -> np.ndarray:
        """Estimated true-minus-measured blade tip (3,) [m] for the supervisor's measured-blade
        checks: from the springs' own torque when the driver reports it
        (:meth:`~usoctl.drivers.base.RobotDriver.deflecting_torque`: the deflection as it is,
        inertia included), else the external-torque estimate filtered as the command's shift;
        never clamped (a clamp would hide from the supervisor the deflection it cut off)."""
        return self._offset

    def report(self) -> dict:
        """For the run summary: what the compensator did."""
        return {
            "kind": "torque",
            "available": self.available,
            "clamped_ticks": self.clamped_ticks,
            "supervised_with": "springs" if self.dynamic else "external",
        }

    def fault(self) -> None:
        """The torques alone raise no fault of their own (the supervisor guards the force)."""
        return None

    def update(
        self, state_cmd: BladeState, q_meas: np.ndarray, driver: RobotDriver, deflection
    ) -> None:
        """Loop hook: fill ``deflection`` (3,) in place (kept when no torques are reported),
        and the supervisor's :attr:`blade_offset`."""
        self.dynamic = springs_deflection(
            driver,
            state_cmd.jacobian[:3],
            self.inv_k,
            self._tau_springs,
            self._dq_springs,
            self._offset,
        )
        if not driver.external_torque(self.tau):
            self.available = False
            return
        if self._directions is not None:
            assert self.normal is not None and self.along is not None
            self._directions.unit_into(state_cmd.position, self.normal, self.along, False)
        across = None
        if self.normal is not None and self.along is not None:
            across = across_kerf(self.normal, self.along, self._across)
        raw = self.estimate(state_cmd, self.tau, across)
        self._shift_prev[:] = deflection  # what this command was computed with
        if self._ticks == 0:
            self._filtered[:] = deflection  # a run may start from a given shift
            self._fast[:] = deflection
        self._ticks += 1
        filtered = self._filtered
        filtered += self.alpha * (raw - filtered)
        if not self.dynamic:
            self._offset += self.alpha * (self.unclamped - self._offset)
        deflection[:] = filtered
        if self.alpha_release is not None and self.normal is not None:
            fast = self._fast
            fast += self.alpha_release * (raw - fast)
            lower = float(fast @ self.normal) - float(filtered @ self.normal)
            if lower < 0.0:
                deflection += lower * self.normal
        if self.along is not None:
            deflection -= float(deflection @ self.along) * self.along
        if self.normal is not None:
            keep = self._retract_ramp(state_cmd.position, deflection)
            if self._gamma > 0.0:
                self._v_lagged += self._gamma * (self._v_plan - self._v_lagged)
                self.slowdown = slowdown_scale(self._v_plan, self._v_lagged)
                deflection *= self.slowdown
            if self.servo_lag is None:
                deflection *= keep
            else:  # the normal part only (see servo_lag)
                deflection -= (1.0 - keep) * float(deflection @ self.normal) * self.normal
        if self.servo_lag is not None:
            deflection += self.servo_lag.update(state_cmd, self._shift_prev)
            norm = float(np.sqrt(deflection @ deflection))
            if norm > self.max_deflection:
                deflection *= self.max_deflection / norm
                self.clamped_ticks += 1

    def _path_directions(self, cut_path: SurfacePath | None) -> CutDirections | None:
        if cut_path is None or not cut_path.curved:
            return None
        if self.normal is None or self.along is None:
            raise ConfigError("a curved cut_path needs floor_normal and cut_direction")
        return CutDirections(cut_path)

    def _retract_ramp(self, p_cmd: np.ndarray, shift: np.ndarray) -> float:
        """The factor (0 to 1) of the shift this tick: ramped out at ``max_rate`` while the
        guarded blade (the commanded tip shifted by the shift it was commanded with: the
        planned motion) leaves the bone along the floor normal faster than ``leave_speed``.

        Not the commanded tip alone: that rises too when the shift's normal part shrinks (a
        force drop, followed at the release filter's pace), and taking that for a retract
        ramped the shift out mid-cut, which raised the command further (stress bench cell,
        8 mm at 3 mm/s, torque mode: the shift collapsed from 0.15 mm to 0 four times in one
        pass, and the arm swung the true blade out of the kerf in the next insertion).
        """
        assert self.normal is not None
        guarded = np.add(p_cmd, self._shift_prev, out=self._guarded)
        if self._ticks > 1:
            step_cmd = np.subtract(guarded, self._p_prev, out=self._step_cmd)
            v_up = float(step_cmd @ self.normal) / self.dt
            self._v_up += self._beta * (v_up - self._v_up)
            self._v_plan = float(np.sqrt(step_cmd @ step_cmd)) / self.dt
        self._p_prev[:] = guarded
        size = float(np.sqrt(shift @ shift))
        self.leave = ramp(self.leave, self._v_up > self.leave_speed, self.max_rate * self.dt, size)
        return self.leave
