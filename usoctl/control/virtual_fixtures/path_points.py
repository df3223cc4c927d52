r"""Fixtures on points of the blade along a curved path: bounds on path coordinates.

The curved counterpart of :mod:`.points`. Every row is

.. math::

    m_i(q) = \sigma_i\, \xi_{a_i}\big(p_{k_i}(q)\big) + c_i \ge 0

with :math:`\xi = (s, y, z)` the path coordinates of a blade point
(:meth:`usoctl.geometry.path.SurfacePath.locate`: arc length of its foot on the path, lateral
offset from the cut surface, height above the local surface), :math:`\sigma_i = \pm 1` and a
constant :math:`c_i`. With :math:`g = \nabla_p \xi_a` and :math:`r_k = R\,\ell_k`,

.. math::

    \nabla_q m_i = \sigma_i \big(g^T J_v + (r_k \times g)^T J_\omega\big).

On a straight path on a plane :math:`\xi` is exactly the plan-frame coordinate and the rows are
those of :mod:`.points` (same margins and gradients, to round-off).

**The next-state guarantee.** The controller accepts a step only when every margin holds at
the next state, by the nonlinear check (:meth:`DiffIKController.update`) unless Taylor's bound
proves it. The frame of a curved path is interpolated linearly between stations, so the
margins' gradients are continuous but their second derivatives jump at the stations: no
finite bound on them holds, and :meth:`PathPointFixture.second_derivative_bound` is
``inf`` on a curved path (every step gets the full nonlinear check, an extra forward
kinematics per tick); on a straight path it is the planar fixtures' bound.
"""

from __future__ import annotations

import math

import numpy as np

from ...errors import ConfigError
from ...geometry.path import PathQuery, SurfacePath
from ...model.blade import BladeState
from .base import Fixture

COORD_S, COORD_Y, COORD_Z = 0, 1, 2


class PathPointFixture(Fixture):
    """Base of the curved position fixtures: rows ``sigma * xi_a(p_k) + c >= 0``.

    Subclasses set :attr:`path`, :attr:`points` (k, 3) in the tip frame and return their rows
    from :meth:`row_spec` (point index, coordinate 0/1/2 = s/y/z, sign, constant [m]).
    """

    path: SurfacePath
    points: np.ndarray
    _compiled_in: list[CompiledPathPoints]

    def row_spec(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def second_derivative_bound(self, reach: float) -> float:
        return math.inf if self.path.curved else reach

    def changed(self) -> None:
        """Call after a parameter changed: every compiled set holding its rows re-reads them."""
        for compiled in getattr(self, "_compiled_in", ()):
            compiled.refresh()

    def _compiled(self) -> CompiledPathPoints:
        compiled = getattr(self, "_compiled_self", None)
        if compiled is None:
            compiled = self._compiled_self = CompiledPathPoints([self])
        return compiled

    def margins(self, state: BladeState) -> np.ndarray:
        return self._compiled().margins(state, np.empty(self.rows))

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        self._compiled().evaluate(state, margins, gradient)


class CompiledPathPoints:
    """The rows of several path point fixtures on one path, evaluated with one query.

    Args:
        fixtures: Path point fixtures on the same :class:`SurfacePath`.
    """

    def __init__(self, fixtures: list[PathPointFixture]):
        if not fixtures:
            raise ConfigError("no path fixtures to compile")
        self.path = fixtures[0].path
        for f in fixtures[1:]:
            if f.path is not self.path:
                raise ConfigError(f"fixture {f.name!r} is on another path")
        self.fixtures = list(fixtures)
        for f in self.fixtures:
            if not hasattr(f, "_compiled_in"):
                f._compiled_in = []
            f._compiled_in.append(self)
        self.refresh()
        self.rows = self.index.size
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

    def locate(self, position: np.ndarray, rotation: np.ndarray) -> PathQuery:
        """Path coordinates of the set's points with the tip at ``position``, ``rotation``."""
        np.matmul(self.points, rotation.T, out=self._offsets)
        np.add(self._offsets, position, out=self._world)
        return self.path.locate_into(self._world, self._query)

    def margins(self, state: BladeState, out: np.ndarray) -> np.ndarray:
        """Nonlinear margins (rows,) at ``state`` [m]."""
        q = self.locate(state.position, state.rotation)
        np.multiply(self.sign, q.coords[self.index, self.axis], out=out)
        out += self.const
        return out

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        """Fill ``margins`` (rows,) and ``gradient`` (rows, n) at ``state``."""
        q = self.locate(state.position, state.rotation)
        self._kernel(
            q.coords,
            q.grads,
            self._offsets,
            self.index,
            self.axis,
            self.sign,
            self.const,
            state.jacobian,
            margins,
            gradient,
        )
