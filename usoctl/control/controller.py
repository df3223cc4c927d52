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

**Two implementations of the same tick.** With the ``compiled`` backend (the default) the
whole step runs in compiled kernels (:mod:`usoctl.control.compiled`: build, a DAQP workspace
set up once, Taylor proof, nonlinear check); the methods below (:meth:`build`,
:meth:`DiffIKController.margins`, ...) are the *reference* tick in Python and numpy, which every
other backend uses, which runs when a fixture is not compiled (:attr:`tick_path` says which
runs), and against which the compiled one is tested (same commands to 1e-12 rad).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from ..errors import ConfigError
from ..model.blade import BladeState
from ..model.joint_limits import JointLimits
from ..model.kinematics import RobotModel
from .backends import CompiledBackend, QPBackend
from .compiled import CompiledTick, KernelUnsupported
from .compiled.kernels import S_TRUST
from .qp import ControllerGains, QPProblem
from .virtual_fixtures import Fixture, FixtureSet, tightened

#: Accepted fixture violation of a verified step [m or sin]: below the 1e-9 test bound.
VERIFY_TOLERANCE = 5e-10
#: Smallest trust region [rad]: the blade can always creep (1e-9 rad/tick).
MIN_TRUST = 1e-9


class StepStatus(enum.IntEnum):
    """Outcome of :meth:`DiffIKController.update` (ruckig style: a status, not an exception)."""

    OK = 0
    #: The QP step was shortened so that the nonlinear fixtures hold.
    SHORTENED = 1
    #: No shortened step held the fixtures: the controller holds the current state.
    HOLD = 2


_STATUSES = (StepStatus.OK, StepStatus.SHORTENED, StepStatus.HOLD)


class DiffIKController:
    """Tracks a tip pose target under joint limits and (when armed) virtual fixtures.

    Args:
        robot: Kinematics (Pinocchio) used for the task, the fixtures and the verification.
        fixtures: The virtual fixtures of the procedure (active while :attr:`armed`).
        limits: Joint position/velocity limits (always active).
        dt: Control period [s].
        posture: (n,) posture target :math:`q_0` [rad] (the home configuration).
        gains: Objective weights.
        backend: The QP backend (:func:`usoctl.control.backends.make_backend`); ``None``: the
            compiled tick.

    Raises:
        ConfigError: ``dt`` not positive, or a fixture without rows.
    """

    def __init__(
        self,
        robot: RobotModel,
        fixtures: Sequence[Fixture],
        limits: JointLimits,
        dt: float,
        posture: np.ndarray,
        gains: ControllerGains | None = None,
        backend: QPBackend | None = None,
    ):
        if not dt > 0.0:
            raise ConfigError(f"control period dt = {dt!r} s not allowed; must be > 0 s")
        empty = [f.name for f in fixtures if f.rows < 1]
        if empty:
            raise ConfigError(f"fixtures without rows: {empty}; every fixture needs >= 1 row")
        self.robot = robot
        self.fixtures = list(fixtures)
        self.limits = limits
        self.dt = float(dt)
        self.posture = np.asarray(posture, dtype=float).copy()
        self.gains = gains or ControllerGains()
        # The fixtures armed from the start (the bone keep-out) come first: the QP's active rows
        # are always a prefix, the rest added while :attr:`armed`.
        self.fixtures = [f for f in fixtures if f.armed_from_start] + [
            f for f in fixtures if not f.armed_from_start
        ]
        #: Fixtures armed from the first tick (the first ones of :attr:`fixtures`).
        self.start_fixtures = sum(1 for f in self.fixtures if f.armed_from_start)
        #: Whether the procedure's fixtures (all but the first :attr:`start_fixtures`) are armed.
        self.armed = False
        n = robot.nq
        self.rows = sum(f.rows for f in self.fixtures)
        self.start_rows = sum(f.rows for f in self.fixtures[: self.start_fixtures])
        self.qp = QPProblem(n, self.rows)
        #: Names of the fixtures, in row order (the per-fixture margins follow it).
        self.fixture_names = [f.name for f in self.fixtures]
        starts = np.cumsum([0] + [f.rows for f in self.fixtures])
        self._fixture_starts = starts[:-1].astype(np.intp)
        self._groups = (
            FixtureSet(self.fixtures[: self.start_fixtures], n, 0),
            FixtureSet(self.fixtures[self.start_fixtures :], n, self.start_rows),
        )
        #: (6,) weights W of the task rows (position, orientation).
        self.task_weights = np.r_[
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
        #: (deflection compensation, :mod:`usoctl.estimation.compensation`): the task and the
        #: fixtures act on the commanded blade shifted by it. Zero (off) by default.
        self.deflection = np.zeros(3)
        self._shifted = robot.new_state()
        #: Bound on the second derivatives of every margin [m or sin] (Taylor proof): the
        #: largest of the fixtures' own (:meth:`Fixture.second_derivative_bound`; a curved
        #: path's fixtures: inf, every step checked nonlinearly).
        self.curvature_bound = max(
            [robot.reach, 1.0] + [f.second_derivative_bound(robot.reach) for f in self.fixtures]
        )
        self.last_margins = np.full(self.rows, np.nan)
        self._trial_margins = np.zeros(self.rows)
        self.backend = backend if backend is not None else CompiledBackend()
        self.backend.attach(robot, self.fixtures, self.gains, self.posture, self.dt)
        self._choose_tick()

    def _choose_tick(self) -> None:
        """The compiled tick when the backend is the compiled one and it compiles every
        fixture, else the reference tick; :attr:`tick_path` and :attr:`tick_note` say which
        and why."""
        #: Which tick runs: ``"compiled"`` or ``"reference"`` (:attr:`tick_note` says why).
        self.tick_path = "reference"
        self.tick_note = f"backend {self.backend.name!r}"
        self._compiled: CompiledTick | None = None
        if getattr(self.backend, "compiled", False):
            try:
                self._compiled = CompiledTick(self, VERIFY_TOLERANCE, MIN_TRUST)
                self.tick_path, self.tick_note = "compiled", "all fixtures compiled"
                if self._compiled.layout.external:
                    self.tick_note += "; obstacle clearance rows from coal in Python"
            except KernelUnsupported as e:
                self.tick_note = f"reference tick: {e}"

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
        wj = self.task_weights[:, None] * jac
        we = self.task_weights * error
        posture_error = g.posture_gain * (state.q - self.posture)
        wp2 = g.posture_cost**2
        np.matmul(wj.T, wj, out=qp.H)
        qp.H.flat[:: qp.H.shape[0] + 1] += wp2 + g.damping
        # Residuals W (J_e dq + e), w_p (dq + g_p (q - q0)): c = J_e^T W^2 e + w_p^2 g_p (q - q0)
        np.matmul(we, wj, out=qp.c)
        qp.c += wp2 * posture_error
        self.step_bounds(state.q, qp.lb, qp.ub)
        m = self._activate()
        if m:
            for group in self._groups[: 1 + self.armed]:
                group.evaluate(state, qp.margins, qp.G)
            np.negative(qp.G[:m], out=qp.G[:m])
            tightened(qp.margins[:m], out=qp.h[:m])
        return qp

    def _activate(self) -> int:
        """Set this tick's active rows and fixtures in the QP; return the number of rows."""
        qp = self.qp
        if self.armed:
            qp.active_rows, qp.active_fixtures = self.rows, len(self.fixtures)
        else:
            qp.active_rows, qp.active_fixtures = self.start_rows, self.start_fixtures
        return qp.active_rows

    def prepare(self, state: BladeState, target: np.ndarray) -> None:
        """Let the active fixtures make this tick's choices (:meth:`Fixture.prepare`)."""
        for fixture in self.fixtures[: self.qp.active_fixtures]:
            fixture.prepare(state, target)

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

    def margins(self, state: BladeState, out: np.ndarray | None = None) -> np.ndarray:
        """Nonlinear margins (rows,) [m or sin] at ``state``: of the fixtures active this tick;
        the rows of fixtures not armed are NaN."""
        out = np.empty(self.rows) if out is None else out
        for group in self._groups[: 1 + self.armed]:
            group.margins(state, out)
        if not self.armed:
            out[self.start_rows :] = np.nan
        return out

    @property
    def qp_solver(self) -> str:
        """Where the tick's QP is solved: ``"daqp-c"`` (DAQP's C workspace, inside the compiled
        step), ``"daqp.Model"`` (the compiled tick with DAQP's Python workspace: an installed
        DAQP whose struct layout is not known), or the backend's name (the reference tick)."""
        return self._compiled.solver if self._compiled is not None else self.backend.name

    def fixture_margins(self, out: np.ndarray) -> np.ndarray:
        """Smallest margin of each fixture after the last accepted step [m or sin].

        Args:
            out: (len(fixtures),) output, in the order of :attr:`fixture_names`.

        Returns:
            ``out``; NaN for the fixtures not armed.
        """
        if self.rows:
            np.minimum.reduceat(self.last_margins, self._fixture_starts, out=out)
        return out

    def solve(self, state: BladeState, target: np.ndarray) -> np.ndarray:
        """The raw QP step (no verification), for tests and the backend comparison."""
        dq = np.zeros(self.robot.nq)
        if self._compiled is not None:
            self._activate()
            self._compiled.trust = self.trust
            self._compiled.build(state, target)
            dq[:] = self._compiled.solve()
            return dq
        self._solve(state, target, dq)
        return dq

    def _solve(self, state: BladeState, target: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Solve this tick's QP into ``dq``; return the current fixture margins."""
        qp = self.qp
        self._activate()
        self.prepare(self._compensated(state), target)
        if self.backend.uses_controller_qp:
            self.build(state, target)
        else:  # the backend builds its own QP: it needs only the step bounds and the arming
            if self.deflection.any():
                raise ConfigError(
                    f"deflection compensation needs a backend that solves the controller's QP "
                    f"('daqp' or 'qpsolvers'), not {self.backend.name!r}"
                )
            self.step_bounds(state.q, qp.lb, qp.ub)
            self.margins(state, qp.margins)
        self.backend.solve(qp, state, target, dq)
        return qp.margins

    def _within_taylor_bound(self, dq: np.ndarray) -> bool:
        r"""True when the step is small enough that no fixture can be crossed, by Taylor's bound.

        For a margin :math:`m = u^T p` of a blade point, every mixed second derivative is
        bounded by the point's distance to the joint axes, :math:`|\partial^2 m /
        \partial q_i \partial q_j| \le \rho` (:attr:`RobotModel.reach`; 1 for the orientation
        margins, dot products of unit vectors), so the true margin after the step is at least
        the linear prediction minus :math:`\tfrac12 \rho \|\Delta q\|_1^2`. The rows make the
        linear prediction :math:`\ge \min(m, 0)` up to the solver's tolerance, so if
        :math:`\tfrac12 \rho \|\Delta q\|_1^2` + tolerance :math:`\le \delta_v` the step
        passes the verification for sure. Only for a backend whose solutions are known to meet
        the controller's rows (:attr:`QPBackend.row_tolerance` not ``None``).
        """
        tolerance = self.backend.row_tolerance
        if tolerance is None:
            return False
        l1 = float(np.abs(dq).sum())
        return 0.5 * self.curvature_bound * l1 * l1 + tolerance <= VERIFY_TOLERANCE

    def _adapt_trust(self, alpha: float, dq: np.ndarray) -> None:
        # The linearisation error grows with the square of the step: after a shortened step
        # the next QP gets a box no larger than what was accepted, so that it can slide along
        # the boundary instead of being cut short again; it grows back by 2x per good step.
        if alpha < 1.0:
            accepted = alpha * float(np.max(np.abs(dq)))
            self.trust = max(accepted, MIN_TRUST)
        else:
            self.trust = min(2.0 * self.trust, self.max_step)

    def update(
        self,
        state: BladeState,
        target: np.ndarray,
        q_next: np.ndarray,
        next_state: BladeState | None = None,
    ) -> StepStatus:
        """Compute the next joint command.

        Args:
            state: Blade state at the current command (Jacobian filled).
            target: (4, 4) tip pose target for the next tick [m].
            q_next: (n,) output: the verified next joint command [rad].
            next_state: Optional output: the blade state at ``q_next`` (pose and Jacobian,
                the numbers of ``robot.update(q_next, next_state)``, bit for bit). The
                compiled tick fills it from the kinematics of the trial it accepted, so that a
                step the nonlinear check verified costs one forward kinematics, not two. Not
                ``state`` itself.

        Returns:
            :class:`StepStatus`.

        Raises:
            SolverError: the QP has no solution (carries the problem).
        """
        compiled = self._compiled
        if compiled is not None:
            self._activate()
            compiled.scalars[S_TRUST] = self.trust
            code = compiled.update(state, target, q_next, next_state)
            self.trust = float(compiled.scalars[S_TRUST])
            return _STATUSES[code]
        status = self._reference_update(state, target, q_next)
        if next_state is not None:
            self.robot.update(q_next, next_state)
        return status

    def _reference_update(
        self, state: BladeState, target: np.ndarray, q_next: np.ndarray
    ) -> StepStatus:
        """:meth:`update` on the reference tick (Python and numpy)."""
        dq = self._dq
        current = self._solve(state, target, dq)
        # The bounds are exact (linear in q); only clip the solver's own round-off.
        np.maximum(dq, self.qp.lb, out=dq)
        np.minimum(dq, self.qp.ub, out=dq)
        status = StepStatus.OK
        m = self.qp.active_rows
        if not m:
            np.add(state.q, dq, out=q_next)
            return status
        last = self.last_margins
        last[m:] = np.nan
        if self._within_taylor_bound(dq):
            # Proven without the extra forward kinematics (see _within_taylor_bound).
            np.add(state.q, dq, out=q_next)
            np.subtract(current[:m], self.qp.G[:m] @ dq, out=last[:m])  # linear prediction
            self._adapt_trust(1.0, dq)
            return status
        # A fixed acceptance floor (not relative to the current margin, which would let a
        # violation creep by the tolerance every tick); a state already past it (only
        # possible from outside, e.g. a measured state) must not get worse.
        floor = np.minimum(current[:m], -VERIFY_TOLERANCE)
        trial = self._trial_margins
        alpha = 1.0
        for _ in range(30):
            np.add(state.q, alpha * dq, out=q_next)
            self.robot.update_pose(q_next, self._trial)
            self._trial.position += self.deflection
            self.margins(self._trial, trial)
            if np.all(trial[:m] >= floor):
                last[:m] = trial[:m]
                self._adapt_trust(alpha, dq)
                return status
            alpha *= 0.5
            status = StepStatus.SHORTENED
        q_next[:] = state.q
        last[:m] = current[:m]
        self._adapt_trust(0.0, dq)
        return StepStatus.HOLD
