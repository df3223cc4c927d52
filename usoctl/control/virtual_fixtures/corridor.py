"""Line corridor: the cutting edge stays within the lateral tolerance of the cut surface."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...geometry.path import SurfacePath
from .points import COORD_Y, PointFixture


class LineCorridor(PointFixture):
    r"""Keeps points of the cutting edge within :math:`\pm w` of the cut surface.

    The cut surface is swept by the surface normal along the planned line (a path; on a
    straight line the plane containing the line and the normal). For each edge point
    :math:`p_k`, :math:`y_k` is its lateral offset from the cut surface at its closest path
    point (:mod:`usoctl.geometry.path`; on a straight line :math:`y^T (p_k - o)`, the plan
    frame's lateral coordinate):

    .. math::

        m_{k,+} = w - y_k \ge 0, \qquad m_{k,-} = w + y_k \ge 0, \qquad
        \nabla m_{k,\pm} = \mp \nabla_q y_k \ \text{(:mod:`.points`)}.

    Args:
        path: The cut path (:attr:`usoctl.plan.Plan.cut_path`).
        lateral_tolerance: Half-width :math:`w` of the corridor [m], > 0.
        edge_points: (k, 3) points of the cutting edge in the tip frame [m].
    """

    name = "line_corridor"

    def __init__(self, path: SurfacePath, lateral_tolerance: float, edge_points: np.ndarray):
        if not lateral_tolerance > 0.0:
            raise ConfigError(f"lateral tolerance {lateral_tolerance!r} m must be > 0")
        self.path = path
        self.tolerance = float(lateral_tolerance)
        self.points = np.asarray(edge_points, dtype=float)
        self.rows = 2 * len(self.points)

    def row_spec(self):
        k = np.arange(len(self.points))
        y = np.full(k.size, COORD_Y)
        tol = np.full(k.size, self.tolerance)
        return np.r_[k, k], np.r_[y, y], np.r_[-np.ones(k.size), np.ones(k.size)], np.r_[tol, tol]
