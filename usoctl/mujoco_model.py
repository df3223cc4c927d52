"""The LBR Med 14 + osteotome in MuJoCo (MJCF), for the mink backend and the MuJoCo plant.

The osteotome (handpiece, blade and the ``blade_tip`` site) is attached to the MJCF's flange
body from the tool file, so URDF and MJCF share one tool definition.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from .blade import BladeState
from .errors import ModelError
from .tool import ToolSpec

TIP_SITE = "blade_tip"


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).ravel())
    return quat


def build_model(mjcf: str | Path, tool: ToolSpec) -> mujoco.MjModel:
    """Compile the MJCF with the osteotome attached to its ``flange`` body."""
    try:
        spec = mujoco.MjSpec.from_file(str(mjcf))
    except Exception as e:  # mujoco raises ValueError or its own errors
        raise ModelError(f"cannot load MJCF {str(mjcf)!r}: {e}") from e
    flange = spec.body("flange")
    if flange is None:
        raise ModelError(f"MJCF {str(mjcf)!r} has no body 'flange'")
    tif = tool.tip_in_flange
    quat = _quat_wxyz(tif[:3, :3])
    hp_len, hp_r = tool.handpiece_length, tool.handpiece_radius
    # Handpiece: a cylinder along the flange z axis, carrying the tool's mass.
    flange.add_geom(
        name="handpiece",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[hp_r, hp_len / 2, 0.0],
        pos=[0.0, 0.0, hp_len / 2],
        mass=tool.handpiece_mass,
        rgba=[0.2, 0.4, 0.8, 1.0],
    )
    # Blade: a box ending at the tip frame, along the tip z axis.
    blade_center = tif[:3, 3] - tif[:3, 2] * (tool.blade_length / 2)
    flange.add_geom(
        name="blade",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[tool.blade_width / 2, tool.blade_thickness / 2, tool.blade_length / 2],
        pos=blade_center.tolist(),
        quat=quat.tolist(),
        mass=0.005,
        rgba=[0.8, 0.8, 0.85, 1.0],
    )
    flange.add_site(name=TIP_SITE, pos=tif[:3, 3].tolist(), quat=quat.tolist(), size=[0.001] * 3)
    try:
        return spec.compile()
    except Exception as e:
        raise ModelError(f"cannot compile MJCF {str(mjcf)!r} with the tool: {e}") from e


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
