"""Jerk-limited motion of a planned cut (ruckig): approach, then insert / cut / retract passes.

Every segment starts and ends at rest and is a ruckig time-optimal profile under the
procedure's speed, acceleration and jerk limits:

- ``approach``, in up to three segments that keep the whole blade above the surface (the bone
  keep-out, :mod:`usoctl.control.virtual_fixtures.keep_out`, is armed from the first tick): a
  *lift* along the normal to the safe height :math:`z_s` when the start is lower (orientation
  kept), a *travel* to the point :math:`z_s` above the entry with the geodesic rotation to the
  cutting orientation (position and angle time-synchronised), a *descent* along the normal to
  the approach height. At or above :math:`z_s` = clearance + the blade's radius around the
  tip + :data:`SAFE_HEIGHT_MARGIN` no blade point can be below the clearance, whatever the
  orientation, and the straight travel between two such points stays there;
- per pass: ``insert`` along the inward normal (at the approach speed down to
  :data:`SURFACE_CLEARANCE` above the surface, then at the insertion speed to the pass depth),
  ``cut`` along the line at the cutting speed, ``retract`` along the normal back to the
  approach height (out of the bone no faster than the insertion, to :data:`SURFACE_CLEARANCE`
  above the surface, then at the retraction speed), and (between passes) ``return`` above the
  surface to the entry at the approach speed; along a curved path the return is slowed where
  its bends need it (:func:`path_rate_limits`: the blade's orientation, the path's local frame,
  turns no faster than the approach's rotation limits), so that a plan valid by the rules is
  not refused for a speed the planner chose.

The tip cuts from half the edge's width after the line's start to half of it before its end
(each :data:`EDGE_INSET` further in), so that the whole edge stays between the line's ends: the
kerf in bone is the planned line less 10 um at each end.
Passes = ceil(target / pass depth); the last one ends exactly at the target depth.
"""

from __future__ import annotations

import enum
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit
from ruckig import InputParameter, Result, Ruckig, Trajectory

from .errors import PlanningError
from .geometry.path import SurfacePath
from .model.tool import ToolSpec
from .plan import Plan, Speeds
from .transforms import rotation_exp, rotation_log

#: Height above the surface where the insertion speed takes over [m].
SURFACE_CLEARANCE = 1e-3
#: Margin of the approach's safe height over the blade's radius and the clearance [m].
SAFE_HEIGHT_MARGIN = 1e-3
#: The edge's planned ends stay this far inside the line's ends [m], so that the nominal cut
#: never presses on the keep-out's end walls (the kerf is the line less twice this). It is the
#: allowance of the blade's along-line deflection at the ends, which no compensation shifts
#: (its shift is normal and lateral): on the elastic bench the estimated true blade's rear
#: corner moved up to 2.7 um back along the line in the insertion (default cell, seeds 0-2,
#: torque and tracker compensation; ``docs/concepts/true-blade.md``), 1 um left it 1.4-1.7 um
#: in the bone outside the kerf. At a curved path's end the arm rings when the drag lets go
#: and the blade springs along the path: with 10 um the estimated true blade went 2.2-8.0 um
#: past the kerf's end in 4 of 6 S-curve runs (default cell, seeds 0-2, torque and tracker),
#: i.e. up to 18 um from the planned edge; 20 um kept all 12 runs of seeds 0-5 inside. The
#: kerf is 0.04 mm shorter than the line.
EDGE_INSET = 20e-6
#: Rotation limits of the approach [rad/s^2], [rad/s^3].
ANGULAR_ACCELERATION = 1.0
ANGULAR_JERK = 10.0


class Phase(enum.IntEnum):
    """What the blade is doing; logged with every tick."""

    APPROACH = 0
    INSERT = 1
    CUT = 2
    RETRACT = 3
    RETURN = 4
    DONE = 5


def cutting_orientation(plan_frame: np.ndarray, turned: bool = False) -> np.ndarray:
    """Tip orientation for cutting: tip x along the line, tip z into the bone (3, 3).

    Args:
        plan_frame: (4, 4) plan frame.
        turned: The blade turned 180 deg about its axis (tip x against the line): the same cut
            (the blade box, its edge and every fixture are symmetric under that turn) with
            the wrist on its other side, e.g. when the first way puts A7 at its limit.
    """
    x, z = plan_frame[:3, 0], plan_frame[:3, 2]
    if turned:
        x = -x
    zb = -z
    yb = np.cross(zb, x)
    return np.column_stack([x, yb, zb])


def local_cutting_orientation(
    tangent: np.ndarray, normal: np.ndarray, turned: bool = False
) -> np.ndarray:
    """Tip orientation for cutting along a path: tip x along the local tangent (against it when
    ``turned``), tip z into the bone along the local normal (3, 3), orthonormalised (the
    path's interpolated frame is unit to ~1e-6 only)."""
    zb = -normal / float(np.linalg.norm(normal))
    x = tangent - float(tangent @ zb) * zb
    x = x / float(np.linalg.norm(x))
    if turned:
        x = -x
    return np.column_stack([x, np.cross(zb, x), zb])


#: Columns of a path's pose table (:func:`pose_table`): station c, tangent t, normal n, and
#: over the segment from the station: dc, dt, dn, its length (the last row's zero).
_C, _T, _N, _DC, _DT, _DN, _LEN = 0, 3, 6, 9, 12, 15, 18
_POSE_TABLES: weakref.WeakKeyDictionary[SurfacePath, np.ndarray] = weakref.WeakKeyDictionary()


def pose_table(path: SurfacePath) -> np.ndarray:
    """The (N, 19) table :func:`_path_pose_kernel` reads (one array: one argument), made once
    per path."""
    table = _POSE_TABLES.get(path)
    if table is None:
        table = np.zeros((path.stations, 19))
        for column, values in ((_C, path.c), (_T, path.t), (_N, path.n)):
            table[:, column : column + 3] = values
        for column, values in ((_DC, path.dc), (_DT, path.dt), (_DN, path.dn)):
            table[:-1, column : column + 3] = values
        table[:-1, _LEN] = path.seg_len
        _POSE_TABLES[path] = table
    return table


@njit(cache=True)
def _path_pose_kernel(
    s_at: np.ndarray,
    table: np.ndarray,
    s: float,
    offset: float,
    turned: bool,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """:meth:`~usoctl.geometry.path.SurfacePath.frame_at` and
    :func:`local_cutting_orientation` of a pose :math:`c(s) + h\\,n(s)` into ``out`` (4, 4), in
    one compiled call with no allocation (the target of every tick of a curved cut; the numpy
    functions are its definition, the tests hold the two to 1e-15). ``s_at``: the stations'
    arc lengths; ``table``: :func:`pose_table`."""
    last = s_at.shape[0] - 1
    if s <= 0.0:
        i, u, inside = 0, s, False  # beyond the start: straight on along the end tangent
    elif s >= s_at[last]:
        i, u, inside = last, s - s_at[last], False
    else:
        i = min(np.searchsorted(s_at, s, side="right") - 1, last - 1)
        u, inside = (s - s_at[i]) / table[i, _LEN], True
    # The point, tangent and normal at s into out's columns 3, 0 and 2 (no scratch arrays).
    row = table[i]
    for k in range(3):
        if inside:
            out[k, 3] = row[_C + k] + u * row[_DC + k]
            out[k, 0] = row[_T + k] + u * row[_DT + k]
            out[k, 2] = row[_N + k] + u * row[_DN + k]
        else:
            out[k, 3] = row[_C + k] + u * row[_T + k]
            out[k, 0] = row[_T + k]
            out[k, 2] = row[_N + k]
    n0, n1, n2 = out[0, 2], out[1, 2], out[2, 2]
    t0, t1, t2 = out[0, 0], out[1, 0], out[2, 0]
    for k in range(3):
        out[k, 3] += offset * out[k, 2]
    norm_n = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    z0, z1, z2 = -n0 / norm_n, -n1 / norm_n, -n2 / norm_n
    along = t0 * z0 + t1 * z1 + t2 * z2
    x0, x1, x2 = t0 - along * z0, t1 - along * z1, t2 - along * z2
    norm_x = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    sign = -1.0 if turned else 1.0
    x0, x1, x2 = sign * x0 / norm_x, sign * x1 / norm_x, sign * x2 / norm_x
    out[0, 0], out[1, 0], out[2, 0] = x0, x1, x2
    out[0, 1], out[1, 1], out[2, 1] = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    out[0, 2], out[1, 2], out[2, 2] = z0, z1, z2


@dataclass
class Segment:
    """One rest-to-rest motion: a ruckig profile of the path parameter(s).

    Attributes:
        phase: The :class:`Phase` of this segment.
        pass_index: 0-based pass this segment belongs to (-1 for the approach).
        start: (3,) start position [m] (base frame).
        direction: (3,) unit direction of the straight path (zero for a pure rotation).
        rotation_start: (3, 3) orientation at the start.
        rotation_axis_angle: (3,) rotation vector from start to end orientation [rad].
        trajectory: The ruckig trajectory (1 DoF path length [m], or 2 DoF with the angle).
        t0: Start time of the segment in the program [s].
    """

    phase: Phase
    pass_index: int
    start: np.ndarray
    direction: np.ndarray
    length: float
    rotation_start: np.ndarray
    rotation_axis_angle: np.ndarray
    trajectory: Trajectory
    t0: float = 0.0

    def __post_init__(self) -> None:
        # Constants of the segment, read every tick (a norm per tick cost ~2 us).
        self._duration = float(self.trajectory.duration)
        self._angle = float(np.linalg.norm(self.rotation_axis_angle))

    @property
    def duration(self) -> float:
        return self._duration

    def pose_at(self, t: float, out: np.ndarray) -> None:
        """Fill the 4x4 ``out`` with the target pose at segment time ``t`` [s]."""
        pos, _, _ = self.trajectory.at_time(min(max(t, 0.0), self._duration))
        s = pos[0]
        position = out[:3, 3]
        np.multiply(self.direction, s, out=position)
        position += self.start
        angle = self._angle
        if angle > 0.0:
            fraction = pos[1] / angle if len(pos) > 1 else s / max(self.length, 1e-12)
            out[:3, :3] = self.rotation_start @ rotation_exp(fraction * self.rotation_axis_angle)
        else:
            out[:3, :3] = self.rotation_start


@dataclass
class PathSegment(Segment):
    r"""A rest-to-rest motion along a curved path at a fixed offset along the local normal.

    The profile's position is the arc length travelled; the tip is at
    :math:`c(s) + h\,n(s)` with :math:`s = s_0 \pm` it, in the local cutting orientation
    (:func:`local_cutting_orientation`).

    Attributes:
        path: The cut path.
        s_start: Arc length where the segment starts [m].
        sign: +1 along the path, -1 back along it.
        offset: Height :math:`h` above the local surface [m] (negative: a depth).
        turned: The blade turned 180 deg about its axis.
    """

    path: SurfacePath | None = None
    s_start: float = 0.0
    sign: float = 1.0
    offset: float = 0.0
    turned: bool = False
    _table: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def pose_at(self, t: float, out: np.ndarray) -> None:
        pos, _, _ = self.trajectory.at_time(min(max(t, 0.0), self.duration))
        path = self.path
        assert path is not None
        table = self._table
        if table is None:
            table = self._table = pose_table(path)
        _path_pose_kernel(
            path.s, table, self.s_start + self.sign * pos[0], self.offset, self.turned, out
        )

    def pose_reference(self, t: float, out: np.ndarray) -> None:
        """:meth:`pose_at` in numpy (:meth:`~usoctl.geometry.path.SurfacePath.frame_at` and
        :func:`local_cutting_orientation`: the definition the kernel is tested against)."""
        pos, _, _ = self.trajectory.at_time(min(max(t, 0.0), self.duration))
        assert self.path is not None
        c, tangent, _, normal = self.path.frame_at(self.s_start + self.sign * pos[0])
        out[:3, 3] = c + self.offset * normal
        out[:3, :3] = local_cutting_orientation(tangent, normal, self.turned)


def edge_within_path(
    path: SurfacePath, tool: ToolSpec, depth: float, turned: bool = False
) -> tuple[float, float]:
    """Arc lengths [m] where the tip starts and ends cutting along ``path`` so that the edge
    stays :data:`EDGE_INSET` within the path's ends at every depth down to ``depth``.

    On a straight path they are half the edge in from the ends. On a curved surface the
    normals fan out below it (a convex one) or in (a concave one): the edge corners' closest
    path points lie farther from the tip below the surface than on it, so the tip moves in
    until the corners' arc lengths at the surface and at ``depth`` are within the ends
    (a few fixed-point steps; the straight case takes none).
    """
    corners = tool.edge_corners()
    inset = EDGE_INSET
    ends = [tool.blade_width / 2 + inset, path.length - tool.blade_width / 2 - inset]
    for which, sign in ((0, 1.0), (1, -1.0)) if path.curved else ():
        for _ in range(8):
            c, t, _, n = path.frame_at(ends[which])
            rotation = local_cutting_orientation(t, n, turned)
            offsets = corners @ rotation.T
            arcs = np.concatenate(
                [path.locate(c + h * n + offsets).coords[:, 0] for h in (0.0, -depth)]
            )
            # How far the corners are past the end (less the inset) along the path.
            past = (inset - arcs.min()) if which == 0 else (arcs.max() - (path.length - inset))
            if past <= 0.0:
                break
            ends[which] += sign * (past + 1e-9)
    if not ends[0] < ends[1]:
        raise PlanningError(
            f"the path ({path.length * 1e3:.3g} mm) leaves the edge no room to cut between its "
            "ends at the planned depth"
        )
    return ends[0], ends[1]


def path_rate_limits(
    path: SurfacePath,
    s_from: float,
    s_to: float,
    limits: tuple[float, float, float],
    angular: tuple[float, float, float],
) -> tuple[float, float, float]:
    r"""Speed, acceleration and jerk along ``path`` between arc lengths ``s_from`` and ``s_to``
    [m] within ``limits`` (speed [m/s], acceleration [m/s^2], jerk [m/s^3]) and such that the
    local cutting orientation turns within ``angular`` (rate [rad/s], acceleration
    [rad/s^2], jerk [rad/s^3]).

    The path's frame :math:`(t, l, n)` turns per arc length at
    :math:`w = \sqrt{\kappa_g^2 + \|dn/ds\|^2}` [rad/m] (the geodesic bend and the normal's
    turn, :meth:`SurfacePath.curvatures`; the angular velocity is
    :math:`	au_g t - \kappa_n l + \kappa_g n`); with the segment's largest :math:`w` the
    orientation's rate is at most :math:`w \dot s`, so :math:`\dot s \le \omega_{max} / w`, and
    likewise for the acceleration and jerk (the term of :math:`w`'s change along the path is
    left out: between stations it is constant). A straight path keeps ``limits``.
    """
    kg, _, turn = path.curvatures()
    lo, hi = min(s_from, s_to), max(s_from, s_to)
    starts, ends = path.s[:-1], path.s[1:]
    overlap = (ends >= lo) & (starts <= hi)
    w = float(np.hypot(kg, turn)[overlap].max()) if overlap.any() else 0.0
    if not w > 0.0:
        return limits
    return (
        min(limits[0], angular[0] / w),
        min(limits[1], angular[1] / w),
        min(limits[2], angular[2] / w),
    )


def _profile(
    distances: list[float],
    v_max: list[float],
    a_max: float | list[float],
    j_max: float | list[float],
) -> Trajectory:
    dofs = len(distances)
    otg = Ruckig(dofs)
    inp = InputParameter(dofs)
    inp.current_position = [0.0] * dofs
    inp.target_position = list(distances)
    inp.max_velocity = list(v_max)
    inp.max_acceleration = list(a_max) if isinstance(a_max, list) else [a_max] * dofs
    inp.max_jerk = list(j_max) if isinstance(j_max, list) else [j_max] * dofs
    trajectory = Trajectory(dofs)
    try:
        result = otg.calculate(inp, trajectory)
    except RuntimeError as e:
        raise PlanningError(f"ruckig could not plan {distances!r}: {e}") from e
    if result not in (Result.Working, Result.Finished):
        raise PlanningError(f"ruckig could not plan a profile over {distances!r} m: {result}")
    return trajectory


def _straight_segment(
    phase: Phase,
    pass_index: int,
    start: np.ndarray,
    direction: np.ndarray,
    length: float,
    speed: float,
    rotation: np.ndarray,
    speeds: Speeds,
) -> Segment:
    """A straight rest-to-rest segment of ``length`` [m] from ``start`` along the unit
    ``direction`` at ``speed`` [m/s] (the plan's acceleration and jerk), in the fixed
    orientation ``rotation``."""
    traj = _profile([length], [speed], speeds.max_acceleration, speeds.max_jerk)
    return Segment(phase, pass_index, start, direction, length, rotation, np.zeros(3), traj)


def out_of_bone_speed(speeds: Speeds) -> float:
    """The speed [m/s] a retract leaves the bone at: no faster than the insertion (the
    joints' servos lag a ramp by different times, so a fast withdrawal puts the blade across
    the line while it is still in the kerf: stress bench cell, 5 mm/s, the true blade 0.12 mm
    across it at 0.7 mm depth)."""
    return min(speeds.insertion, speeds.retraction)


@dataclass(frozen=True)
class _CutEnds:
    """Where every pass of a cut goes into and out of the bone (base frame).

    Attributes:
        entry: (3,) point the start's height is measured from [m]: the line's entry, or the
            tip's start on a curved path.
        cut_start: (3,) tip on the surface where it starts cutting [m].
        cut_end: (3,) tip on the surface where it stops cutting [m].
        normal: (3,) unit outward surface normal at ``cut_start``.
        normal_end: (3,) unit outward surface normal at ``cut_end``.
        rot_cut: (3, 3) cutting orientation at ``cut_start``.
        rot_end: (3, 3) cutting orientation at ``cut_end``.
        tip_start: Along the line (path), where the tip cuts from [m].
        tip_end: Along the line (path), where the tip cuts to [m].
        above_entry: (3,) the approach height above ``cut_start`` [m].
        above_surface: (3,) :data:`SURFACE_CLEARANCE` (at most the approach height) above
            ``cut_start`` [m], where the insertion speed takes over.
        above_surface_end: (3,) the same above ``cut_end`` [m], where the retraction speed
            takes over.
    """

    entry: np.ndarray
    cut_start: np.ndarray
    cut_end: np.ndarray
    normal: np.ndarray
    normal_end: np.ndarray
    rot_cut: np.ndarray
    rot_end: np.ndarray
    tip_start: float
    tip_end: float
    above_entry: np.ndarray
    above_surface: np.ndarray
    above_surface_end: np.ndarray


def _cut_ends(plan: Plan, tool: ToolSpec, turned: bool) -> _CutEnds:
    """The :class:`_CutEnds` of ``plan`` cut with ``tool``'s edge (``turned``: the blade
    turned 180 deg): on a line, half the edge and :data:`EDGE_INSET` in from its ends, in the
    plan's cutting orientation; on a curved path (:func:`edge_within_path`), insert along the
    local normal at the tip's start and retract along the one at its end, in the local cutting
    orientation there."""
    frame = plan.plan_frame
    entry, x_axis, normal = frame[:3, 3], frame[:3, 0], frame[:3, 2]
    rot_cut = cutting_orientation(frame, turned)
    half_edge = tool.blade_width / 2
    tip_start = half_edge + EDGE_INSET
    tip_end = plan.length - half_edge - EDGE_INSET
    cut_start = entry + tip_start * x_axis
    cut_end = entry + tip_end * x_axis
    path = plan.path
    normal_end, rot_end = normal, rot_cut
    if path is not None:
        tip_start, tip_end = edge_within_path(path, tool, float(plan.pass_depths()[-1]), turned)
        cut_start, t0, _, normal = path.frame_at(tip_start)
        cut_end, t1, _, normal_end = path.frame_at(tip_end)
        entry = cut_start
        rot_cut = local_cutting_orientation(t0, normal, turned)
        rot_end = local_cutting_orientation(t1, normal_end, turned)
        normal = normal / float(np.linalg.norm(normal))
        normal_end = normal_end / float(np.linalg.norm(normal_end))
    above_entry = cut_start + plan.approach_height * normal
    clearance = min(SURFACE_CLEARANCE, plan.approach_height)
    above_surface = cut_start + clearance * normal
    above_surface_end = cut_end + clearance * normal_end
    return _CutEnds(
        entry, cut_start, cut_end, normal, normal_end, rot_cut, rot_end,
        tip_start, tip_end, above_entry, above_surface, above_surface_end,
    )  # fmt: skip


class CutProgram:
    """The whole timed target of a cut: a list of segments, sampled tick by tick.

    Args:
        plan: The validated plan.
        start_pose: (4, 4) tip pose the robot is at when the program starts [m].
        tool: The blade (its edge width and radius); ``None``: the plan's tool.
        angular_speed: Max rotation speed of the approach [rad/s].
        blade_turned: Cut with the blade turned 180 deg about its axis
            (:func:`cutting_orientation`).

    Raises:
        PlanningError: no tool to plan with, or ruckig cannot plan a segment.
    """

    def __init__(
        self,
        plan: Plan,
        start_pose: np.ndarray,
        tool: ToolSpec | None = None,
        angular_speed: float = 0.25,
        blade_turned: bool = False,
    ):
        tool = tool if tool is not None else plan.tool
        if tool is None:
            raise PlanningError("the cut program needs the tool (its blade); the plan has none")
        self.plan = plan
        #: [rad/s] Max rotation speed of the approach (and of the returns along a path).
        self.angular_speed = float(angular_speed)
        self.blade_turned = bool(blade_turned)
        ends = _cut_ends(plan, tool, self.blade_turned)
        #: [m] Along the line, where the tip cuts from and to (the edge within the ends).
        self.tip_start, self.tip_end = ends.tip_start, ends.tip_end
        radius = float(np.linalg.norm(tool.blade_vertices(), axis=1).max())
        #: [m] Tip height above the surface at which no blade point can be below the clearance.
        self.safe_height = plan.tolerances.surface_clearance + radius + SAFE_HEIGHT_MARGIN
        self.segments: list[Segment] = []
        self._add_approach(start_pose, ends, angular_speed)
        self._add_passes(ends, angular_speed)
        t = 0.0
        for seg in self.segments:
            seg.t0 = t
            t += seg.duration
        self.duration = t
        self._index = 0

    def _add_straight(
        self,
        phase: Phase,
        pass_index: int,
        p0: np.ndarray,
        p1: np.ndarray,
        speed: float,
        rotation: np.ndarray,
    ) -> None:
        """Append a straight rest-to-rest segment from ``p0`` to ``p1`` [m] at ``speed``
        [m/s] (the plan's acceleration and jerk), in the fixed orientation ``rotation``."""
        delta = p1 - p0
        length = float(np.linalg.norm(delta))
        direction = delta / length if length > 0 else np.zeros(3)
        self.segments.append(
            _straight_segment(
                phase, pass_index, p0, direction, length, speed, rotation, self.plan.speeds
            )
        )

    def _add_along_path(
        self,
        phase: Phase,
        pass_index: int,
        s_from: float,
        s_to: float,
        offset: float,
        speed: float,
        ends: _CutEnds,
        angular_speed: float,
    ) -> None:
        """Append a segment along the plan's path from arc length ``s_from`` to ``s_to`` [m],
        ``offset`` [m] along the local normal, at ``speed`` [m/s]; a return is slowed where the
        bends need it (:func:`path_rate_limits` with ``angular_speed`` [rad/s])."""
        path = self.plan.path
        assert path is not None
        a, j = self.plan.speeds.max_acceleration, self.plan.speeds.max_jerk
        distance = abs(s_to - s_from)
        v, acc, jerk = speed, a, j
        if phase == Phase.RETURN:  # the planner's speed: slowed where the bends need it
            angular = (angular_speed, ANGULAR_ACCELERATION, ANGULAR_JERK)
            v, acc, jerk = path_rate_limits(path, s_from, s_to, (speed, a, j), angular)
        traj = _profile([distance], [v], acc, jerk)
        seg = PathSegment(
            phase, pass_index, np.zeros(3), np.zeros(3), distance, ends.rot_cut, np.zeros(3),
            traj, path=path, s_start=s_from, sign=1.0 if s_to >= s_from else -1.0,
            offset=offset, turned=self.blade_turned,
        )  # fmt: skip
        pose = np.eye(4)
        seg.pose_at(0.0, pose)
        seg.start, seg.rotation_start = pose[:3, 3].copy(), pose[:3, :3].copy()
        self.segments.append(seg)

    def _add_approach(self, start_pose: np.ndarray, ends: _CutEnds, angular_speed: float) -> None:
        """Append the approach from ``start_pose``: lift (if low), travel and rotate at the safe
        height (position and angle time-synchronised), descend to the approach height."""
        plan, sp, normal = self.plan, self.plan.speeds, ends.normal
        p_start = start_pose[:3, 3].copy()
        r_start = start_pose[:3, :3].copy()
        start_height = float(np.dot(p_start - ends.entry, normal))
        if start_height < self.safe_height:
            lifted = p_start + (self.safe_height - start_height) * normal
            self._add_straight(Phase.APPROACH, -1, p_start, lifted, sp.approach, r_start)
            p_start = lifted
        travel_end = ends.cut_start + max(plan.approach_height, self.safe_height) * normal
        rotvec = rotation_log(r_start.T @ ends.rot_cut)
        delta = travel_end - p_start
        length = float(np.linalg.norm(delta))
        angle = float(np.linalg.norm(rotvec))
        traj = _profile(
            [length, angle],
            [sp.approach, angular_speed],
            [sp.max_acceleration, ANGULAR_ACCELERATION],
            [sp.max_jerk, ANGULAR_JERK],
        )
        direction = delta / length if length > 0 else np.zeros(3)
        self.segments.append(
            Segment(Phase.APPROACH, -1, p_start, direction, length, r_start, rotvec, traj)
        )
        if self.safe_height > plan.approach_height:
            self._add_straight(
                Phase.APPROACH, -1, travel_end, ends.above_entry, sp.approach, ends.rot_cut
            )

    def _add_passes(self, ends: _CutEnds, angular_speed: float) -> None:
        """Append every pass: insert (at the approach speed down to just above the surface,
        then at the insertion speed into the bone), cut, retract, and between passes return
        (along a curved path at the approach height, not a chord over bone)."""
        plan, sp, path = self.plan, self.plan.speeds, self.plan.path
        straight, along = self._add_straight, self._add_along_path
        above_entry, rot_cut = ends.above_entry, ends.rot_cut
        depths = plan.pass_depths()
        for k, depth in enumerate(depths):
            bottom_start = ends.cut_start - depth * ends.normal
            bottom_end = ends.cut_end - depth * ends.normal_end
            straight(Phase.INSERT, k, above_entry, ends.above_surface, sp.approach, rot_cut)
            straight(Phase.INSERT, k, ends.above_surface, bottom_start, sp.insertion, rot_cut)
            above_end = ends.cut_end + plan.approach_height * ends.normal_end
            if path is None:
                straight(Phase.CUT, k, bottom_start, bottom_end, sp.cutting, rot_cut)
                self._add_retract(k, bottom_end, ends.above_surface_end, above_end, rot_cut)
            else:
                along(
                    Phase.CUT, k, self.tip_start, self.tip_end, -depth, sp.cutting, ends,
                    angular_speed,
                )  # fmt: skip
                self._add_retract(k, bottom_end, ends.above_surface_end, above_end, ends.rot_end)
            if k + 1 < len(depths):
                if path is None:
                    straight(Phase.RETURN, k, above_end, above_entry, sp.approach, rot_cut)
                else:
                    along(
                        Phase.RETURN, k, self.tip_end, self.tip_start, plan.approach_height,
                        sp.approach, ends, angular_speed,
                    )  # fmt: skip

    def _add_retract(
        self,
        k: int,
        bottom: np.ndarray,
        above_surface: np.ndarray,
        above: np.ndarray,
        rotation: np.ndarray,
    ) -> None:
        """Append pass ``k``'s retract: out of the bone at :func:`out_of_bone_speed` (to
        :data:`SURFACE_CLEARANCE` above the surface), then at the retraction speed to the
        approach height."""
        sp = self.plan.speeds
        self._add_straight(Phase.RETRACT, k, bottom, above_surface, out_of_bone_speed(sp), rotation)
        self._add_straight(Phase.RETRACT, k, above_surface, above, sp.retraction, rotation)

    @property
    def passes(self) -> int:
        return len(self.plan.pass_depths())

    def sample(self, t: float, out: np.ndarray) -> tuple[Phase, int]:
        """Fill the 4x4 ``out`` with the target pose at program time ``t`` [s].

        Returns:
            (phase, pass index); :attr:`Phase.DONE` after the end (pose = final pose).
        """
        segs = self.segments
        i = self._index
        if t < segs[i].t0:
            i = 0
        while i + 1 < len(segs) and t >= segs[i + 1].t0:
            i += 1
        self._index = i
        seg = segs[i]
        seg.pose_at(t - seg.t0, out)
        if t >= self.duration:
            return Phase.DONE, seg.pass_index
        return seg.phase, seg.pass_index

    def speed_at(self, t: float) -> float:
        """Translational speed of the target at program time ``t`` [m/s]."""
        segs = self.segments
        i = next((j for j in range(len(segs) - 1, -1, -1) if segs[j].t0 <= t), 0)
        seg = segs[i]
        _, vel, _ = seg.trajectory.at_time(min(max(t - seg.t0, 0.0), seg.duration))
        return abs(float(vel[0]))

    def phase_times(self) -> list[dict[str, Any]]:
        """Start, duration and phase of every segment (for the summary and logs)."""
        return [
            {
                "phase": s.phase.name.lower(),
                "pass": s.pass_index,
                "t0_s": s.t0,
                "duration_s": s.duration,
            }
            for s in self.segments
        ]


class Retract:
    """A fault's or the operator's retract: its straight stages, one after the other (each rest
    to rest), sampled as one segment (``pose_at``, ``duration``, ``pass_index``).

    Args:
        stages: The stages, in order (at least one).
    """

    def __init__(self, stages: list[Segment]):
        if not stages:
            raise PlanningError("a retract needs at least one stage")
        self.stages = stages
        self.pass_index = stages[0].pass_index
        self.ends = np.cumsum([stage.duration for stage in stages])

    @property
    def duration(self) -> float:
        return float(self.ends[-1])

    def pose_at(self, t: float, out: np.ndarray) -> None:
        """Fill the 4x4 ``out`` with the target pose at retract time ``t`` [s]."""
        k = min(int(np.searchsorted(self.ends, t)), len(self.stages) - 1)
        start = 0.0 if k == 0 else float(self.ends[k - 1])
        self.stages[k].pose_at(t - start, out)


def _retract_stage(
    pass_index: int,
    start: np.ndarray,
    normal: np.ndarray,
    length: float,
    speed: float,
    rotation: np.ndarray,
    speeds: Speeds,
) -> Segment:
    """A retract stage: :func:`_straight_segment` along ``normal`` (copied) from ``start``."""
    return _straight_segment(
        Phase.RETRACT, pass_index, start, normal.copy(), length, speed, rotation, speeds
    )


def retract_segment(plan: Plan, pose: np.ndarray, pass_index: int) -> Retract | None:
    """A straight retract along the outward normal from ``pose`` (4, 4) to the approach
    height, keeping the orientation (the operator's abort, a fault's retract): out of the
    bone no faster than the insertion (to :data:`SURFACE_CLEARANCE` above the surface), then
    at the retraction speed, as a pass's retract (the servos' lag puts a faster blade across
    the line while it is still in the kerf).

    Along the normal the blade leaves the kerf the way it came in: never sideways through
    bone, inside every fixture that holds at ``pose``.

    Returns:
        The retract (time 0 at ``pose``), or ``None`` when the tip is already at or above
        that height.
    """
    # Along the local normal at the tip's closest point on the cut path (a line's: its normal).
    query = plan.cut_path.locate(pose[:3, 3][None])
    height = float(query.coords[0, 2])
    normal = query.normal[0] / float(np.linalg.norm(query.normal[0]))
    length = plan.approach_height - height
    if length <= 0.0:
        return None
    sp = plan.speeds
    position, rotation = pose[:3, 3].copy(), pose[:3, :3].copy()
    slow_speed = out_of_bone_speed(sp)
    slow = 0.0  # the stage out of the bone, up to SURFACE_CLEARANCE above the surface
    if slow_speed < sp.retraction:
        slow = max(min(SURFACE_CLEARANCE, plan.approach_height) - height, 0.0)
    stages = []
    if slow > 0.0:
        stages.append(_retract_stage(pass_index, position, normal, slow, slow_speed, rotation, sp))
    if length > slow:
        above = position + slow * normal
        rest = length - slow
        stages.append(_retract_stage(pass_index, above, normal, rest, sp.retraction, rotation, sp))
    return Retract(stages)
