"""Blade orientation: the blade plane stays aligned with the cut plane, edge into the bone."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...model.blade import BladeState
from ...transforms import skew
from .base import Fixture, plan_axes


class BladeOrientation(Fixture):
    r"""Bounds the blade's yaw, roll and pitch from the cutting orientation.

    The cutting orientation has the tip axes :math:`x_b = x` (edge along the line),
    :math:`y_b = -y` (blade plane = cut plane) and :math:`z_b = -z` (edge into the bone).
    With :math:`s = \sin\theta_{tol}` the margins are

    .. math::

        s \mp x^T y_b \ \text{(yaw)},\quad s \mp z^T y_b \ \text{(roll)},\quad
        s \mp x^T z_b \ \text{(pitch)},\quad -z^T z_b - \cos(2\theta_{tol})
        \ \text{(edge into the bone, not flipped)}.

    For a body axis :math:`a` and a fixed unit vector :math:`u`,
    :math:`\partial (u^T a) / \partial q = (a \times u)^T J_\omega`.

    Args:
        plan_frame: (4, 4) plan frame in the base frame [m].
        tolerance: :math:`\theta_{tol}` [rad], in (0, pi/8].
    """

    name = "blade_orientation"
    rows = 7
    unit = "sin"

    def __init__(self, plan_frame: np.ndarray, tolerance: float):
        if not 0.0 < tolerance <= np.pi / 8:
            raise ConfigError(f"orientation tolerance {tolerance!r} rad must be in (0, pi/8]")
        _, self.x, _, self.z = plan_axes(plan_frame)
        self.tolerance = float(tolerance)
        self.sin_tol = float(np.sin(tolerance))
        self.cos_cone = float(np.cos(2.0 * tolerance))
        # Margins m = sign * dots[index] + const over dots = (x.yb, x.zb, z.yb, z.zb):
        # yaw = x.yb, pitch = x.zb, roll = z.yb, cone = -z.zb - cos(2 tol). Public: the
        # compiled tick (usoctl.control.compiled) reads the same rows.
        self._plan_xz = np.vstack([self.x, self.z])
        self._neg_skews = np.stack([-skew(self.x), -skew(self.z)])
        self.row_dots = np.array([0, 0, 2, 2, 1, 1, 3])
        self.row_signs = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
        self.row_constants = np.array([self.sin_tol] * 6 + [-self.cos_cone])

    def _dots(self, state: BladeState) -> np.ndarray:
        # (x, z)^T (y_b, z_b): [[x.yb, x.zb], [z.yb, z.zb]]
        return self._plan_xz @ state.rotation[:, 1:]

    def margins(self, state: BladeState) -> np.ndarray:
        out = np.empty(self.rows)
        np.multiply(self.row_signs, self._dots(state).ravel()[self.row_dots], out=out)
        out += self.row_constants
        return out

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        np.multiply(self.row_signs, self._dots(state).ravel()[self.row_dots], out=margins)
        margins += self.row_constants
        # d(u^T a)/dq = (a x u)^T J_w and a x u = -[u]_x a, for a in (y_b, z_b), u in (x, z):
        # rows of crosses: [y_b x x, z_b x x, y_b x z, z_b x z] (same order as _dots().ravel()).
        crosses = (self._neg_skews @ state.rotation[:, 1:]).transpose(0, 2, 1).reshape(4, 3)
        d = crosses @ state.jacobian[3:]
        np.multiply(self.row_signs[:, None], d[self.row_dots], out=gradient)
