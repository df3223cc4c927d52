"""A set of fixtures evaluated together: their rows, and the smallest margin of each."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from ...model.blade import BladeState
from .base import Fixture
from .points import CompiledPointFixtures, PointFixture


class FixtureSet:
    """Fixtures whose rows are evaluated together, into rows ``offset ...`` of a larger array.

    The point fixtures (corridor, floor, ...) on one path are evaluated together
    (:class:`CompiledPointFixtures`) and their rows scattered to their places; the others one
    by one.

    Args:
        fixtures: The fixtures, in row order.
        nq: Number of joints n.
        offset: Index of the set's first row in the arrays it fills.
    """

    def __init__(self, fixtures: Sequence[Fixture], nq: int, offset: int = 0):
        self.fixtures = list(fixtures)
        starts = offset + np.cumsum([0] + [f.rows for f in self.fixtures])
        slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(starts)]
        self.rows = int(starts[-1] - offset)
        self._starts = (starts[:-1] - offset).astype(np.intp)
        points = [f for f in self.fixtures if isinstance(f, PointFixture)]
        self.points = CompiledPointFixtures(points) if points else None
        self.point_rows = np.concatenate(
            [
                np.arange(r.start, r.stop)
                for f, r in zip(self.fixtures, slices, strict=True)
                if isinstance(f, PointFixture)
            ]
            or [np.zeros(0, dtype=np.intp)]
        )
        self.others = [
            (f, r)
            for f, r in zip(self.fixtures, slices, strict=True)
            if not isinstance(f, PointFixture)
        ]
        self._margins = np.zeros(self.point_rows.size)
        self._gradient = np.zeros((self.point_rows.size, nq))
        self._own = np.zeros(offset + self.rows)
        self._offset = offset

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        """Fill the set's rows of ``margins`` (rows,) and ``gradient`` (rows, n)."""
        if self.points is not None:
            self.points.evaluate(state, self._margins, self._gradient)
            margins[self.point_rows] = self._margins
            gradient[self.point_rows] = self._gradient
        for fixture, rows in self.others:
            fixture.evaluate(state, margins[rows], gradient[rows])

    def margins(self, state: BladeState, out: np.ndarray) -> None:
        """Fill the set's rows of ``out`` with the nonlinear margins at ``state``."""
        if self.points is not None:
            out[self.point_rows] = self.points.margins(state, self._margins)
        for fixture, rows in self.others:
            out[rows] = fixture.margins(state)

    def minima(self, state: BladeState, out: np.ndarray) -> np.ndarray:
        """Smallest margin of each fixture at ``state``, (len(fixtures),) into ``out``."""
        self.margins(state, self._own)
        np.minimum.reduceat(self._own[self._offset :], self._starts, out=out)
        return out
