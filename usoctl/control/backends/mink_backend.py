"""The reference backend: the same tasks and fixtures through mink on the MJCF.

mink builds the QP from MuJoCo's kinematics (``FrameTask`` on the ``blade_tip`` site, a
``PostureTask``), the fixtures are wrapped as mink ``Limit``\\ s, the joint step bounds are the
controller's (limits and trust region, read from its problem), and qpsolvers calls DAQP with the
same tight tolerance. Slower than the direct backend; used to check it.
"""

from __future__ import annotations

from collections.abc import Sequence

import mink
import numpy as np
from mink.limits.limit import Constraint as MinkConstraint

from ...errors import ConfigError, SolverError
from ...model.blade import BladeState
from ...model.kinematics import RobotModel
from ...model.mjcf import TIP_SITE, build_model
from ...model.mujoco_kinematics import MujocoKinematics
from ..qp import ControllerGains, QPProblem
from ..virtual_fixtures import Fixture
from .base import QPBackend
from .daqp_backend import DAQP_PRIMAL_TOL


class FixtureLimit(mink.Limit):
    """A usoctl fixture as a mink ``Limit``: the blade state comes from MuJoCo."""

    def __init__(self, fixture: Fixture, kinematics: MujocoKinematics):
        self.fixture = fixture
        self.kinematics = kinematics
        self.state = BladeState(kinematics.nq)

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float):
        self.kinematics.read(self.state)  # configuration.update ran mj_kinematics + mj_comPos
        G, h = self.fixture.compute_qp_inequalities(self.state, dt)
        return MinkConstraint(G, h)


class StepBoundsLimit(mink.Limit):
    """The controller's joint step bounds ``lb <= dq <= ub`` as mink rows."""

    def __init__(self, nq: int):
        self.lb = np.zeros(nq)
        self.ub = np.zeros(nq)
        self.eye = np.eye(nq)

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float):
        return MinkConstraint(np.vstack([self.eye, -self.eye]), np.r_[self.ub, -self.lb])


class MinkBackend(QPBackend):
    """Solves the controller's QP with mink (see the module docstring)."""

    name = "mink"
    row_tolerance = None  # mink's rows come from MuJoCo, not the controller's problem
    uses_controller_qp = False

    def attach(
        self,
        robot: RobotModel,
        fixtures: Sequence[Fixture],
        gains: ControllerGains,
        posture: np.ndarray,
        dt: float,
    ) -> None:
        if robot.cell is None:
            raise ConfigError("the mink backend needs a robot loaded from a cell (for the MJCF)")
        self.model = build_model(robot.cell.mjcf, robot.tool)
        self.configuration = mink.Configuration(self.model)
        self.kinematics = MujocoKinematics(self.model, self.configuration.data)
        self.frame_task = mink.FrameTask(
            TIP_SITE,
            "site",
            position_cost=gains.position_cost,
            orientation_cost=gains.orientation_cost,
        )
        self.posture_task = mink.PostureTask(
            self.model, cost=gains.posture_cost, gain=gains.posture_gain
        )
        self.posture_task.set_target(posture)
        self.fixture_limits = [FixtureLimit(f, self.kinematics) for f in fixtures]
        self.bounds = StepBoundsLimit(robot.nq)
        self.damping = gains.damping
        self.dt = dt

    def solve(self, qp: QPProblem, state: BladeState, target: np.ndarray, out: np.ndarray) -> None:
        self.configuration.update(state.q)
        self.frame_task.set_target(mink.SE3.from_matrix(target))
        self.bounds.lb[:] = qp.lb
        self.bounds.ub[:] = qp.ub
        limits = [self.bounds, *self.fixture_limits[: qp.active_fixtures]]
        try:
            velocity = mink.solve_ik(
                self.configuration,
                [self.frame_task, self.posture_task],
                self.dt,
                solver="daqp",
                damping=self.damping,
                limits=limits,
                primal_tol=DAQP_PRIMAL_TOL,
            )
        except mink.NoSolutionFound as e:
            raise SolverError(f"mink/DAQP found no solution: {e}", qp.as_dict()) from e
        out[:] = velocity * self.dt
