"""The compiled tick of :class:`~usoctl.control.controller.DiffIKController`.

One tick is one compiled call, :func:`.kernels.step`: it fills the whole QP (:func:`.kernels.
build`), solves it in DAQP's C workspace set up once (:mod:`.daqp_workspace`: the C functions
``daqp.Model``'s ``update`` and ``solve`` call, hot-started from the previous working set) and
clips and proves the step (:func:`.kernels.finish`). With a DAQP whose struct layout is not
known, the same three steps run as three calls with ``daqp.Model`` in between (the same
commands, bit for bit; :attr:`CompiledTick.solver` says which). Only a step too large for
Taylor's bound (the fast approach, never the cut) takes the nonlinear check: Pinocchio's forward
kinematics at the trial command and :func:`.kernels.check_trial`, halving as the reference does.
A caller that wants the next blade state anyway (the engine does, every tick) passes it: the
accepted trial's kinematics (with the Jacobian) are that state, not computed a second time.

The QP has all the controller's rows on every tick; the rows of fixtures not armed get a zero
row and an infinite bound, so that the workspace's size never changes.

**Obstacle clearance** (:class:`~usoctl.control.virtual_fixtures.ObstacleClearance`): its rows
are computed in Python (coal distances and Pinocchio joint Jacobians, no kernel) and written
into the QP before :func:`.kernels.build`, which leaves them (*external* rows); its margins at
each trial state go where :func:`.kernels.check_trial` reads them. Its Taylor bound is
infinite, so every step of a controller with an obstacle takes the nonlinear check.

**Fixtures along a curved path** (:mod:`.layout`; a straight one is the plane frame's affine
coordinates, computed in the kernels): before
:func:`.kernels.build` (and before each nonlinear check) the blade points at the compensated
state are located on the path by its compiled query
(:meth:`~usoctl.geometry.path.SurfacePath.locate_into`, the tip as the last point) into the
path buffer the kernels read, with the same numpy operations as the reference fixtures
(:class:`~usoctl.control.virtual_fixtures.points.CompiledPointFixtures`); the step kernel
reuses the query of the last accepted trial when the state's pose is that trial's, bit for bit
(it compares the query's pose key), and asks for a query otherwise; the keep-out's
mode choice gets the target's lowest vertex above the local surface from the keep-out's own
query, located only on a tick where both modes hold at the current state (the only case the
target decides: in the slot the target is not located), or held at the last tick (then it is
located before the build, which would otherwise stop to ask for it). A curved path's
coordinates have gradients that jump at its stations
(:mod:`~usoctl.control.virtual_fixtures.points`): every step gets the nonlinear check, as on
the reference tick.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import daqp
import numpy as np

from ...errors import SolverError
from ...geometry.path import new_pose_key, pose_buffer_size
from ..backends.daqp_backend import DAQP_PRIMAL_TOL
from ..virtual_fixtures.base import tightened
from . import kernels
from .daqp_workspace import workspace_for
from .kernels import S_BOTH_HELD, S_TARGET_ABOVE, S_TRUST
from .layout import KernelLayout
from .path_buffer import PathBuffer

if TYPE_CHECKING:
    from ...model.blade import BladeState

#: Halvings of a step before the controller holds (as the reference tick).
MAX_HALVINGS = 30
OK, SHORTENED, HOLD = 0, 1, 2


class CompiledTick:
    """Buffers, DAQP workspace and kernel calls of one controller's compiled tick.

    Args:
        controller: The :class:`~usoctl.control.controller.DiffIKController` (its fixtures,
            limits, gains and QP buffers are used; the kernel writes the same QP buffers the
            reference tick writes). Not imported here: the controller imports this module.
        verify_tolerance: The controller's acceptance floor of a verified step [m or sin].
        min_trust: Smallest trust region [rad].
        c_workspace: Solve in DAQP's C workspace, in the one compiled call that builds the QP
            and finishes the step (:func:`.kernels.step`), when the installed DAQP has a known
            layout (:func:`.daqp_workspace.workspace_for`); ``False``: in ``daqp.Model``
            (three calls: build, solve, finish). The commands are the same bit for bit.

    Raises:
        KernelUnsupported: a fixture the kernel does not compile.
    """

    def __init__(
        self,
        controller: Any,
        verify_tolerance: float,
        min_trust: float,
        c_workspace: bool = True,
    ):
        self.controller = controller
        limits, n = controller.limits, controller.robot.nq
        self.layout = KernelLayout(
            controller.fixtures,
            controller.posture,
            controller.task_weights,
            limits.lower,
            limits.upper,
            limits.v_max,
        )
        self.rows = controller.rows
        row_tolerance = controller.backend.row_tolerance
        self.scalars = self.layout.scalars(
            controller.gains,
            controller.dt,
            controller.curvature_bound,
            -1.0 if row_tolerance is None else row_tolerance,
            verify_tolerance,
            controller.max_step,
            min_trust,
        )
        self.dims = self.layout.dims
        self.scratch = np.zeros(kernels.scratch_size(n, self.rows, len(self.layout.points)))
        # The trial margins of the external rows (the obstacle clearance) are written here.
        first = kernels.trial_offset(n, len(self.layout.points))
        self._trial_margins = self.scratch[first : first + self.rows]
        self.trial = controller.robot.new_state()
        self._qp = controller.qp
        self._path_setup()
        self.workspace = None
        if c_workspace:
            self.workspace = workspace_for(self._qp, DAQP_PRIMAL_TOL)
        #: Which DAQP workspace the tick solves in (:mod:`.daqp_workspace`).
        self.solver = "daqp-c" if self.workspace is not None else "daqp.Model"
        if self.workspace is None:
            self._model_setup(n)
        else:  # the arguments of kernels.step past the state and target (arrays updated in
            w, lay = self.workspace, self.layout  # place, never replaced), in one tuple
            self._step_args = (
                controller.deflection, self.dims, lay.tf, lay.ti, self.scalars, self._qp.buffer,
                self.scratch, self.pbuf, self.paths.located, w.solver, w.exitflag, w.x,
                controller.last_margins,
            )  # fmt: skip

    def _model_setup(self, n: int) -> None:
        """``daqp.Model``'s workspace (the tick's solver when DAQP's C one is not used)."""
        self.model = daqp.Model()
        exitflag, _ = self.model.setup(
            np.eye(n), np.zeros(n), np.zeros((self.rows, n)), np.full(n + self.rows, 1.0),
            np.full(n + self.rows, -1.0), np.zeros(n + self.rows, dtype=np.int32),
        )  # fmt: skip
        if exitflag < 0:
            raise SolverError(f"DAQP workspace setup failed with exit flag {exitflag}", {})
        settings = self.model.settings
        settings["primal_tol"] = DAQP_PRIMAL_TOL
        self.model.settings = settings

    def _path_setup(self) -> None:
        """The path buffer, and the keep-out's target query (its mode choice on a path)."""
        self.paths = PathBuffer(self.layout)
        self.pbuf = self.paths.pbuf
        self.path = self.layout.path
        keep_out = self.layout.keep_out
        self._target_points = None
        if self.path is not None and keep_out is not None:
            self._target_points = np.ascontiguousarray(keep_out.above.points)
            kt = len(self._target_points)
            self._target_rows = kt
            self._target_buf = np.zeros(pose_buffer_size(kt, kt))
            #: The target pose last located, and its lowest vertex height (NaN: none).
            self._target_key = new_pose_key()
            # A contiguous float copy of the target (one compiled signature, whatever the
            # caller's array).
            self._target_pose = np.zeros((4, 4))

    def _target_above(self, target: np.ndarray) -> None:
        """The lowest blade vertex of the target pose above the local surface, less the
        clearance [m], for the keep-out's mode choice (the keep-out's rows at the target)."""
        keep_out = self.layout.keep_out
        if self._target_points is None or self.path is None or keep_out is None:
            return
        pose = self._target_pose
        pose[:] = target
        self.path.locate_buffered(
            self._target_points, pose, self._target_key, self._target_buf, self._target_rows
        )
        self.scalars[S_TARGET_ABOVE] = self._target_key[12] - keep_out.above.clearance

    @property
    def trust(self) -> float:
        return float(self.scalars[S_TRUST])

    @trust.setter
    def trust(self, value: float) -> None:
        self.scalars[S_TRUST] = value

    def build(self, state: BladeState, target: np.ndarray) -> int:
        """Fill the controller's QP for this tick; return the keep-out mode (-1: none), which
        is also set on the keep-out (its reference methods then follow the same mode).

        Raises:
            SolverError: the joint step bounds cross (infeasible QP, as DAQP reports it).
        """
        self._prepare(state, target)
        mode = self._build_kernel(state, target)
        if mode == kernels.NEEDS_TARGET:
            self._target_above(target)
            mode = self._build_kernel(state, target)
        return self._checked(mode)

    def _prepare(self, state: BladeState, target: np.ndarray, locate: bool = True) -> None:
        """What the kernels read besides the state: the active rows, the external rows,
        (with ``locate``) the path query at the state, and the target's height where both
        keep-out modes held at the last tick (else it is located only if the mode needs it)."""
        self.dims[1] = self._qp.active_rows
        if self.layout.external:
            self._external_rows(state)
        if self.path is not None:
            if locate:
                self.paths.locate(state.position, state.rotation, self.controller.deflection)
            self.scalars[S_TARGET_ABOVE] = np.nan
            if self.scalars[S_BOTH_HELD] == 1.0:
                self._target_above(target)

    def _checked(self, mode: int) -> int:
        """The built QP's mode, set on the keep-out; a crossed step bound raised.

        Raises:
            SolverError: the joint step bounds cross (infeasible QP, as DAQP reports it).
        """
        if mode == kernels.BOUNDS_CROSSED:
            qp = self._qp
            j = int(np.argmax(qp.lb - qp.ub))
            problem = qp.as_dict()
            problem["exitflag"] = -1
            raise SolverError(
                f"DAQP failed with exit flag -1 (1 = optimal; -1 = infeasible): the step bounds "
                f"of joint A{j + 1} cross (lower {qp.lb[j]:.6g} rad > upper {qp.ub[j]:.6g} rad)",
                problem,
            )
        if mode >= 0 and self.layout.keep_out is not None:
            self.layout.keep_out.mode = mode
        return mode

    def _build_kernel(self, state: BladeState, target: np.ndarray) -> int:
        """One call of :func:`.kernels.build` on this tick's state and target."""
        lay = self.layout
        return int(
            kernels.build(
                state.q, state.position, state.rotation, state.jacobian, target,
                self.controller.deflection, self.dims, lay.tf, lay.ti, self.scalars,
                self._qp.buffer, self.scratch, self.pbuf,
            )
        )  # fmt: skip

    def _external_rows(self, state: BladeState) -> None:
        """The rows the kernels do not compute (the obstacle clearance's, from coal): margins,
        ``G = -gradient``, ``h``, as the reference :meth:`DiffIKController.build` fills them."""
        qp = self._qp
        for fixture, rows in self.layout.external:
            fixture.evaluate(state, qp.margins[rows], qp.G[rows])
            np.negative(qp.G[rows], out=qp.G[rows])
            tightened(qp.margins[rows], out=qp.h[rows])

    def _external_trial(self, trial: BladeState) -> None:
        """The external rows' margins at a trial state, where :func:`.kernels.check_trial` reads
        them."""
        for fixture, rows in self.layout.external:
            self._trial_margins[rows] = fixture.margins(trial)

    def solve(self) -> np.ndarray:
        """DAQP on the built QP (workspace reused, hot start); the raw step (n,) [rad]."""
        qp, workspace = self._qp, self.workspace
        if workspace is not None:
            exitflag = workspace.solve()
            x = workspace.x.copy()
        else:
            flag = self.model.update(H=qp.H, f=qp.c, A=qp.G, bupper=qp.upper, blower=qp.lower)
            x, _, exitflag, _ = self.model.solve()
            exitflag = flag if flag < 0 else exitflag
        if exitflag < 1:
            self._failed(exitflag)
        return x

    def _failed(self, exitflag: int) -> None:
        """Raise DAQP's failure, its working set reset (it must not seed the next solve).

        Raises:
            SolverError: always, with the problem.
        """
        problem = self._qp.as_dict()
        problem["exitflag"] = int(exitflag)
        if self.workspace is not None:
            self.workspace.reset_working_set()
        else:
            self.model.update(sense=np.zeros(self._qp.upper.size, dtype=np.int32))
        raise SolverError(
            f"DAQP failed with exit flag {exitflag} (1 = optimal; -1 = infeasible)", problem
        )

    def _step(self, state: BladeState, target: np.ndarray, q_next: np.ndarray) -> tuple[int, int]:
        """Build, solve and finish in DAQP's C workspace (:func:`.kernels.step`): the mode and
        :data:`.kernels.PROVEN` or :data:`.kernels.NEEDS_CHECK`.

        Raises:
            SolverError: crossed step bounds, DAQP failed, or the step ended without a step.
        """
        self._prepare(state, target, locate=False)  # (the kernel checks the query's pose)
        mode, status = self._step_kernel(state, target, q_next)
        if status == kernels.NEEDS_LOCATE:
            self.paths.locate(state.position, state.rotation, self.controller.deflection)
            mode, status = self._step_kernel(state, target, q_next)
        if mode == kernels.NEEDS_TARGET:
            self._target_above(target)
            mode, status = self._step_kernel(state, target, q_next)
        self._checked(mode)
        if status == kernels.SOLVER_FAILED:
            assert self.workspace is not None
            self._failed(int(self.workspace.exitflag[0]))
        if status != kernels.PROVEN and status != kernels.NEEDS_CHECK:  # (no such path known)
            raise SolverError(
                f"the compiled step ended without a step (status {status}, mode {mode}): "
                f"nothing is commanded", self._qp.as_dict()
            )  # fmt: skip
        return mode, status

    def _step_kernel(
        self, state: BladeState, target: np.ndarray, q_next: np.ndarray
    ) -> tuple[int, int]:
        """One call of :func:`.kernels.step` on this tick's state and target."""
        mode, status = kernels.step(
            state.q, state.position, state.rotation, state.jacobian, target, *self._step_args,
            q_next,
        )  # fmt: skip
        return int(mode), int(status)

    def update(
        self,
        state: BladeState,
        target: np.ndarray,
        q_next: np.ndarray,
        next_state: BladeState | None = None,
    ) -> int:
        """One verified step into ``q_next``; returns OK / SHORTENED / HOLD (0 / 1 / 2).

        With ``next_state`` given, it is filled at ``q_next`` (pose and Jacobian): a checked
        step's trials are evaluated in it with the full kinematics (the same pose, bit for bit,
        as the pose-only kinematics), so that the accepted trial is the next state.
        """
        c, lay, s, dims = self.controller, self.layout, self.scalars, self.dims
        buf, scratch, last = self._qp.buffer, self.scratch, c.last_margins
        if self.workspace is not None:
            mode, status = self._step(state, target, q_next)
        else:
            mode = self.build(state, target)
            x = self.solve()
            status = kernels.finish(state.q, x, dims, buf, scratch, last, q_next, s)
        if status == kernels.PROVEN:
            if next_state is not None:
                c.robot.update(q_next, next_state)
            return OK
        status, alpha = OK, 1.0
        if next_state is None:
            trial, kinematics = self.trial, c.robot.update_pose
        else:
            trial, kinematics = next_state, c.robot.update
        for halving in range(MAX_HALVINGS):
            if halving:  # (finish filled the full step's)
                kernels.trial_command(state.q, dims, scratch, alpha, q_next)
            kinematics(q_next, trial)
            self.paths.locate(trial.position, trial.rotation, c.deflection)
            if self.layout.external:
                self._external_trial(trial)
            if kernels.check_trial(
                trial.position, trial.rotation, mode, c.deflection, dims, lay.tf, lay.ti, buf,
                scratch, last, alpha, s, self.pbuf,
            ):  # fmt: skip
                return status
            alpha *= 0.5
            status = SHORTENED
        kernels.hold(state.q, dims, buf, last, q_next, s)
        if next_state is not None:
            c.robot.update(q_next, next_state)
        return HOLD
