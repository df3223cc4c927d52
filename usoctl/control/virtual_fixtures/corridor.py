"""Line corridor: the cutting edge stays within the lateral tolerance of the cut plane."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from .points import AXIS_Y, PointFixture


class LineCorridor(PointFixture):
    r"""Keeps points of the cutting edge within :math:`\pm w` of the cut plane.

    The cut plane contains the planned line and the surface normal; its normal is the plan
    frame's lateral axis :math:`y`. For each edge point :math:`p_k` (lateral offset
    :math:`y_k = y^T (p_k - o)`):

    .. math::

        m_{k,+} = w - y_k \ge 0, \qquad m_{k,-} = w + y_k \ge 0, \qquad
        \nabla m_{k,\pm} = \mp\, y^T J_{p_k}.

    Args:
        plan_frame: (4, 4) plan frame in the base frame [m].
        lateral_tolerance: Half-width :math:`w` of the corridor [m], > 0.
        edge_points: (k, 3) points of the cutting edge in the tip frame [m].
    """

    name = "line_corridor"

    def __init__(self, plan_frame: np.ndarray, lateral_tolerance: float, edge_points: np.ndarray):
        if not lateral_tolerance > 0.0:
            raise ConfigError(f"lateral tolerance {lateral_tolerance!r} m must be > 0")
        self.plan_frame = np.array(plan_frame, dtype=float)
        self.tolerance = float(lateral_tolerance)
        self.points = np.asarray(edge_points, dtype=float)
        self.rows = 2 * len(self.points)

    def row_spec(self):
        k = np.arange(len(self.points))
        y = np.full(k.size, AXIS_Y)
        tol = np.full(k.size, self.tolerance)
        return np.r_[k, k], np.r_[y, y], np.r_[-np.ones(k.size), np.ones(k.size)], np.r_[tol, tol]
