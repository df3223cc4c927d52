r"""Bone surfaces a cut path lies on: a plane, or a height map on a grid (a triangle mesh:
:mod:`.mesh`).

A surface answers three questions, all in the robot base frame [m]:

- :meth:`Surface.project`: the surface point "under" a point (a plane: along its normal; a
  height map: along the base z axis, :math:`z = h(x, y)`);
- :meth:`Surface.normal`: the outward unit normal there;
- :meth:`Surface.offset`: how far a point is off the surface along that direction (signed,
  positive outside).
"""

from __future__ import annotations

import abc

import numpy as np
from scipy.interpolate import RectBivariateSpline


class Surface(abc.ABC):
    """An outward-oriented bone surface in the base frame."""

    #: Short name for messages ("plane", "height map").
    kind: str = "surface"
    #: What the surface is defined over, for messages ("grid": a height map's).
    footprint: str = "grid"

    @abc.abstractmethod
    def project(self, points: np.ndarray) -> np.ndarray:
        """Surface points under ``points`` (k, 3) [m], (k, 3)."""

    @abc.abstractmethod
    def normal(self, points: np.ndarray) -> np.ndarray:
        """Outward unit normals (k, 3) at surface points ``points`` (k, 3) [m]."""

    @abc.abstractmethod
    def offset(self, points: np.ndarray) -> np.ndarray:
        """Signed offset (k,) [m] of ``points`` (k, 3) from the surface (positive outside)."""

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(k,) mask of the points the surface is defined under (all, for a plane)."""
        return np.ones(len(points), dtype=bool)


class PlaneSurface(Surface):
    r"""The plane through ``origin`` with outward unit normal ``normal``.

    Args:
        origin: (3,) a point of the plane [m].
        normal: (3,) outward normal (normalised here).
    """

    kind = "plane"

    def __init__(self, origin: np.ndarray, normal: np.ndarray):
        self.origin = np.asarray(origin, dtype=float).reshape(3).copy()
        n = np.asarray(normal, dtype=float).reshape(3)
        self.unit_normal = n / float(np.linalg.norm(n))

    def offset(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=float) - self.origin) @ self.unit_normal

    def project(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        return p - np.outer(self.offset(p), self.unit_normal)

    def normal(self, points: np.ndarray) -> np.ndarray:
        return np.tile(self.unit_normal, (len(points), 1))


class HeightMapSurface(Surface):
    r"""A height map :math:`z = h(x, y)` in the base frame, a bicubic spline through a grid.

    The outward normal is :math:`(-h_x, -h_y, 1) / \|(-h_x, -h_y, 1)\|` (the bone below,
    the robot above); offsets are vertical, :math:`z - h(x, y)`.

    Args:
        x: (nx,) increasing grid x coordinates [m] (nx >= 4).
        y: (ny,) increasing grid y coordinates [m] (ny >= 4).
        heights: (ny, nx) heights [m]: row j at ``y[j]``, column i at ``x[i]``.
    """

    kind = "height map"

    def __init__(self, x: np.ndarray, y: np.ndarray, heights: np.ndarray):
        self.x = np.asarray(x, dtype=float)
        self.y = np.asarray(y, dtype=float)
        self.heights = np.asarray(heights, dtype=float)
        # RectBivariateSpline takes z[i, j] at (x[i], y[j]): the transpose of the file's rows.
        self._spline = RectBivariateSpline(self.x, self.y, self.heights.T, kx=3, ky=3, s=0)

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        return (
            (p[:, 0] >= self.x[0])
            & (p[:, 0] <= self.x[-1])
            & (p[:, 1] >= self.y[0])
            & (p[:, 1] <= self.y[-1])
        )

    def height(self, points: np.ndarray) -> np.ndarray:
        """:math:`h(x, y)` (k,) [m] under ``points`` (k, 3)."""
        p = np.asarray(points, dtype=float)
        return self._spline.ev(p[:, 0], p[:, 1])

    def offset(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        return p[:, 2] - self.height(p)

    def project(self, points: np.ndarray) -> np.ndarray:
        p = np.array(points, dtype=float)
        p[:, 2] = self.height(p)
        return p

    def normal(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        hx = self._spline.ev(p[:, 0], p[:, 1], dx=1)
        hy = self._spline.ev(p[:, 0], p[:, 1], dy=1)
        n = np.column_stack([-hx, -hy, np.ones(len(p))])
        return n / np.linalg.norm(n, axis=1)[:, None]
