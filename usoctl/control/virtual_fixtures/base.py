"""Common shape of a virtual fixture: nonlinear margins, their gradient, linearised QP rows."""

from __future__ import annotations

import abc
from typing import NamedTuple

import numpy as np

from ...model.blade import BladeState

#: Linearisation allowance [m or -]: rows are tightened by this much while there is room, so
#: that the second-order error of a normal step does not cross the boundary.
LINEARISATION_ALLOWANCE = 1e-10


class Constraint(NamedTuple):
    r"""Linear inequality :math:`G \Delta q \le h` (mink's shape).

    Attributes:
        G: (m, n) matrix, or ``None`` when inactive.
        h: (m,) vector, or ``None`` when inactive.
    """

    G: np.ndarray | None = None
    h: np.ndarray | None = None

    @property
    def inactive(self) -> bool:
        return self.G is None and self.h is None


class Fixture(abc.ABC):
    r"""A virtual fixture: ``rows`` scalar margins :math:`m_i(q) \ge 0` on the blade.

    A margin is the signed distance to the fixture's boundary (positive inside) in [m] for
    position fixtures, or a dimensionless sine for orientation fixtures. The QP rows keep the
    linearised margin of the *next* tick non-negative:

    .. math::

        m(q + \Delta q) \approx m(q) + \nabla m(q)\,\Delta q \ge \epsilon
        \quad\Longleftrightarrow\quad
        -\nabla m(q)\,\Delta q \le m(q) - \epsilon,

    with :math:`\epsilon = \min(\epsilon_0, \max(m(q), 0))` so that :math:`\Delta q = 0` stays
    feasible whenever the current state is.
    """

    #: Short name used in logs and errors.
    name: str = "fixture"
    #: Number of scalar margins (QP rows).
    rows: int = 0
    #: Unit of the margins, for messages: "m" or "sin".
    unit: str = "m"
    #: Armed from the program's first tick (else from the first insertion on).
    armed_from_start: bool = False

    def prepare(self, state: BladeState, target: np.ndarray) -> None:  # noqa: B027
        """Called once per tick before the rows are built (``target``: 4x4 tip pose [m]).

        A fixture whose rows depend on a choice (:class:`~.keep_out.BoneKeepOut`'s mode)
        makes it here; the rows and margins until the next call follow it.
        """

    def second_derivative_bound(self, reach: float) -> float:
        r"""Bound on :math:`|\partial^2 m_i / \partial q_j \partial q_k|` of every margin.

        The controller proves a small step safe without the nonlinear check when
        :math:`\tfrac12 B \|\Delta q\|_1^2` is below its tolerance, with :math:`B` the largest
        bound of its fixtures. For a margin :math:`u^T p` of a blade point with a fixed
        :math:`u` it is the point's distance to the joint axes, at most ``reach`` [m]
        (:attr:`usoctl.model.kinematics.RobotModel.reach`); a fixture whose boundary curves
        returns a larger one (``math.inf``: always the nonlinear check).
        """
        return reach

    def clearance_margin(self, state: BladeState) -> float:
        """Signed distance of ``state`` to the fixture's allowed set: its smallest margin."""
        return float(self.margins(state).min())

    @abc.abstractmethod
    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        """Fill ``margins`` (rows,) and ``gradient`` (rows, n) = d margins / dq at ``state``."""

    @abc.abstractmethod
    def margins(self, state: BladeState) -> np.ndarray:
        """The nonlinear margins (rows,) at ``state`` (pose only; no Jacobian needed)."""

    def compute_qp_inequalities(self, state: BladeState, dt: float) -> Constraint:
        """Rows ``G dq <= h`` that keep the fixture at the next tick (``dt`` [s] unused)."""
        margins = np.empty(self.rows)
        gradient = np.empty((self.rows, state.q.size))
        self.evaluate(state, margins, gradient)
        return Constraint(-gradient, tightened(margins))


def tightened(margins: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Right-hand side ``h = m - min(eps, max(m, 0))`` of the linearised rows."""
    # np.clip has a large per-call overhead on small arrays; min/max do the same.
    allowance = np.maximum(margins, 0.0)
    np.minimum(allowance, LINEARISATION_ALLOWANCE, out=allowance)
    return np.subtract(margins, allowance, out=out)


def plan_axes(plan_frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Origin and x (along the line), y (lateral), z (outward normal) axes of a plan frame."""
    return (
        plan_frame[:3, 3].copy(),
        plan_frame[:3, 0].copy(),
        plan_frame[:3, 1].copy(),
        plan_frame[:3, 2].copy(),
    )
