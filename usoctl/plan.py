"""The cut plan: a constraint set (TOML, surgeon units) read into SI units and validated.

A constraint set describes one straight osteotomy in the robot base frame: the line on the bone
surface, the outward surface normal, the target depth and depth per pass, the speeds of each
phase and the tolerances of the virtual fixtures. See ``constraints/sacral_transverse.toml``
for the commented template. Files are in mm, mm/s and deg; a :class:`Plan` is in m, m/s, rad.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import Table, load_toml, shown
from .errors import ConfigError
from .geometry.mesh import MeshFileError, MeshGeometryError, MeshSurface, read_mesh
from .geometry.path import (
    PathGeometryError,
    SurfacePath,
    build_path,
    check_followable,
    polyline_length,
)
from .geometry.surface import HeightMapSurface, PlaneSurface, Surface
from .model.collision import (
    DEFAULT_APPROACH_SPEED,
    DEFAULT_INFLUENCE,
    SHAPES,
    WRIST_AND_TOOL,
    Obstacle,
    Scene,
)
from .model.registration import load_registration
from .model.tool import ToolSpec, load_tool
from .resources import default_constraint_set
from .transforms import rot_rpy

MM_PER_M = 1000.0
"""Millimetres per metre (files are in mm; divide to get metres)."""

# Allowed ranges, in file units (the keyword arguments of Table.number).
LENGTH_MM = {"gt": 0.0, "le": 500.0}
TARGET_MM = {"gt": 0.0}  # plus: target_mm + floor_margin_mm < blade length
PER_PASS_MM = {"ge": 0.1, "le": 100.0}
APPROACH_HEIGHT_MM = {"gt": 0.0, "le": 100.0}
APPROACH_MM_S = {"gt": 0.0, "le": 100.0}
INSERTION_MM_S = {"gt": 0.0, "le": 10.0}
CUTTING_MM_S = {"gt": 0.0, "le": 20.0}
RETRACTION_MM_S = {"gt": 0.0, "le": 20.0}
ACCELERATION_MM_S2 = {"gt": 0.0, "le": 2000.0}
JERK_MM_S3 = {"gt": 0.0, "le": 20000.0}
LATERAL_MM = {"gt": 0.0, "le": 2.0}
FLOOR_MARGIN_MM = {"ge": 0.0, "le": 1.0}
ORIENTATION_DEG = {"gt": 0.0, "le": 10.0}
SURFACE_CLEARANCE_MM = {"ge": 0.0, "le": 5.0}  # plus: < approach_height_mm
END_OVERRUN_MM = {"ge": 0.0, "le": 5.0}
#: [mm] Defaults of the optional tolerances.
DEFAULT_SURFACE_CLEARANCE_MM = 0.5
DEFAULT_END_OVERRUN_MM = 0.0
WORKSPACE_MM = 5000.0
"""[mm] Every coordinate of ``entry_mm`` and ``end_mm`` must lie within +- this of the robot
base. A point farther away is certainly out of reach of the arm (0.8 m); the bound catches
typos and absurd values before they reach the motion planning, it is no reachability check."""
MAX_PLANE_OFFSET_MM = 0.1
"""[mm] The line runs in the surface: its end may lie at most this far off the surface plane
(the plane through ``entry_mm`` perpendicular to ``normal``). A line out of the plane is
refused, never projected onto it (a projected cut would not end where the file says)."""
PARALLEL_NORMAL_DEG = 45.0
"""[deg] A line out of the surface plane that makes less than this angle with the normal is
reported as a normal (nearly) parallel to the line, rather than as an end off the plane."""

_DEPTH_EPS = 1e-12
"""[m] A last pass shallower than this is float noise and is merged into the previous one."""


@dataclass(frozen=True)
class Speeds:
    """Speeds and limits of the motion phases.

    Attributes:
        approach: Free-space approach to the point above the entry [m/s].
        insertion: Plunge along the normal down to the pass depth [m/s].
        cutting: Feed along the line at depth [m/s].
        retraction: Withdrawal along the normal [m/s], from ``SURFACE_CLEARANCE`` above the
            surface (out of the bone at most ``insertion``: :mod:`usoctl.motion`).
        max_acceleration: Cartesian acceleration limit of the tip [m/s^2].
        max_jerk: Cartesian jerk limit of the tip [m/s^3].
    """

    approach: float
    insertion: float
    cutting: float
    retraction: float
    max_acceleration: float
    max_jerk: float


@dataclass(frozen=True)
class Tolerances:
    """Virtual-fixture tolerances.

    Attributes:
        lateral: Half-width of the corridor around the cut plane for the cutting edge [m].
        floor_margin: The depth floor lies this far below the target depth [m].
        orientation: Max tilt of the blade plane/axis from the cut plane [rad].
        surface_clearance: Outside the kerf slot every blade point stays this far above the
            surface plane [m] (the bone keep-out, armed for the whole procedure).
        end_overrun: The blade's edge may pass each end of the line by this much [m]
            (0: the kerf in bone is exactly the planned line).
    """

    lateral: float
    floor_margin: float
    orientation: float
    surface_clearance: float = DEFAULT_SURFACE_CLEARANCE_MM / 1000.0
    end_overrun: float = DEFAULT_END_OVERRUN_MM / 1000.0


@dataclass(frozen=True)
class Plan:
    """A validated cut plan in SI units; all positions in the robot base frame.

    Attributes:
        name: Procedure name.
        source: File the plan was read from (``""`` if built in code).
        entry: (3,) start of the line on the bone surface [m].
        end: (3,) end of the line [m] (computed when the file gives direction + length).
        normal: (3,) outward unit surface normal.
        target_depth: Final depth below the surface [m].
        pass_depth: Depth added per pass [m].
        approach_height: Height above the surface where insertion starts [m].
        speeds: Phase speeds and limits.
        tolerances: Fixture tolerances.
        tool: The tool the depth was checked against (``None`` if built in code).
        path: The curved cut path of a ``[path]`` table (``None`` for a straight ``[line]``);
            ``entry``/``end``/``normal`` are then its first point, last point and first normal.
        surface: The bone surface the path lies on (``None`` for a ``[line]``).
        scene: The obstacles the arm and the handpiece keep clear of (``[[obstacle]]``,
            ``[scene]``); none by default.
    """

    name: str
    source: str
    entry: np.ndarray
    end: np.ndarray
    normal: np.ndarray
    target_depth: float
    pass_depth: float
    approach_height: float
    speeds: Speeds
    tolerances: Tolerances
    tool: ToolSpec | None = dataclasses.field(default=None, repr=False, compare=False)
    path: SurfacePath | None = dataclasses.field(default=None, repr=False, compare=False)
    surface: Surface | None = dataclasses.field(default=None, repr=False, compare=False)
    scene: Scene = dataclasses.field(default_factory=Scene, repr=False, compare=False)

    @property
    def length(self) -> float:
        """Length of the line perpendicular to the normal [m] (of a path: its arc length)."""
        if self.path is not None:
            return self.path.length
        d = self.end - self.entry
        return float(np.linalg.norm(d - np.dot(d, self.normal) * self.normal))

    @functools.cached_property
    def cut_path(self) -> SurfacePath:
        """The cut as a path: the curved :attr:`path`, or the straight line as a path of zero
        curvature (:meth:`~usoctl.geometry.path.SurfacePath.straight`: its coordinates are the
        plan frame's). The metrics are computed along it, the same way for every plan."""
        if self.path is not None:
            return self.path
        return SurfacePath.straight(self.entry, self.end, self.normal)

    @property
    def plan_frame(self) -> np.ndarray:
        """(4, 4) plan frame in the base frame: origin entry, x along the line, z the normal
        (of a path: its local frame at the entry; :attr:`SurfacePath.entry_frame`)."""
        return self.cut_path.entry_frame

    @property
    def floor_depth(self) -> float:
        """Depth of the final floor below the surface [m] (the last pass's floor)."""
        return self.target_depth + self.tolerances.floor_margin

    def pass_floor_depths(self) -> np.ndarray:
        """Floor of each pass, (passes,) [m]: its own depth plus the floor margin."""
        floors: np.ndarray = self.pass_depths() + self.tolerances.floor_margin
        return floors

    @property
    def passes(self) -> int:
        """Number of passes, ``ceil(target_depth / pass_depth)`` robust to float error."""
        n = max(1, math.ceil(self.target_depth / self.pass_depth))
        if n > 1 and self.target_depth - (n - 1) * self.pass_depth <= _DEPTH_EPS:
            n -= 1
        return n

    def pass_depths(self) -> np.ndarray:
        """Depth of each pass, (passes,) [m]: ``k * pass_depth``, the last exactly the target."""
        depths = self.pass_depth * np.arange(1, self.passes + 1, dtype=float)
        depths[-1] = self.target_depth
        return depths

    def with_overrides(
        self,
        *,
        target_depth_mm: float | None = None,
        cutting_speed_mm_s: float | None = None,
        pass_depth_mm: float | None = None,
        tool: ToolSpec | None = None,
    ) -> Plan:
        """A copy with overridden values, validated with the file's rules.

        Args:
            target_depth_mm: The target depth [mm] (``depth.target_mm``); the file's per-pass
                depth is kept.
            cutting_speed_mm_s: The cutting speed [mm/s] (``speeds.cutting_mm_s``).
            pass_depth_mm: The depth per pass [mm] (``depth.per_pass_mm``).
            tool: Tool to check the depth against; ``None`` keeps the plan's tool (or the
                shipped tool file if the plan has none).

        Raises:
            ConfigError: an override out of its bounds, with the constraint set's key of the
                value (``depth.target_mm``, ``depth.per_pass_mm``, ``speeds.cutting_mm_s``)
                and no path (the command line maps the keys to its flags).
        """
        changes: dict[str, Any] = {}
        if target_depth_mm is not None:
            target = _override("depth.target_mm", target_depth_mm, TARGET_MM)
            changes["target_depth"] = target / MM_PER_M
        if pass_depth_mm is not None:
            per_pass = _override("depth.per_pass_mm", pass_depth_mm, PER_PASS_MM)
            changes["pass_depth"] = per_pass / MM_PER_M
        if cutting_speed_mm_s is not None:
            cutting = _override("speeds.cutting_mm_s", cutting_speed_mm_s, CUTTING_MM_S) / MM_PER_M
            changes["speeds"] = dataclasses.replace(self.speeds, cutting=cutting)
        if tool is None:
            tool = self.tool if self.tool is not None else load_tool()
        changes["tool"] = tool
        if target_depth_mm is not None:
            _check_depth(target_depth_mm, self.tolerances, tool, None, "depth.target_mm")
        else:
            _check_depth(
                self.target_depth * MM_PER_M,
                self.tolerances,
                tool,
                self.source or None,
                "depth.target_mm",
            )
        return dataclasses.replace(self, **changes)

    def summary_dict(self) -> dict[str, Any]:
        """The plan as a plain JSON-able dict in surgeon units (mm, mm/s, deg), for logs."""

        def mm(x: Any) -> Any:
            if isinstance(x, np.ndarray):
                return [round(float(v) * MM_PER_M, 9) for v in x]
            return round(float(x) * MM_PER_M, 9)

        s, t = self.speeds, self.tolerances
        extra: dict[str, Any] = {}
        if self.path is not None:
            extra["path"] = {
                "stations": self.path.stations,
                "arc_length_mm": mm(self.path.length),
                "surface": self.surface.kind if self.surface is not None else None,
                "min_radius_mm": _min_radius_mm(self.path),
                # The path itself, so that a run log's plan is the path (usoctl replay).
                "stations_mm": [[round(float(v) * MM_PER_M, 9) for v in c] for c in self.path.c],
                "normals": [[round(float(v), 12) for v in n] for n in self.path.n],
            }
        if self.scene.obstacles:
            extra["obstacles"] = [
                {"name": o.name, "shape": o.shape, "frame": o.frame, "margin_mm": mm(o.margin)}
                for o in self.scene.obstacles
            ]
        return {
            "name": self.name,
            "source": self.source,
            "tool": self.tool.name if self.tool is not None else None,
            "entry_mm": mm(self.entry),
            "end_mm": mm(self.end),
            "normal": [float(v) for v in self.normal],
            "length_mm": mm(self.length),
            "target_depth_mm": mm(self.target_depth),
            "pass_depth_mm": mm(self.pass_depth),
            "passes": self.passes,
            "pass_depths_mm": mm(self.pass_depths()),
            "floor_depth_mm": mm(self.floor_depth),
            "pass_floor_depths_mm": mm(self.pass_floor_depths()),
            "approach_height_mm": mm(self.approach_height),
            "speeds": {
                "approach_mm_s": mm(s.approach),
                "insertion_mm_s": mm(s.insertion),
                "cutting_mm_s": mm(s.cutting),
                "retraction_mm_s": mm(s.retraction),
                "max_acceleration_mm_s2": mm(s.max_acceleration),
                "max_jerk_mm_s3": mm(s.max_jerk),
            },
            "tolerances": {
                "lateral_mm": mm(t.lateral),
                "floor_margin_mm": mm(t.floor_margin),
                "orientation_deg": round(math.degrees(t.orientation), 9),
                "surface_clearance_mm": mm(t.surface_clearance),
                "end_overrun_mm": mm(t.end_overrun),
            },
            **extra,
        }


def _override(key: str, value: float, bounds: dict[str, float]) -> float:
    """An overriding number checked against ``bounds`` as the file's ``key`` would be (errors
    name the key, no path)."""
    table, _, name = key.rpartition(".")
    return Table({name: value}, None, table).number(name, **bounds)  # type: ignore[arg-type]


def _check_depth(
    target_mm: float, tolerances: Tolerances, tool: ToolSpec, path: str | None, key: str
) -> None:
    """Refuse a target depth whose immersed blade part would not fit on the blade.

    The blade part that may be below the surface clearance at the final floor, tilted by up
    to twice the orientation tolerance (the orientation fixture's cone), must be shorter than
    the blade (:meth:`ToolSpec.immersion_height`).
    """
    floor_mm = target_mm + tolerances.floor_margin * MM_PER_M
    blade_mm = tool.blade_length * MM_PER_M
    immersed_mm = (
        tool.immersion_height(
            floor_mm / MM_PER_M, tolerances.surface_clearance, 2.0 * tolerances.orientation
        )
        * MM_PER_M
    )
    if not immersed_mm < blade_mm:
        raise ConfigError(
            f"depth deeper than the blade: value {target_mm:g} mm plus the floor margin "
            f"{tolerances.floor_margin * MM_PER_M:g} mm = {floor_mm:g} mm; with the surface "
            f"clearance {tolerances.surface_clearance * MM_PER_M:g} mm and a tilt of up to "
            f"{2.0 * math.degrees(tolerances.orientation):g} deg the blade would be immersed "
            f"over {immersed_mm:.3g} mm; it must be < the blade length {blade_mm:g} mm "
            f"(tool {tool.name!r}, {tool.source or 'built in code'})",
            path=path,
            key=key,
        )


def _check_line_fits_blade(
    length: float, tool: ToolSpec, path: str | None, key: str, value: Any
) -> None:
    """Refuse a line not longer than the blade's edge: the edge must fit between its ends."""
    if not length > tool.blade_width:
        raise ConfigError(
            f"value {value!r} gives a line {length * MM_PER_M:g} mm long; it must be longer "
            f"than the blade's edge, {tool.blade_width * MM_PER_M:g} mm (tool {tool.name!r}), "
            "which cuts between the line's ends",
            path=path,
            key=key,
        )


def _unit(v: np.ndarray) -> np.ndarray | None:
    """``v / |v|`` without overflow or underflow (scaled by its largest entry first).

    Returns:
        The unit vector, or ``None`` for a zero vector.
    """
    scale = float(np.max(np.abs(v)))
    if scale == 0.0:
        return None
    u = v / scale
    unit: np.ndarray = u / float(np.linalg.norm(u))
    return unit


def _check_in_workspace(line: Table, key: str, point_mm: np.ndarray, what: str) -> None:
    """Refuse a point with a coordinate beyond :data:`WORKSPACE_MM` from the robot base."""
    i = int(np.argmax(np.abs(point_mm)))
    if not abs(point_mm[i]) <= WORKSPACE_MM:
        raise line.error(
            key,
            f"value {shown(line.data[key])}: {what} has {'xyz'[i]} = {point_mm[i]:g} mm, outside "
            f"the workspace; allowed: every coordinate within -{WORKSPACE_MM:g} to "
            f"{WORKSPACE_MM:g} mm of the robot base (farther is out of the arm's reach)",
        )


def _read_line(line: Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry, end [m] and unit normal from the ``[line]`` table.

    The line must lie in the surface plane (the plane through ``entry_mm`` perpendicular to
    ``normal``): its end at most :data:`MAX_PLANE_OFFSET_MM` off the plane. Both points lie
    within :data:`WORKSPACE_MM` of the robot base in every coordinate.

    Raises:
        ConfigError: naming the key, its value and what is allowed.
    """
    entry = line.vector("entry_mm", 3)
    _check_in_workspace(line, "entry_mm", entry, "the entry point")
    has_end = line.has("end_mm")
    has_direction = line.has("direction") or line.has("length_mm")
    if has_end and has_direction:
        given = {k: line.data[k] for k in ("end_mm", "direction", "length_mm") if k in line.data}
        raise line.error(
            "end_mm", f"give either end_mm or direction + length_mm, not both (got {given})"
        )
    if has_direction:
        line_key = "direction"
        direction = _unit(line.vector("direction", 3))
        if direction is None:
            raise line.error("direction", f"value {shown(line.data['direction'])} must not be zero")
        length = line.number("length_mm", **LENGTH_MM)
        end = entry + length * direction
        _check_in_workspace(line, "length_mm", end, "the line's end (entry_mm + length_mm)")
    else:
        line_key = "end_mm"
        end = line.vector("end_mm", 3)
        _check_in_workspace(line, "end_mm", end, "the end point")
        length = float(np.linalg.norm(end - entry))
        if length == 0.0:
            raise line.error(
                "end_mm",
                f"value {shown(line.data['end_mm'])} equals entry_mm: the line has no length",
            )
        if length > LENGTH_MM["le"]:
            raise line.error(
                "end_mm",
                f"value {shown(line.data['end_mm'])} is {length:g} mm from entry_mm; "
                f"the line must be at most {LENGTH_MM['le']:g} mm long",
            )
    normal = _unit(line.vector("normal", 3))
    if normal is None:
        raise line.error("normal", f"value {shown(line.data['normal'])} must not be zero")
    _check_in_plane(line, line_key, entry, end, normal)
    line.finish()
    return entry / MM_PER_M, end / MM_PER_M, normal


def _check_in_plane(
    line: Table, line_key: str, entry: np.ndarray, end: np.ndarray, normal: np.ndarray
) -> None:
    """Refuse a line whose end is more than :data:`MAX_PLANE_OFFSET_MM` off the surface plane.

    Args:
        line: The ``[line]`` table (for messages).
        line_key: ``"end_mm"`` or ``"direction"``: the form the file gives the line in.
        entry: (3,) entry point [mm].
        end: (3,) end point [mm].
        normal: (3,) unit surface normal.
    """
    d = end - entry
    length = float(np.linalg.norm(d))
    offset = float(np.dot(d, normal))  # [mm] signed height of the end above the plane
    if abs(offset) <= MAX_PLANE_OFFSET_MM:
        return
    out_of_plane_deg = math.degrees(math.asin(min(1.0, abs(offset) / length)))
    allowed = f"allowed: at most {MAX_PLANE_OFFSET_MM:g} mm off the plane"
    plane = "the surface plane (through entry_mm, perpendicular to the normal)"
    if 90.0 - out_of_plane_deg < PARALLEL_NORMAL_DEG:
        raise line.error(
            "normal",
            f"value {shown(line.data['normal'])} is (nearly) parallel to the line (from entry_mm, "
            f"{line_key} = {shown(line.data[line_key])}): the angle between them is "
            f"{90.0 - out_of_plane_deg:.1f} deg, so the line's end is {abs(offset):.3g} mm off "
            f"{plane}; the line must run along the surface, the normal point out of it; "
            f"{allowed}",
        )
    side = "above" if offset > 0 else "below"
    if line_key == "end_mm":
        raise line.error(
            "end_mm",
            f"value {shown(line.data['end_mm'])} is {abs(offset):.3g} mm {side} {plane}, normal "
            f"{shown(line.data['normal'])}; {allowed} (the line is not projected onto the surface: "
            "move end_mm into the plane or correct the normal)",
        )
    allowed_deg = math.degrees(math.asin(min(1.0, MAX_PLANE_OFFSET_MM / length)))
    raise line.error(
        "direction",
        f"value {shown(line.data['direction'])} is {out_of_plane_deg:.3g} deg out of {plane}, "
        f"normal {shown(line.data['normal'])}: over length_mm = {length:g} its end would be "
        f"{abs(offset):.3g} mm {side} the plane; allowed: at most {allowed_deg:.3g} deg "
        f"({MAX_PLANE_OFFSET_MM:g} mm over the length)",
    )


def load_plan(path: str | Path | None = None, tool: ToolSpec | None = None) -> Plan:
    """Read and validate a constraint set.

    Args:
        path: Constraint-set TOML file; ``None`` reads the shipped default
            (:func:`usoctl.resources.default_constraint_set`).
        tool: Tool to check the depth against; ``None`` reads the shipped tool file.

    Returns:
        The plan in SI units.

    Raises:
        ConfigError: naming the file, the key, the value and what is allowed.
    """
    path = Path(path) if path is not None else default_constraint_set()
    tool = tool if tool is not None else load_tool()
    root = Table(load_toml(path), str(path))

    procedure = root.table("procedure")
    name = procedure.string("name")
    procedure.finish()

    has_path = root.has("path")
    if root.has("line") and has_path:
        raise root.error("path", "give either a [line] or a [path] table, not both")
    path_table: Table | None = None
    surface: Surface | None = None
    if has_path:
        path_table = root.table("path")
        points_m, surface, interpolation = _read_path(path_table, Path(path))
        entry, end, normal = _path_ends(path_table, points_m, surface)
    else:
        entry, end, normal = _read_line(root.table("line"))

    depth = root.table("depth")
    target_mm = depth.number("target_mm", **TARGET_MM)
    per_pass_mm = depth.number("per_pass_mm", **PER_PASS_MM)
    approach_height_mm = depth.number("approach_height_mm", **APPROACH_HEIGHT_MM)
    depth.finish()

    speeds = _read_speeds(root.table("speeds"))
    tolerances = _read_tolerances(root.table("tolerances"), approach_height_mm)
    scene = read_scene(root, Path(path), None if has_path else (entry, normal))
    root.finish()

    _check_depth(target_mm, tolerances, tool, str(path), "depth.target_mm")
    cut_path: SurfacePath | None = None
    if path_table is not None and surface is not None:
        cut_path = _build_checked_path(
            path_table, points_m, surface, interpolation, tolerances, tool
        )
    else:
        line_key = "line.end_mm" if "end_mm" in root.data["line"] else "line.length_mm"
        length = float(np.linalg.norm((end - entry) - np.dot(end - entry, normal) * normal))
        _check_line_fits_blade(
            length, tool, str(path), line_key, root.data["line"].get(line_key[5:])
        )
    return Plan(
        name=name,
        source=str(path),
        entry=entry,
        end=end,
        normal=normal,
        target_depth=target_mm / MM_PER_M,
        pass_depth=per_pass_mm / MM_PER_M,
        approach_height=approach_height_mm / MM_PER_M,
        speeds=speeds,
        tolerances=tolerances,
        tool=tool,
        path=cut_path,
        surface=surface if cut_path is not None else None,
        scene=scene,
    )


def _path_ends(
    path_table: Table, points_m: np.ndarray, surface: Surface
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A path's entry and end on the surface, and the surface normal at the entry [m]."""
    try:
        normal = surface.normal(points_m[:1])[0]
        entry = surface.project(points_m[:1])[0]
        end = surface.project(points_m[-1:])[0]
    except MeshGeometryError as e:  # a fold or bad triangle under an end of the path
        raise path_table.error("mesh", f"path refused: {e.args[0]}") from e
    return entry, end, normal


def _read_speeds(sp: Table) -> Speeds:
    """``[speeds]`` in SI units."""
    speeds = Speeds(
        approach=sp.number("approach_mm_s", **APPROACH_MM_S) / MM_PER_M,
        insertion=sp.number("insertion_mm_s", **INSERTION_MM_S) / MM_PER_M,
        cutting=sp.number("cutting_mm_s", **CUTTING_MM_S) / MM_PER_M,
        retraction=sp.number("retraction_mm_s", **RETRACTION_MM_S) / MM_PER_M,
        max_acceleration=sp.number("max_acceleration_mm_s2", **ACCELERATION_MM_S2) / MM_PER_M,
        max_jerk=sp.number("max_jerk_mm_s3", **JERK_MM_S3) / MM_PER_M,
    )
    sp.finish()
    return speeds


def _read_tolerances(tol: Table, approach_height_mm: float) -> Tolerances:
    """``[tolerances]`` in SI units; the surface clearance must lie below the approach height."""
    tolerances = Tolerances(
        lateral=tol.number("lateral_mm", **LATERAL_MM) / MM_PER_M,
        floor_margin=tol.number("floor_margin_mm", **FLOOR_MARGIN_MM) / MM_PER_M,
        orientation=math.radians(tol.number("orientation_deg", **ORIENTATION_DEG)),
        surface_clearance=tol.number(
            "surface_clearance_mm", DEFAULT_SURFACE_CLEARANCE_MM, **SURFACE_CLEARANCE_MM
        )
        / MM_PER_M,
        end_overrun=tol.number("end_overrun_mm", DEFAULT_END_OVERRUN_MM, **END_OVERRUN_MM)
        / MM_PER_M,
    )
    if not tolerances.surface_clearance < approach_height_mm / MM_PER_M:
        raise tol.error(
            "surface_clearance_mm",
            f"value {tolerances.surface_clearance * MM_PER_M:g} mm must be < "
            f"depth.approach_height_mm = {approach_height_mm:g} mm (the approach ends above "
            "the clearance)",
        )
    tol.finish()
    return tolerances


#: [mm] The scene's influence distance beyond an obstacle's margin, its damper's approach speed.
INFLUENCE_MM = {"gt": 0.0, "le": 500.0}
APPROACH_SPEED_MM_S = {"gt": 0.0, "le": 1000.0}
#: [mm] The handpiece's and the wrist's clearance above a straight cut's surface plane (0: none).
BONE_MARGIN_MM = {"ge": 0.0, "le": 50.0}
#: [mm] An obstacle's safety distance (every body keeps at least this far from it).
OBSTACLE_MARGIN_MM = {"gt": 0.0, "le": 500.0}
#: [mm] Box edges, capsule radii.
OBSTACLE_SIZE_MM = {"gt": 0.0, "le": 2 * 5000.0}
MAX_OBSTACLES = 32
OBSTACLE_NAME = re.compile(r"[A-Za-z0-9_-]{1,40}")
FRAMES = ("robot", "image")


def read_scene(
    root: Table, file: Path, bone_plane: tuple[np.ndarray, np.ndarray] | None = None
) -> Scene:
    """The ``[[obstacle]]`` tables and the ``[scene]`` table of a constraint set.

    ``[scene] bone_margin_mm`` (optional) adds the obstacle ``bone``: the half-space below the
    surface plane of a straight cut (``bone_plane``: the entry [m] and the outward normal; the
    surface of a ``[path]`` is not a plane: refused there), which the handpiece and the wrist
    keep this far above (the blade is the blade fixtures' concern).

    Each obstacle: ``name``, ``frame`` (``robot``: the base frame; ``image``: the image's LPS
    frame, mapped with ``[scene] registration``), ``margin_mm`` and exactly one shape: ``box =
    { center_mm, size_mm, rpy_deg }``, ``capsule = { a_mm, b_mm, radius_mm }``, ``halfspace =
    { point_mm, normal }`` (the solid opposite the normal: the table) or ``mesh = "file"`` (a
    closed STL, OBJ or PLY surface in mm, relative to the constraint set).

    Raises:
        ConfigError: naming the file, the key, the value and what is allowed.
    """
    sc = root.table("scene", required=False)
    influence = sc.number("influence_mm", DEFAULT_INFLUENCE * MM_PER_M, **INFLUENCE_MM)
    speed = sc.number(
        "approach_speed_mm_s", DEFAULT_APPROACH_SPEED * MM_PER_M, **APPROACH_SPEED_MM_S
    )
    registration = sc.string("registration") if sc.has("registration") else ""
    sc.allow("registration")
    bone_margin = sc.number("bone_margin_mm", 0.0, ge=0.0, le=BONE_MARGIN_MM["le"]) / MM_PER_M
    if bone_margin > 0.0 and bone_plane is None:
        raise sc.error(
            "bone_margin_mm",
            f"value {bone_margin * MM_PER_M:g} mm: allowed only with a straight [line] cut (the "
            "surface of a [path] is no plane); declare the bone as a mesh obstacle instead",
        )
    sc.finish()
    raw = root.data.get("obstacle", [])
    root.allow("obstacle")
    if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
        raise root.error("obstacle", f"expected [[obstacle]] tables, got {shown(raw)}")
    if len(raw) > MAX_OBSTACLES:
        raise root.error("obstacle", f"{len(raw)} obstacles; allowed: at most {MAX_OBSTACLES}")
    image_in_base = None
    tables = [Table(t, root.path, f"obstacle[{i}]") for i, t in enumerate(raw)]
    if any(t.data.get("frame") == "image" for t in tables):
        if not registration:
            raise sc.error(
                "registration",
                "missing: obstacles in frame 'image' need the image registration file "
                "(usoctl register-image) that maps them to the robot base",
            )
        reg_file = Path(registration)
        image_in_base = load_registration(
            reg_file if reg_file.is_absolute() else file.parent / reg_file
        ).image_in_base
    obstacles: list[Obstacle] = []
    if bone_margin > 0.0 and bone_plane is not None:
        entry, normal = bone_plane
        obstacles.append(
            Obstacle(
                "bone",
                "halfspace",
                bone_margin,
                normal=normal.copy(),
                offset=float(normal @ entry),
                bodies=WRIST_AND_TOOL,  # a local plane: not the shoulder's nor the base's
            )
        )
    for t in tables:
        obstacle = _read_obstacle(t, file, image_in_base)
        if any(o.name == obstacle.name for o in obstacles):
            raise t.error("name", f"value {obstacle.name!r}: two obstacles of that name")
        obstacles.append(obstacle)
    return Scene(tuple(obstacles), influence / MM_PER_M, speed / MM_PER_M, registration)


def _read_obstacle(t: Table, file: Path, image_in_base: np.ndarray | None) -> Obstacle:
    """One ``[[obstacle]]`` table, in the base frame [m] (``image_in_base`` [mm] maps an
    image-frame one)."""
    name = t.string("name")
    if not OBSTACLE_NAME.fullmatch(name):
        raise t.error(
            "name", f"value {shown(name)} not allowed; allowed: 1 to 40 letters, digits, _ or -"
        )
    frame = t.string("frame", choices=FRAMES)
    margin = t.number("margin_mm", **OBSTACLE_MARGIN_MM) / MM_PER_M
    given = [k for k in SHAPES if t.has(k)]
    t.allow(*SHAPES)
    if len(given) != 1:
        raise t.error(
            given[1] if len(given) > 1 else "box",
            f"give exactly one shape of {', '.join(SHAPES)}; got {given or 'none'}",
        )
    shape = given[0]
    T = image_in_base if frame == "image" else np.eye(4)
    T = T.copy() if T is not None else np.eye(4)
    T[:3, 3] /= MM_PER_M  # translations in [m]
    base = Obstacle(name, shape, margin, frame=frame)
    if shape == "mesh":
        vertices, faces = _read_obstacle_mesh(t, file)
        vertices = vertices @ T[:3, :3].T + T[:3, 3]
        _check_workspace(t, "mesh", vertices)
        t.finish()
        return dataclasses.replace(base, vertices=vertices, faces=faces, source=t.string("mesh"))
    s = t.table(shape)
    if shape == "halfspace":
        point = T[:3, :3] @ (s.vector("point_mm", 3) / MM_PER_M) + T[:3, 3]
        _check_workspace(s, "point_mm", point[None])
        n = s.vector("normal", 3)
        if not np.linalg.norm(n) > 0.0:
            raise s.error("normal", f"value {n.tolist()} is zero; allowed: any non-zero vector")
        n = T[:3, :3] @ (n / np.linalg.norm(n))
        s.finish()
        t.finish()
        return dataclasses.replace(base, normal=n, offset=float(n @ point))
    pose = np.eye(4)
    if shape == "box":
        size = s.vector("size_mm", 3)
        if not np.all((size > 0.0) & (size <= OBSTACLE_SIZE_MM["le"])):
            raise s.error(
                "size_mm",
                f"value {size.tolist()} mm not allowed; allowed: edges > 0 and <= "
                f"{OBSTACLE_SIZE_MM['le']:g} mm",
            )
        pose[:3, :3] = T[:3, :3] @ rot_rpy(np.deg2rad(s.vector("rpy_deg", 3, [0.0, 0.0, 0.0])))
        pose[:3, 3] = T[:3, :3] @ (s.vector("center_mm", 3) / MM_PER_M) + T[:3, 3]
        size_m = size / MM_PER_M
    else:  # capsule
        a = T[:3, :3] @ (s.vector("a_mm", 3) / MM_PER_M) + T[:3, 3]
        b = T[:3, :3] @ (s.vector("b_mm", 3) / MM_PER_M) + T[:3, 3]
        radius = s.number("radius_mm", **OBSTACLE_SIZE_MM) / MM_PER_M
        pose = _capsule_pose(a, b)
        size_m = np.array([radius, float(np.linalg.norm(b - a))])
    _check_workspace(s, "center_mm" if shape == "box" else "a_mm", pose[None, :3, 3])
    s.finish()
    t.finish()
    return dataclasses.replace(base, pose=pose, size=size_m)


def _capsule_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose of a capsule from ``a`` to ``b`` [m]: its centre, z along the segment."""
    pose = np.eye(4)
    pose[:3, 3] = 0.5 * (a + b)
    axis = b - a
    if np.linalg.norm(axis) > 0.0:
        z = axis / np.linalg.norm(axis)
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    return pose


def _check_workspace(t: Table, key: str, points_m: np.ndarray) -> None:
    if np.abs(points_m).max() * MM_PER_M > WORKSPACE_MM:
        raise t.error(
            key,
            f"lies beyond +-{WORKSPACE_MM:g} mm of the robot base (in the base frame); "
            "allowed: an obstacle in the cell, in mm (a mesh in mm, an image-frame one mapped "
            "by the registration)",
        )


def _mesh_beside(table: Table, base: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    """The table's ``mesh`` file (relative to the constraint set ``base``, or absolute) and
    its vertices [m] and faces; a file that cannot be read is refused naming the key."""
    name = table.string("mesh")
    file = (base.parent / name) if not Path(name).is_absolute() else Path(name)
    try:
        vertices, faces = read_mesh(file)
    except MeshFileError as e:
        raise table.error("mesh", str(e)) from e
    return file, vertices, faces


def _read_obstacle_mesh(t: Table, file: Path) -> tuple[np.ndarray, np.ndarray]:
    """The obstacle's ``mesh`` file [m]: a closed (watertight) triangle surface."""
    import trimesh

    mesh_file, vertices, faces = _mesh_beside(t, file)
    if not trimesh.Trimesh(vertices, faces, process=False).is_watertight:
        raise t.error(
            "mesh",
            f"{shown(str(mesh_file), 120)} is not a closed surface (not watertight: edges with "
            "other than two triangles); allowed: a closed triangle mesh, whose inside is "
            "defined (close the segmentation's model before exporting it)",
        )
    return vertices, faces


#: [mm] Largest height-map grid (cells per side) and spacing bounds.
HEIGHT_MAP_MAX_CELLS = 2000
GRID_SPACING_MM = {"ge": 0.05, "le": 50.0}
MAX_PATH_POINTS = 1000
SURFACES = ("plane", "height_map", "mesh")


def _min_radius_mm(path: SurfacePath) -> float | None:
    kg, _, _ = path.curvatures()
    worst = float(np.abs(kg).max())
    return round(1e3 / worst, 6) if worst > 1e-9 else None


def _read_height_map(table: Table, base: Path) -> HeightMapSurface:
    """The ``height_map`` file (CSV or NPY, heights [mm], row j at y0 + j dy) and its grid."""
    name = table.string("height_map")
    file = (base.parent / name) if not Path(name).is_absolute() else Path(name)
    try:
        if file.suffix.lower() == ".npy":
            heights = np.load(file, allow_pickle=False)
        elif file.suffix.lower() == ".csv":
            heights = np.loadtxt(file, delimiter=",", ndmin=2)
        else:
            raise table.error(
                "height_map", f"value {name!r}: allowed a .csv or .npy file of heights [mm]"
            )
    except OSError as e:
        raise table.error(
            "height_map", f"cannot read {shown(str(file), 120)}: {e.strerror or e}"
        ) from e
    except ValueError as e:
        raise table.error(
            "height_map", f"{shown(str(file), 120)} is no grid of numbers: {e}"
        ) from e
    heights = np.asarray(heights, dtype=float)
    if heights.ndim != 2 or min(heights.shape) < 4 or max(heights.shape) > HEIGHT_MAP_MAX_CELLS:
        raise table.error(
            "height_map",
            f"{shown(str(file), 120)} has shape {heights.shape}; allowed: a 2-D grid of 4 to "
            f"{HEIGHT_MAP_MAX_CELLS} rows and columns",
        )
    if not np.all(np.isfinite(heights)) or np.abs(heights).max() > WORKSPACE_MM:
        raise table.error(
            "height_map",
            f"{shown(str(file), 120)} has non-finite heights or heights beyond "
            f"+-{WORKSPACE_MM:g} mm",
        )
    origin = table.vector("grid_origin_mm", 2)
    spacing = table.vector("grid_spacing_mm", 2)
    for v, axis in zip(spacing, "xy", strict=True):
        if not GRID_SPACING_MM["ge"] <= v <= GRID_SPACING_MM["le"]:
            raise table.error(
                "grid_spacing_mm",
                f"{axis} spacing {v:g} mm not allowed; allowed: {GRID_SPACING_MM['ge']:g} to "
                f"{GRID_SPACING_MM['le']:g} mm",
            )
    x = (origin[0] + spacing[0] * np.arange(heights.shape[1])) / MM_PER_M
    y = (origin[1] + spacing[1] * np.arange(heights.shape[0])) / MM_PER_M
    return HeightMapSurface(x, y, heights / MM_PER_M)


def _read_mesh(table: Table, base: Path, points_mm: np.ndarray) -> MeshSurface:
    """The ``mesh`` file (STL, OBJ or PLY, base frame [mm]) as a height-field surface; refused
    when none of the path's points (P, 3) [mm] lies over it (a mesh in m, or in a CT frame)."""
    file, vertices, faces = _mesh_beside(table, base)
    if np.abs(vertices).max() * MM_PER_M > WORKSPACE_MM:
        raise table.error(
            "mesh",
            f"{shown(str(file), 120)} has vertices beyond +-{WORKSPACE_MM:g} mm of the robot base; "
            "allowed: a mesh in the base frame in mm (not m, not a CT frame)",
        )
    lo, hi = vertices.min(axis=0) * MM_PER_M, vertices.max(axis=0) * MM_PER_M
    over = np.all((points_mm[:, :2] >= lo[:2]) & (points_mm[:, :2] <= hi[:2]), axis=1)
    if not over.any():
        span = ", ".join(f"{a} {lo[i]:.4g} to {hi[i]:.4g}" for i, a in enumerate("xyz"))
        raise table.error(
            "mesh",
            f"{shown(str(file), 120)} spans {span} mm, under none of the path's points; "
            "allowed: a mesh in mm in the robot base frame under the path (not in m, not in a "
            "CT frame)",
        )
    try:
        return MeshSurface(vertices, faces)
    except MeshFileError as e:
        raise table.error("mesh", f"{shown(str(file), 120)}: {e}") from e


def _finite_triple(point: Any) -> bool:
    """Whether ``point`` is a list of three finite numbers (no bool; an int beyond a float's
    range is not finite)."""
    if not isinstance(point, list) or len(point) != 3:
        return False
    for v in point:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False
        try:
            if not math.isfinite(float(v)):
                return False
        except OverflowError:
            return False
    return True


def _read_path(table: Table, file: Path) -> tuple[np.ndarray, Surface, str]:
    """Points [m], surface and interpolation of the ``[path]`` table (not yet checked)."""
    raw = table.value("points_mm")
    if not isinstance(raw, list) or not 2 <= len(raw) <= MAX_PATH_POINTS:
        raise table.error(
            "points_mm",
            f"expected a list of 2 to {MAX_PATH_POINTS} points [x, y, z] in mm, got "
            f"{type(raw).__name__} of length {len(raw) if isinstance(raw, list) else '-'}",
        )
    rows = []
    for i, point in enumerate(raw):
        if not _finite_triple(point):
            raise table.error(
                "points_mm",
                f"point {i}: expected a list of 3 finite numbers [x, y, z] in mm, got "
                f"{shown(point)}",
            )
        rows.append([float(v) for v in point])
    points = np.array(rows)
    for i, point in enumerate(points):
        j = int(np.argmax(np.abs(point)))
        if abs(point[j]) > WORKSPACE_MM:
            raise table.error(
                "points_mm",
                f"point {i} has {'xyz'[j]} = {point[j]:g} mm, outside the workspace; allowed: "
                f"every coordinate within +-{WORKSPACE_MM:g} mm of the robot base",
            )
    if polyline_length(points) > 2 * LENGTH_MM["le"]:
        raise table.error(
            "points_mm",
            f"the points span {polyline_length(points):g} mm; allowed: a path of at most "
            f"{LENGTH_MM['le']:g} mm",
        )
    interpolation = table.string("interpolation", "spline", choices=("spline", "polyline"))
    kind = table.string("surface", choices=SURFACES)
    surface: Surface
    if kind == "plane":
        normal = _unit(table.vector("normal", 3))
        if normal is None:
            raise table.error("normal", f"value {table.data['normal']!r} must not be zero")
        surface = PlaneSurface(points[0] / MM_PER_M, normal)
    elif kind == "mesh":
        surface = _read_mesh(table, file, points)
    else:
        surface = _read_height_map(table, file)
    table.finish()
    return points / MM_PER_M, surface, interpolation


def _build_checked_path(
    table: Table,
    points: np.ndarray,
    surface: Surface,
    interpolation: str,
    tolerances: Tolerances,
    tool: ToolSpec,
) -> SurfacePath:
    """The path of a ``[path]`` table, refused (with where along it) when the blade cannot
    follow it (:func:`usoctl.geometry.path.check_followable`)."""
    try:
        cut_path = build_path(points, surface, interpolation)
        check_followable(
            cut_path,
            surface,
            lateral=tolerances.lateral,
            orientation=tolerances.orientation,
            blade_width=tool.blade_width,
            blade_thickness=tool.blade_thickness,
        )
    except PathGeometryError as e:
        where = f" (at s = {e.arc_length * MM_PER_M:.2f} mm)" if e.arc_length is not None else ""
        key = "mesh" if isinstance(e, MeshGeometryError) else "points_mm"
        raise table.error(key, f"path refused{where}: {e.args[0]}") from e
    if not cut_path.length > tool.blade_width:
        raise table.error(
            "points_mm",
            f"the path is {cut_path.length * MM_PER_M:g} mm long; it must be longer than the "
            f"blade's edge, {tool.blade_width * MM_PER_M:g} mm (tool {tool.name!r})",
        )
    if cut_path.length > LENGTH_MM["le"] / MM_PER_M:
        raise table.error(
            "points_mm",
            f"the path is {cut_path.length * MM_PER_M:g} mm long; allowed: at most "
            f"{LENGTH_MM['le']:g} mm",
        )
    return cut_path
