"""The path query of a layout's blade points, in the buffer the kernels read.

:func:`.kernels.build`, :func:`.kernels.check_trial` and :func:`.kernels.fixture_minima` read
the rows of fixtures along a path from the path coordinates of the layout's blade points and
of the tip (:func:`.kernels.path_views`). :class:`PathBuffer` fills that buffer with one
call of the path's compiled query (the kernel of
:meth:`~usoctl.geometry.path.SurfacePath.locate_buffered`, called directly:
:meth:`~usoctl.geometry.path.SurfacePath.buffered_pose_query`) before each of them.

The buffer remembers the pose it was located at (the call's key): the pose
the nonlinear check accepted is the next tick's commanded pose, bit for bit, so the next
:func:`.kernels.step` reads the same query without locating again (it compares the key itself).
Only an identical pose (position, deflection and rotation, every bit) reuses it; the query is a
pure function of them. The buffer also holds each point's warm start of the coarse station
search (:mod:`usoctl.geometry._locate`), which changes how fast a query is found, never what.
"""

from __future__ import annotations

import numpy as np

from ...geometry.path import new_pose_key, pose_buffer_query, pose_buffer_size
from . import kernels
from .layout import KernelLayout


class PathBuffer:
    """The path buffer of a layout (zeros, never filled, for a planar one).

    Args:
        layout: The kernel layout.

    Attributes:
        pbuf: The buffer (:func:`.kernels.path_views`).
    """

    def __init__(self, layout: KernelLayout):
        points = layout.points
        k = len(points)
        self.layout = layout
        self.path = layout.path
        self.pbuf = np.zeros(kernels.path_buffer_size(k))
        #: The pose buffer of the query (:meth:`SurfacePath.locate_buffered`), then the frame.
        self._rows = k + 1
        size = pose_buffer_size(k, self._rows)
        if size + 16 != self.pbuf.size:  # the kernels' views of the buffer, and the query's
            raise AssertionError(f"path buffer {self.pbuf.size} != pose buffer {size} + frame")
        self._pose_buf = self.pbuf[:size]
        self.query, self._offsets = pose_buffer_query(self._pose_buf, k, self._rows)
        #: The shifted position and rotation of the last query, the lowest height (NaN: none).
        self.located = new_pose_key()
        self._points = layout.points
        if self.path is not None:
            self._query, self._table, self._coarse = self.path.buffered_pose_query()

    def locate(self, position: np.ndarray, rotation: np.ndarray, deflection: np.ndarray) -> bool:
        """The query of the blade points and the tip (last) at the pose shifted by
        ``deflection`` (3,) [m] (the kernels fill the tip's local frame from it), unless the
        buffer holds that pose's already; whether it located (never, for a planar layout)."""
        if self.path is None:
            return False
        return bool(
            self._query(
                self._points, position, rotation, deflection, self.located, self._table,
                self._coarse, self._pose_buf, self._rows,
            )
        )  # fmt: skip
