r"""The QP of one control tick: its weights and its preallocated buffers.

.. math::

    \min_{\Delta q}\ \tfrac12 \Delta q^T H \Delta q + c^T \Delta q
    \quad \text{s.t.}\quad l \le \Delta q \le u,\quad G \Delta q \le h

:class:`QPProblem` holds :math:`H, c, l, u, G, h` (and the fixture margins the rows came from)
as buffers made once and filled in place every tick by
:meth:`usoctl.control.controller.DiffIKController.build`; every backend
(:mod:`usoctl.control.backends`) reads them from here.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

#: "No bound" for DAQP's stacked lower bounds of the rows.
INF = 1e30


@dataclass(frozen=True)
class ControllerGains:
    r"""Weights of the QP objective.

    Attributes:
        position_cost: Weight of the tip position error [1/m].
        orientation_cost: Weight of the tip orientation error [1/rad].
        posture_cost: Weight :math:`w_p` of the posture term [1/rad]; small so that it only
            acts in the null space of the pose task.
        posture_gain: Fraction :math:`g_p` of the posture error corrected per tick [-].
        damping: Levenberg-Marquardt damping :math:`\lambda` (mink's default).
    """

    position_cost: float = 1.0
    orientation_cost: float = 1.0
    posture_cost: float = 1e-4
    posture_gain: float = 1e-5
    damping: float = 1e-12


def buffer_layout(nq: int, rows: int) -> tuple[int, ...]:
    """Offsets in :attr:`QPProblem.buffer` of H, c, lb, ub, G, h, margins, upper, lower, end."""
    n, m = nq, rows
    sizes = (n * n, n, n, n, m * n, m, m, n + m, n + m)
    offsets = [0]
    for size in sizes:
        offsets.append(offsets[-1] + size)
    return tuple(offsets)


class QPProblem:
    """Preallocated buffers of one tick's QP (filled in place, no allocation per tick).

    Args:
        nq: Number of joints n.
        rows: Number of fixture rows m (all fixtures armed).

    Attributes:
        H: (n, n) Hessian. c: (n,) linear term.
        lb, ub: (n,) bounds on the joint step [rad].
        G: (m, n) fixture rows; only the first :attr:`active_rows` are in use.
        h: (m,) right-hand side of the rows [m or sin].
        margins: (m,) nonlinear fixture margins at the current state [m or sin].
        active_rows: Rows in use this tick: the first ones (the fixtures armed from the
            start), all while the procedure's fixtures are armed.
        active_fixtures: Fixtures whose rows are in use (the first ones, in row order).
        upper, lower, sense: (n + m,) DAQP's stacked bounds (simple bounds first, then rows).
        buffer: The flat float buffer all the float arrays above are views of.
    """

    def __init__(self, nq: int, rows: int):
        n, m = nq, rows
        # One flat buffer, the arrays its views (the compiled tick takes the buffer whole:
        # :func:`buffer_layout`).
        sizes = buffer_layout(n, m)
        self.buffer = np.zeros(sizes[-1])
        views = [self.buffer[a:b] for a, b in itertools.pairwise(sizes)]
        self.H = views[0].reshape(n, n)
        self.c, self.lb, self.ub = views[1], views[2], views[3]
        self.G = views[4].reshape(m, n)
        self.h, self.margins, self.upper, self.lower = views[5], views[6], views[7], views[8]
        self.lower[:] = -INF
        self.active_rows = rows
        self.active_fixtures = 0
        self.sense = np.zeros(nq + rows, dtype=np.int32)

    def as_dict(self) -> dict:
        """Copies of the active problem (for :class:`~usoctl.errors.SolverError` reports)."""
        m = self.active_rows
        return {
            "H": self.H.copy(),
            "c": self.c.copy(),
            "G": self.G[:m].copy(),
            "h": self.h[:m].copy(),
            "lb": self.lb.copy(),
            "ub": self.ub.copy(),
        }
