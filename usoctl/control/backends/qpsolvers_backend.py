"""Any QP solver qpsolvers knows (OSQP, DAQP, ProxQP, ...) on the controller's QP.

For trying solvers, not for speed: qpsolvers builds the solver's problem anew every tick (OSQP
sets up a new workspace each call, about 0.7 ms). Solvers that iterate (OSQP, ProxQP) stop at a
tolerance, so their steps are never trusted to satisfy the rows exactly: the controller checks
every step with the full nonlinear kinematics (:attr:`QPBackend.row_tolerance` is ``None``),
except for DAQP, an exact active-set method called with the direct backend's tolerance.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse

from ...errors import ConfigError, SolverError
from ...model.blade import BladeState
from ..qp import QPProblem
from .base import QPBackend
from .daqp_backend import DAQP_PRIMAL_TOL

#: Settings per solver: tight tolerances (the rows are in metres). OSQP runs without its
#: polishing step, which osqp 1.x reports on stdout even when not verbose (it would corrupt
#: ``usoctl run --json``); its ADMM iterate meets 1e-9, and every step is verified anyway.
SOLVER_SETTINGS: dict[str, dict[str, Any]] = {
    "daqp": {"primal_tol": DAQP_PRIMAL_TOL},
    "osqp": {
        "eps_abs": 1e-9,
        "eps_rel": 0.0,
        "polishing": False,
        "max_iter": 20000,
        "raise_error": False,  # an unsolved problem is reported as no solution
    },
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
}
#: Row tolerance [m or sin] a solver's solution is known to meet (only DAQP's is exact).
ROW_TOLERANCE: dict[str, float] = {"daqp": DAQP_PRIMAL_TOL}


class QpsolversBackend(QPBackend):
    """Solves the controller's QP through ``qpsolvers.solve_qp`` with the named solver.

    Args:
        solver: A name from ``qpsolvers.available_solvers`` (``"osqp"`` by default).
        **settings: Solver settings; they override :data:`SOLVER_SETTINGS`.

    Raises:
        ConfigError: the solver is not installed.
    """

    name = "qpsolvers"

    def __init__(self, solver: str = "osqp", **settings: Any):
        available = sorted(qpsolvers.available_solvers)
        if solver not in available:
            raise ConfigError(f"QP solver {solver!r} is not installed; available: {available}")
        self.solver = solver
        self.settings = {**SOLVER_SETTINGS.get(solver, {}), **settings}
        self.row_tolerance = ROW_TOLERANCE.get(solver)
        self.name = f"qpsolvers/{solver}"
        self._sparse = solver in qpsolvers.sparse_solvers

    def solve(self, qp: QPProblem, state: BladeState, target: np.ndarray, out: np.ndarray) -> None:
        m = qp.active_rows
        H, G = qp.H, qp.G[:m] if m else None
        if self._sparse:  # a sparse solver takes CSC matrices (converted here, not in qpsolvers)
            H = scipy.sparse.csc_matrix(H)
            G = scipy.sparse.csc_matrix(G) if G is not None else None
        try:
            x = qpsolvers.solve_qp(
                H,
                qp.c,
                G,
                qp.h[:m] if m else None,
                lb=qp.lb,
                ub=qp.ub,
                solver=self.solver,
                **self.settings,
            )
        except Exception as e:  # solvers raise their own exception types
            raise SolverError(f"{self.solver} (qpsolvers) raised {e!r}", qp.as_dict()) from e
        if x is None or not np.all(np.isfinite(x)):
            raise SolverError(f"{self.solver} (qpsolvers) found no solution", qp.as_dict())
        out[:] = x
