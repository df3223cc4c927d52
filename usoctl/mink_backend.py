"""The reference controller backend: the same tasks and fixtures through mink on the MJCF.

mink builds the QP from MuJoCo's kinematics (``FrameTask`` on the ``blade_tip`` site, a
``PostureTask``), the fixtures are wrapped as mink ``Limit``\\ s, and qpsolvers calls DAQP with
the same tight tolerance. Slower than the direct backend; used to check it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mink
import numpy as np
from mink.limits.limit import Constraint as MinkConstraint

from .blade import BladeState
from .errors import SolverError
from .fixtures import Fixture
from .mujoco_model import TIP_SITE, MujocoKinematics, build_model

if TYPE_CHECKING:
    from .controller import DiffIKController
    from .kinematics import RobotModel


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


class JointBoundsLimit(mink.Limit):
    """usoctl's joint step bounds (limits and trust region) as mink rows."""

    def __init__(self, controller: DiffIKController, nq: int):
        self.controller = controller
        self.lb = np.zeros(nq)
        self.ub = np.zeros(nq)
        self.eye = np.eye(nq)

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float):
        self.controller.step_bounds(configuration.q, self.lb, self.ub)
        return MinkConstraint(np.vstack([self.eye, -self.eye]), np.r_[self.ub, -self.lb])


class MinkBackend:
    """Solves the controller's QP with mink (see module docstring)."""

    name = "mink"

    def __init__(self, robot: RobotModel, controller: DiffIKController):
        if robot.cell is None:
            raise ValueError("the mink backend needs a robot loaded from a cell (for the MJCF)")
        self.model = build_model(robot.cell.mjcf, robot.tool)
        self.configuration = mink.Configuration(self.model)
        self.kinematics = MujocoKinematics(self.model, self.configuration.data)
        g = controller.gains
        self.frame_task = mink.FrameTask(
            TIP_SITE, "site", position_cost=g.position_cost, orientation_cost=g.orientation_cost
        )
        self.posture_task = mink.PostureTask(self.model, cost=g.posture_cost, gain=g.posture_gain)
        self.posture_task.set_target(controller.posture)
        self.fixture_limits = [FixtureLimit(f, self.kinematics) for f in controller.fixtures]
        self.bounds = JointBoundsLimit(controller, robot.nq)
        self.damping = g.damping
        self.dt = controller.dt

    def step(self, q: np.ndarray, target: np.ndarray, armed: bool, out: np.ndarray) -> None:
        self.configuration.update(q)
        self.frame_task.set_target(mink.SE3.from_matrix(target))
        limits = [self.bounds, *(self.fixture_limits if armed else [])]
        try:
            velocity = mink.solve_ik(
                self.configuration,
                [self.frame_task, self.posture_task],
                self.dt,
                solver="daqp",
                damping=self.damping,
                limits=limits,
                primal_tol=1e-10,
            )
        except mink.NoSolutionFound as e:
            raise SolverError(f"mink/DAQP found no solution: {e}") from e
        out[:] = velocity * self.dt
