"""Building a cut from a plan: plan + cell -> fixtures, controller, motion program, driver.

Running it is :func:`usoctl.runtime.run.run_cut`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..control.backends import QPBackend, make_backend
from ..control.controller import DiffIKController
from ..control.virtual_fixtures import (
    BladeOrientation,
    BoneKeepOut,
    DepthFloor,
    Fixture,
    LineCorridor,
    ObstacleClearance,
)
from ..drivers.base import RobotDriver
from ..drivers.generator import Generator, OutputGenerator, SimulatedGenerator
from ..drivers.kinematic import KinematicPlant
from ..errors import ConfigError
from ..model.cell import CellSpec, load_cell
from ..model.collision import CollisionScene
from ..model.joint_limits import JointLimits
from ..model.kinematics import RobotModel
from ..model.tool import ToolSpec
from ..motion import CutProgram
from ..plan import Plan

#: Robots accepted by :func:`make_driver` (and ``usoctl run --robot``).
ROBOTS = ("kinematic", "mujoco", "fri")


@dataclass
class CutSetup:
    """Everything a run needs, built from a plan and a cell."""

    plan: Plan
    cell: CellSpec
    robot: RobotModel
    controller: DiffIKController
    program: CutProgram


def fixtures_for_plan(plan: Plan, tool: ToolSpec) -> list[Fixture]:
    """The fixture set of a planned cut: keep-out, corridor, floor, orientation, on its path.

    A straight line and a curved path are the same four fixtures on :attr:`Plan.cut_path` (the
    line as a path of zero curvature). The bone keep-out (armed from the first tick) lets the
    blade into the bone only through the kerf slot along the path; the slot holds the blade
    part that can be below the clearance at the final floor, tilted by up to the orientation
    fixture's cone (:meth:`ToolSpec.immersion_height`). The floor starts at the first pass's
    (:func:`usoctl.safety.arming.FixtureSchedule` moves it pass by pass).
    """
    path, tol = plan.cut_path, plan.tolerances
    immersed = tool.immersion_height(plan.floor_depth, tol.surface_clearance, 2 * tol.orientation)
    if not immersed < tool.blade_length:
        raise ConfigError(
            f"the blade part below the surface clearance, {immersed * 1e3:.3g} mm, must be "
            f"shorter than the blade, {tool.blade_length * 1e3:g} mm (tool {tool.name!r})"
        )
    slot = tool.blade_vertices(immersed)
    return [
        BoneKeepOut(
            path,
            tol.lateral + tool.blade_thickness / 2,
            tol.end_overrun,
            tol.surface_clearance,
            blade_vertices=tool.blade_vertices(),
            slot_vertices=slot,
            upper_vertices=np.vstack([slot[4:], tool.blade_vertices()[4:]]),
        ),
        LineCorridor(path, tol.lateral, tool.edge_ends()),
        DepthFloor(path, float(plan.pass_floor_depths()[0]), tool.edge_corners()),
        BladeOrientation(path, tol.orientation),
    ]


def clearance_fixtures(plan: Plan, robot: RobotModel, dt: float) -> list[Fixture]:
    """One :class:`ObstacleClearance` per obstacle of the plan's scene (none without), all on
    one :class:`~usoctl.model.collision.CollisionScene` (one forward kinematics per state)."""
    scene = plan.scene
    if not scene.obstacles:
        return []
    distances = CollisionScene(robot, scene.obstacles, exact_within=scene.influence)
    return [
        ObstacleClearance(distances, k, scene.influence, scene.approach_speed, dt)
        for k in range(len(scene.obstacles))
    ]


def cut_fixtures(plan: Plan, robot: RobotModel, dt: float) -> list[Fixture]:
    """Every fixture of a cut: the blade's (:func:`fixtures_for_plan`) and the obstacles'
    (:func:`clearance_fixtures`), for a controller at tick ``dt`` [s]."""
    return fixtures_for_plan(plan, robot.tool) + clearance_fixtures(plan, robot, dt)


def joint_limits(robot: RobotModel, cell: CellSpec) -> JointLimits:
    """The cell's joint limits: datasheet positions minus the margin, scaled velocities."""
    return JointLimits(
        robot.q_lower, robot.q_upper, cell.joint_limit_margin, robot.v_max * cell.velocity_scale
    )


def build_cut(
    plan: Plan,
    cell: CellSpec | None = None,
    tick_s: float = 1e-3,
    backend: str | QPBackend = "compiled",
    robot: RobotModel | None = None,
    solver: str | None = None,
    blade_turned: bool = False,
) -> CutSetup:
    """Build the robot model, fixtures, controller and motion program for ``plan``.

    Args:
        plan: The validated plan.
        cell: The cell (``None``: the shipped ``robots/cell.toml``).
        tick_s: Control period [s].
        backend: A backend name (:data:`usoctl.control.backends.BACKENDS`) or object.
        robot: Kinematics to reuse (``None``: loaded from the cell with the plan's tool).
        solver: The qpsolvers solver for ``backend="qpsolvers"``.
        blade_turned: Cut with the blade turned 180 deg about its axis
            (:func:`usoctl.motion.cutting_orientation`).
    """
    cell = cell or load_cell()
    robot = robot or RobotModel.load(cell, plan.tool)
    qp_backend = make_backend(backend, solver) if isinstance(backend, str) else backend
    controller = DiffIKController(
        robot,
        cut_fixtures(plan, robot, tick_s),
        joint_limits(robot, cell),
        tick_s,
        cell.home,
        backend=qp_backend,
    )
    program = CutProgram(plan, robot.tip_pose(cell.home), robot.tool, blade_turned=blade_turned)
    return CutSetup(plan, cell, robot, controller, program)


def make_generator(cell: CellSpec, driver: RobotDriver) -> Generator:
    """The ultrasonic generator: the cell's FRI output over FRI, else a simulated one."""
    if cell.generator_output and hasattr(driver, "set_digital_output"):
        return OutputGenerator(driver, cell.generator_output)
    return SimulatedGenerator()


def make_driver(
    kind: str,
    setup: CutSetup,
    port: int = 30200,
    host: str = "0.0.0.0",
    fri_version: str = "2.5",
) -> RobotDriver:
    """The robot: ``kinematic`` (measured = commanded), ``mujoco`` (servo dynamics) or ``fri``
    (a KUKA controller, real or ``usoctl sim-robot``, on UDP ``host:port``).

    Raises:
        ConfigError: an unknown kind.
    """
    if kind == "kinematic":
        return KinematicPlant(setup.robot.nq)
    if kind == "mujoco":
        from ..drivers.mujoco_plant import MujocoPlant

        return MujocoPlant(setup.cell, setup.robot.tool)
    if kind == "fri":
        from ..drivers.fri import FriDriver

        return FriDriver(
            setup.controller.limits,
            host=host,
            port=port,
            version=fri_version,
            fast_codec=setup.cell.timing.fri_fast_codec,
        )
    raise ConfigError(f"unknown robot {kind!r}; allowed: {', '.join(ROBOTS)}")
