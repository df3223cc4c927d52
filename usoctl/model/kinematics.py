"""Kinematics of the LBR Med 14 with the osteotome, from the URDF (Pinocchio).

The tip frame ``blade_tip`` is added to the URDF model from the tool file's ``tip_in_flange``,
so that a new tip calibration changes the kinematics without touching the URDF.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import ModelError
from .blade import BladeState
from .cell import CellSpec, load_cell
from .tool import ToolSpec, load_tool

TIP_FRAME = "blade_tip"
FLANGE_FRAME = "flange"


class RobotModel:
    """LBR Med 14 + osteotome kinematics (Pinocchio).

    Args:
        urdf: Path of the robot URDF (must have a ``flange`` frame).
        tool: The osteotome; its ``tip_in_flange`` defines the ``blade_tip`` frame.
        cell: The cell (home pose, limit margin, velocity scale); ``None`` for the shipped one.

    Attributes:
        nq: Number of joints (7).
        q_lower, q_upper: (nq,) joint position limits [rad] (datasheet, without margin).
        v_max: (nq,) joint velocity limits [rad/s] (datasheet, without scaling).
    """

    def __init__(self, urdf: str | Path, tool: ToolSpec, cell: CellSpec | None = None):
        try:
            self.model = pin.buildModelFromUrdf(str(urdf))
        except (RuntimeError, ValueError) as e:
            raise ModelError(f"cannot load URDF {str(urdf)!r}: {e}") from e
        if not self.model.existFrame(FLANGE_FRAME):
            raise ModelError(f"URDF {str(urdf)!r} has no frame {FLANGE_FRAME!r}")
        self.tool = tool
        self.cell = cell
        #: The URDF file (its link cylinders are the collision bodies, :mod:`.collision`).
        self.urdf = str(urdf)
        flange_id = self.model.getFrameId(FLANGE_FRAME)
        flange = self.model.frames[flange_id]
        tip_in_flange = pin.SE3(tool.tip_in_flange[:3, :3].copy(), tool.tip_in_flange[:3, 3].copy())
        self.tip_id = self.model.addFrame(
            pin.Frame(
                TIP_FRAME,
                flange.parentJoint,
                flange_id,
                flange.placement * tip_in_flange,
                pin.FrameType.OP_FRAME,
            )
        )
        self.flange_id = flange_id
        self.data = self.model.createData()
        self.nq = self.model.nq
        self.q_lower = self.model.lowerPositionLimit.copy()
        self.q_upper = self.model.upperPositionLimit.copy()
        self.v_max = self.model.velocityLimit.copy()
        self.joint_names = [self.model.names[i] for i in range(1, self.model.njoints)]
        # Upper bound on the distance from any blade point to any joint axis [m]: the chain
        # from the first joint on, the flange, the tip offset and the blade's extent.
        chain = sum(
            float(np.linalg.norm(self.model.jointPlacements[j].translation))
            for j in range(2, self.model.njoints)
        )
        chain += float(np.linalg.norm(flange.placement.translation))
        chain += float(np.linalg.norm(tool.tip_in_flange[:3, 3]))
        chain += tool.blade_length + tool.blade_width + tool.blade_thickness
        #: Bound on the second derivatives of any blade point's coordinates [m] (see
        #: :meth:`usoctl.control.controller.DiffIKController._within_taylor_bound`).
        self.reach = chain

    @classmethod
    def load(cls, cell: str | Path | CellSpec | None = None, tool: ToolSpec | None = None):
        """The shipped robot (or the one a cell file names), with its tool."""
        spec = cell if isinstance(cell, CellSpec) else load_cell(cell)
        return cls(spec.urdf, tool if tool is not None else load_tool(spec.tool), spec)

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise ModelError(f"expected a configuration of shape ({self.nq},), got {q.shape}")
        return q

    def frame_pose(self, q: np.ndarray, frame_id: int) -> np.ndarray:
        """4x4 pose of a frame in the base frame [m]."""
        pin.forwardKinematics(self.model, self.data, self._check_q(q))
        placement = pin.updateFramePlacement(self.model, self.data, frame_id)
        return placement.homogeneous.copy()

    def flange_pose(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the flange in the base frame [m] (``flange_in_base``)."""
        return self.frame_pose(q, self.flange_id)

    def tip_pose(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the blade tip frame in the base frame [m]."""
        return self.frame_pose(q, self.tip_id)

    def new_state(self) -> BladeState:
        return BladeState(self.nq)

    def update_pose(self, q: np.ndarray, state: BladeState) -> BladeState:
        """Fill ``state.q``, ``position`` and ``rotation`` (no Jacobian): one FK."""
        pin.forwardKinematics(self.model, self.data, q)
        # (One conversion of the placement to numpy, not one per part.)
        pose = pin.updateFramePlacement(self.model, self.data, self.tip_id).homogeneous
        state.q[:] = q
        state.position[:] = pose[:3, 3]
        state.rotation[:] = pose[:3, :3]
        return state

    def update(self, q: np.ndarray, state: BladeState) -> BladeState:
        """Fill a blade state at ``q``: tip pose and world-aligned tip Jacobian."""
        pin.computeJointJacobians(self.model, self.data, q)
        pose = pin.updateFramePlacement(self.model, self.data, self.tip_id).homogeneous
        state.q[:] = q
        state.position[:] = pose[:3, 3]
        state.rotation[:] = pose[:3, :3]
        state.jacobian[:] = pin.getFrameJacobian(
            self.model, self.data, self.tip_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return state

    def state(self, q: np.ndarray) -> BladeState:
        """A new blade state at ``q``."""
        return self.update(self._check_q(q), self.new_state())
