"""Path tube: the cutting edge stays within the lateral tolerance of the curved cut surface."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...geometry.path import SurfacePath
from .path_points import COORD_Y, PathPointFixture


class PathTube(PathPointFixture):
    r"""Keeps points of the cutting edge within :math:`\pm w` of the cut surface along a path.

    The cut surface is swept by the surface normal along the path; :math:`y_k` is the lateral
    offset of edge point :math:`p_k` from it at its closest path point
    (:mod:`usoctl.geometry.path`):

    .. math::

        m_{k,+} = w - y_k \ge 0, \qquad m_{k,-} = w + y_k \ge 0.

    On a straight path it is :class:`~.corridor.LineCorridor`.

    Args:
        path: The cut path.
        lateral_tolerance: Half-width :math:`w` [m], > 0.
        edge_points: (k, 3) points of the cutting edge in the tip frame [m].
    """

    name = "path_tube"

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
