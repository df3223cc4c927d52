r"""Fixtures on points of the blade, written as bounds on path coordinates (a line is a path).

Every position fixture (corridor, floor, kerf, the keep-out's clearance) is a set of rows

.. math::

    m_i(q) = \sigma_i\, \xi_{a_i}\big(p_{k_i}(q)\big) + c_i \ge 0

with :math:`p_k = p_{tip} + R\,\ell_k` a point fixed on the blade (:math:`\ell_k` in the tip
frame), :math:`\xi = (s, y, z)` its path coordinates
(:meth:`usoctl.geometry.path.SurfacePath.locate`: arc length of its foot on the path, lateral
offset from the cut surface, height above the local surface), :math:`\sigma_i = \pm 1` and a
constant :math:`c_i`. With :math:`g = \nabla_p \xi_a` and :math:`r_k = R\,\ell_k`,

.. math::

    \nabla_q m_i = \sigma_i \big(g^T J_v + (r_k \times g)^T J_\omega\big).

A fixture only declares its points and rows (:meth:`PointFixture.row_spec`); the math above is
shared, and :class:`CompiledPointFixtures` evaluates the rows of several fixtures on one path
together (the controller's reference tick, the supervisor's fallback).

**Zero curvature** (a straight line on a plane, :attr:`SurfacePath.plane_frame`): the path
coordinates are the plane frame's, :math:`\xi_a = a^T (p - o)` with :math:`a` its x (along the
line), y (lateral) and z (outward normal) axis, and :math:`g = a` is constant: the rows are
evaluated in a few vectorised operations with no closest-point query (the same numbers as the
query, to round-off: ``tests/test_path_geometry.py``).

**The next-state guarantee.** The controller accepts a step only when every margin holds at
the next state, by the nonlinear check (:meth:`DiffIKController.update`) unless Taylor's bound
proves it. On a straight path the margin of a blade point is :math:`a^T p` with a fixed
:math:`a`: its second derivatives are bounded by the point's distance to the joint axes, at
most the robot's reach. The frame of a curved path is interpolated linearly between stations,
so the path coordinates are continuous but their *gradients* jump at the stations, by about
the angle between a segment's chord and the interpolated tangent at its ends,
:math:`\kappa\,\Delta s` (0.4-5e-3 on the shipped S-curve, measured in
``tests/test_path_geometry.py``): Taylor's expansion of a margin has a first-order error over a
step that crosses a station, which no bound on second derivatives covers.
:meth:`PointFixture.second_derivative_bound` is ``inf`` on a curved path: every step gets the
full nonlinear check (the trial's forward kinematics are the next state's: no extra cost there).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from ...errors import ConfigError
from ...geometry.path import PathQuery, SurfacePath
from ...model.blade import BladeState
from ...transforms import skew
from .base import Fixture

#: Path coordinates of a point: arc length, lateral offset, height above the surface.
COORD_S, COORD_Y, COORD_Z = 0, 1, 2


class RowTables(Protocol):
    """Anything that holds copies of point fixtures' rows and re-reads them on a change."""

    def refresh(self) -> None: ...


class PointFixture(Fixture):
    """Base of the position fixtures: rows ``sigma * xi_a(p_k) + c >= 0`` (module docstring).

    Subclasses set :attr:`path`, :attr:`points` (k, 3) in the tip frame and return their rows
    from :meth:`row_spec`.
    """

    path: SurfacePath
    points: np.ndarray
    _compiled_in: list[RowTables]  # set by the compiled sets / tables that hold its rows

    def row_spec(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(point index, coordinate 0/1/2 = s/y/z, sign +-1, constant [m]) of every row."""
        raise NotImplementedError

    def second_derivative_bound(self, reach: float) -> float:
        return math.inf if self.path.curved else reach

    def changed(self) -> None:
        """Call after a parameter changed: every compiled set holding its rows re-reads them
        (the controller's, the supervisor's, its own), so that none checks stale rows."""
        for compiled in getattr(self, "_compiled_in", ()):
            compiled.refresh()

    def _compiled(self) -> CompiledPointFixtures:
        compiled = getattr(self, "_compiled_self", None)
        if compiled is None:
            compiled = self._compiled_self = CompiledPointFixtures([self])
        return compiled

    def margins(self, state: BladeState) -> np.ndarray:
        return self._compiled().margins(state, np.empty(self.rows))

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        self._compiled().evaluate(state, margins, gradient)


class CompiledPointFixtures:
    """The rows of several point fixtures on one path, evaluated together.

    On a straight path the plane frame's affine coordinates (module docstring); on a curved one
    one compiled query of every point (:meth:`SurfacePath.locate_into`) and the compiled rows.

    Args:
        fixtures: Point fixtures on the same :class:`SurfacePath`.
    """

    def __init__(self, fixtures: list[PointFixture]):
        if not fixtures:
            raise ConfigError("no point fixtures to compile")
        self.path = fixtures[0].path
        for f in fixtures[1:]:
            if f.path is not self.path:
                raise ConfigError(f"fixture {f.name!r} is on another path")
        self.fixtures = list(fixtures)
        for f in self.fixtures:  # so that a fixture's change reaches this set (changed())
            if not hasattr(f, "_compiled_in"):
                f._compiled_in = []
            f._compiled_in.append(self)
        self.refresh()
        self.rows = self.index.size
        frame = self.path.plane_frame
        self.affine = frame is not None
        if frame is not None:
            self.origin = frame[:3, 3].copy()
            self.axes = frame[:3, :3].copy()  # columns x, y, z
            # [a]_x for the three plane axes, stacked as (3, 3, 3): skews[a] = [axis a]_x.
            self._skews = np.stack([skew(self.axes[:, a]) for a in range(3)])
            return
        k = len(self.points)
        self._world = np.empty((k, 3))
        self._offsets = np.empty((k, 3))
        v = [np.empty((k, 3)) for _ in range(6)]
        self._query = PathQuery(v[0], np.empty((k, 3, 3)), v[1], v[2], v[3], v[4], v[5])
        from ._path_rows import rows_kernel  # numba: imported only for a curved cut

        self._kernel = rows_kernel

    def refresh(self) -> None:
        """Re-read the rows of the fixtures (after a parameter changed, e.g. a pass floor)."""
        points, index, axis, sign, const = [], [], [], [], []
        offset = 0
        for f in self.fixtures:
            k, a, s, c = f.row_spec()
            points.append(f.points)
            index.append(k + offset)
            axis.append(a)
            sign.append(s)
            const.append(c)
            offset += len(f.points)
        self.points = np.ascontiguousarray(np.vstack(points))
        self.index = np.concatenate(index).astype(np.intp)
        self.axis = np.concatenate(axis).astype(np.intp)
        self.sign = np.concatenate(sign).astype(float)
        self.const = np.concatenate(const).astype(float)

    def coordinates(self, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """(k, 3) path coordinates of the set's points with the tip at ``position``,
        ``rotation`` [m] (on a curved path the query's, kept for :meth:`evaluate`)."""
        if self.affine:
            offsets = self.points @ rotation.T  # (k, 3) r_k in the base frame
            self._offsets = offsets
            return (offsets + (position - self.origin)) @ self.axes
        np.matmul(self.points, rotation.T, out=self._offsets)
        np.add(self._offsets, position, out=self._world)
        return self.path.locate_into(self._world, self._query).coords

    def margins(self, state: BladeState, out: np.ndarray) -> np.ndarray:
        """Nonlinear margins (rows,) at ``state`` [m]."""
        coords = self.coordinates(state.position, state.rotation)
        np.multiply(self.sign, coords[self.index, self.axis], out=out)
        out += self.const
        return out

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        """Fill ``margins`` (rows,) and ``gradient`` (rows, n) at ``state``."""
        coords = self.coordinates(state.position, state.rotation)
        if not self.affine:
            q = self._query
            self._kernel(
                coords, q.grads, self._offsets, self.index, self.axis, self.sign, self.const,
                state.jacobian, margins, gradient,
            )  # fmt: skip
            return
        np.multiply(self.sign, coords[self.index, self.axis], out=margins)
        margins += self.const
        jv, jw = state.jacobian[:3], state.jacobian[3:]
        # Per plane axis a: d(a^T p_k)/dq = a^T J_v + r_k^T [a]_x J_w, for all points at once.
        skew_jw = self._skews @ jw  # (3, 3, n)
        point_axis = np.einsum("kj,ajn->kan", self._offsets, skew_jw)  # (k, 3, n)
        point_axis += (self.axes.T @ jv)[None]
        np.multiply(self.sign[:, None], point_axis[self.index, self.axis], out=gradient)
