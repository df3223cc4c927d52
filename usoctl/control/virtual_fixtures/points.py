r"""Fixtures on points of the blade, written as bounds on plan-frame coordinates.

Every position fixture (corridor, floor, kerf) is a set of rows of the form

.. math::

    m_i(q) = s_i\, a_i^T \big(p_{k_i}(q) - o\big) + c_i \ge 0

with :math:`p_k = p_{tip} + R\,\ell_k` a point fixed on the blade (:math:`\ell_k` in the tip
frame), :math:`a_i` one axis of the plan frame (x along the line, y lateral, z the outward
normal), :math:`s_i = \pm 1` and a constant :math:`c_i`. Its gradient is

.. math::

    \nabla m_i = s_i \big(a_i^T J_v + r_k^T [a_i]_\times J_\omega\big), \qquad r_k = R\,\ell_k .

A fixture only declares its points and rows (:meth:`PointFixture.row_spec`); the math above is
shared, and :class:`CompiledPointFixtures` evaluates the rows of several fixtures on one plan
frame in a few vectorised operations (the controller's hot path).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ...errors import ConfigError
from ...model.blade import BladeState
from ...transforms import skew
from .base import Fixture

AXIS_X, AXIS_Y, AXIS_Z = 0, 1, 2


class RowTables(Protocol):
    """Anything that holds copies of point fixtures' rows and re-reads them on a change."""

    def refresh(self) -> None: ...


class PointFixture(Fixture):
    """Base of the position fixtures: rows ``s * a^T (p_k - o) + c >= 0`` (module docstring).

    Subclasses set :attr:`plan_frame`, :attr:`points` (k, 3) and return their rows from
    :meth:`row_spec`.
    """

    plan_frame: np.ndarray
    points: np.ndarray
    _compiled_in: list[RowTables]  # set by the compiled sets / tables that hold its rows

    def row_spec(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(point index, plan axis 0/1/2, sign +-1, constant [m]) of every row, each (rows,)."""
        raise NotImplementedError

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
    """The rows of several point fixtures on one plan frame, evaluated together.

    Args:
        fixtures: Point fixtures sharing the same plan frame.
    """

    def __init__(self, fixtures: list[PointFixture]):
        if not fixtures:
            raise ConfigError("no point fixtures to compile")
        frame = fixtures[0].plan_frame
        for f in fixtures[1:]:
            if not np.array_equal(f.plan_frame, frame):
                raise ConfigError(f"fixture {f.name!r} uses another plan frame")
        self.fixtures = list(fixtures)
        self.origin = frame[:3, 3].copy()
        self.axes = frame[:3, :3].copy()  # columns x, y, z
        for f in self.fixtures:  # so that a fixture's change reaches this set (changed())
            if not hasattr(f, "_compiled_in"):
                f._compiled_in = []
            f._compiled_in.append(self)
        self.refresh()
        self.rows = self.index.size
        # [a]_x for the three plan axes, stacked as (3, 3, 3): skews[a] = [axis a]_x.
        self._skews = np.stack([skew(self.axes[:, a]) for a in range(3)])

    def refresh(self) -> None:
        """Re-read the rows of the fixtures (after a parameter changed, e.g. a pass floor)."""
        # All points of all fixtures, and every row mapped onto them.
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
        self.points = np.vstack(points)
        self.index = np.concatenate(index).astype(np.intp)
        self.axis = np.concatenate(axis).astype(np.intp)
        self.sign = np.concatenate(sign).astype(float)
        self.const = np.concatenate(const).astype(float)

    def _coordinates(self, state: BladeState) -> tuple[np.ndarray, np.ndarray]:
        offsets = self.points @ state.rotation.T  # (k, 3) r_k in the base frame
        coords = (offsets + (state.position - self.origin)) @ self.axes  # (k, 3) plan frame
        return offsets, coords

    def margins(self, state: BladeState, out: np.ndarray) -> np.ndarray:
        """Nonlinear margins (rows,) at ``state`` [m]."""
        _, coords = self._coordinates(state)
        np.multiply(self.sign, coords[self.index, self.axis], out=out)
        out += self.const
        return out

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        """Fill ``margins`` (rows,) and ``gradient`` (rows, n) at ``state``."""
        offsets, coords = self._coordinates(state)
        np.multiply(self.sign, coords[self.index, self.axis], out=margins)
        margins += self.const
        jv, jw = state.jacobian[:3], state.jacobian[3:]
        # Per plan axis a: d(a^T p_k)/dq = a^T J_v + r_k^T [a]_x J_w, for all points at once.
        skew_jw = self._skews @ jw  # (3, 3, n)
        point_axis = np.einsum("kj,ajn->kan", offsets, skew_jw)  # (k, 3, n)
        point_axis += (self.axes.T @ jv)[None]
        np.multiply(self.sign[:, None], point_axis[self.index, self.axis], out=gradient)
