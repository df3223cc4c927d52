"""Each fixture's smallest margin at a blade pose, compiled: the supervisor's per-tick check.

:class:`CompiledMinima` has the shape of :meth:`~..virtual_fixtures.FixtureSet.minima` and the
same result (tested against it); :func:`fixture_minima` returns it, or the
:class:`~..virtual_fixtures.FixtureSet` itself when a fixture is not compiled. Its tables are
its own (not the controller's): the supervisor checks the command with its own evaluation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ...model.blade import BladeState
from ..virtual_fixtures import Fixture, FixtureSet
from ..virtual_fixtures.keep_out import INERT_MARGIN
from . import kernels
from .layout import KernelLayout, KernelUnsupported
from .path_buffer import PathBuffer


class CompiledMinima:
    """Per-fixture minimum margins of ``fixtures`` (in their order) at a blade pose.

    Args:
        fixtures: The fixtures. nq: Number of joints.

    Raises:
        KernelUnsupported: a fixture the kernel does not compile.
    """

    def __init__(self, fixtures: Sequence[Fixture], nq: int):
        self.fixtures = list(fixtures)
        zeros = np.zeros(nq)
        self.layout = KernelLayout(self.fixtures, zeros, np.zeros(6), zeros, zeros, zeros)
        self.paths = PathBuffer(self.layout)
        rows = self.layout.dims[kernels.D_ROWS]
        self.scratch = np.zeros(kernels.scratch_size(nq, rows, len(self.layout.points)))
        self.starts = np.cumsum([0] + [f.rows for f in self.fixtures[:-1]]).astype(np.int64)
        first = kernels.trial_offset(nq, len(self.layout.points))
        self._external_margins = self.scratch[first : first + rows]  # kernels.EXTERNAL rows
        self._zero = np.zeros(3)

    def minima(self, state: BladeState, out: np.ndarray) -> np.ndarray:
        """Smallest margin of each fixture at ``state``'s pose, (len(fixtures),) into ``out``."""
        lay = self.layout
        keep_out = lay.keep_out
        self.paths.locate(state.position, state.rotation, self._zero)
        if lay.external:  # the obstacle clearance: coal, at state.q
            for fixture, rows in lay.external:
                self._external_margins[rows] = fixture.margins(state)
        kernels.fixture_minima(
            state.position, state.rotation, self._zero, -1 if keep_out is None else keep_out.mode,
            INERT_MARGIN, lay.dims, lay.tf, lay.ti, self.scratch, self.starts, out,
            self.paths.pbuf, lay.path is not None,
        )  # fmt: skip
        return out


def fixture_minima(fixtures: Sequence[Fixture], nq: int) -> CompiledMinima | FixtureSet:
    """The compiled per-fixture minima of ``fixtures``, or the reference set when not compiled."""
    try:
        return CompiledMinima(fixtures, nq)
    except KernelUnsupported:
        return FixtureSet(fixtures, nq)
