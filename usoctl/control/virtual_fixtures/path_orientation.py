"""Blade orientation along a path: the blade follows the local tangent and surface normal."""

from __future__ import annotations

import math

import numpy as np

from ...errors import ConfigError
from ...geometry.path import PathQuery, SurfacePath
from ...model.blade import BladeState
from .base import Fixture


class PathOrientation(Fixture):
    r"""Bounds the blade's yaw, roll and pitch from the local cutting orientation.

    As :class:`~.orientation.BladeOrientation`, with the plan axes replaced by the path's
    tangent :math:`t` and normal :math:`n` at the foot of the tip on the path:

    .. math::

        s \mp t^T y_b,\quad s \mp n^T y_b,\quad s \mp t^T z_b,\quad -n^T z_b - \cos 2\theta.

    The frame moves with the tip: for :math:`u(p)^T a` with a body axis :math:`a`,

    .. math::

        \partial (u^T a)/\partial q = (a \times u)^T J_\omega
            + (a^T \Delta u)\,(\partial u^*/\partial p)^T J_v,

    :math:`\Delta u` the change of :math:`u` over the foot's segment. On a curved path its
    second derivatives are unbounded at the stations (:mod:`.path_points`): every step is
    checked nonlinearly; on a straight one it is :class:`~.orientation.BladeOrientation`.

    Args:
        path: The cut path.
        tolerance: :math:`\theta_{tol}` [rad], in (0, pi/8].
    """

    name = "path_orientation"
    rows = 7
    unit = "sin"

    def __init__(self, path: SurfacePath, tolerance: float):
        if not 0.0 < tolerance <= np.pi / 8:
            raise ConfigError(f"orientation tolerance {tolerance!r} rad must be in (0, pi/8]")
        self.path = path
        self.tolerance = float(tolerance)
        self.sin_tol = float(np.sin(tolerance))
        self.cos_cone = float(np.cos(2.0 * tolerance))
        # Same layout as BladeOrientation: dots = (t.yb, t.zb, n.yb, n.zb).
        self.row_dots = np.array([0, 0, 2, 2, 1, 1, 3])
        self.row_signs = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
        self.row_constants = np.array([self.sin_tol] * 6 + [-self.cos_cone])
        self._tip = np.zeros((1, 3))
        v = [np.empty((1, 3)) for _ in range(6)]
        self._query = PathQuery(v[0], np.empty((1, 3, 3)), v[1], v[2], v[3], v[4], v[5])
        self._frame = np.empty((2, 3))
        self._skew = np.zeros((3, 3))
        self._crosses = np.empty((4, 3))

    def second_derivative_bound(self, reach: float) -> float:
        return math.inf if self.path.curved else 1.0

    def _locate(self, state: BladeState) -> PathQuery:
        self._tip[0] = state.position
        q = self.path.locate_into(self._tip, self._query)
        self._frame[0] = q.tangent[0]
        self._frame[1] = q.normal[0]
        return q

    def _dots(self) -> np.ndarray:
        return self._frame @ self._axes  # [[t.yb, t.zb], [n.yb, n.zb]]

    def margins(self, state: BladeState) -> np.ndarray:
        self._locate(state)
        self._axes = state.rotation[:, 1:]
        out = np.empty(self.rows)
        np.multiply(self.row_signs, self._dots().ravel()[self.row_dots], out=out)
        out += self.row_constants
        return out

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        q = self._locate(state)
        axes = self._axes = state.rotation[:, 1:]  # columns y_b, z_b
        np.multiply(self.row_signs, self._dots().ravel()[self.row_dots], out=margins)
        margins += self.row_constants
        jv, jw = state.jacobian[:3], state.jacobian[3:]
        # Rows in the order of _dots().ravel(): (t, yb), (t, zb), (n, yb), (n, zb):
        # d(u.a)/dq = (a x u)^T J_w + (a . du) (du*/dp)^T J_v, with a x u = [a]_x u.
        frame = self._frame
        du_jv = q.du_dp[0] @ jv
        crosses, ax = self._crosses, self._skew
        for j in range(2):
            a = axes[:, j]
            ax[0, 1], ax[0, 2], ax[1, 2] = -a[2], a[1], -a[0]
            ax[1, 0], ax[2, 0], ax[2, 1] = a[2], -a[1], a[0]
            crosses[j::2] = frame @ ax.T  # rows i: a_j x u_i = [a_j]_x u_i
        d = crosses @ jw
        dt_a = axes.T @ q.d_tangent[0]  # (a . dt) for a = yb, zb
        dn_a = axes.T @ q.d_normal[0]
        d[0] += dt_a[0] * du_jv
        d[1] += dt_a[1] * du_jv
        d[2] += dn_a[0] * du_jv
        d[3] += dn_a[1] * du_jv
        np.multiply(self.row_signs[:, None], d[self.row_dots], out=gradient)
