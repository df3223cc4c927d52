"""Small SE(3)/SO(3) helpers on numpy arrays (4x4 homogeneous poses, 3x3 rotations)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import ConfigError

ROTATION_TOL = 1e-6
"""Allowed deviation of a stored rotation from orthonormality and of det R from +1."""


def rot_rpy(rpy: np.ndarray) -> np.ndarray:
    """Rotation from roll-pitch-yaw [rad] (URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def pose_from_rpy(translation: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """4x4 pose from a translation [m] and roll-pitch-yaw [rad]."""
    pose = np.eye(4)
    pose[:3, :3] = rot_rpy(rpy)
    pose[:3, 3] = translation
    return pose


def inverse(pose: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: skew(a) @ b == cross(a, b)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of a rotation matrix (axis times angle), robust near 0 and pi."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    if np.pi - angle < 1e-6:
        # Near pi, sin(angle) ~ 0: the axis is the largest column of (R + I) / 2 = a a^T.
        B = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(B[k, k])
        return angle * axis
    return angle / (2.0 * np.sin(angle)) * w


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector [rad] (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3) + skew(w)
    k = skew(w / angle)
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def frame_from_line(entry: np.ndarray, end: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The plan frame of a straight cut, as a 4x4 pose in the robot base frame.

    Origin at ``entry`` (the line's start on the surface), x along the line (its component
    perpendicular to the normal), z along the outward surface normal, y = z cross x (lateral).
    """
    z = normal / np.linalg.norm(normal)
    d = end - entry
    x = d - np.dot(d, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, entry
    return pose


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``(..., 4)`` ordered ``w, x, y, z`` (normalised first).

    Args:
        q: (4,) or (N, 4) quaternions, scalar first.

    Returns:
        (3, 3) or (N, 3, 3) rotation matrices.
    """
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def check_rigid(T: Any, what: str) -> np.ndarray:
    """Return ``T`` as a (4, 4) float array if it is a rigid transform.

    Args:
        T: Candidate matrix (nested lists or array).
        what: Name used in the error message.

    Raises:
        ConfigError: describing the defect (shape, last row, rotation); a ``ValueError``.
    """
    arr = np.asarray(T, dtype=float)
    if arr.shape != (4, 4):
        raise ConfigError(f"{what}: expected a 4x4 matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{what}: has non-finite entries")
    if np.max(np.abs(arr[3] - [0.0, 0.0, 0.0, 1.0])) > ROTATION_TOL:
        raise ConfigError(f"{what}: last row is {arr[3].tolist()}, must be [0, 0, 0, 1]")
    R = arr[:3, :3]
    ortho = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if ortho > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise ConfigError(
            f"{what}: rotation part is not a proper rotation (max |R^T R - I| = {ortho:.3g}, "
            f"det R = {det:.9g}); allowed: orthonormal within {ROTATION_TOL:g} and det +1"
        )
    return arr
