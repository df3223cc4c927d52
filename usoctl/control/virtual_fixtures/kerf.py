"""Entry/exit (kerf): the immersed blade stays inside the kerf column around the planned cut."""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...geometry.path import SurfacePath
from .points import COORD_S, COORD_Y, PointFixture


class Kerf(PointFixture):
    r"""Keeps every vertex of the immersed blade part inside the kerf column along the path.

    The kerf is the slot the blade cuts: laterally :math:`|y| \le h_y` (corridor tolerance
    plus half the blade thickness), along the path :math:`-a \le s \le L + a` (its ends, with
    the overrun tolerance :math:`a`, 0 by default), with :math:`s_k, y_k` the arc length and
    lateral offset of vertex :math:`v_k` (on a straight line the plan frame's :math:`x, y`).
    Applied to the eight vertices of the part of the blade that can be below the surface, it
    means the blade can only go in and out of the bone along the kerf: no lateral escape on
    insertion or retraction, and the edge (the whole blade, not only the tip) never passes an
    end of the path by more than :math:`a`:

    .. math::

        m = (h_y - y_k,\ h_y + y_k,\ s_k + a,\ L + a - s_k) \ge 0.

    Args:
        path: The cut path (its arc length :math:`L`, > 0).
        half_width: Lateral half-width :math:`h_y` [m], > 0.
        end_allowance: :math:`a` [m], >= 0.
        vertices: (k, 3) blade vertices in the tip frame [m].
    """

    name = "kerf"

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
