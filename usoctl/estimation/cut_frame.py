"""The cut's local directions at the commanded tip, for the deflection estimators.

The compensation's shift is shaped in the cut's own directions: its component along the cut is
removed (the drag along the cut does not move the kerf, and a command that leads the blade by
it lets the blade spring past the path's end when the force goes), and its part along the
outward normal is limited, filtered and ramped out in a retract (:mod:`.compensation`,
:mod:`.tracker_fusion`). On a straight line those directions are the plan frame's x and z, the
same on every tick. Along a curved path they are the path's tangent and normal at the foot of
the commanded tip (:meth:`usoctl.geometry.path.SurfacePath.locate`): :class:`CutDirections`
gives them, with one closest-point query of one point per tick, nothing allocated.
"""

from __future__ import annotations

import numpy as np

from ..geometry.path import PathQuery, SurfacePath


class CutDirections:
    """The tangent and the outward normal of a cut path at the foot of a point.

    Args:
        path: The cut path (:attr:`usoctl.plan.Plan.cut_path`).

    Attributes:
        curved: Whether the directions change along the path (else :meth:`at` is never
            needed: a straight path's are its plane frame's x and z).
    """

    def __init__(self, path: SurfacePath):
        self.path = path
        self.curved = bool(path.curved)
        self._point = np.zeros((1, 3))
        v = [np.zeros((1, 3)) for _ in range(6)]
        self._query = PathQuery(v[0], np.zeros((1, 3, 3)), v[1], v[2], v[3], v[4], v[5])
        self._part = np.zeros(3)

    def at(self, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The interpolated tangent and normal (each (3,), not normalised: a path's frame is
        unit at its stations) at the foot of ``position`` (3,) [m] on the path; views of the
        query's buffers, valid until the next call."""
        self._point[0] = position
        q = self.path.locate_into(self._point, self._query)
        return q.tangent[0], q.normal[0]

    def unit_into(
        self, position: np.ndarray, normal: np.ndarray, along: np.ndarray, orthogonal: bool
    ) -> None:
        """The unit normal and the unit direction along the cut at the foot of ``position``
        (3,) [m] into ``normal`` and ``along`` (3,) each; with ``orthogonal``, the direction
        along the cut less its part along the normal first (nothing allocated)."""
        tangent, n = self.at(position)
        np.divide(n, np.sqrt(n @ n), out=normal)
        if orthogonal:
            part = self._part
            np.multiply(normal, float(tangent @ normal), out=part)
            tangent = np.subtract(tangent, part, out=part)
        np.divide(tangent, np.sqrt(tangent @ tangent), out=along)
