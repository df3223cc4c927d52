r"""Collision geometry of the arm and the handpiece, the declared obstacles, and their distances.

**The robot's bodies** (:func:`robot_bodies`) are capsules (a segment :math:`[a, b]` swept by a
sphere of radius :math:`r`) attached to a joint of the Pinocchio model:

- ``link_1`` ... ``link_7`` (:data:`ARM_LINKS`, the whole moving arm): from the URDF's cylinder
  of each link, its axis the segment and its radius the capsule's. The capsule contains the
  cylinder: a point of the cylinder is within :math:`r` of its axis segment (its distance to the
  axis is at most :math:`r` and its foot lies on the segment); the capsule is the cylinder plus
  two half-spheres of radius :math:`r` over its end faces (conservative by up to :math:`r` along
  the axis: 70 mm at the shoulder, 40 mm at link 7);
- ``flange``: the media flange and tool adapter, :data:`FLANGE_ADAPTER_LENGTH` along the flange
  z axis with the radius of link 7's cylinder (the URDF's flange link has no geometry);
- ``handpiece``: the tool file's handpiece (``[handpiece] length_mm, radius_mm``) along the
  flange z axis, the segment from the flange to :math:`L_h - r_h`, so that the end cap reaches
  the handpiece's end on its axis (the nose, where the blade leaves it, is rounded: the blade
  and the bone are the blade fixtures' concern, never this module's).

**The base** (``base_link``, :func:`base_cylinder`) does not move: its URDF cylinder itself (not
a capsule, which would reach below the mounting plane) is checked once, when the scene is built
(:attr:`CollisionScene.base_distance`, :meth:`CollisionScene.base_intrusion`): an obstacle
within its margin of the base is refused before motion, never checked per tick.

**Obstacles** (:class:`Obstacle`) are a box, a capsule, a half-space (the table: the solid on the
side opposite its normal) or a closed triangle mesh, each with a safety distance :math:`d_s`
(``margin_mm``), all in the robot base frame [m]. An obstacle may apply to some bodies only
(:attr:`Obstacle.bodies`: the bone surface's half-space, :data:`WRIST_AND_TOOL`, is a local
plane that the shoulder and the base, far below its extension, must not be held to).

**Distances** (:class:`CollisionScene`) come from ``coal`` (Pinocchio's collision library): the
signed distance :math:`d` between a body and an obstacle (negative when they overlap; for a
mesh, the distance to its surface, so a mesh obstacle must never contain a body: refused before
motion) and the witness points :math:`p` (on the body) and :math:`o` (on the obstacle), with the
unit normal :math:`n` from body to obstacle. The obstacle does not move, so

.. math::

    \dot d = -n^T \dot p = -n^T \big(J_v - [p - o_j]_\times J_\omega\big)\,\dot q

with :math:`J_v, J_\omega` the world-aligned Jacobian of the body's joint at its origin
:math:`o_j` (Pinocchio): :meth:`CollisionScene.gradients` gives :math:`\nabla d` (1, n) per body.

**Broad phase** (``exact_within``): a pair (body, obstacle) far from its margin costs no coal
call. Each pair keeps an *anchor*: the joints :math:`q_0` and the exact distance :math:`d_0` of
its last coal call. At any :math:`q` its distance is bounded below by

.. math::

    d(q) \ \ge\ \ell(q) = d_0 - \sum_j \rho_{bj}\, |q_j - q_{0,j}|,
    \qquad
    \rho_{bj} = \sum_{l \in (j, k]} |t_l| + \max(|a|, |b|) + r

(:math:`k` the body's joint, :math:`t_l` the fixed translation of joint :math:`l` in its
parent, the sum over the joints between :math:`j` and :math:`k` on the chain). *Proof.* Along
the straight joint path :math:`q(s) = q_0 + s (q - q_0)`, a point :math:`x` of the capsule
moves at :math:`\dot x = \sum_j \omega_j \times (x - o_j)\,\dot q_j` (revolute joints only,
unit axes :math:`\omega_j` through the joint origins :math:`o_j`; other joints are refused),
so :math:`|\dot x| \le \sum_j |x - o_j|\,|\dot q_j|`. By the triangle inequality along the
chain (rotations keep lengths), :math:`|x - o_j| \le |o_k - o_j| + |x - o_k| \le \sum_{l \in
(j, k]} |t_l| + \max(|a|, |b|) + r = \rho_{bj}` in every configuration (the farthest point of
a capsule from :math:`o_k` lies on an end cap). Integrating, every point of the body moves by at
most :math:`\delta = \sum_j \rho_{bj} |q_j - q_{0,j}|`, and the distance between two sets
changes by at most the largest displacement of a point (the moved body lies in the
:math:`\delta`-neighbourhood of the old one). While :math:`d_0 - \delta > 0` the body never
touches the obstacle on the way, so the signed distance is the unsigned one (for a mesh: the
body stays on the side of the surface it was on). :math:`\square` With the joint velocity
limits this is at most :math:`\Delta t \sum_j \rho_{bj} \dot q_{j,\max}` per tick (the
handpiece: about 8 mm at 1 ms); the bound uses the joints' actual motion, which the QP's step
bounds keep below that, and holds for any :math:`q` wherever it came from (a trial, a held
step, the measured arm).

:meth:`CollisionScene.update` computes a pair (coal) when :math:`\ell(q) \le d_s +` the scene's
``exact_within`` (the clearance fixture's influence distance: every damper row, every pair
within it, is exact, witness points and gradient included), or when its bound is the least of
its obstacle's and not yet computed (so that each obstacle's least distance is exact, a branch
and bound: the log, the reports and the supervisor's messages see the true nearest body).
Every other pair gets :math:`\ell(q) > d_s + ` ``exact_within`` as its distance: a lower bound,
an inert damper row (zero gradient), a margin larger than the influence distance at the next
state too, proven by the bound (the nonlinear check and the supervisor stay exact: a pair is
either computed at the state checked or proven outside its margin there). ``exact_within =
inf`` (the default) computes every pair every time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ..errors import ModelError

if TYPE_CHECKING:
    from .kinematics import RobotModel

#: [m] Length of the media flange and tool adapter along the flange z axis (the ``flange`` body).
FLANGE_ADAPTER_LENGTH = 0.025
#: URDF links whose cylinders become bodies: the whole moving arm.
ARM_LINKS = ("link_1", "link_2", "link_3", "link_4", "link_5", "link_6", "link_7")
#: The bodies near the tool (the wrist, the flange, the handpiece): the bone surface's
#: half-space applies to these only.
WRIST_AND_TOOL = ("link_5", "link_6", "link_7", "flange", "handpiece")
#: The URDF link of the robot's base (fixed: checked once, :func:`base_cylinder`).
BASE_LINK = "base_link"
#: Convergence tolerance of coal's GJK / EPA distance iterations (its default: 1e-6).
GJK_TOLERANCE = 1e-12
#: Obstacle shapes of a constraint set's ``[[obstacle]]`` tables.
SHAPES = ("box", "capsule", "halfspace", "mesh")
#: Pinocchio joint models the broad phase's motion bound covers (revolute joints).
REVOLUTE_JOINTS = (
    "JointModelRX",
    "JointModelRY",
    "JointModelRZ",
    "JointModelRevoluteUnaligned",
)


@dataclass(frozen=True)
class RobotBody:
    """A capsule attached to a joint.

    Attributes:
        name: ``link_1`` ... ``handpiece`` (named in messages and reports).
        joint: Pinocchio joint index the body moves with.
        a, b: (3,) segment end points in the joint frame [m].
        radius: Capsule radius [m].
    """

    name: str
    joint: int
    a: np.ndarray
    b: np.ndarray
    radius: float

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.b - self.a))


@dataclass(frozen=True)
class Obstacle:
    r"""A declared obstacle in the robot base frame (SI units).

    Attributes:
        name: Its name (letters, digits, ``_``, ``-``): in fault messages, log columns, reports.
        shape: One of :data:`SHAPES`.
        margin: Safety distance :math:`d_s` [m]: every body keeps at least this far from it.
        pose: (4, 4) pose of the shape in the base frame [m] (box and capsule: the centre, the
            capsule's axis along z; identity for a half-space and a mesh).
        size: Box: (3,) full edge lengths [m]; capsule: (radius, length) [m]; else empty.
        normal: Half-space: (3,) unit outward normal (the solid is where
            :math:`n^T x \le n^T x_0`); else empty.
        offset: Half-space: :math:`n^T x_0` [m].
        vertices: Mesh: (V, 3) vertices in the base frame [m]; else empty.
        faces: Mesh: (F, 3) vertex indices; else empty.
        frame: The frame the file declared it in (``robot`` or ``image``).
        source: The mesh file (``""`` for a primitive).
        bodies: The names of the bodies it applies to (``()``: every body and the base).
    """

    name: str
    shape: str
    margin: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    size: np.ndarray = field(default_factory=lambda: np.zeros(0))
    normal: np.ndarray = field(default_factory=lambda: np.zeros(0))
    offset: float = 0.0
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    frame: str = "robot"
    source: str = ""
    bodies: tuple[str, ...] = ()

    def applies_to(self, body: str) -> bool:
        """Whether ``body`` (a body's name or :data:`BASE_LINK`) is held clear of it."""
        return not self.bodies or body in self.bodies


#: [m] Default influence distance beyond the margin: the damper acts closer than this.
DEFAULT_INFLUENCE = 0.05
#: [m/s] Default approach speed :math:`\xi` of the velocity damper at the influence distance.
DEFAULT_APPROACH_SPEED = 0.1


@dataclass(frozen=True)
class Scene:
    r"""The obstacles of a constraint set and the damper that keeps the robot from them.

    Attributes:
        obstacles: The obstacles, in the base frame.
        influence: :math:`d_i - d_s` [m]: a body closer than this beyond an obstacle's margin
            gets a velocity-damper row.
        approach_speed: :math:`\xi` [m/s]: the fastest a body may approach an obstacle at the
            influence distance (linearly less closer in, zero at the margin).
        registration: The registration file that mapped the image-frame obstacles (``""``:
            none).
    """

    obstacles: tuple[Obstacle, ...] = ()
    influence: float = DEFAULT_INFLUENCE
    approach_speed: float = DEFAULT_APPROACH_SPEED
    registration: str = ""


def _link_cylinders(robot: RobotModel) -> dict[str, tuple[int, np.ndarray, np.ndarray, float]]:
    """Each URDF link's cylinder (its visual geometry, read by Pinocchio): the joint, the end
    points of its axis in the joint frame [m] and its radius [m], by link name."""
    import pinocchio as pin

    geometry = pin.buildGeomFromUrdf(robot.model, robot.urdf, pin.GeometryType.VISUAL)
    out: dict[str, tuple[int, np.ndarray, np.ndarray, float]] = {}
    for obj in geometry.geometryObjects:
        if hasattr(obj.geometry, "halfLength"):
            half = float(obj.geometry.halfLength)
            axis = obj.placement.rotation[:, 2]
            a = obj.placement.translation - half * axis
            b = obj.placement.translation + half * axis
            link = robot.model.frames[obj.parentFrame].name
            out.setdefault(link, (int(obj.parentJoint), a, b, float(obj.geometry.radius)))
    return out


def _cylinder(cylinders: dict, robot: RobotModel, link: str) -> tuple:
    if link not in cylinders:
        raise ModelError(
            f"URDF {robot.urdf!r} has no cylinder for link {link!r} (a collision body)"
        )
    return cylinders[link]


def robot_bodies(robot: RobotModel) -> list[RobotBody]:
    """The bodies checked against the obstacles: links 1 to 7, the flange, the handpiece."""
    cylinders = _link_cylinders(robot)
    bodies = [RobotBody(link, *_cylinder(cylinders, robot, link)) for link in ARM_LINKS]
    flange = robot.model.frames[robot.flange_id]
    joint = int(flange.parentJoint)
    origin = flange.placement.translation
    z = flange.placement.rotation[:, 2]
    bodies.append(
        RobotBody("flange", joint, origin, origin + FLANGE_ADAPTER_LENGTH * z, bodies[-1].radius)
    )
    tool = robot.tool
    r = tool.handpiece_radius
    end = max(tool.handpiece_length - r, 0.0)
    bodies.append(RobotBody("handpiece", joint, origin.copy(), origin + end * z, r))
    return bodies


def base_cylinder(robot: RobotModel) -> tuple[np.ndarray, float, float]:
    """The base's URDF cylinder in the base frame: its (4, 4) pose (axis along z, centred),
    radius and length [m]."""
    joint, a, b, radius = _cylinder(_link_cylinders(robot), robot, BASE_LINK)
    if joint != 0:
        raise ModelError(f"URDF {robot.urdf!r}: link {BASE_LINK!r} moves (joint {joint})")
    rotation, centre = _segment_frame(RobotBody(BASE_LINK, 0, a, b, radius))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, centre
    return pose, radius, float(np.linalg.norm(b - a))


def _coal_shape(obstacle: Obstacle):
    """The coal geometry of an obstacle (placed by its pose, :attr:`Obstacle.pose`)."""
    import coal

    if obstacle.shape == "box":
        shape = coal.Box(*[float(v) for v in obstacle.size])
    elif obstacle.shape == "capsule":
        shape = coal.Capsule(float(obstacle.size[0]), float(obstacle.size[1]))
    elif obstacle.shape == "halfspace":
        shape = coal.Halfspace(np.asarray(obstacle.normal, dtype=float), float(obstacle.offset))
    elif obstacle.shape == "mesh":
        shape = coal.BVHModelOBBRSS()
        shape.beginModel(len(obstacle.faces), len(obstacle.vertices))
        shape.addVertices(np.ascontiguousarray(obstacle.vertices, dtype=float))
        shape.addTriangles(np.ascontiguousarray(obstacle.faces, dtype=np.int64))
        shape.endModel()
    else:
        raise ModelError(f"obstacle {obstacle.name!r}: shape {obstacle.shape!r} not in {SHAPES}")
    return shape


def _segment_frame(body: RobotBody) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (z along the segment) and centre of a body's capsule in its joint frame."""
    axis = body.b - body.a
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 0.0 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z]), 0.5 * (body.a + body.b)


def motion_reach(robot: RobotModel, bodies: list[RobotBody]) -> np.ndarray:
    r""":math:`\rho_{bj}` (bodies, nv) [m/rad]: how far a point of body ``b`` moves per radian
    of joint ``j`` at most (module docstring, *broad phase*); 0 where ``j`` does not move it.

    Raises:
        ModelError: a joint moving a body is not revolute (the bound covers rotations only).
    """
    model = robot.model
    out = np.zeros((len(bodies), model.nv))
    for i, body in enumerate(bodies):
        chain = [j for j in model.supports[body.joint] if j > 0]
        end = max(float(np.linalg.norm(body.a)), float(np.linalg.norm(body.b))) + body.radius
        for n, joint in enumerate(chain):
            kind = model.joints[joint].shortname()
            if kind not in REVOLUTE_JOINTS:
                raise ModelError(
                    f"joint {model.names[joint]!r} ({kind}) moves body {body.name!r}: the "
                    f"collision broad phase covers revolute joints only ({REVOLUTE_JOINTS})"
                )
            links = sum(
                float(np.linalg.norm(model.jointPlacements[after].translation))
                for after in chain[n + 1 :]
            )
            out[i, model.joints[joint].idx_v] = links + end
    return out


@njit(cache=True)
def _bound_pairs(
    q, anchor_q, anchor_d, reach, exact_below, excluded, lower, wanted, active, changes, computed
):  # pragma: no cover
    """Lower bounds of every pair's distance at ``q`` into ``lower`` and the pairs to compute
    (``wanted``: bound within ``exact_below``, or the least bound of its obstacle); the pairs
    whose activation changes into ``changes`` (``active`` updated) and the wanted ones into
    ``computed``: returns the two counts. An ``excluded`` pair (its obstacle does not apply to
    the body) is never computed: its bound is inf."""
    pairs, nv = anchor_q.shape
    bodies = reach.shape[0]
    for p in range(pairs):
        if excluded[p]:
            lower[p] = np.inf
            wanted[p] = False
            continue
        motion = 0.0
        b = p % bodies
        for j in range(nv):
            if reach[b, j] > 0.0:
                motion += reach[b, j] * abs(q[j] - anchor_q[p, j])
        lower[p] = anchor_d[p] - motion
        if lower[p] != lower[p]:  # NaN joints: no bound, coal decides (as without the phase)
            lower[p] = -np.inf
        wanted[p] = lower[p] <= exact_below[p]
    for k in range(pairs // bodies):
        least = -1
        for p in range(k * bodies, (k + 1) * bodies):
            if not excluded[p] and (least < 0 or lower[p] < lower[least]):
                least = p
        wanted[least] = True
    n_changes, n_computed = 0, 0
    for p in range(pairs):
        if wanted[p] != active[p]:
            active[p] = wanted[p]
            changes[n_changes] = p
            n_changes += 1
        if wanted[p]:
            computed[n_computed] = p
            n_computed += 1
    return n_changes, n_computed


@njit(cache=True)
def _settle(
    q, distance, computed, excluded, bodies, anchor_q, anchor_d, least, out
):  # pragma: no cover
    """Per obstacle, its least distance into ``least``; the pairs of least distance not
    computed into ``out`` (the branch and bound's next pairs), their count returned; when none
    is left, the anchors of the computed pairs move to ``q``."""
    count = 0
    for k in range(distance.size // bodies):
        best = -1
        for p in range(k * bodies, (k + 1) * bodies):
            if not excluded[p] and (best < 0 or distance[p] < distance[best]):
                best = p
        least[k] = distance[best]
        if not computed[best]:
            out[count] = best
            count += 1
    if count == 0:
        for p in range(distance.size):
            if computed[p]:
                anchor_d[p] = distance[p]
                anchor_q[p, :] = q
    return count


class CollisionScene:
    """The robot's bodies and the obstacles: coal distances, witness points and gradients.

    Its own Pinocchio data (the robot model's is not touched) and geometry model (the capsules
    and the obstacles, one collision pair per body and obstacle): one
    ``pinocchio.computeDistances`` per joint configuration on the pairs the broad phase keeps
    (module docstring; a second call at the same ``q`` reuses it), the joint Jacobians only
    when a gradient is asked for.

    Args:
        robot: The kinematics (its model, URDF and tool give the bodies).
        obstacles: The obstacles, in the base frame.
        bodies: The bodies (``None``: :func:`robot_bodies`).
        exact_within: [m] Beyond an obstacle's margin, the distances exact below this (the
            clearance fixture's influence distance); farther pairs get the broad phase's lower
            bound (module docstring). ``inf``: every pair computed every time.

    Attributes:
        body_names: Names of the bodies, in row order of every per-obstacle array.
        obstacle_names: Names of the obstacles.
        margins: (obstacles,) safety distance of each [m].
        exact_within: As given.
        base_distance: (obstacles,) distance of the base's cylinder to each obstacle [m] (inf
            for an obstacle not applying to the base), computed once.
        coal_pairs: Pairs computed by coal so far (all :meth:`update` calls): the broad phase's
            effect, for benchmarks and tests.
    """

    def __init__(
        self,
        robot: RobotModel,
        obstacles: list[Obstacle] | tuple[Obstacle, ...],
        bodies: list[RobotBody] | None = None,
        exact_within: float = math.inf,
    ):
        import pinocchio as pin

        if not exact_within >= 0.0:
            raise ModelError(f"collision scene: exact_within {exact_within!r} m must be >= 0")
        self._pin = pin
        self.model = robot.model
        self.data = robot.model.createData()
        self.bodies = list(bodies) if bodies is not None else robot_bodies(robot)
        self.obstacles = list(obstacles)
        self.body_names = tuple(b.name for b in self.bodies)
        self.obstacle_names = tuple(o.name for o in self.obstacles)
        self.margins = np.array([o.margin for o in self.obstacles])
        self.exact_within = float(exact_within)
        self._build_geometry()
        nb, no = len(self.bodies), len(self.obstacles)
        for obstacle in self.obstacles:
            if not any(obstacle.applies_to(name) for name in self.body_names):
                raise ModelError(
                    f"obstacle {obstacle.name!r} applies to bodies {obstacle.bodies}, none of "
                    f"the robot's {self.body_names}"
                )
        self.base_distance = self._base_distances(robot)
        # The broad phase (module docstring): per pair, obstacle-major, the anchor (joints and
        # exact distance of its last coal call; -inf: never computed yet), the motion bound per
        # joint, the threshold below which a pair is computed, and the pairs of an obstacle not
        # applying to the body (never computed, distance inf).
        pairs = no * nb
        self._anchor_q = np.zeros((pairs, robot.model.nv))
        self._anchor_d = np.full(pairs, -np.inf)
        self._reach = motion_reach(robot, self.bodies)
        self._exact_below = np.repeat(self.margins + self.exact_within, nb)
        self._excluded = np.array(
            [not o.applies_to(name) for o in self.obstacles for name in self.body_names],
            dtype=bool,
        ).reshape(pairs)
        self._wanted = np.zeros(pairs, dtype=bool)
        self._active = np.ones(pairs, dtype=bool)  # Pinocchio's activeCollisionPairs
        self._changes = np.zeros(pairs, dtype=np.int64)
        self._computed = np.zeros(pairs, dtype=np.int64)
        self._next = np.zeros(no, dtype=np.int64)
        #: (obstacles,) the least distance to each obstacle [m] at the last :meth:`update`
        #: (exact).
        self.least = np.full(no, np.inf)
        self.coal_pairs = 0
        # The results, one per pair (kept: computeDistances fills them in place).
        self._results = list(self.geometry_data.distanceResults)
        self._flat = np.full(pairs, np.inf)
        #: (obstacles, bodies) signed distance [m] at the last :meth:`update`'s ``q`` (exact
        #: within ``exact_within`` of the margin and at each obstacle's least, else the broad
        #: phase's lower bound); the witness points on the body and the unit normal from body
        #: to obstacle of an obstacle's pairs are filled by :meth:`gradients`.
        self.distance = self._flat.reshape(no, nb)
        self.witness_body = np.zeros((no, nb, 3))
        self.normal = np.zeros((no, nb, 3))
        # The joints (their bytes) of the last distances and of the last Jacobians.
        self._q = b""
        self._q_jacobians = b""
        self._world_jacobian = np.zeros((6, robot.model.nv))
        #: (bodies, nv) 1 where a joint moves the body (its joint's support), else 0.
        self._support = (self._reach > 0.0).astype(float)
        self._cross = np.zeros((nb, 3))

    def _build_geometry(self) -> None:
        """Pinocchio's geometry model: the capsules on their joints, the obstacles on the
        universe, one collision pair per (obstacle, body), obstacle-major;
        ``pinocchio.computeDistances`` places them and runs coal on every active pair."""
        import coal

        pin = self._pin
        self.geometry = pin.GeometryModel()
        bodies_ids = []
        for body in self.bodies:
            rotation, centre = _segment_frame(body)
            capsule = coal.Capsule(body.radius, body.length)
            obj = pin.GeometryObject(body.name, body.joint, pin.SE3(rotation, centre), capsule)
            bodies_ids.append(self.geometry.addGeometryObject(obj))
        self._shapes = []
        for obstacle in self.obstacles:
            shape = _coal_shape(obstacle)
            self._shapes.append(shape)
            placement = pin.SE3(obstacle.pose[:3, :3].copy(), obstacle.pose[:3, 3].copy())
            k = self.geometry.addGeometryObject(
                pin.GeometryObject(f"obstacle_{obstacle.name}", 0, placement, shape)
            )
            for i in bodies_ids:
                self.geometry.addCollisionPair(pin.CollisionPair(i, k))
        self.geometry_data = self.geometry.createData()
        for request in self.geometry_data.distanceRequests:
            # GJK's default tolerance (1e-6, relative) is coarser than the controller's
            # verification (5e-10 m): converge to GJK_TOLERANCE.
            request.gjk_tolerance = GJK_TOLERANCE
            request.epa_tolerance = GJK_TOLERANCE

    def _base_distances(self, robot: RobotModel) -> np.ndarray:
        """Distance of the base's cylinder to each obstacle [m], once (the base is fixed)."""
        import coal

        pose, radius, length = base_cylinder(robot)
        cylinder = coal.Cylinder(radius, length)
        placement = coal.Transform3s(pose[:3, :3].copy(), pose[:3, 3].copy())
        out = np.full(len(self.obstacles), np.inf)
        request = coal.DistanceRequest()
        request.gjk_tolerance = request.epa_tolerance = GJK_TOLERANCE
        for k, (obstacle, shape) in enumerate(zip(self.obstacles, self._shapes, strict=True)):
            if obstacle.applies_to(BASE_LINK):
                tf = coal.Transform3s(obstacle.pose[:3, :3].copy(), obstacle.pose[:3, 3].copy())
                result = coal.DistanceResult()
                out[k] = coal.distance(cylinder, placement, shape, tf, request, result)
                if obstacle.shape == "mesh" and out[k] > 0.0:
                    axis = pose[:3, 3] + np.linspace(-0.5, 0.5, 9)[:, None] * length * pose[:3, 2]
                    if np.any(winding_numbers(axis, obstacle.vertices, obstacle.faces) > 0.5):
                        out[k] = -np.inf  # inside the closed mesh
        return out

    def base_intrusion(self) -> tuple[int, float] | None:
        """The obstacle whose margin the base is deepest inside and its clearance
        :math:`d - d_s` [m] (``-inf``: inside a closed mesh); ``None``: the base is clear of
        every obstacle's margin."""
        if not self.obstacles:
            return None
        clearance = self.base_distance - self.margins
        k = int(np.argmin(clearance))
        return (k, float(clearance[k])) if clearance[k] < 0.0 else None

    def update(self, q: np.ndarray) -> np.ndarray:
        """Distances of every body to every obstacle at ``q`` [rad]; (obstacles, bodies) [m]
        (exact within ``exact_within`` of the margin and at each obstacle's least, else a
        lower bound beyond it: module docstring)."""
        key = q.tobytes()  # 0.1 us; np.array_equal costs 2.5 us, called per fixture
        if key == self._q:
            return self.distance
        flat, wanted, results, data = self._flat, self._wanted, self._results, self.geometry_data
        changes, computed = _bound_pairs(
            q, self._anchor_q, self._anchor_d, self._reach, self._exact_below, self._excluded,
            flat, wanted, self._active, self._changes, self._computed,
        )  # fmt: skip
        for p in self._changes[:changes]:  # the pairs whose activation changes
            if wanted[p]:
                data.activateCollisionPair(int(p))
            else:
                data.deactivateCollisionPair(int(p))
        self._pin.computeDistances(self.model, self.data, self.geometry, data, q)
        self._q = key
        for p in self._computed[:computed]:
            flat[p] = results[p].min_distance
        self.coal_pairs += computed
        args = (wanted, self._excluded, len(self.bodies), self._anchor_q, self._anchor_d)
        next_pairs = self._next
        count = _settle(q, flat, *args, self.least, next_pairs)
        while count:  # an obstacle's least bound not computed: compute it (branch and bound)
            for p in next_pairs[:count]:
                flat[p] = self._pin.computeDistance(self.geometry, data, int(p)).min_distance
                wanted[p] = True
            self.coal_pairs += count
            count = _settle(q, flat, *args, self.least, next_pairs)
        return self.distance

    def gradients(
        self, q: np.ndarray, obstacle: int, out: np.ndarray, bodies: np.ndarray | None = None
    ) -> np.ndarray:
        r""":math:`\nabla d` of every body's distance to ``obstacle`` at ``q``, (bodies, n).

        With Pinocchio's joint Jacobians in the world frame (the spatial velocity
        :math:`(v_0, \omega)` of each joint axis at the world origin), the witness point
        moves at :math:`v_0 + \omega \times p`, so :math:`\nabla d = -(n^T J_{v_0} + (p \times
        n)^T J_\omega)` over the columns of the body's joint's support (the module docstring's
        form, at the world origin instead of the joint's).

        Args:
            q: (n,) joints [rad]. obstacle: Its index. out: (bodies, n) output [m/rad].
            bodies: (bodies,) bool: the rows wanted (the others are left unspecified, finite);
                ``None``: all.
        """
        self.update(q)
        key = q.tobytes()
        if key != self._q_jacobians:
            self._world_jacobian[:] = self._pin.computeJointJacobians(self.model, self.data, q)
            self._q_jacobians = key
        nb = len(self.bodies)
        p, n = self.witness_body[obstacle], self.normal[obstacle]
        for i, result in enumerate(self._results[obstacle * nb : (obstacle + 1) * nb]):
            if bodies is None or bodies[i]:  # the witness getters cost ~1 us a pair
                p[i] = result.getNearestPoint1()
                n[i] = result.normal
        c = self._cross
        # p x n, row by row (np.cross costs ~15 us a call)
        c[:, 0] = p[:, 1] * n[:, 2] - p[:, 2] * n[:, 1]
        c[:, 1] = p[:, 2] * n[:, 0] - p[:, 0] * n[:, 2]
        c[:, 2] = p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0]
        J = self._world_jacobian
        np.matmul(n, J[:3], out=out)
        out += c @ J[3:]
        np.negative(out, out=out)
        out *= self._support  # a body moves with its joint's ancestors only
        return out

    def closest(self, q: np.ndarray) -> tuple[int, int, float]:
        """The (obstacle, body) pair with the least clearance beyond its margin at ``q``, and
        that clearance :math:`d - d_s` [m]."""
        clearance = self.update(q) - self.margins[:, None]
        k, i = np.unravel_index(int(np.argmin(clearance)), clearance.shape)
        return int(k), int(i), float(clearance[k, i])

    def inside_mesh(self, q: np.ndarray, samples: int = 9) -> tuple[int, int] | None:
        """A (mesh obstacle, body) pair whose body axis has a point inside the closed mesh at
        ``q`` (``None``: none): a mesh's coal distance is to its surface, so a body inside it
        must be refused before motion (:func:`winding_numbers`)."""
        self._pin.forwardKinematics(self.model, self.data, q)
        t = np.linspace(0.0, 1.0, samples)[:, None]
        for k, obstacle in enumerate(self.obstacles):
            if obstacle.shape != "mesh":
                continue
            for i, body in enumerate(self.bodies):
                joint = self.data.oMi[body.joint]
                points = (body.a + t * (body.b - body.a)) @ joint.rotation.T + joint.translation
                if np.any(winding_numbers(points, obstacle.vertices, obstacle.faces) > 0.5):
                    return k, i
        return None


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    r"""Winding number of a closed triangle mesh about each point, (P,): 1 inside, 0 outside.

    The sum of the signed solid angles of the triangles seen from the point over :math:`4\pi`
    (Van Oosterom & Strackee 1983: :math:`\tan(\Omega/2) = a \cdot (b \times c) / (|a||b||c|
    + (a \cdot b)|c| + (b \cdot c)|a| + (c \cdot a)|b|)` with :math:`a, b, c` the corners
    relative to the point). Exact for a watertight mesh, whatever its orientation's sign (the
    absolute value is taken).
    """
    out = np.zeros(len(points))
    for p, point in enumerate(points):
        a, b, c = (vertices[faces[:, j]] - point for j in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
        numerator = np.einsum("ij,ij->i", a, np.cross(b, c))
        denominator = (
            la * lb * lc
            + np.einsum("ij,ij->i", a, b) * lc
            + np.einsum("ij,ij->i", b, c) * la
            + np.einsum("ij,ij->i", c, a) * lb
        )
        out[p] = abs(2.0 * np.arctan2(numerator, denominator).sum() / (4.0 * np.pi))
    return out
