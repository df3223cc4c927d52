"""The path query of a layout's blade points, in the buffer the kernels read.

:func:`.kernels.build`, :func:`.kernels.check_trial` and :func:`.kernels.fixture_minima` read
the rows of fixtures along a path from the path coordinates of the layout's blade points and
of the tip (:func:`.kernels.path_views`). :class:`PathBuffer` fills that buffer with one
compiled call (:meth:`~usoctl.geometry.path.SurfacePath.locate_pose_into`) before each of them.

The buffer remembers the pose it was located at (:func:`.kernels.same_located_pose`): the pose
the nonlinear check accepted is the next tick's commanded pose, bit for bit, so the next
:func:`.kernels.build` reads the same query without locating again. Only an identical pose
(position, deflection and rotation, every bit) reuses it; the query is a pure function of them.
"""

from __future__ import annotations

import numpy as np

from ...geometry.path import PathQuery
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
        kp, o = k + 1, 0
        views = []
        for shape in ((kp, 3), (kp, 3, 3), *[(kp, 3)] * 5, (k, 3)):
            size = int(np.prod(shape))
            views.append(self.pbuf[o : o + size].reshape(shape))
            o += size
        self.query = PathQuery(*views[:7])
        self._offsets = views[7]
        self._oframe = self.pbuf[o : o + 16].reshape((4, 4))
        self._world = np.zeros((kp, 3))
        self._shifted = np.zeros(3)
        #: The shifted position and rotation of the last query (NaN: none yet).
        self._located = np.full(12, np.nan)

    def locate(self, position: np.ndarray, rotation: np.ndarray, deflection: np.ndarray) -> None:
        """The query of the blade points and the tip (last) at the pose shifted by
        ``deflection`` (3,) [m], and the tip's local frame; nothing for a planar layout."""
        if self.path is None or kernels.same_located_pose(
            self._located, position, rotation, deflection
        ):
            return
        shifted = self._shifted
        np.add(position, deflection, out=shifted)
        self.path.locate_pose_into(
            self.layout.points, shifted, rotation, self._offsets, self._world, self.query
        )
        frame, q = self._oframe, self.query
        frame[:3, 0] = q.tangent[-1]
        frame[:3, 2] = q.normal[-1]
