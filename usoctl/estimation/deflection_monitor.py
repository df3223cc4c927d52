r"""Deflection monitor: the supervisor guards the estimated true blade, the command is unshifted.

Without compensation the supervisor's measured blade is the forward kinematics of the measured
joints, which an elastic arm reports on the motor side: a blade the cutting force pushes 0.1 mm
out of the kerf looks on the line. Measured on the stress bench cell (``bench/speed_sweep.py``
``off``), the true blade went 0.065-0.155 mm past the keep-out in runs that reported
completed. The monitor gives the supervisor the deflection the joint torques show, every tick,
and leaves the controller's ``deflection`` (the command's shift) at zero: the fixtures still
act on the commanded blade, and the measured-blade checks (``check_blade``, the cell's
``measured_violation_mm``) act on

.. math::  \hat p_{true} = p(q_{meas}) + \hat d.

The estimate :math:`\hat d` [m], from the best torque the driver reports:

1. the springs' own torque :math:`\tau_s` beyond the compensated sag
   (:meth:`~usoctl.drivers.base.RobotDriver.deflecting_torque`): the deflection the joints
   have now, inertia included, :math:`\hat d = -J K^{-1} \tau_s`, unfiltered;
2. otherwise the external torques :math:`\tau_{ext}` through the rigid model: the static
   deflection the tip force causes, :math:`\hat d = J K^{-1} J^T \hat f` with
   :math:`\hat f = -(J J^T + \lambda^2 I)^{-1} J \tau_{ext}`
   (:meth:`~.compensation.DeflectionCompensator.estimate`), low-passed;
3. otherwise nothing: the ticks are counted (``unavailable_ticks``) and the last estimate is
   kept (a driver that never reports torques leaves it at zero: the measured blade, as before).

:math:`J` is the tip's position Jacobian at the commanded configuration and :math:`K` the
nominal joint stiffness [Nm/rad]. The estimate is never clamped: a torque that says the blade
is far off is a fixture violation, a stop, not a number to cut down.
"""

from __future__ import annotations

import math

import numpy as np

from ..drivers.base import RobotDriver
from ..model.blade import BladeState
from ..model.kinematics import RobotModel
from .compensation import DeflectionCompensator, springs_deflection


class DeflectionMonitor:
    """The true blade's deflection for the supervisor only (``loop.compensator``).

    Args:
        robot_model: Kinematics (its ``nq``).
        nominal_stiffness: (n,) joint stiffness [Nm/rad] (the cell's, or ``usoctl identify``'s).
        dt: Control period [s].
        filter_time: Low-pass time constant [s] of the external-torque estimate (0: none).

    Raises:
        ConfigError: a stiffness not (n,) finite positive, ``dt <= 0`` or ``filter_time < 0``.
    """

    def __init__(
        self,
        robot_model: RobotModel,
        nominal_stiffness: np.ndarray,
        dt: float = 1e-3,
        filter_time: float = 0.0,
    ):
        self._static = DeflectionCompensator(
            robot_model, nominal_stiffness, dt, filter_time, max_deflection=math.inf
        )
        n = int(robot_model.nq)
        self._tau = np.zeros(n)
        self._dq = np.zeros(n)
        self._offset = np.zeros(3)
        #: The torques this tick were the springs' own (not the external ones).
        self.dynamic = False
        #: Ticks without any torque from the driver (the last estimate kept).
        self.unavailable_ticks = 0
        #: Largest estimated deflection this run [m].
        self.max_offset = 0.0

    @property
    def blade_offset(self) -> np.ndarray:
        """Estimated true-minus-measured blade tip (3,) [m] (the supervisor's shift)."""
        return self._offset

    @property
    def available(self) -> bool:
        """Every tick so far had torques to estimate from."""
        return self.unavailable_ticks == 0

    def reset(self) -> None:
        """A new run: no estimate, no counts."""
        self._static.reset()
        self._offset[:] = 0.0
        self.dynamic = False
        self.unavailable_ticks = 0
        self.max_offset = 0.0

    def report(self) -> dict:
        """For the run summary: what the monitor saw."""
        return {
            "kind": "monitor",
            "torque": "springs" if self.dynamic else "external",
            "unavailable_ticks": self.unavailable_ticks,
            "max_offset_mm": self.max_offset * 1e3,
        }

    def fault(self) -> None:
        """No fault of its own: the supervisor's measured-blade checks react to the estimate."""
        return None

    def update(
        self, state_cmd: BladeState, q_meas: np.ndarray, driver: RobotDriver, deflection
    ) -> None:
        """Loop hook (after every measurement). ``deflection``, the command's shift, is left
        as it is (zero: this is a monitor, not a compensator)."""
        offset = self._offset
        J, inv_k = state_cmd.jacobian[:3], self._static.inv_k
        if springs_deflection(driver, J, inv_k, self._tau, self._dq, offset):
            self.dynamic = True
        elif driver.external_torque(self._tau):
            self.dynamic = False
            raw = self._static.estimate(state_cmd, self._tau)
            offset += self._static.alpha * (raw - offset)
        else:
            self.unavailable_ticks += 1
            return
        norm = math.sqrt(float(offset @ offset))
        if norm > self.max_offset:
            self.max_offset = norm
