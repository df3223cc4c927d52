r"""Collision geometry of the arm and the handpiece, the declared obstacles, and their distances.

**The robot's bodies** (:func:`robot_bodies`) are capsules (a segment :math:`[a, b]` swept by a
sphere of radius :math:`r`) attached to a joint of the Pinocchio model:

- ``link_5``, ``link_6``, ``link_7``: from the URDF's cylinder of each link (its axis is the
  segment, its radius the capsule's): the capsule contains the cylinder;
- ``flange``: the media flange and tool adapter, :data:`FLANGE_ADAPTER_LENGTH` along the flange
  z axis with the radius of link 7's cylinder (the URDF's flange link has no geometry);
- ``handpiece``: the tool file's handpiece (``[handpiece] length_mm, radius_mm``) along the
  flange z axis, the segment from the flange to :math:`L_h - r_h`, so that the end cap reaches
  the handpiece's end on its axis (the nose, where the blade leaves it, is rounded: the blade
  and the bone are the blade fixtures' concern, never this module's).

Links 1 to 4 stay far above the patient in every pose of a cut from above (the shoulder and the
elbow): they are not checked (add a body here to check them).

**Obstacles** (:class:`Obstacle`) are a box, a capsule, a half-space (the table: the solid on the
side opposite its normal) or a closed triangle mesh, each with a safety distance :math:`d_s`
(``margin_mm``), all in the robot base frame [m].

**Distances** (:class:`CollisionScene`) come from ``coal`` (Pinocchio's collision library): the
signed distance :math:`d` between a body and an obstacle (negative when they overlap; for a
mesh, the distance to its surface, so a mesh obstacle must never contain a body: refused before
motion) and the witness points :math:`p` (on the body) and :math:`o` (on the obstacle), with the
unit normal :math:`n` from body to obstacle. The obstacle does not move, so

.. math::

    \dot d = -n^T \dot p = -n^T \big(J_v - [p - o_j]_\times J_\omega\big)\,\dot q

with :math:`J_v, J_\omega` the world-aligned Jacobian of the body's joint at its origin
:math:`o_j` (Pinocchio): :meth:`CollisionScene.gradients` gives :math:`\nabla d` (1, n) per body.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ModelError

if TYPE_CHECKING:
    from .kinematics import RobotModel

#: [m] Length of the media flange and tool adapter along the flange z axis (the ``flange`` body).
FLANGE_ADAPTER_LENGTH = 0.025
#: URDF links whose cylinders become bodies (the wrist: the links that pass over the patient).
WRIST_LINKS = ("link_5", "link_6", "link_7")
#: Convergence tolerance of coal's GJK / EPA distance iterations (its default: 1e-6).
GJK_TOLERANCE = 1e-12
#: Obstacle shapes of a constraint set's ``[[obstacle]]`` tables.
SHAPES = ("box", "capsule", "halfspace", "mesh")


@dataclass(frozen=True)
class RobotBody:
    """A capsule attached to a joint.

    Attributes:
        name: ``link_5`` ... ``handpiece`` (named in messages and reports).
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


def _link_capsule(robot: RobotModel, link: str) -> RobotBody:
    """The capsule around a URDF link's cylinder (its visual geometry, read by Pinocchio)."""
    import pinocchio as pin

    geometry = pin.buildGeomFromUrdf(robot.model, robot.urdf, pin.GeometryType.VISUAL)
    for obj in geometry.geometryObjects:
        if robot.model.frames[obj.parentFrame].name == link and hasattr(obj.geometry, "halfLength"):
            half = float(obj.geometry.halfLength)
            placement = obj.placement
            axis = placement.rotation[:, 2]
            a = placement.translation - half * axis
            b = placement.translation + half * axis
            return RobotBody(link, int(obj.parentJoint), a, b, float(obj.geometry.radius))
    raise ModelError(f"URDF {robot.urdf!r} has no cylinder for link {link!r} (a collision body)")


def robot_bodies(robot: RobotModel) -> list[RobotBody]:
    """The bodies checked against the obstacles: the wrist links, the flange, the handpiece."""
    bodies = [_link_capsule(robot, link) for link in WRIST_LINKS]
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


class CollisionScene:
    """The robot's bodies and the obstacles: coal distances, witness points and gradients.

    Its own Pinocchio data (the robot model's is not touched) and geometry model (the capsules
    and the obstacles, one collision pair per body and obstacle): one
    ``pinocchio.computeDistances`` per joint configuration (a second call at the same ``q``
    reuses it), the joint Jacobians only when a gradient is asked for.

    Args:
        robot: The kinematics (its model, URDF and tool give the bodies).
        obstacles: The obstacles, in the base frame.
        bodies: The bodies (``None``: :func:`robot_bodies`).

    Attributes:
        body_names: Names of the bodies, in row order of every per-obstacle array.
        obstacle_names: Names of the obstacles.
        margins: (obstacles,) safety distance of each [m].
    """

    def __init__(
        self,
        robot: RobotModel,
        obstacles: list[Obstacle] | tuple[Obstacle, ...],
        bodies: list[RobotBody] | None = None,
    ):
        import coal
        import pinocchio as pin

        self._pin = pin
        self.model = robot.model
        self.data = robot.model.createData()
        self.bodies = list(bodies) if bodies is not None else robot_bodies(robot)
        self.obstacles = list(obstacles)
        self.body_names = tuple(b.name for b in self.bodies)
        self.obstacle_names = tuple(o.name for o in self.obstacles)
        self.margins = np.array([o.margin for o in self.obstacles])
        # Pinocchio's geometry model: the capsules on their joints, the obstacles on the
        # universe, one collision pair per (obstacle, body), obstacle-major;
        # pinocchio.computeDistances places them and runs coal on every pair in one call.
        self.geometry = pin.GeometryModel()
        bodies_ids = []
        for body in self.bodies:
            rotation, centre = _segment_frame(body)
            capsule = coal.Capsule(body.radius, body.length)
            obj = pin.GeometryObject(body.name, body.joint, pin.SE3(rotation, centre), capsule)
            bodies_ids.append(self.geometry.addGeometryObject(obj))
        for obstacle in self.obstacles:
            shape = _coal_shape(obstacle)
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
        # The results, one per pair (kept: computeDistances fills them in place).
        self._results = list(self.geometry_data.distanceResults)
        nb, no = len(self.bodies), len(self.obstacles)
        self._flat = np.full(no * nb, np.inf)
        #: (obstacles, bodies) signed distance [m] at the last :meth:`update`'s ``q``; the
        #: witness points on the body and the unit normal from body to obstacle of an
        #: obstacle's pairs are filled by :meth:`gradients`.
        self.distance = self._flat.reshape(no, nb)
        self.witness_body = np.zeros((no, nb, 3))
        self.normal = np.zeros((no, nb, 3))
        # The joints (their bytes) of the last distances and of the last Jacobians.
        self._q = b""
        self._q_jacobians = b""
        self._world_jacobian = np.zeros((6, robot.model.nv))
        #: (bodies, nv) 1 where a joint moves the body (its joint's support), else 0.
        self._support = np.zeros((nb, robot.model.nv))
        for i, body in enumerate(self.bodies):
            for joint in robot.model.supports[body.joint]:
                if joint > 0:
                    idx, nv = robot.model.joints[joint].idx_v, robot.model.joints[joint].nv
                    self._support[i, idx : idx + nv] = 1.0
        self._cross = np.zeros((nb, 3))

    def update(self, q: np.ndarray) -> np.ndarray:
        """Distances of every body to every obstacle at ``q`` [rad]; (obstacles, bodies) [m]."""
        key = q.tobytes()  # 0.1 us; np.array_equal costs 2.5 us, called per fixture
        if key == self._q:
            return self.distance
        self._pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, q)
        self._q = key
        flat = self._flat
        for p, result in enumerate(self._results):
            flat[p] = result.min_distance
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
        self.update(q)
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
