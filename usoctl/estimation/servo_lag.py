r"""Servo lag across the motion: where the joint servos put the blade off the commanded path.

A joint position servo follows a ramp a constant time behind it: a second-order servo
:math:`\ddot\theta = k_p (u - \theta) - 2\zeta\sqrt{k_p}\,\dot\theta` lags a command moving at
:math:`\dot u` by :math:`T = 2\zeta/\sqrt{k_p}` [s]. When every joint lagged by the same time the
blade would run late along the commanded path, but on it. The joints' lags differ (the LBR's
wrist servos are softer than its base's: 0.045 to 0.089 s in the bench cells), so the lagging
configuration is off the path, across the motion:

.. math::  \Delta x_{lag} = -(I - \hat v \hat v^T)\, J\, \mathrm{diag}(T)\, \dot q,
           \qquad v = J \dot q,

with :math:`J` the tip's position Jacobian at the commanded configuration and :math:`\dot q`
the commanded joint velocity. The part along :math:`\hat v` (the blade late along its path) is
removed; what is left is independent of any common lag (a common :math:`T` gives
:math:`J T \dot q = T v`, which the projection removes), so a command delay shared by the
joints (FRI's) needs no term. Measured on the bench's default cell: the retract at 5 mm/s put
the true blade 0.1188 mm across the line with no force on it, this term predicts 0.1190 mm
(``usoctl run --robot elastic``, seed 0, before this term was in the command).

The estimate is added to the compensators' shift of the commanded blade
(:attr:`~usoctl.control.controller.DiffIKController.deflection`: true minus commanded tip), so
the controller puts the command on the other side of the path by it and the lagging blade lands
on the line. Through the command that would be a loop: the controller's answer moves the
command across the path, a joint velocity the term would see (a common lag :math:`T` on a
shift changing by :math:`\delta` per tick answers :math:`T\delta/dt`, ten times :math:`\delta`
at a 5 ms tick: unstable). So :math:`\dot q` is the *planned* motion's: the command's joint
velocity less the part the shift's own change caused,

.. math::  \dot q = \frac{q_k - q_{k-1}}{dt} + J_6^+ \begin{bmatrix}(s_{k-1} - s_{k-2})/dt
           \\ 0\end{bmatrix},

(:math:`s` the shift each command was computed with, :math:`J_6^+` the damped pseudo-inverse of
the tip's 6 x n Jacobian: the controller holds the blade's orientation while it moves the tip
by the shift). That motion drives a model of each joint's servo (exact per tick), whose error
replaces :math:`\mathrm{diag}(T)\,\dot q` above: the same once the motion is steady, and the
lag's build-up and decay when the motion starts, turns or stops (default bench cell, tracker
mode: the ramp formula put the true blade 0.049 mm across the line at the retract's start, the
model 0.033 mm). The projection is along the modelled servos' tip velocity, which the error
lies along when a motion stops (along the planned velocity, the decaying error of the 20 mm/s
approach left the blade 0.028 mm outside the corridor where the fixtures arm: refused).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from ..errors import ConfigError
from ..model.blade import BladeState


def ramp_lag(kp: np.ndarray, zeta: float) -> np.ndarray:
    r"""Lag of a second-order position servo behind a ramp, per joint (n,) [s]:
    :math:`T = 2\zeta/\sqrt{k_p}` for gains ``kp`` (n,) [1/s^2] and damping ratio ``zeta``."""
    kp = np.asarray(kp, dtype=float)
    if np.any(~np.isfinite(kp)) or np.any(kp <= 0.0) or not (math.isfinite(zeta) and zeta > 0.0):
        raise ConfigError(f"servo gains {kp.tolist()} [1/s^2] must be > 0 and zeta {zeta!r} > 0")
    return 2.0 * float(zeta) / np.sqrt(kp)


class ServoLag:
    r"""The blade's offset across its motion from the joints' servo lags (module docstring).

    Each joint's servo is modelled as the robot's (second order, gains ``kp``, damping ratio
    ``zeta``, the command held over a tick), driven by the planned joint motion; its error
    :math:`e_j = u_j - \theta_j` (the ramp lag :math:`T_j \dot u_j` once the motion is steady,
    and its build-up and decay when the motion starts, turns or stops) gives the offset
    :math:`-(I - \hat v \hat v^T) J e`, with :math:`\hat v` the direction the modelled servos
    move the tip (which the error lies along when the motion stops, unlike the planned one's).

    Args:
        kp: (n,) servo gains [1/s^2] (:math:`\omega_n = \sqrt{k_p}`).
        zeta: Servo damping ratio.
        dt: Control period [s] (the command is held over it).
        min_speed: Tip speed [m/s] below which the direction of motion is not trusted: the
            projection is :math:`v v^T / (v^T v + v_{min}^2)`.
        damping: :math:`\lambda` of the damped pseudo-inverse of the 6 x n Jacobian [m].

    Raises:
        ConfigError: gains not (n,) finite > 0, ``zeta <= 0``, ``dt <= 0`` or
            ``min_speed <= 0``.
    """

    def __init__(
        self,
        kp: np.ndarray,
        zeta: float,
        dt: float,
        min_speed: float = 1e-4,
        damping: float = 1e-4,
    ):
        kp = np.asarray(kp, dtype=float)
        #: Each joint's lag behind a ramp (n,) [s].
        self.lag = ramp_lag(kp, zeta)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ConfigError(f"servo lag: dt {dt!r} s must be > 0")
        if not (math.isfinite(min_speed) and min_speed > 0.0):
            raise ConfigError(f"servo lag min_speed {min_speed!r} m/s must be > 0")
        self.dt = float(dt)
        self.min_speed2 = float(min_speed) ** 2
        self.damping2 = float(damping) ** 2
        n = kp.size
        # Exact discretisation of each joint's servo, zero-order hold on the command u:
        # [theta, theta'] <- Ad [theta, theta'] + Bd u.
        self._Ad = np.zeros((4, n))
        self._Bd = np.zeros((2, n))
        for j in range(n):
            w = math.sqrt(kp[j])
            A = np.array([[0.0, 1.0], [-kp[j], -2.0 * zeta * w]])
            Ad = scipy.linalg.expm(A * dt)
            self._Ad[:, j] = Ad.ravel()
            self._Bd[:, j] = np.linalg.solve(A, (Ad - np.eye(2)) @ np.array([0.0, kp[j]]))
        self._shift_prev = np.zeros(3)
        self._twist = np.zeros(6)
        self._A = np.zeros((6, 6))
        self._y = np.zeros(6)
        self._q_prev = np.zeros(n)
        self._step = np.zeros(n)
        self._tmp = np.zeros(n)
        self._term = np.zeros(n)
        self._v = np.zeros(3)
        #: The planned joint command the model follows (n,) [rad] (from 0 at the start).
        self.planned = np.zeros(n)
        #: The modelled servo's position (n,) [rad] and velocity (n,) [rad/s].
        self.theta = np.zeros(n)
        self.theta_rate = np.zeros(n)
        #: Planned joint velocity this tick (n,) [rad/s].
        self.velocity = np.zeros(n)
        #: The modelled servo error (n,) [rad].
        self.error = np.zeros(n)
        #: This tick's offset (3,) [m]: true minus commanded tip across the motion.
        self.offset = np.zeros(3)
        self._ticks = 0

    def reset(self) -> None:
        """A new run: at rest."""
        for a in (self.planned, self.theta, self.theta_rate, self.velocity, self.error):
            a[:] = 0.0
        self.offset[:] = 0.0
        self._ticks = 0

    def update(self, state_cmd: BladeState, shift: np.ndarray) -> np.ndarray:
        """The offset (3,) [m] after the command ``state_cmd`` (its ``q`` and Jacobian),
        computed with the shift ``shift`` (3,) [m] (the controller's ``deflection`` before
        this tick's update)."""
        q = state_cmd.q
        if self._ticks == 0:
            self._q_prev[:] = q
            self._shift_prev[:] = shift
        self._ticks += 1
        step = np.subtract(q, self._q_prev, out=self._step)
        self._q_prev[:] = q
        # The joint motion the shift's own change caused, J6^+ [ds; 0], added back: the model
        # follows the planned motion, not the answer to its own offset.
        twist = self._twist
        np.subtract(shift, self._shift_prev, out=twist[:3])
        self._shift_prev[:] = shift
        J6 = state_cmd.jacobian
        A = np.matmul(J6, J6.T, out=self._A)
        A.flat[::7] += self.damping2
        self._y[:] = np.linalg.solve(A, twist)
        step += np.matmul(self._y, J6, out=self._tmp)
        self.planned += step
        np.multiply(step, 1.0 / self.dt, out=self.velocity)
        self._servo_step()
        e = np.subtract(self.planned, self.theta, out=self.error)
        J = J6[:3]
        v = np.matmul(J, self.theta_rate, out=self._v)  # where the lagging blade heads
        off = np.matmul(J, e, out=self.offset)
        off *= -1.0
        off -= (float(off @ v) / (float(v @ v) + self.min_speed2)) * v
        return off

    def _servo_step(self) -> None:
        """One tick of the modelled servos toward :attr:`planned`."""
        Ad, Bd, th, rate = self._Ad, self._Bd, self.theta, self.theta_rate
        tmp, term = self._tmp, self._term
        np.multiply(Ad[2], th, out=tmp)  # theta' <- a21 theta + a22 theta' + b2 u
        th *= Ad[0]  # theta <- a11 theta + a12 theta' + b1 u
        th += np.multiply(Ad[1], rate, out=term)
        th += np.multiply(Bd[0], self.planned, out=term)
        rate *= Ad[3]
        rate += tmp
        rate += np.multiply(Bd[1], self.planned, out=term)
