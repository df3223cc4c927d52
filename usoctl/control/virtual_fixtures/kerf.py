"""Entry/exit (kerf): the whole blade stays inside the kerf's box around the planned cut."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from .points import AXIS_X, AXIS_Y, PointFixture


class Kerf(PointFixture):
    r"""Keeps every vertex of the blade inside the kerf column over the planned line.

    The kerf is the slot the blade cuts: laterally :math:`|y| \le h_y` (corridor tolerance
    plus half the blade thickness), along the line :math:`-a \le x \le L + a` (the line's
    ends, with the overrun tolerance :math:`a`, 0 by default). Applied to the eight vertices of
    the part of the blade that can be below the surface, it means the blade can only go in and
    out of the bone along the kerf: no lateral escape on insertion or retraction, and the edge
    (the whole blade, not only the tip) never passes an end of the line by more than
    :math:`a`. For vertex :math:`v_k` with
    :math:`x_k = x^T (v_k - o)`, :math:`y_k = y^T(v_k - o)`:

    .. math::

        m = (h_y - y_k,\ h_y + y_k,\ x_k + a,\ L + a - x_k) \ge 0.

    Args:
        plan_frame: (4, 4) plan frame in the base frame [m].
        length: Line length :math:`L` [m], > 0.
        half_width: Lateral half-width :math:`h_y` [m], > 0.
        end_allowance: :math:`a` [m], >= 0.
        vertices: (k, 3) blade vertices in the tip frame [m].
    """

    name = "kerf"

    def __init__(
        self,
        plan_frame: np.ndarray,
        length: float,
        half_width: float,
        end_allowance: float,
        vertices: np.ndarray,
    ):
        if not length > 0.0 or not half_width > 0.0 or not end_allowance >= 0.0:
            raise ConfigError(
                f"kerf needs length > 0, half_width > 0, end_allowance >= 0 [m]; got "
                f"{length!r}, {half_width!r}, {end_allowance!r}"
            )
        self.plan_frame = np.array(plan_frame, dtype=float)
        self.length = float(length)
        self.half_width = float(half_width)
        self.end_allowance = float(end_allowance)
        self.points = np.asarray(vertices, dtype=float)
        self.rows = 4 * len(self.points)

    def row_spec(self):
        k = np.arange(len(self.points))
        ones = np.ones(k.size)
        x, y = np.full(k.size, AXIS_X), np.full(k.size, AXIS_Y)
        hw, a, end = self.half_width * ones, self.end_allowance * ones, self.length * ones
        return (
            np.r_[k, k, k, k],
            np.r_[y, y, x, x],
            np.r_[-ones, ones, ones, -ones],
            np.r_[hw, hw, a, end + a],
        )
