r"""The differential-IK QP controller with hard virtual fixtures.

Each tick solves, for the joint step :math:`\Delta q` [rad],

.. math::

    \min_{\Delta q}\ \tfrac12 \| W (J_e \Delta q + e) \|^2
        + \tfrac12 w_p^2 \| \Delta q + g_p (q - q_0) \|^2 + \tfrac12 \lambda \|\Delta q\|^2
    \quad \text{s.t.}\quad l \le \Delta q \le u,\quad G \Delta q \le h

where :math:`e = \log(T_b^{-1} T^*)` is the body-frame pose error of the tip to the next
tick's target :math:`T^*` and :math:`J_e = -J_{\log}(T^{*-1} T_b)\, J_b` (exactly mink's
``FrameTask`` with gain 1), the posture term (small :math:`w_p`, slow :math:`g_p`) only resolves
the redundant degree of freedom, the bounds are the joint position (with margin) and velocity
limits, and :math:`G, h` the rows of the armed virtual fixtures.

After solving, the step is *verified*: every fixture margin at :math:`q + \Delta q` must be
:math:`\ge -\delta_v` (:data:`VERIFY_TOLERANCE`). Small steps (cutting speeds) are proven by
Taylor's bound on the second derivatives of the blade points; larger ones are checked with the
full nonlinear kinematics. A step that fails is shortened (halved) until it passes, else the
controller holds (:math:`\Delta q = 0`, feasible whenever the current state is); after a
shortened step a trust region keeps the next QP's step at the accepted length, so that a blade
pressed on a boundary slides along it. So a command never leaves the controller past a fixture,
whatever the target.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import daqp
import numpy as np
import pinocchio as pin

from .blade import BladeState
from .errors import SolverError
from .fixtures import Fixture, JointLimits, tightened
from .fixtures.points import CompiledPointFixtures, PointFixture
from .kinematics import RobotModel

#: Accepted fixture violation of a verified step [m or sin]: below the 1e-9 test bound.
VERIFY_TOLERANCE = 5e-10
#: DAQP feasibility tolerance: the default 1e-6 lets a metre-scaled fixture be crossed by 1 um.
DAQP_PRIMAL_TOL = 1e-10
_INF = 1e30
#: Smallest trust region [rad]: the blade can always creep (1e-9 rad/tick).
MIN_TRUST = 1e-9


class StepStatus(enum.IntEnum):
    """Outcome of :meth:`DiffIKController.update` (ruckig style: a status, not an exception)."""

    OK = 0
    #: The QP step was shortened so that the nonlinear fixtures hold.
    SHORTENED = 1
    #: No shortened step held the fixtures: the controller holds the current state.
    HOLD = 2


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
    """Preallocated buffers of one tick's QP (filled in place, no allocation per tick)."""

    def __init__(self, nq: int, rows: int):
        self.H = np.zeros((nq, nq))
        self.c = np.zeros(nq)
        self.lb = np.zeros(nq)
        self.ub = np.zeros(nq)
        self.G = np.zeros((rows, nq))
        self.h = np.zeros(rows)
        self.margins = np.zeros(rows)
        self.active_rows = rows
        # DAQP's stacked form: simple bounds first, then the rows.
        self.upper = np.zeros(nq + rows)
        self.lower = np.full(nq + rows, -_INF)
        self.sense = np.zeros(nq + rows, dtype=np.int32)

    def as_dict(self) -> dict:
        m = self.active_rows
        return {
            "H": self.H.copy(),
            "c": self.c.copy(),
            "G": self.G[:m].copy(),
            "h": self.h[:m].copy(),
            "lb": self.lb.copy(),
            "ub": self.ub.copy(),
        }


class DaqpBackend:
    """Solves the QP by calling DAQP directly (the default, fast backend)."""

    name = "daqp"

    def __init__(self, primal_tol: float = DAQP_PRIMAL_TOL):
        self.primal_tol = primal_tol

    def solve(self, qp: QPProblem, out: np.ndarray) -> None:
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


class DiffIKController:
    """Tracks a tip pose target under joint limits and (when armed) virtual fixtures.

    Args:
        robot: Kinematics (Pinocchio) used for the task, the fixtures and the verification.
        fixtures: The virtual fixtures of the procedure (active while :attr:`armed`).
        limits: Joint position/velocity limits (always active).
        dt: Control period [s].
        posture: (n,) posture target :math:`q_0` [rad] (the home configuration).
        gains: Objective weights.
        backend: ``"daqp"`` (default) or ``"mink"`` (the reference; slower).
    """

    def __init__(
        self,
        robot: RobotModel,
        fixtures: Sequence[Fixture],
        limits: JointLimits,
        dt: float,
        posture: np.ndarray,
        gains: ControllerGains | None = None,
        backend: str = "daqp",
    ):
        if not dt > 0.0:
            raise ValueError(f"dt {dt!r} s must be > 0")
        self.robot = robot
        self.fixtures = list(fixtures)
        self.limits = limits
        self.dt = float(dt)
        self.posture = np.asarray(posture, dtype=float).copy()
        self.gains = gains or ControllerGains()
        self.armed = False
        n = robot.nq
        self.rows = sum(f.rows for f in self.fixtures)
        self.qp = QPProblem(n, self.rows)
        self._slices = []
        start = 0
        for f in self.fixtures:
            self._slices.append(slice(start, start + f.rows))
            start += f.rows
        # The point fixtures (corridor, floor, kerf) are evaluated together, in a few
        # vectorised operations; their rows are scattered to their places in the QP.
        points = [f for f in self.fixtures if isinstance(f, PointFixture)]
        self._points = CompiledPointFixtures(points) if points else None
        self._point_rows = np.concatenate(
            [
                np.arange(r.start, r.stop)
                for f, r in zip(self.fixtures, self._slices, strict=True)
                if isinstance(f, PointFixture)
            ]
            or [np.zeros(0, dtype=np.intp)]
        )
        self._others = [
            (f, r)
            for f, r in zip(self.fixtures, self._slices, strict=True)
            if not isinstance(f, PointFixture)
        ]
        self._point_margins = np.zeros(self._point_rows.size)
        self._point_gradient = np.zeros((self._point_rows.size, n))
        self._weights = np.r_[
            np.full(3, self.gains.position_cost), np.full(3, self.gains.orientation_cost)
        ]
        self._target = pin.SE3.Identity()
        self._dq = np.zeros(n)
        #: Trust region on every joint step [rad]: starts at (and never exceeds) the largest
        #: velocity step; shrinks to the accepted length when a step had to be shortened and
        #: doubles after every step that passed unshortened (see :meth:`update`).
        self.max_step = float(np.max(limits.v_max) * self.dt)
        self.trust = self.max_step
        self._lb_limits = np.zeros(n)
        self._trial = robot.new_state()
        #: Estimated deflection of the true blade from the commanded one, in the base frame [m]
        #: (deflection compensation, :mod:`usoctl.compensation`): the task and the fixtures act
        #: on the commanded blade shifted by it. Zero (off) by default.
        self.deflection = np.zeros(3)
        self._shifted = robot.new_state()
        self._curvature = max(robot.reach, 1.0)
        self.last_margins = np.zeros(self.rows)
        if backend == "daqp":
            self.backend = DaqpBackend()
        elif backend == "mink":
            from .mink_backend import MinkBackend

            self.backend = MinkBackend(robot, self)
        else:
            raise ValueError(f"unknown controller backend {backend!r}; allowed: 'daqp', 'mink'")

    # -- QP assembly -------------------------------------------------------------------------

    def task(self, state: BladeState, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose error :math:`e` (6,) and task Jacobian :math:`J_e` (6, n) (mink's FrameTask)."""
        current = pin.SE3(state.rotation, state.position)
        self._target.rotation = target[:3, :3]
        self._target.translation = target[:3, 3]
        target_in_tip = current.actInv(self._target)
        error = pin.log6(target_in_tip).vector
        jacobian_local = np.empty_like(state.jacobian)
        R = state.rotation
        jacobian_local[:3] = R.T @ state.jacobian[:3]
        jacobian_local[3:] = R.T @ state.jacobian[3:]
        return error, -pin.Jlog6(target_in_tip.inverse()) @ jacobian_local

    def _compensated(self, state: BladeState) -> BladeState:
        """``state`` with the blade shifted by :attr:`deflection` (itself when it is zero)."""
        if not self.deflection.any():
            return state
        shifted = self._shifted
        shifted.q[:] = state.q
        shifted.rotation[:] = state.rotation
        shifted.jacobian[:] = state.jacobian
        np.add(state.position, self.deflection, out=shifted.position)
        return shifted

    def build(self, state: BladeState, target: np.ndarray) -> QPProblem:
        """Fill the QP for a step from ``state`` toward the 4x4 ``target`` tip pose."""
        state = self._compensated(state)
        qp, g = self.qp, self.gains
        error, jac = self.task(state, target)
        wj = self._weights[:, None] * jac
        we = self._weights * error
        posture_error = g.posture_gain * (state.q - self.posture)
        wp2 = g.posture_cost**2
        np.matmul(wj.T, wj, out=qp.H)
        qp.H.flat[:: qp.H.shape[0] + 1] += wp2 + g.damping
        # Residuals W (J_e dq + e), w_p (dq + g_p (q - q0)): c = J_e^T W^2 e + w_p^2 g_p (q - q0)
        np.matmul(we, wj, out=qp.c)
        qp.c += wp2 * posture_error
        self.step_bounds(state.q, qp.lb, qp.ub)
        if self.armed:
            if self._points is not None:
                self._points.evaluate(state, self._point_margins, self._point_gradient)
                qp.margins[self._point_rows] = self._point_margins
                qp.G[self._point_rows] = self._point_gradient
            for fixture, rows in self._others:
                fixture.evaluate(state, qp.margins[rows], qp.G[rows])
            np.negative(qp.G, out=qp.G)
            tightened(qp.margins, out=qp.h)
            qp.active_rows = self.rows
        else:
            qp.active_rows = 0
        return qp

    # -- one tick ----------------------------------------------------------------------------

    def step_bounds(self, q: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> None:
        """Joint step bounds: position/velocity limits intersected with the trust region."""
        self.limits.bounds(q, self.dt, lb, ub)
        # lb' = max(lb, min(-trust, ub)), ub' = min(ub, max(trust, lb)): the trust region never
        # blocks a return the limits demand, and bounds the limits cross stay crossed (the QP
        # then fails: nothing is clipped silently).
        np.maximum(lb, np.minimum(-self.trust, ub), out=self._lb_limits)
        np.minimum(ub, np.maximum(self.trust, lb), out=ub)
        lb[:] = self._lb_limits

    def margins(self, state: BladeState) -> np.ndarray:
        """Nonlinear margins of every fixture at ``state`` (rows,) [m or sin]."""
        out = np.empty(self.rows)
        if self._points is not None:
            out[self._point_rows] = self._points.margins(state, self._point_margins)
        for fixture, rows in self._others:
            out[rows] = fixture.margins(state)
        return out

    def solve(self, state: BladeState, target: np.ndarray) -> np.ndarray:
        """The raw QP step (no verification), for tests and the backend comparison."""
        dq = np.zeros(self.robot.nq)
        self._solve(state, target, dq)
        return dq

    def _solve(self, state: BladeState, target: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Solve this tick's QP into ``dq``; return the current fixture margins."""
        if isinstance(self.backend, DaqpBackend):
            self.build(state, target)
            self.backend.solve(self.qp, dq)
            return self.qp.margins
        if self.deflection.any():
            raise ValueError("deflection compensation needs the 'daqp' backend")
        self.backend.step(state.q, target, self.armed, dq)
        self.step_bounds(state.q, self.qp.lb, self.qp.ub)
        if self.armed:
            self.qp.margins[:] = self.margins(state)
        return self.qp.margins

    def _within_taylor_bound(self, dq: np.ndarray) -> bool:
        r"""True when the step is small enough that no fixture can be crossed, by Taylor's bound.

        For a margin :math:`m = u^T p` of a blade point, every mixed second derivative is
        bounded by the point's distance to the joint axes, :math:`|\partial^2 m /
        \partial q_i \partial q_j| \le \rho` (:attr:`RobotModel.reach`; 1 for the orientation
        margins, dot products of unit vectors), so the true margin after the step is at least
        the linear prediction minus :math:`\tfrac12 \rho \|\Delta q\|_1^2`. The rows make the
        linear prediction :math:`\ge \min(m, 0)` up to the solver's tolerance, so if
        :math:`\tfrac12 \rho \|\Delta q\|_1^2` + tolerance :math:`\le \delta_v` the step
        passes the verification for sure. Only for the direct backend (it has the rows).
        """
        if not isinstance(self.backend, DaqpBackend):
            return False
        l1 = float(np.abs(dq).sum())
        return 0.5 * self._curvature * l1 * l1 + DAQP_PRIMAL_TOL <= VERIFY_TOLERANCE

    def _adapt_trust(self, alpha: float, dq: np.ndarray) -> None:
        # The linearisation error grows with the square of the step: after a shortened step
        # the next QP gets a box no larger than what was accepted, so that it can slide along
        # the boundary instead of being cut short again; it grows back by 2x per good step.
        if alpha < 1.0:
            accepted = alpha * float(np.max(np.abs(dq)))
            self.trust = max(accepted, MIN_TRUST)
        else:
            self.trust = min(2.0 * self.trust, self.max_step)

    def update(self, state: BladeState, target: np.ndarray, q_next: np.ndarray) -> StepStatus:
        """Compute the next joint command.

        Args:
            state: Blade state at the current command (Jacobian filled).
            target: (4, 4) tip pose target for the next tick [m].
            q_next: (n,) output: the verified next joint command [rad].

        Returns:
            :class:`StepStatus`.

        Raises:
            SolverError: the QP has no solution (carries the problem).
        """
        dq = self._dq
        current = self._solve(state, target, dq)
        # The bounds are exact (linear in q); only clip the solver's own round-off.
        np.maximum(dq, self.qp.lb, out=dq)
        np.minimum(dq, self.qp.ub, out=dq)
        status = StepStatus.OK
        if self.armed and self._within_taylor_bound(dq):
            # Proven without the extra forward kinematics (see _within_taylor_bound).
            np.add(state.q, dq, out=q_next)
            np.subtract(current, self.qp.G @ dq, out=self.last_margins)  # linear prediction
            self._adapt_trust(1.0, dq)
            return status
        if self.armed:
            # A fixed acceptance floor (not relative to the current margin, which would let a
            # violation creep by the tolerance every tick); a state already past it (only
            # possible from outside, e.g. a measured state) must not get worse.
            floor = np.minimum(current, -VERIFY_TOLERANCE)
            alpha = 1.0
            for _ in range(30):
                np.add(state.q, alpha * dq, out=q_next)
                self.robot.update_pose(q_next, self._trial)
                self._trial.position += self.deflection
                trial = self.margins(self._trial)
                if np.all(trial >= floor):
                    self.last_margins[:] = trial
                    self._adapt_trust(alpha, dq)
                    return status
                alpha *= 0.5
                status = StepStatus.SHORTENED
            q_next[:] = state.q
            self.last_margins[:] = current
            self._adapt_trust(0.0, dq)
            return StepStatus.HOLD
        np.add(state.q, dq, out=q_next)
        return status
