r"""Bone keep-out along a curved path: outside the curved kerf, the blade stays above the bone.

The curved counterpart of :mod:`.keep_out`, with the plan frame replaced by the path's local
frame at each vertex's closest path point (:mod:`usoctl.geometry.path`): heights are measured
above the local tangent plane of the surface, along its normal (the plan's loader refuses a
surface that rises above those planes near the path, so that a height above them is a height
above the bone), the slot is the kerf swept along the path. The two modes:

- **above**: every vertex of the blade box at least the clearance :math:`c` above the local
  surface, :math:`z(v_k) - c \ge 0`;
- **slot**: the vertices up to the immersion height in the curved kerf column
  (:class:`PathKerf`: :math:`-a \le s(v_k) \le L + a`, :math:`|y(v_k)| \le h_y`), the vertices
  above the immersion height above the clearance.

Mode choice, feasibility and the induction that the QP stays feasible and the blade never
enters the bone outside the kerf are those of :class:`~.keep_out.BoneKeepOut` (its module
docstring), with the curved margins; the controller checks every step against them
nonlinearly (:mod:`.path_points`). Between the vertices the blade's faces are straight while
the curved column and the local tangent planes bend; the straight faces between vertices that
satisfy a mode stay within :math:`\kappa_g w^2/8` of the column's walls and above the surface
where it is convex (checked at load): the bend bound of the plan
(:func:`usoctl.geometry.path.minimum_radius`) keeps that within the kerf's corridor share.
"""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...geometry.path import SurfacePath
from ...model.blade import BladeState
from .keep_out import TwoModeKeepOut
from .path_points import COORD_S, COORD_Y, COORD_Z, CompiledPathPoints, PathPointFixture


class PathClearance(PathPointFixture):
    r"""Points of the blade at least :math:`c` above the local surface: :math:`z_k - c \ge 0`.

    Args:
        path: The cut path.
        clearance: :math:`c` [m], >= 0.
        points: (k, 3) blade points in the tip frame [m].
    """

    name = "path_clearance"

    def __init__(self, path: SurfacePath, clearance: float, points: np.ndarray):
        if not clearance >= 0.0:
            raise ConfigError(f"surface clearance {clearance!r} m must be >= 0")
        self.path = path
        self.clearance = float(clearance)
        self.points = np.asarray(points, dtype=float)
        self.rows = len(self.points)

    def row_spec(self):
        k = np.arange(len(self.points))
        return k, np.full(k.size, COORD_Z), np.ones(k.size), np.full(k.size, -self.clearance)


class PathKerf(PathPointFixture):
    r"""Every vertex of the immersed blade part inside the kerf column along the path.

    .. math::

        m = (h_y - y_k,\ h_y + y_k,\ s_k + a,\ L + a - s_k) \ge 0

    with :math:`s_k, y_k` the arc length and lateral offset of vertex :math:`v_k`.

    Args:
        path: The cut path (its arc length :math:`L`).
        half_width: :math:`h_y` [m], > 0.
        end_allowance: :math:`a` [m], >= 0.
        vertices: (k, 3) blade vertices in the tip frame [m].
    """

    name = "path_kerf"

    def __init__(
        self, path: SurfacePath, half_width: float, end_allowance: float, vertices: np.ndarray
    ):
        if not half_width > 0.0 or not end_allowance >= 0.0:
            raise ConfigError(
                f"kerf needs half_width > 0, end_allowance >= 0 [m]; got {half_width!r}, "
                f"{end_allowance!r}"
            )
        self.path = path
        self.length = path.length
        self.half_width = float(half_width)
        self.end_allowance = float(end_allowance)
        self.points = np.asarray(vertices, dtype=float)
        self.rows = 4 * len(self.points)

    def row_spec(self):
        k = np.arange(len(self.points))
        ones = np.ones(k.size)
        s, y = np.full(k.size, COORD_S), np.full(k.size, COORD_Y)
        hw, a, end = self.half_width * ones, self.end_allowance * ones, self.length * ones
        return (
            np.r_[k, k, k, k],
            np.r_[y, y, s, s],
            np.r_[-ones, ones, ones, -ones],
            np.r_[hw, hw, a, end + a],
        )


class PathKeepOut(TwoModeKeepOut):
    """The bone keep-out along a path, two modes (module docstring).

    Args:
        path: The cut path.
        half_width: Kerf half-width [m] (corridor tolerance + half the blade thickness).
        end_overrun: How far the blade may pass each end of the path [m].
        clearance: Clearance above the surface outside the slot [m].
        blade_vertices: (8, 3) vertices of the whole blade box, tip frame [m].
        slot_vertices: (8, 3) vertices of the blade part up to the immersion height [m].
        upper_vertices: (8, 3) vertices from the immersion height to the blade's end [m].
    """

    name = "path_keep_out"

    def __init__(
        self,
        path: SurfacePath,
        half_width: float,
        end_overrun: float,
        clearance: float,
        blade_vertices: np.ndarray,
        slot_vertices: np.ndarray,
        upper_vertices: np.ndarray,
    ):
        self.path = path
        self.above = PathClearance(path, clearance, blade_vertices)
        self.kerf = PathKerf(path, half_width, end_overrun, slot_vertices)
        self.upper = PathClearance(path, clearance, upper_vertices)
        self._rows = CompiledPathPoints([self.above, self.kerf, self.upper])
        self.rows = self._rows.rows
        n_above = self.above.rows
        self._mode_rows = (slice(0, n_above), slice(n_above, self.rows))
        self._inert = (self._mode_rows[1], self._mode_rows[0])
        self._mode_sets = (
            CompiledPathPoints([self.above]),
            CompiledPathPoints([self.kerf, self.upper]),
        )
        self._target_set = CompiledPathPoints([self.above])
        self._target_margins = np.empty(self.above.rows)
        self.mode = self.ABOVE
        self._all = np.empty(self.rows)

    def second_derivative_bound(self, reach: float) -> float:
        return self.above.second_derivative_bound(reach)

    def prepare(self, state: BladeState, target: np.ndarray) -> None:
        """Choose this tick's mode from the current state and the 4x4 target tip pose."""
        q = self._target_set.locate(target[:3, 3], target[:3, :3])
        self.choose_mode(state, float(q.coords[:, 2].min()) - self.above.clearance)
