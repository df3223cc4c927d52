"""Tip pose and Jacobian from the MuJoCo model: the reference for the Pinocchio kinematics.

Fills the same :class:`~usoctl.model.blade.BladeState` as
:class:`~usoctl.model.kinematics.RobotModel`, so that tests compare the two libraries value by
value and the mink backend feeds the fixtures from MuJoCo.
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..errors import ModelError
from .blade import BladeState
from .mjcf import TIP_SITE


class MujocoKinematics:
    """Tip pose and Jacobian from the MJCF model (the reference for the URDF model)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData | None = None):
        self.model = model
        self.data = data if data is not None else mujoco.MjData(model)
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TIP_SITE)
        if self.site_id < 0:
            raise ModelError(f"MJCF model has no site {TIP_SITE!r}")
        self.nq = model.nq
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def update(self, q: np.ndarray, state: BladeState) -> BladeState:
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)  # mj_jacSite needs it after mj_kinematics
        return self.read(state)

    def read(self, state: BladeState) -> BladeState:
        """Fill ``state`` from the data's current kinematics (mj_kinematics + mj_comPos done)."""
        q = self.data.qpos
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site_id)
        state.q[:] = q
        state.position[:] = self.data.site_xpos[self.site_id]
        state.rotation[:] = self.data.site_xmat[self.site_id].reshape(3, 3)
        state.jacobian[:3] = self._jacp
        state.jacobian[3:] = self._jacr
        return state

    def state(self, q: np.ndarray) -> BladeState:
        return self.update(np.asarray(q, dtype=float), BladeState(self.nq))
