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
    """

    def __init__(self, nq: int, rows: int):
        self.H = np.zeros((nq, nq))
        self.c = np.zeros(nq)
        self.lb = np.zeros(nq)
        self.ub = np.zeros(nq)
        self.G = np.zeros((rows, nq))
        self.h = np.zeros(rows)
        self.margins = np.zeros(rows)
        self.active_rows = rows
        self.active_fixtures = 0
        self.upper = np.zeros(nq + rows)
        self.lower = np.full(nq + rows, -INF)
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
