"""DAQP called directly on the controller's QP: the default, fast backend."""

from __future__ import annotations

import daqp
import numpy as np

from ...errors import SolverError
from ...model.blade import BladeState
from ..qp import QPProblem
from .base import QPBackend

#: DAQP feasibility tolerance: the default 1e-6 lets a metre-scaled fixture be crossed by 1 um.
DAQP_PRIMAL_TOL = 1e-10


class DaqpBackend(QPBackend):
    """Solves the QP with ``daqp.solve`` on the problem's own buffers (no copies).

    Args:
        primal_tol: DAQP's feasibility tolerance [m or sin]; also the backend's
            :attr:`row_tolerance`.
    """

    name = "daqp"

    def __init__(self, primal_tol: float = DAQP_PRIMAL_TOL):
        self.primal_tol = float(primal_tol)
        self.row_tolerance = self.primal_tol

    def solve(self, qp: QPProblem, state: BladeState, target: np.ndarray, out: np.ndarray) -> None:
        n, m = qp.c.size, qp.active_rows
        qp.upper[:n] = qp.ub
        qp.lower[:n] = qp.lb
        qp.upper[n : n + m] = qp.h[:m]
        try:
            x, _, exitflag, _ = daqp.solve(
                qp.H,
                qp.c,
                qp.G[:m],
                qp.upper[: n + m],
                qp.lower[: n + m],
                qp.sense[: n + m],
                primal_tol=self.primal_tol,
            )
        except Exception as e:  # daqp raises plain exceptions on bad input
            raise SolverError(f"DAQP raised {e!r}", qp.as_dict()) from e
        if exitflag < 1:
            problem = qp.as_dict()
            problem["exitflag"] = int(exitflag)
            raise SolverError(
                f"DAQP failed with exit flag {exitflag} (1 = optimal; -1 = infeasible)", problem
            )
        out[:] = x


class CompiledBackend(DaqpBackend):
    """DAQP behind the compiled tick (:mod:`usoctl.control.compiled`): the default.

    The controller then builds, solves and verifies each step in compiled kernels with a DAQP
    workspace set up once; fixtures the kernel does not compile make it run the reference
    tick (with :class:`DaqpBackend`'s solve) instead. :meth:`solve` is DaqpBackend's, for the
    reference path's callers.
    """

    name = "compiled"
    compiled = True
