"""The MuJoCo plant: rigid-body dynamics with a position servo per joint.

The joints are driven by a decoupling position servo (computed torque, as a KUKA controller
does in spirit): tau = M(q) (w^2 (q_cmd - q) - 2 zeta w qdot) + bias(q, qdot), so every joint's
error obeys e'' + 2 zeta w e' + w^2 e = q_cmd'' with w = 2 pi ``bandwidth_hz``. The bandwidth
is finite, so the measured position lags the command (by about 2 zeta / w times the joint
velocity).
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..model.cell import CellSpec
from ..model.mjcf import build_model
from ..model.tool import ToolSpec
from .base import RobotDriver


class MujocoPlant(RobotDriver):
    """Simulated LBR Med 14 in MuJoCo with per-joint position servos.

    Args:
        cell: Cell spec (MJCF path, servo bandwidth and damping).
        tool: The osteotome (its mass loads the wrist).
        substeps_per_ms: Physics steps per millisecond of command time.
    """

    name = "mujoco"

    def __init__(self, cell: CellSpec, tool: ToolSpec, substeps_per_ms: int = 2):
        self.model = build_model(cell.mjcf, tool)
        self.model.opt.timestep = 1e-3 / substeps_per_ms
        self.data = mujoco.MjData(self.model)
        self.bandwidth_hz = cell.servo_bandwidth_hz
        self.zeta = cell.servo_damping_ratio
        n = self.model.nv
        self._kp = np.zeros(n)
        self._kd = np.zeros(n)
        self._q_cmd = np.zeros(n)
        self._mass = np.zeros((n, n))

    def start(self, q0: np.ndarray) -> np.ndarray:
        self.data.qpos[:] = q0
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        omega = 2.0 * np.pi * self.bandwidth_hz
        self._kp[:] = omega**2
        self._kd[:] = 2.0 * self.zeta * omega
        self._q_cmd[:] = q0
        return self.data.qpos.copy()

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        self._q_cmd[:] = q_cmd
        steps = max(1, round(dt / self.model.opt.timestep))
        d = self.data
        for _ in range(steps):
            # mj_step1 computes M(q) and qfrc_bias at this state; apply the servo torque and
            # integrate with mj_step2.
            mujoco.mj_step1(self.model, d)
            mujoco.mj_fullM(self.model, d, self._mass)
            accel = self._kp * (self._q_cmd - d.qpos) - self._kd * d.qvel
            d.qfrc_applied[:] = self._mass @ accel + d.qfrc_bias
            mujoco.mj_step2(self.model, d)

    def measured(self, out: np.ndarray) -> np.ndarray:
        out[:] = self.data.qpos
        return out
