"""The blade state: what every fixture and the controller need of the robot at one instant.

The fixtures depend only on this (pose and Jacobian of the tip frame), never on the kinematics
library that filled it: Pinocchio (:mod:`usoctl.kinematics`) and MuJoCo
(:mod:`usoctl.mujoco_model`) both produce it.
"""

from __future__ import annotations

import numpy as np


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross has a large overhead on small arrays)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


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

    def points(self, local: np.ndarray) -> np.ndarray:
        """Positions of points given in the tip frame, (k, 3) -> (k, 3) in the base frame [m]."""
        return self.position + local @ self.rotation.T

    def point_jacobians(self, local: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Jacobians of points fixed in the tip frame, (k, 3) -> (k, 3, n).

        For a point p = p_tip + R c:  dp/dq = J_v - [R c]_x J_w.
        """
        r = local @ self.rotation.T  # (k, 3) offsets from the tip origin
        jv, jw = self.jacobian[:3], self.jacobian[3:]
        if out is None:
            out = np.empty((local.shape[0], 3, self.q.size))
        # Column-wise cross(jw, r), written out: np.cross is slow on small arrays.
        rx, ry, rz = r[:, 0:1], r[:, 1:2], r[:, 2:3]
        np.add(jv[0], jw[1] * rz - jw[2] * ry, out=out[:, 0])
        np.add(jv[1], jw[2] * rx - jw[0] * rz, out=out[:, 1])
        np.add(jv[2], jw[0] * ry - jw[1] * rx, out=out[:, 2])
        return out

    def pose(self) -> np.ndarray:
        """4x4 pose of the tip frame in the base frame."""
        pose = np.eye(4)
        pose[:3, :3] = self.rotation
        pose[:3, 3] = self.position
        return pose
