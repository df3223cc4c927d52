"""The arm and the handpiece keep clear of the declared obstacles (the patient, the table).

The closed-loop tests check the logged joint commands with an *independent* distance: the
bodies placed by a second Pinocchio model's forward kinematics and coal's distance called
here directly, not :class:`usoctl.model.collision.CollisionScene` nor the fixture.
"""

from __future__ import annotations

import math
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin
import pytest
import trimesh
from scenes import write_short_constraint_set

from usoctl.control.controller import VERIFY_TOLERANCE
from usoctl.control.virtual_fixtures import ObstacleClearance
from usoctl.drivers import KinematicPlant
from usoctl.engine.loop import ControlLoop
from usoctl.errors import ConfigError
from usoctl.model.collision import (
    WRIST_AND_TOOL,
    CollisionScene,
    Obstacle,
    motion_reach,
    robot_bodies,
)
from usoctl.model.kinematics import RobotModel
from usoctl.plan import load_plan
from usoctl.records.runlog import TickLogWriter, read_log, tick_columns
from usoctl.resources import default_constraint_set
from usoctl.runtime.cut import build_cut
from usoctl.runtime.envelope import envelope_preflight
from usoctl.runtime.run import run_cut
from usoctl.safety.supervisor import Fault, Supervisor

#: A box the wrist passes through on the straight approach from home to above the entry.
TRAY = """
[[obstacle]]
name = "tray"
frame = "robot"
margin_mm = 5.0
box = { center_mm = [568.5, -25.0, 300.0], size_mm = [10.0, 10.0, 30.0] }
"""
#: The table below the patient and the patient's body beside the cut (within the influence
#: distance of the handpiece during the cut: its damper rows are active).
TABLE_AND_PATIENT = """
[[obstacle]]
name = "table"
frame = "robot"
margin_mm = 20.0
halfspace = { point_mm = [0.0, 0.0, -50.0], normal = [0.0, 0.0, 1.0] }

[[obstacle]]
name = "patient"
frame = "robot"
margin_mm = 10.0
box = { center_mm = [900.0, 0.0, 90.0], size_mm = [500.0, 400.0, 280.0] }
"""


def plan_file(tmp_path: Path, scene: str, short: bool = True, name: str = "plan.toml") -> Path:
    path = tmp_path / name
    if short:
        write_short_constraint_set(path)
    else:
        path.write_text(default_constraint_set().read_text())
    path.write_text(path.read_text() + scene)
    return path


class IndependentDistance:
    """Body-obstacle distances from a second Pinocchio model and coal called directly."""

    def __init__(self, robot: RobotModel, obstacles: tuple[Obstacle, ...]):
        self.model = pin.buildModelFromUrdf(robot.urdf)
        self.data = self.model.createData()
        self.bodies = robot_bodies(robot)
        self.obstacles = obstacles
        self.shapes = []
        for o in obstacles:
            tf = coal.Transform3s(o.pose[:3, :3].copy(), o.pose[:3, 3].copy())
            if o.shape == "box":
                self.shapes.append((coal.Box(*o.size), tf))
            elif o.shape == "halfspace":
                self.shapes.append((coal.Halfspace(o.normal, o.offset), tf))
            else:
                raise AssertionError(o.shape)

    def clearances(self, q: np.ndarray) -> np.ndarray:
        """(obstacles, bodies) distance minus margin [m]."""
        pin.forwardKinematics(self.model, self.data, q)
        out = np.zeros((len(self.obstacles), len(self.bodies)))
        for i, b in enumerate(self.bodies):
            joint = self.data.oMi[b.joint]
            a = joint.act(b.a)
            e = joint.act(b.b)
            # A capsule from a to e: coal's capsule is centred, along its z axis.
            z = (e - a) / np.linalg.norm(e - a)
            x = np.cross([1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            tf = coal.Transform3s(np.column_stack([x, np.cross(z, x), z]), 0.5 * (a + e))
            capsule = coal.Capsule(b.radius, float(np.linalg.norm(e - a)))
            for k, (shape, placement) in enumerate(self.shapes):
                if self.obstacles[k].bodies and b.name not in self.obstacles[k].bodies:
                    out[k, i] = np.inf  # the obstacle does not apply to this body
                    continue
                result = coal.DistanceResult()
                d = coal.distance(capsule, tf, shape, placement, coal.DistanceRequest(), result)
                out[k, i] = d - self.obstacles[k].margin
        return out


def run_logged(setup, folder: Path):
    """The program on the kinematic model without the preflight (the loop's own checks only),
    logged."""
    ctrl = setup.controller
    log = TickLogWriter(folder, tick_columns(setup.robot.nq, ctrl.fixture_names))
    loop = ControlLoop(setup.robot, ctrl, KinematicPlant(setup.robot.nq), setup.program, log=log)
    try:
        result = loop.run(setup.cell.home)
    finally:
        log.close()
    return result, read_log(folder)


# -- the scene file ----------------------------------------------------------------------------


def test_every_shape_loads_in_the_base_frame_in_metres(tmp_path):
    mesh = trimesh.creation.box(extents=[40.0, 50.0, 60.0])
    mesh.apply_translation([700.0, 100.0, 30.0])
    mesh.export(tmp_path / "block.stl")
    scene = (
        TABLE_AND_PATIENT
        + """
[[obstacle]]
name = "rail"
frame = "robot"
margin_mm = 3.0
capsule = { a_mm = [400.0, -300.0, 100.0], b_mm = [400.0, 300.0, 100.0], radius_mm = 15.0 }

[[obstacle]]
name = "block"
frame = "robot"
margin_mm = 2.0
mesh = "block.stl"

[scene]
influence_mm = 40.0
approach_speed_mm_s = 80.0
"""
    )
    plan = load_plan(plan_file(tmp_path, scene))
    obstacles = {o.name: o for o in plan.scene.obstacles}
    assert list(obstacles) == ["table", "patient", "rail", "block"]
    assert plan.scene.influence == pytest.approx(0.04)
    assert plan.scene.approach_speed == pytest.approx(0.08)
    table = obstacles["table"]
    assert table.margin == pytest.approx(0.02) and table.offset == pytest.approx(-0.05)
    np.testing.assert_allclose(obstacles["patient"].pose[:3, 3], [0.9, 0.0, 0.09])
    np.testing.assert_allclose(obstacles["patient"].size, [0.5, 0.4, 0.28])
    rail = obstacles["rail"]
    np.testing.assert_allclose(rail.size, [0.015, 0.6])
    np.testing.assert_allclose(rail.pose[:3, 2] * np.sign(rail.pose[1, 2]), [0.0, 1.0, 0.0])
    block = obstacles["block"]
    np.testing.assert_allclose(block.vertices.min(axis=0), [0.68, 0.075, 0.0])
    np.testing.assert_allclose(block.vertices.max(axis=0), [0.72, 0.125, 0.06])
    assert [o["name"] for o in plan.summary_dict()["obstacles"]] == list(obstacles)


BAD_SCENES = {
    "negative margin": (
        'name = "p"\nframe = "robot"\nmargin_mm = -1.0\n'
        "box = { center_mm = [0.0, 0.0, 0.0], size_mm = [1.0, 1.0, 1.0] }",
        "obstacle[0].margin_mm",
        "value -1 mm not allowed; must be > 0 mm",
    ),
    "missing mesh": (
        'name = "p"\nframe = "robot"\nmargin_mm = 1.0\nmesh = "nowhere.stl"',
        "obstacle[0].mesh",
        "nowhere.stl",
    ),
    "empty mesh": (
        'name = "p"\nframe = "robot"\nmargin_mm = 1.0\nmesh = "empty.stl"',
        "obstacle[0].mesh",
        "is empty",
    ),
    "open mesh": (
        'name = "p"\nframe = "robot"\nmargin_mm = 1.0\nmesh = "open.stl"',
        "obstacle[0].mesh",
        "not watertight",
    ),
    "two shapes": (
        'name = "p"\nframe = "robot"\nmargin_mm = 1.0\nmesh = "open.stl"\n'
        "box = { center_mm = [0.0, 0.0, 0.0], size_mm = [1.0, 1.0, 1.0] }",
        "obstacle[0].mesh",
        "exactly one shape of box, capsule, halfspace, mesh",
    ),
    "unknown frame": (
        'name = "p"\nframe = "ct"\nmargin_mm = 1.0\n'
        "box = { center_mm = [0.0, 0.0, 0.0], size_mm = [1.0, 1.0, 1.0] }",
        "obstacle[0].frame",
        "allowed: ['image', 'robot']",
    ),
    "wrong unit": (
        'name = "p"\nframe = "robot"\nmargin_m = 1.0\n'
        "box = { center_mm = [0.0, 0.0, 0.0], size_mm = [1.0, 1.0, 1.0] }",
        "obstacle[0].margin_m",
        "wrong unit 'm'",
    ),
    "zero box edge": (
        'name = "p"\nframe = "robot"\nmargin_mm = 1.0\n'
        "box = { center_mm = [0.0, 0.0, 0.0], size_mm = [1.0, 0.0, 1.0] }",
        "obstacle[0].box.size_mm",
        "edges > 0",
    ),
    "zero normal": (
        'name = "p"\nframe = "robot"\nmargin_mm = 1.0\n'
        "halfspace = { point_mm = [0.0, 0.0, 0.0], normal = [0.0, 0.0, 0.0] }",
        "obstacle[0].halfspace.normal",
        "is zero",
    ),
    "bad name": (
        'name = "a b"\nframe = "robot"\nmargin_mm = 1.0\n'
        "box = { center_mm = [0.0, 0.0, 0.0], size_mm = [1.0, 1.0, 1.0] }",
        "obstacle[0].name",
        "letters, digits, _ or -",
    ),
    "image without registration": (
        'name = "p"\nframe = "image"\nmargin_mm = 1.0\n'
        "box = { center_mm = [0.0, 0.0, 0.0], size_mm = [1.0, 1.0, 1.0] }",
        "scene.registration",
        "need the image registration file",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_bad_scene_input_is_refused_naming_file_key_and_value(tmp_path, case):
    body, key, words = BAD_SCENES[case]
    (tmp_path / "empty.stl").write_text("")
    open_mesh = trimesh.creation.box(extents=[10.0, 10.0, 10.0])
    open_mesh.update_faces(np.arange(len(open_mesh.faces) - 1))  # one triangle missing
    open_mesh.export(tmp_path / "open.stl")
    path = plan_file(tmp_path, "\n[[obstacle]]\n" + body + "\n")
    with pytest.raises(ConfigError) as e:
        load_plan(path)
    message = str(e.value)
    assert str(path) in message and key in message and words in message, message


def test_two_obstacles_of_one_name_are_refused(tmp_path):
    box = 'name = "p"\nframe = "robot"\nmargin_mm = 1.0\nbox = { center_mm = [0.0, 0.0, 0.0], '
    box += "size_mm = [1.0, 1.0, 1.0] }\n"
    path = plan_file(tmp_path, "\n[[obstacle]]\n" + box + "\n[[obstacle]]\n" + box)
    with pytest.raises(ConfigError, match=r"obstacle\[1\]\.name.*two obstacles of that name"):
        load_plan(path)


def test_image_frame_mesh_goes_through_the_registration(tmp_path):
    """A mesh segmented in the image (LPS, mm) lands where the registration puts it: the same
    distances as the box it is, declared in the robot frame."""
    rotation = pin.rpy.rpyToMatrix(0.3, -0.2, 1.1)
    image_in_base = np.eye(4)
    image_in_base[:3, :3] = rotation
    image_in_base[:3, 3] = [620.0, -40.0, 80.0]
    rows = ", ".join("[" + ", ".join(f"{v:.17g}" for v in row) + "]" for row in image_in_base)
    (tmp_path / "registration.toml").write_text(
        f'[registration]\nimage_coordinate_system = "LPS"\nimage_in_base = [{rows}]\n'
    )
    # The box in the base frame: centre (640, 40, 60) mm, axes of the base.
    centre_base = np.array([640.0, 40.0, 60.0])
    extents = np.array([60.0, 80.0, 100.0])
    box_base = trimesh.creation.box(extents=extents)
    box_base.apply_translation(centre_base)
    base_in_image = np.linalg.inv(image_in_base)
    box_image = box_base.copy()
    box_image.apply_transform(base_in_image)
    box_image.export(tmp_path / "pelvis_lps.stl")
    scene = """
[scene]
registration = "registration.toml"

[[obstacle]]
name = "pelvis"
frame = "image"
margin_mm = 5.0
mesh = "pelvis_lps.stl"
"""
    plan = load_plan(plan_file(tmp_path, scene))
    (pelvis,) = plan.scene.obstacles
    assert pelvis.frame == "image" and plan.scene.registration == "registration.toml"
    # (an STL stores float32: micrometres in mm)
    lo, hi = (centre_base - extents / 2) / 1e3, (centre_base + extents / 2) / 1e3
    np.testing.assert_allclose(pelvis.vertices.min(axis=0), lo, atol=1e-7)
    np.testing.assert_allclose(pelvis.vertices.max(axis=0), hi, atol=1e-7)
    robot = RobotModel.load()
    pose = np.eye(4)
    pose[:3, 3] = centre_base / 1e3
    as_box = Obstacle("box", "box", 0.005, pose=pose, size=extents / 1e3)
    mesh_scene = CollisionScene(robot, plan.scene.obstacles)
    box_scene = CollisionScene(robot, [as_box])
    rng = np.random.default_rng(3)
    for _ in range(10):  # apart (a mesh's distance is to its surface, a box's is signed)
        q = robot.cell.home + rng.uniform(-0.3, 0.3, 7)
        d = box_scene.update(q)
        apart = d > 0.0
        np.testing.assert_allclose(mesh_scene.update(q)[apart], d[apart], atol=1e-6)
    assert apart.sum() >= 4


# -- the distances and the fixture -------------------------------------------------------------


def test_distance_gradients_match_finite_differences():
    robot = RobotModel.load()
    plan = load_plan(default_constraint_set())
    pose = np.eye(4)
    pose[:3, 3] = [0.62, 0.1, 0.25]
    obstacles = [
        Obstacle("box", "box", 0.01, pose=pose, size=np.array([0.05, 0.08, 0.1])),
        Obstacle("table", "halfspace", 0.02, normal=np.array([0.0, 0.0, 1.0]), offset=0.0),
    ]
    scene = CollisionScene(robot, obstacles)
    rng = np.random.default_rng(7)
    gradient = np.zeros((len(scene.bodies), robot.nq))
    eps = 1e-6
    for _ in range(10):
        q = robot.cell.home + rng.uniform(-0.4, 0.4, robot.nq)
        for k in range(len(obstacles)):
            numeric = np.zeros_like(gradient)
            for j in range(robot.nq):
                step = np.zeros(robot.nq)
                step[j] = eps
                ahead = scene.update(q + step)[k].copy()
                numeric[:, j] = (ahead - scene.update(q - step)[k]) / (2 * eps)
            scene.gradients(q, k, gradient)
            np.testing.assert_allclose(gradient, numeric, atol=1e-6)
    assert plan.scene.obstacles == ()


def test_the_damper_rows_bound_the_approach_speed():
    """Within the influence distance a row allows d to fall by at most rho (d - d_s) per tick;
    beyond it the row is inert."""
    robot = RobotModel.load()
    pose = np.eye(4)
    pose[:3, 3] = [0.587, 0.0, 0.45]  # above the flange at home
    scene = CollisionScene(robot, [Obstacle("lamp", "box", 0.01, pose=pose, size=np.full(3, 0.05))])
    fixture = ObstacleClearance(scene, 0, influence=0.2, approach_speed=0.1, dt=1e-3)
    state = robot.state(robot.cell.home)
    margins, gradient = np.zeros(fixture.rows), np.zeros((fixture.rows, robot.nq))
    fixture.evaluate(state, margins, gradient)
    true_gradient = scene.gradients(state.q, 0, np.zeros_like(gradient))
    for b in range(fixture.rows):
        if margins[b] < fixture.influence:
            np.testing.assert_allclose(gradient[b] * fixture.ratio, true_gradient[b])
        else:
            assert not gradient[b].any()
    assert fixture.ratio == pytest.approx(0.1 * 1e-3 / 0.2)
    with pytest.raises(ConfigError, match="less than one tick"):
        ObstacleClearance(scene, 0, influence=1e-4, approach_speed=0.5, dt=1e-3)


def test_without_obstacles_the_cut_is_unchanged():
    setup = build_cut(load_plan(None))
    assert setup.controller.fixture_names == [
        "bone_keep_out",
        "line_corridor",
        "depth_floor",
        "blade_orientation",
    ]
    assert setup.controller.tick_path == "compiled"
    assert setup.controller.tick_note == "all fixtures compiled"
    assert math.isfinite(setup.controller.curvature_bound)


def urdf_cylinders(urdf: Path) -> dict[str, tuple[np.ndarray, float, float]]:
    """Each link's visual cylinder read from the URDF's XML: centre in the link frame [m],
    radius, length (the links' visual origins carry no rotation: the axis is the link's z)."""
    import xml.etree.ElementTree as ET

    out = {}
    for link in ET.parse(urdf).getroot().iter("link"):
        visual = link.find("visual")
        if visual is None:
            continue
        origin = visual.find("origin")
        assert origin is None or origin.get("rpy") in (None, "0 0 0")
        centre = np.array(
            [float(v) for v in (origin.get("xyz") if origin is not None else "0 0 0").split()]
        )
        cylinder = visual.find("geometry/cylinder")
        out[link.get("name")] = (
            centre,
            float(cylinder.get("radius")),
            float(cylinder.get("length")),
        )
    return out


def test_the_whole_arm_is_bodies_each_capsule_containing_its_link_cylinder():
    """Links 1 to 7, the flange and the handpiece; each link's URDF cylinder (read from the
    XML) lies in its capsule: the cylinder is the convex hull of its two edge circles and the
    capsule is convex, so the circles' points (sampled) within the capsule prove it."""
    robot = RobotModel.load()
    bodies = robot_bodies(robot)
    assert [b.name for b in bodies] == [f"link_{i}" for i in range(1, 8)] + ["flange", "handpiece"]
    cylinders = urdf_cylinders(robot.urdf)
    angle = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    for body in bodies[:7]:
        centre, radius, length = cylinders[body.name]
        circle = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), 0 * angle])
        points = np.vstack([centre + circle + [0, 0, h * length] for h in (-0.5, 0.5)])
        axis = body.b - body.a
        t = np.clip((points - body.a) @ axis / (axis @ axis), 0.0, 1.0)
        distance = np.linalg.norm(points - (body.a + t[:, None] * axis), axis=1)
        assert distance.max() <= body.radius + 1e-12, body.name
        assert distance.max() > body.radius - 1e-12  # the capsule is the cylinder's radius
        assert body.joint == robot.model.frames[robot.model.getFrameId(body.name)].parentJoint


def test_the_motion_bound_holds_for_every_point_of_every_body():
    """The broad phase's bound: a point of a body moves by at most sum_j rho_bj |dq_j| between
    any two configurations (points sampled on the capsules' end caps, independent kinematics)."""
    robot = RobotModel.load()
    bodies = robot_bodies(robot)
    reach = motion_reach(robot, bodies)
    model = pin.buildModelFromUrdf(robot.urdf)
    data = model.createData()
    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(300):
        q0 = rng.uniform(robot.q_lower, robot.q_upper)
        q1 = q0 + rng.normal(0.0, rng.choice([0.01, 0.3]), 7)
        pin.forwardKinematics(model, data, q0)
        before = [data.oMi[b.joint].copy() for b in bodies]
        pin.forwardKinematics(model, data, q1)
        bound = reach @ np.abs(q1 - q0)
        for i, b in enumerate(bodies):
            cap = rng.normal(size=(20, 3))
            cap *= b.radius / np.linalg.norm(cap, axis=1, keepdims=True)
            local = np.vstack([b.a + cap[:10], b.b + cap[10:]])
            moved = np.array([data.oMi[b.joint].act(x) - before[i].act(x) for x in local])
            ratio = np.linalg.norm(moved, axis=1).max() / bound[i]
            assert ratio <= 1.0 + 1e-12, (b.name, ratio)
            worst = max(worst, ratio)
    assert worst > 0.3  # the bound is not vacuous


def test_the_broad_phase_gives_exact_distances_near_and_lower_bounds_far():
    """Against every pair computed every time, along a random walk with jumps: every distance
    is a lower bound, exact within the influence distance of the margin, each obstacle's least
    exact; far pairs cost no coal call."""
    robot = RobotModel.load()
    pose = np.eye(4)
    pose[:3, 3] = [0.8, 0.0, 0.1]
    lamp = np.eye(4)
    lamp[:3, 3] = [0.3, 0.3, 0.9]
    mesh = trimesh.creation.box(extents=[0.1, 0.2, 0.1])
    mesh.apply_translation([0.2, -0.5, 0.3])
    obstacles = [
        Obstacle("patient", "box", 0.01, pose=pose, size=np.array([0.5, 0.4, 0.28])),
        Obstacle("table", "halfspace", 0.02, normal=np.array([0.0, 0.0, 1.0]), offset=-0.05),
        Obstacle("lamp", "capsule", 0.005, pose=lamp, size=np.array([0.05, 0.3])),
        Obstacle("cart", "mesh", 0.01, vertices=mesh.vertices, faces=mesh.faces),
        Obstacle("bone", "halfspace", 0.005, normal=np.array([0.0, 0.0, 1.0]), offset=0.15,
                 bodies=WRIST_AND_TOOL),
    ]  # fmt: skip
    influence = 0.05
    exact = CollisionScene(robot, obstacles)
    broad = CollisionScene(robot, obstacles, exact_within=influence)
    rng = np.random.default_rng(2)
    q = robot.cell.home.copy()
    near_pairs = 0
    for k in range(2000):
        q = q + rng.normal(0.0, 0.003 if k % 100 else 0.2, 7)
        truth = exact.update(q).copy()
        bound = broad.update(q)
        assert np.all(bound <= truth + 1e-12)
        near = truth < exact.margins[:, None] + influence
        np.testing.assert_array_equal(bound[near], truth[near])
        np.testing.assert_array_equal(bound.min(axis=1), truth.min(axis=1))
        assert np.all(bound[~near] > broad.margins[:, None].repeat(9, axis=1)[~near] + influence)
        near_pairs += int(near.sum())
    assert np.isinf(truth[4, :4]).all() and np.isinf(bound[4, :4]).all()  # not the shoulder's
    assert near_pairs > 1000  # the walk came near
    assert exact.coal_pairs == 2000 * (len(obstacles) * 9 - 4)
    assert broad.coal_pairs < exact.coal_pairs / 3, (broad.coal_pairs, exact.coal_pairs)
    broken = q.copy()
    broken[2] = np.nan  # no bound from a NaN joint: coal decides for the bodies it moves
    np.testing.assert_array_equal(broad.update(broken)[:, 2:], exact.update(broken)[:, 2:])
    assert np.all(broad.distance[:, :2] <= exact.distance[:, :2])  # links 1, 2: before A3
    np.testing.assert_array_equal(broad.update(q).min(axis=1), exact.update(q).min(axis=1))


def test_a_fixture_needs_distances_exact_over_its_influence_distance():
    robot = RobotModel.load()
    table = Obstacle("table", "halfspace", 0.02, normal=np.array([0.0, 0.0, 1.0]), offset=-0.05)
    scene = CollisionScene(robot, [table], exact_within=0.03)
    ObstacleClearance(scene, 0, influence=0.03, approach_speed=0.1, dt=1e-3)
    with pytest.raises(ConfigError, match="exact within 30 mm of the margin, less than the"):
        ObstacleClearance(scene, 0, influence=0.05, approach_speed=0.1, dt=1e-3)


BASE_CART = """
[[obstacle]]
name = "cart"
frame = "robot"
margin_mm = 30.0
box = { center_mm = [-150.0, 0.0, 60.0], size_mm = [100.0, 300.0, 120.0] }
"""


def test_an_obstacle_at_the_base_is_refused_once_before_motion(tmp_path):
    """The base does not move: its URDF cylinder (radius 80 mm, up to 157.5 mm) is checked
    once. A cart 20 mm from it within a 30 mm margin is refused before motion, naming the base,
    the obstacle, the phase and the time; 40 mm away (the cart moved) passes; the table 50 mm
    below the base within a 20 mm margin passes."""
    report = envelope_preflight(build_cut(load_plan(plan_file(tmp_path, BASE_CART)), tick_s=4e-3))
    assert not report["passed"]
    refusal = report["refusal"]
    assert refusal.startswith("the robot's base (base_link, fixed) is within obstacle 'cart': ")
    assert "10 mm inside its 30 mm margin, before the approach (t = 0 s)" in refusal, refusal
    assert refusal.endswith("[base_in_obstacle]")
    farther = BASE_CART.replace("-150.0, 0.0", "-170.0, 0.0")
    plan = load_plan(plan_file(tmp_path, farther + TABLE_AND_PATIENT, name="far.toml"))
    setup = build_cut(plan, tick_s=4e-3)
    scene = next(f for f in setup.controller.fixtures if isinstance(f, ObstacleClearance)).scene
    assert scene.base_distance[0] == pytest.approx(0.04, abs=1e-9)  # cart: 170 - 50 - 80 mm
    assert scene.base_distance[1] == pytest.approx(0.05, abs=1e-9)  # table: 50 mm below
    assert scene.base_intrusion() is None
    report = envelope_preflight(setup)
    assert report["passed"], report["refusal"]


def test_a_mesh_around_the_base_is_refused(tmp_path):
    mesh = trimesh.creation.box(extents=[400.0, 400.0, 400.0])  # the base: up to 157.5 mm
    mesh.export(tmp_path / "housing.stl")
    scene = (
        '\n[[obstacle]]\nname = "housing"\nframe = "robot"\nmargin_mm = 5.0\nmesh = "housing.stl"\n'
    )
    report = envelope_preflight(build_cut(load_plan(plan_file(tmp_path, scene)), tick_s=4e-3))
    assert not report["passed"]
    assert "is within obstacle 'housing': inside it (a closed mesh)" in report["refusal"]


# -- closed loop: every tick clear, or refused before motion -----------------------------------


def test_a_program_through_an_obstacle_never_brings_a_body_inside_its_margin(tmp_path):
    """The straight approach swings the wrist through the tray: the loop, run without the
    preflight, holds every body outside the margin on every tick (independent distance), and
    the preflight refuses the plan naming the body, the obstacle, the phase and the time."""
    plan = load_plan(plan_file(tmp_path, TRAY))
    setup = build_cut(plan, tick_s=2e-3)
    assert setup.controller.tick_path == "compiled"
    result, log = run_logged(setup, tmp_path / "log")
    assert not result.completed  # the tray blocks the way
    independent = IndependentDistance(setup.robot, plan.scene.obstacles)
    q = np.column_stack([log[f"q_cmd_{i + 1}"] for i in range(7)])
    worst = min(float(independent.clearances(qk).min()) for qk in q)
    assert worst >= -VERIFY_TOLERANCE
    assert worst < 1e-3  # it did come close: the fixture held it
    np.testing.assert_allclose(
        log["margin_clearance_tray"],
        [independent.clearances(qk).min() for qk in q],
        atol=1e-9,
    )
    report = envelope_preflight(build_cut(plan, tick_s=2e-3))
    assert not report["passed"]
    refusal = report["refusal"]
    body = report["min_clearance"]["tray"]["body"]
    assert body in {b.name for b in robot_bodies(setup.robot)}
    assert f"the {body} is held" in refusal and "obstacle 'tray'" in refusal
    assert "into the approach (t = " in refusal, refusal


def test_the_reference_tick_keeps_the_same_clearance(tmp_path):
    """The reference tick (another backend) gives the compiled tick's commands to round-off."""
    plan = load_plan(plan_file(tmp_path, TRAY))
    compiled = build_cut(plan, tick_s=2e-3)
    reference = build_cut(plan, tick_s=2e-3, backend="daqp")
    assert reference.controller.tick_path == "reference"
    logs = [run_logged(s, tmp_path / name)[1] for s, name in ((compiled, "c"), (reference, "r"))]
    n = min(len(logs[0]["t_s"]), len(logs[1]["t_s"]))
    for i in range(7):
        np.testing.assert_allclose(logs[0][f"q_cmd_{i + 1}"][:n], logs[1][f"q_cmd_{i + 1}"][:n],
                                   atol=1e-9)  # fmt: skip


def test_the_broad_phase_changes_no_command(tmp_path):
    """The cut beside the patient and the table with the broad phase and with every pair
    computed every tick: the same commands and the same logged clearances (each obstacle's
    least is exact; a far pair's bound only enters an inert row), for a fraction of the coal
    calls."""
    plan = load_plan(plan_file(tmp_path, TABLE_AND_PATIENT))
    broad = build_cut(plan, tick_s=2e-3)
    exact = build_cut(plan, tick_s=2e-3)
    every_pair = CollisionScene(exact.robot, plan.scene.obstacles)
    for fixture in exact.controller.fixtures:
        if isinstance(fixture, ObstacleClearance):
            fixture.scene = every_pair
    scene = next(f for f in broad.controller.fixtures if isinstance(f, ObstacleClearance)).scene
    assert scene.exact_within == plan.scene.influence and every_pair.exact_within == math.inf
    runs = [run_logged(setup, tmp_path / name) for setup, name in ((broad, "b"), (exact, "e"))]
    assert all(result.completed for result, _ in runs)
    logs = [log for _, log in runs]
    assert len(logs[0]["t_s"]) == len(logs[1]["t_s"])
    for column in [f"q_cmd_{i + 1}" for i in range(7)]:
        np.testing.assert_allclose(logs[0][column], logs[1][column], atol=1e-12)
    for name in ("table", "patient"):
        np.testing.assert_allclose(
            logs[0][f"margin_clearance_{name}"], logs[1][f"margin_clearance_{name}"], atol=1e-12
        )
    assert scene.coal_pairs < every_pair.coal_pairs / 4, (scene.coal_pairs, every_pair.coal_pairs)


def test_a_cut_beside_the_patient_completes_clear_on_every_tick(tmp_path):
    """Table and patient within the influence distance during the cut: the run (preflight,
    loop, log, summary) completes; the rehearsal and the summary report each obstacle's
    smallest clearance; every logged tick is clear (independent distance)."""
    plan = load_plan(plan_file(tmp_path, TABLE_AND_PATIENT))
    setup = build_cut(plan, tick_s=2e-3)
    result, summary = run_cut(setup, KinematicPlant(7), tmp_path / "log")
    assert result.completed, result.fault_message
    rehearsed = summary["envelope"]["min_clearance"]
    assert set(rehearsed) == {"table", "patient"}
    assert 0.0 < rehearsed["patient"]["mm"] < plan.scene.influence * 1e3  # damper rows active
    reported = summary["min_clearance_mm"]
    log = read_log(tmp_path / "log")
    independent = IndependentDistance(setup.robot, plan.scene.obstacles)
    q = np.column_stack([log[f"q_cmd_{i + 1}"] for i in range(7)])
    lowest = np.min([independent.clearances(qk).min(axis=1) for qk in q], axis=0)
    assert np.all(lowest >= 0.0)
    for k, name in enumerate(("table", "patient")):
        assert reported[name]["mm"] == pytest.approx(lowest[k] * 1e3, abs=1e-6)
        assert reported[name]["mm"] == pytest.approx(rehearsed[name]["mm"], abs=1e-3)
        assert reported[name]["margin_mm"] == pytest.approx(plan.scene.obstacles[k].margin * 1e3)
    assert reported["patient"]["phase"] in {"approach", "insert", "cut", "retract", "return"}
    from usoctl.cli.replay import format_replay, replay

    _, replayed = replay(tmp_path / "log")
    for name in ("table", "patient"):
        assert replayed["min_clearance"][name]["mm"] == pytest.approx(reported[name]["mm"])
        assert replayed["min_clearance"][name]["t_s"] == pytest.approx(reported[name]["t_s"])
    assert "min clearance patient" in format_replay(replayed)


def test_a_start_inside_an_obstacle_is_refused_before_motion(tmp_path):
    scene = """
[[obstacle]]
name = "drape"
frame = "robot"
margin_mm = 5.0
box = { center_mm = [587.0, 0.0, 300.0], size_mm = [10.0, 10.0, 10.0] }
"""
    report = envelope_preflight(build_cut(load_plan(plan_file(tmp_path, scene)), tick_s=2e-3))
    assert not report["passed"]
    assert "at the start the handpiece is" in report["refusal"]
    assert "margin of obstacle 'drape'" in report["refusal"]


def test_a_box_at_the_elbow_is_refused_at_the_start_naming_the_link(tmp_path):
    """A box 2 mm into the elbow's capsules at home (links 3 and 4 meet at A4, 60 mm radius):
    refused before motion naming the link and the box; the report's smallest clearance is the
    start's, with that link (not a pose nobody commanded)."""
    robot = RobotModel.load()
    elbow = robot.frame_pose(robot.cell.home, robot.model.getFrameId("A4"))[:3, 3] * 1e3
    scene = (
        '\n[[obstacle]]\nname = "lamp"\nframe = "robot"\nmargin_mm = 3.0\n'
        f"box = {{ center_mm = [{elbow[0]:.3f}, {elbow[1] - 108.0:.3f}, {elbow[2]:.3f}], "
        "size_mm = [100.0, 100.0, 100.0] }\n"
    )
    report = envelope_preflight(build_cut(load_plan(plan_file(tmp_path, scene)), tick_s=4e-3))
    assert not report["passed"]
    lowest = report["min_clearance"]["lamp"]
    assert lowest["body"] in {"link_3", "link_4"} and lowest["t_s"] == 0.0
    assert lowest["mm"] == pytest.approx(-5.0, abs=1e-6)  # 2 mm into the body, 3 mm margin
    assert report["refusal"].startswith(f"at the start the {lowest['body']} is 5 mm inside the")
    assert "margin of obstacle 'lamp'" in report["refusal"]


def test_a_start_inside_a_mesh_obstacle_is_refused_before_motion(tmp_path):
    """A closed mesh around the whole wrist: its coal distance (to the surface) is positive,
    the containment check refuses."""
    mesh = trimesh.creation.box(extents=[600.0, 600.0, 600.0])
    mesh.apply_translation([587.0, 0.0, 400.0])
    mesh.export(tmp_path / "tent.stl")
    scene = '\n[[obstacle]]\nname = "tent"\nframe = "robot"\nmargin_mm = 5.0\nmesh = "tent.stl"\n'
    report = envelope_preflight(build_cut(load_plan(plan_file(tmp_path, scene)), tick_s=2e-3))
    assert not report["passed"]
    assert "inside obstacle 'tent' (a closed mesh)" in report["refusal"]
    assert report["refusal"].endswith("[start_in_obstacle]")


def test_the_supervisor_refuses_a_command_inside_a_margin(tmp_path):
    plan = load_plan(plan_file(tmp_path, TRAY))
    setup = build_cut(plan, tick_s=2e-3)
    ctrl = setup.controller
    fixture = next(f for f in ctrl.fixtures if isinstance(f, ObstacleClearance))
    # The clearance alone (a random pose puts the blade in the bone too).
    supervisor = Supervisor(setup.robot, ctrl.limits, [fixture], ctrl.dt)
    rng = np.random.default_rng(1)
    home = setup.cell.home
    for _ in range(200):
        q = home + rng.uniform(-0.15, 0.15, 7)
        state = setup.robot.state(q)
        if fixture.clearance_margin(state) < -1e-4:
            break
    else:
        pytest.fail("no configuration inside the tray's margin found")
    fault = supervisor.check_command(q, state, 1)
    assert fault is not None and fault.fault == Fault.FIXTURE_VIOLATION
    body, _ = fixture.closest(state)
    assert f"the commanded {body} would be" in fault.message
    assert "margin of obstacle 'tray'" in fault.message


def test_usoctl_check_shows_the_smallest_clearance_of_each_obstacle(tmp_path, capsys):
    from usoctl.cli import main

    path = plan_file(tmp_path, TABLE_AND_PATIENT)
    assert main(["check", str(path), "--tick-ms", "4"]) == 0
    out = capsys.readouterr().out
    for name in ("table", "patient"):
        line = next(x for x in out.splitlines() if x.startswith(f"min clearance {name}"))
        assert "mm beyond its" in line and "mm margin (" in line and "s into the" in line
    path = plan_file(tmp_path, TRAY, name="tray.toml")
    assert main(["check", str(path), "--tick-ms", "4"]) == 1
    out = capsys.readouterr().out
    assert "obstacle 'tray'" in out and "min clearance tray" in out


def test_the_shipped_examples_cut_beside_the_patient_and_refuse_the_holder():
    from usoctl.resources import constraints_dir

    scene = load_plan(constraints_dir() / "sacral_transverse_scene.toml")
    assert [o.name for o in scene.scene.obstacles] == ["bone", "table", "patient"]
    report = envelope_preflight(build_cut(scene, tick_s=4e-3))
    assert report["passed"], report["refusal"]
    assert all(c["mm"] > 0.0 for c in report["min_clearance"].values())
    holder = load_plan(constraints_dir() / "approach_through_holder.toml")
    report = envelope_preflight(build_cut(holder, tick_s=4e-3))
    assert not report["passed"]
    assert (
        report["refusal"].startswith("the handpiece is held ")
        and "mm outside the 5 mm margin of obstacle 'holder'" in report["refusal"]
    )
    assert "into the approach (t = " in report["refusal"]


def test_the_live_status_line_carries_the_smallest_clearance():
    from usoctl.live.igtl import RowReader

    columns = tick_columns(7, ["depth_floor", "clearance_table", "clearance_patient"])
    index = {c: i for i, c in enumerate(columns)}
    row = np.zeros(len(columns))
    row[index["margin_clearance_table"]], row[index["margin_clearance_patient"]] = 0.19, 0.0387
    reader = RowReader(columns, lambda q: np.eye(3), np.eye(4), {0: "approach"}, {0: "running"})
    assert reader.status(row).endswith(" generator=off clearance_mm=38.700")
    plain_columns = tick_columns(7, ["depth_floor"])
    plain = RowReader(plain_columns, lambda q: np.eye(3), np.eye(4), {}, {})
    assert "clearance" not in plain.status(np.zeros(len(plain_columns)))


@pytest.mark.parametrize(
    "body", ["link_3", "link_4", "link_5", "link_6", "link_7", "flange", "handpiece"]
)
def test_an_obstacle_where_a_body_ends_its_approach_is_never_entered(tmp_path, body):
    """A box placed beside where ``body`` ends the approach (2 mm into it, far from its start;
    beside the point of the body's axis, an end or the middle, that the approach moves most:
    for link 3 and link 4, the elbow): the direct motion would hit it. Run without the
    preflight, every logged tick keeps every body outside the margin (independent distance),
    ``body`` came within the influence distance; the preflight refuses the plan naming a body,
    the box, the phase and the time, or passes it when the arm's redundancy takes the body
    round the box (the logged run then completed)."""
    path = tmp_path / "free.toml"
    write_short_constraint_set(path)
    free = build_cut(load_plan(path), tick_s=2e-3)
    commands, phases = [], []
    loop = ControlLoop(free.robot, free.controller, KinematicPlant(7), free.program)
    loop.on_tick = lambda step: (commands.append(step.command.copy()), phases.append(step.phase))
    assert loop.run(free.cell.home).completed
    end = max(i for i, phase in enumerate(phases) if phase.name == "APPROACH")
    model = pin.buildModelFromUrdf(free.robot.urdf)
    data = model.createData()
    spec = next(b for b in robot_bodies(free.robot) if b.name == body)

    def points(q):  # the axis's ends and middle, (3, 3) [m]
        pin.forwardKinematics(model, data, q)
        return np.array(
            [data.oMi[spec.joint].act(x) for x in (spec.a, 0.5 * (spec.a + spec.b), spec.b)]
        )

    first, last = points(commands[0]), points(commands[end])
    moved = int(np.argmax(np.linalg.norm((last - first)[:, :2], axis=1)))
    start, stop = first[moved], last[moved]
    ahead = np.r_[(stop - start)[:2], 0.0]
    ahead /= np.linalg.norm(ahead)
    half, margin = 5.0, 3.0  # [mm]
    centre = stop * 1e3 + ahead * (spec.radius * 1e3 + half - 2.0)
    scene = (
        f'\n[[obstacle]]\nname = "box"\nframe = "robot"\nmargin_mm = {margin}\n'
        f"box = {{ center_mm = [{centre[0]:.3f}, {centre[1]:.3f}, {centre[2]:.3f}], "
        f"size_mm = [{2 * half}, {2 * half}, {2 * half}] }}\n"
    )
    path.write_text(path.read_text() + scene)
    plan = load_plan(path)
    setup = build_cut(plan, tick_s=2e-3)
    independent = IndependentDistance(setup.robot, plan.scene.obstacles)
    names = [b.name for b in independent.bodies]
    assert independent.clearances(setup.cell.home).min() > 0.01  # clear at the start
    assert independent.clearances(commands[end])[0, names.index(body)] < 0.0  # hit at the end
    result, log = run_logged(setup, tmp_path / "log")
    q = np.column_stack([log[f"q_cmd_{i + 1}"] for i in range(7)])
    clearances = np.array([independent.clearances(qk)[0] for qk in q])
    assert clearances.min() >= -VERIFY_TOLERANCE
    assert clearances[:, names.index(body)].min() < plan.scene.influence
    report = envelope_preflight(build_cut(plan, tick_s=2e-3))
    if report["passed"]:  # the elbow went round: the cut avoids the box
        assert result.completed and report["min_clearance"]["box"]["mm"] >= 0.0
    else:  # the body, the obstacle, the phase and the time
        refusal = report["refusal"]
        assert "obstacle 'box'" in refusal and refusal.split()[1] in names, refusal
        assert " s into the " in refusal and "(t = " in refusal, refusal


def test_the_bone_surface_keeps_the_handpiece_above_it(tmp_path):
    """``[scene] bone_margin_mm``: the half-space below a straight cut's surface plane is an
    obstacle of the handpiece and the wrist. 5 mm is met by the short cut (1 mm deep: the
    handpiece ends 19 mm above the surface); 25 mm cannot be (the approach ends with the
    handpiece 23 mm above it), and is refused naming the handpiece and the bone."""
    plan = load_plan(plan_file(tmp_path, "\n[scene]\nbone_margin_mm = 5.0\n"))
    (bone,) = plan.scene.obstacles
    assert bone.name == "bone" and bone.shape == "halfspace"
    np.testing.assert_allclose(bone.normal, plan.normal)
    assert bone.offset == pytest.approx(float(plan.normal @ plan.entry))
    report = envelope_preflight(build_cut(plan, tick_s=2e-3))
    assert report["passed"], report["refusal"]
    assert report["min_clearance"]["bone"]["body"] == "handpiece"
    deep = load_plan(plan_file(tmp_path, "\n[scene]\nbone_margin_mm = 25.0\n", name="deep.toml"))
    report = envelope_preflight(build_cut(deep, tick_s=2e-3))
    assert not report["passed"]
    assert "the handpiece is held" in report["refusal"]
    assert "obstacle 'bone'" in report["refusal"] and " s into the " in report["refusal"]


def test_a_bone_margin_on_a_curved_path_is_refused(tmp_path):
    from usoctl.resources import constraints_dir

    text = (constraints_dir() / "sacral_s_curve.toml").read_text()
    (tmp_path / "sacrum_patch.csv").write_bytes(
        (constraints_dir() / "sacrum_patch.csv").read_bytes()
    )
    path = tmp_path / "curve.toml"
    path.write_text(text + "\n[scene]\nbone_margin_mm = 5.0\n")
    with pytest.raises(ConfigError, match=r"scene\.bone_margin_mm.*straight \[line\] cut"):
        load_plan(path)


def test_the_public_api_keeps_the_arm_clear_as_the_command_line_does():
    # An embedding lab's cut (usoctl.Cut, its stepped controller) carries the plan's obstacles:
    # the rehearsal refuses the holder naming it, and the first update of the controller is a
    # refusal with nothing commanded; the cut beside the patient is accepted with its clearances.
    from usoctl import Cut
    from usoctl.engine.step import TickStatus
    from usoctl.resources import constraints_dir

    holder = Cut.from_plan(constraints_dir() / "approach_through_holder.toml", tick_s=4e-3)
    report = holder.check()
    assert not report["passed"] and "margin of obstacle 'holder'" in report["refusal"]
    controller = holder.controller
    step = controller.update(holder.home, 0.0)
    assert step.status == TickStatus.REFUSED and "holder" in step.message
    scene = Cut.from_plan(constraints_dir() / "sacral_transverse_scene.toml", tick_s=4e-3)
    report = scene.check()
    assert report["passed"], report["refusal"]
    assert set(report["min_clearance"]) == {"bone", "table", "patient"}
