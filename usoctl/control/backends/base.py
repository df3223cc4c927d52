"""The one protocol every QP backend of the controller follows."""

from __future__ import annotations

import abc
from collections.abc import Sequence

import numpy as np

from ...model.blade import BladeState
from ...model.kinematics import RobotModel
from ..qp import ControllerGains, QPProblem
from ..virtual_fixtures import Fixture


class QPBackend(abc.ABC):
    """Solves one tick's QP into a joint step.

    The controller fills a :class:`~usoctl.control.qp.QPProblem` every tick and calls
    :meth:`solve`; a backend either solves that problem (DAQP, any qpsolvers solver) or builds
    the same problem its own way (mink, from MuJoCo's kinematics). Whatever the backend, the
    controller then verifies the step against the nonlinear fixtures.

    Attributes:
        name: Short name for logs and the command line.
        row_tolerance: Bound [m or sin] to which a solution is known to satisfy the rows of
            the controller's :class:`QPProblem`, or ``None`` when it is not known. Only with a
            bound may the controller prove small steps by Taylor's bound instead of checking
            them with the full kinematics.
        uses_controller_qp: False when the backend builds its own QP (it then cannot see the
            controller's deflection compensation).
    """

    name: str = "backend"
    row_tolerance: float | None = None
    uses_controller_qp: bool = True

    def attach(  # noqa: B027 - optional hook
        self,
        robot: RobotModel,
        fixtures: Sequence[Fixture],
        gains: ControllerGains,
        posture: np.ndarray,
        dt: float,
    ) -> None:
        """Called once by the controller; backends that build their own QP keep what they need.

        Args:
            robot: The robot the controller commands.
            fixtures: The controller's fixtures (in row order).
            gains: Objective weights.
            posture: (n,) posture target [rad].
            dt: Control period [s].
        """

    @abc.abstractmethod
    def solve(self, qp: QPProblem, state: BladeState, target: np.ndarray, out: np.ndarray) -> None:
        """Write this tick's joint step (n,) [rad] into ``out``.

        Args:
            qp: The controller's problem, filled for this tick (``qp.active_rows`` rows).
            state: Blade state the step starts from.
            target: (4, 4) tip pose target of the next tick [m].
            out: (n,) output.

        Raises:
            SolverError: no solution (carrying the problem); ``out`` is left unchanged.
        """
