"""Blade orientation: the blade plane stays aligned with the cut surface, edge into the bone."""

from __future__ import annotations

import math

import numpy as np

from ...errors import ConfigError
from ...geometry.path import PathQuery, SurfacePath
from ...model.blade import BladeState
from ...transforms import skew
from .base import Fixture


class BladeOrientation(Fixture):
    r"""Bounds the blade's yaw, roll and pitch from the local cutting orientation.

    The cutting orientation has the tip axes :math:`x_b = t` (edge along the path's tangent),
    :math:`y_b = -l` (blade plane = cut surface) and :math:`z_b = -n` (edge into the bone),
    with :math:`t, n` the path's tangent and normal at the foot of the tip on the path (on a
    straight line the plan frame's x and z). With :math:`s = \sin\theta_{tol}` the margins are

    .. math::

        s \mp t^T y_b \ \text{(yaw)},\quad s \mp n^T y_b \ \text{(roll)},\quad
        s \mp t^T z_b \ \text{(pitch)},\quad -n^T z_b - \cos(2\theta_{tol})
        \ \text{(edge into the bone, not flipped)}.

    For a body axis :math:`a` and the frame vector :math:`u(p)` at the tip's foot,

    .. math::

        \partial (u^T a)/\partial q = (a \times u)^T J_\omega
            + (a^T \Delta u)\,(\partial u^*/\partial p)^T J_v,

    :math:`\Delta u` the change of :math:`u` over the foot's segment. On a straight line
    :math:`\Delta u = 0` and the frame is constant (no query; the second derivatives are those
    of a unit body axis, bounded by 1). On a curved path the frame's gradient jumps at the
    stations (:mod:`.points`): every step is checked nonlinearly.

    Args:
        path: The cut path (:attr:`usoctl.plan.Plan.cut_path`).
        tolerance: :math:`\theta_{tol}` [rad], in (0, pi/8].
    """

    name = "blade_orientation"
    rows = 7
    unit = "sin"

    def __init__(self, path: SurfacePath, tolerance: float):
        if not 0.0 < tolerance <= np.pi / 8:
            raise ConfigError(f"orientation tolerance {tolerance!r} rad must be in (0, pi/8]")
        self.path = path
        self.tolerance = float(tolerance)
        self.sin_tol = float(np.sin(tolerance))
        self.cos_cone = float(np.cos(2.0 * tolerance))
        # Margins m = sign * dots[index] + const over dots = (t.yb, t.zb, n.yb, n.zb):
        # yaw = t.yb, pitch = t.zb, roll = n.yb, cone = -n.zb - cos(2 tol). Public: the
        # compiled tick (usoctl.control.compiled) reads the same rows.
        self.row_dots = np.array([0, 0, 2, 2, 1, 1, 3])
        self.row_signs = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
        self.row_constants = np.array([self.sin_tol] * 6 + [-self.cos_cone])
        #: (2, 3) rows t, n: constant on a straight line, the tip's foot's on a curved path.
        self._frame = np.empty((2, 3))
        frame = path.plane_frame
        if frame is not None:
            self._frame[0], self._frame[1] = frame[:3, 0], frame[:3, 2]
            self._neg_skews = np.stack([-skew(frame[:3, 0]), -skew(frame[:3, 2])])
            return
        self._tip = np.zeros((1, 3))
        v = [np.empty((1, 3)) for _ in range(6)]
        self._query = PathQuery(v[0], np.empty((1, 3, 3)), v[1], v[2], v[3], v[4], v[5])
        self._skew = np.zeros((3, 3))
        self._crosses = np.empty((4, 3))

    def second_derivative_bound(self, reach: float) -> float:
        return math.inf if self.path.curved else 1.0

    def _locate(self, state: BladeState) -> PathQuery | None:
        """The tip's foot on a curved path (its frame into ``_frame``); ``None`` if straight."""
        if self.path.plane_frame is not None:
            return None
        self._tip[0] = state.position
        q = self.path.locate_into(self._tip, self._query)
        self._frame[0] = q.tangent[0]
        self._frame[1] = q.normal[0]
        return q

    def _fill_margins(self, rotation: np.ndarray, out: np.ndarray) -> None:
        dots = self._frame @ rotation[:, 1:]  # [[t.yb, t.zb], [n.yb, n.zb]]
        np.multiply(self.row_signs, dots.ravel()[self.row_dots], out=out)
        out += self.row_constants

    def margins(self, state: BladeState) -> np.ndarray:
        self._locate(state)
        out = np.empty(self.rows)
        self._fill_margins(state.rotation, out)
        return out

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        q = self._locate(state)
        self._fill_margins(state.rotation, margins)
        if q is None:
            # d(u^T a)/dq = (a x u)^T J_w and a x u = -[u]_x a, for a in (y_b, z_b), u in
            # (t, n): rows of crosses [y_b x t, z_b x t, y_b x n, z_b x n] (the dots' order).
            crosses = (self._neg_skews @ state.rotation[:, 1:]).transpose(0, 2, 1).reshape(4, 3)
            d = crosses @ state.jacobian[3:]
        else:
            d = self._moving_frame_gradient(state, q)
        np.multiply(self.row_signs[:, None], d[self.row_dots], out=gradient)

    def _moving_frame_gradient(self, state: BladeState, q: PathQuery) -> np.ndarray:
        """(4, n) gradients of the dots on a curved path: the frame moves with the tip."""
        axes = state.rotation[:, 1:]  # columns y_b, z_b
        jv, jw = state.jacobian[:3], state.jacobian[3:]
        # Rows in the dots' order: (t, yb), (t, zb), (n, yb), (n, zb):
        # d(u.a)/dq = (a x u)^T J_w + (a . du) (du*/dp)^T J_v, with a x u = [a]_x u.
        du_jv = q.du_dp[0] @ jv
        crosses, ax = self._crosses, self._skew
        for j in range(2):
            a = axes[:, j]
            ax[0, 1], ax[0, 2], ax[1, 2] = -a[2], a[1], -a[0]
            ax[1, 0], ax[2, 0], ax[2, 1] = a[2], -a[1], a[0]
            crosses[j::2] = self._frame @ ax.T  # rows i: a_j x u_i = [a_j]_x u_i
        d = crosses @ jw
        dt_a = axes.T @ q.d_tangent[0]  # (a . dt) for a = yb, zb
        dn_a = axes.T @ q.d_normal[0]
        d[0] += dt_a[0] * du_jv
        d[1] += dt_a[1] * du_jv
        d[2] += dn_a[0] * du_jv
        d[3] += dn_a[1] * du_jv
        return d
