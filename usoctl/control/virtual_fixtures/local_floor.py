"""Local floor: no corner of the edge deeper than the floor below the local bone surface."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...geometry.path import SurfacePath
from .path_points import COORD_Z, PathPointFixture


class LocalFloor(PathPointFixture):
    r"""Keeps the edge corners above the floor at depth :math:`D_f` below the local surface.

    :math:`z_k` is the height of corner :math:`c_k` above the local surface along its normal
    at the corner's closest path point (:mod:`usoctl.geometry.path`):

    .. math::

        m_k = z_k + D_f \ge 0 .

    On a straight path on a plane it is :class:`~.floor.DepthFloor`. The floor of a cut in
    passes is the current pass's (:meth:`set_floor_depth`), moved deeper between passes with
    the blade above the surface.

    Args:
        path: The cut path.
        floor_depth: :math:`D_f` [m], > 0.
        corners: (k, 3) blade corners in the tip frame [m].
    """

    name = "local_floor"

    def __init__(self, path: SurfacePath, floor_depth: float, corners: np.ndarray):
        if not floor_depth > 0.0:
            raise ConfigError(f"floor depth {floor_depth!r} m must be > 0")
        self.path = path
        self.floor_depth = float(floor_depth)
        self.points = np.asarray(corners, dtype=float)
        self.rows = len(self.points)

    def set_floor_depth(self, floor_depth: float) -> None:
        """Move the floor to ``floor_depth`` [m] below the local surface (> 0)."""
        if not floor_depth > 0.0:
            raise ConfigError(f"floor depth {floor_depth!r} m must be > 0")
        self.floor_depth = float(floor_depth)
        self.changed()

    def row_spec(self):
        k = np.arange(len(self.points))
        return k, np.full(k.size, COORD_Z), np.ones(k.size), np.full(k.size, self.floor_depth)
