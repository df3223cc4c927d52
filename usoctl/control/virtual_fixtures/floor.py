"""Depth floor: no point of the cutting edge goes deeper than the floor below the surface."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...geometry.path import SurfacePath
from .points import COORD_Z, PointFixture


class DepthFloor(PointFixture):
    r"""Keeps the lowest points of the blade (the edge corners) above the depth floor.

    :math:`z_k` is the height of corner :math:`c_k` above the local bone surface along its
    normal at the corner's closest path point (:mod:`usoctl.geometry.path`; on a straight line
    on a plane :math:`z^T (c_k - o)` with :math:`z` the outward normal and :math:`o` the line
    start), :math:`D_f` the floor depth below the surface:

    .. math::

        m_k = z_k + D_f \ge 0, \qquad \nabla m_k = \nabla_q z_k \ \text{(:mod:`.points`)}.

    Applying it to all four corners (not only the tip frame) means a tilted blade cannot dip
    one corner below the floor.

    The floor of a cut in passes is the current pass's (:meth:`set_floor_depth`): it only
    deepens between passes, with the blade above the surface, so the change never puts the
    blade outside the fixture.

    Args:
        path: The cut path (:attr:`usoctl.plan.Plan.cut_path`).
        floor_depth: :math:`D_f` [m], > 0.
        corners: (k, 3) blade corners in the tip frame [m].
    """

    name = "depth_floor"

    def __init__(self, path: SurfacePath, floor_depth: float, corners: np.ndarray):
        if not floor_depth > 0.0:
            raise ConfigError(f"floor depth {floor_depth!r} m must be > 0")
        self.path = path
        self.floor_depth = float(floor_depth)
        self.points = np.asarray(corners, dtype=float)
        self.rows = len(self.points)

    def set_floor_depth(self, floor_depth: float) -> None:
        """Move the floor to ``floor_depth`` [m] below the surface (> 0).

        Every compiled set holding the floor's rows re-reads them (:meth:`changed`).
        """
        if not floor_depth > 0.0:
            raise ConfigError(f"floor depth {floor_depth!r} m must be > 0")
        self.floor_depth = float(floor_depth)
        self.changed()

    def row_spec(self):
        k = np.arange(len(self.points))
        return k, np.full(k.size, COORD_Z), np.ones(k.size), np.full(k.size, self.floor_depth)
