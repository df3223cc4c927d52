"""The blade state: what every fixture and the controller need of the robot at one instant.

The fixtures depend only on this (pose and Jacobian of the tip frame), never on the kinematics
library that filled it: Pinocchio (:mod:`usoctl.model.kinematics`) and MuJoCo
(:mod:`usoctl.model.mujoco_kinematics`) both produce it.
"""

from __future__ import annotations

import numpy as np


class BladeState:
    """Pose and Jacobian of the blade tip frame, as preallocated buffers.

    Attributes:
        q: (n,) joint configuration [rad].
        position: (3,) tip position in the base frame [m].
        rotation: (3, 3) tip orientation in the base frame (columns: tip x, y, z axes).
        jacobian: (6, n) world-aligned tip Jacobian: rows 0-2 the linear velocity of the tip
            origin [m/rad], rows 3-5 the angular velocity [rad/rad], both in the base frame.
    """

    __slots__ = ("jacobian", "position", "q", "rotation")

    def __init__(self, nq: int):
        self.q = np.zeros(nq)
        self.position = np.zeros(3)
        self.rotation = np.eye(3)
        self.jacobian = np.zeros((6, nq))

    def copy(self) -> BladeState:
        other = BladeState(self.q.size)
        other.q[:] = self.q
        other.position[:] = self.position
        other.rotation[:] = self.rotation
        other.jacobian[:] = self.jacobian
        return other

    def offsets(self, local: np.ndarray) -> np.ndarray:
        """Offsets R c from the tip origin of points c given in the tip frame, (k, 3) [m]."""
        return local @ self.rotation.T

    def axis_jacobians(
        self, offsets: np.ndarray, axis: np.ndarray, axis_skew: np.ndarray
    ) -> np.ndarray:
        r"""Jacobians of :math:`u^T p_k` for points :math:`p_k = p_{tip} + r_k`, (k, n).

        With :math:`\dot p_k = v + \omega \times r_k` and
        :math:`u^T(\omega \times r) = (r \times u)^T \omega = r^T [u]_\times \omega`:
        :math:`\partial (u^T p_k) / \partial q = u^T J_v + r_k^T [u]_\times J_\omega`.

        Args:
            offsets: (k, 3) offsets :math:`r_k` from :meth:`offsets` [m].
            axis: (3,) fixed direction :math:`u` in the base frame.
            axis_skew: (3, 3) :math:`[u]_\times` (precomputed by the caller: it is constant).
        """
        out = offsets @ (axis_skew @ self.jacobian[3:])
        out += axis @ self.jacobian[:3]
        return out

    def pose(self) -> np.ndarray:
        """4x4 pose of the tip frame in the base frame."""
        pose = np.eye(4)
        pose[:3, :3] = self.rotation
        pose[:3, 3] = self.position
        return pose
