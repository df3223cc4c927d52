"""Depth floor: no point of the cutting edge goes deeper than the floor."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from .points import AXIS_Z, PointFixture


class DepthFloor(PointFixture):
    r"""Keeps the lowest points of the blade (the edge corners) above the depth floor.

    With :math:`z` the outward surface normal, :math:`o` the line start on the surface and
    :math:`D_f` the floor depth below the surface, for each corner :math:`c_k`:

    .. math::

        m_k = z^T (c_k - o) + D_f \ge 0, \qquad \nabla m_k = z^T J_{c_k}.

    Applying it to all four corners (not only the tip frame) means a tilted blade cannot dip
    one corner below the floor.

    The floor of a cut in passes is the current pass's (:meth:`set_floor_depth`): it only
    deepens between passes, with the blade above the surface, so the change never puts the
    blade outside the fixture.

    Args:
        plan_frame: (4, 4) plan frame in the base frame [m].
        floor_depth: Depth of the floor below the surface [m], > 0.
        corners: (k, 3) blade corners in the tip frame [m].
    """

    name = "depth_floor"

    def __init__(self, plan_frame: np.ndarray, floor_depth: float, corners: np.ndarray):
        if not floor_depth > 0.0:
            raise ConfigError(f"floor depth {floor_depth!r} m must be > 0")
        self.plan_frame = np.array(plan_frame, dtype=float)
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
        z = np.full(k.size, AXIS_Z)
        return k, z, np.ones(k.size), np.full(k.size, self.floor_depth)
