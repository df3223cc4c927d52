"""The LBR Med 14 + osteotome as a MuJoCo model (MJCF), for the mink backend and the plants.

The osteotome (handpiece, blade and the ``blade_tip`` site) is attached to the MJCF's flange
body from the tool file, so URDF and MJCF share one tool definition.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from ..errors import ModelError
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
