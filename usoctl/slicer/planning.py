r"""A cut planned in 3D Slicer -> a constraint set in the robot base frame.

The planned line is the one ``Line`` markup among the markups given (its first control point
is the entry, its second the end), on the image (LPS [mm]). The outward surface normal comes,
in this order of precedence, from

1. ``normal_base``: a direction given in the robot base frame (``--normal``), or
2. a ``Plane`` markup: its ``normal`` (as Slicer shows it: point it out of the bone), or, for a
   plane file without one, :math:`(p_1 - p_0) \times (p_2 - p_0)` of its first three points;
3. a third control point: a ``Fiducial`` markup with exactly one point, placed outside the
   bone on the side the blade comes from; the normal is its offset from the entry, less its
   component along the line.

Line and normal are mapped to the base, :math:`p_{base} = R\,p_{LPS} + t`,
:math:`n_{base} = R\,n_{LPS}`. The line runs in the surface: a normal that is not
perpendicular to the line is made so (its component along the line removed), if it was at most
:data:`MAX_NORMAL_TILT_DEG` off; the tilt is reported. A larger tilt means that the line and
the surface do not belong together and is refused.

A curved cut is one ``Curve`` markup instead (:func:`curve_from_markups`; a ``ClosedCurve`` is
refused: a kerf has two ends): its control points in order, the first the entry. A markups file
does not store how Slicer interpolated the curve (cardinal spline by default; linear,
Kochanek and polynomial exist), so the type is chosen here (``--curve``: ``cardinal``, the
default, or ``linear``); the path passes through every control point and is written resampled
(``--curve-spacing``, 1 mm by default) as a ``[path]`` table on the plane surface of the
normal (:func:`resample_curve`), or, with a surface model exported from Slicer
(``--surface-model``), as its control points on that model, written beside the set in the
robot base (:func:`read_surface_model`, :func:`write_surface_model`). The written path is
what is cut: review it against the curve Slicer draws with ``usoctl export`` of the set.

The depth, passes and speeds come from the command line and a template constraint set (the
shipped default unless given); the result is a commented constraint set that
:func:`usoctl.plan.load_plan` accepts (checked before it is kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from ..config import shown
from ..errors import DataError, UsoctlError
from ..model.tool import ToolSpec
from ..plan import MAX_PATH_POINTS, MAX_PLANE_OFFSET_MM, MM_PER_M, Plan, load_plan
from .markups import Markup, angle_deg
from .registration import ImageRegistration

MAX_NORMAL_TILT_DEG = 15.0
"""[deg] Largest angle between the given normal and the plane perpendicular to the line (of a
curve: between the given normal and the normal of its control points' plane)."""
SUPPORTED = ("Line", "Curve", "Plane", "Fiducial")
#: How the path runs between a Curve's control points (``--curve``): Slicer's default curve
#: type is a cardinal spline; ``linear`` is straight segments.
CURVES = ("cardinal", "linear")
DEFAULT_CURVE = "cardinal"
DEFAULT_CURVE_SPACING_MM = 1.0
"""[mm] Default arc length between two written path points (``--curve-spacing``)."""
CURVE_SPACING_MM = (0.1, 10.0)
"""[mm] Allowed ``--curve-spacing``."""
COLLINEAR_SPREAD_MM = 0.5
"""[mm] Control points within this RMS of a straight line span no plane of their own."""


@dataclass(frozen=True)
class SlicerCut:
    """A planned cut read from markups, in the robot base frame.

    Attributes:
        entry_mm, end_mm: (3,) ends of the line in the base [mm].
        normal: (3,) unit outward normal in the base, perpendicular to the line.
        normal_source: Where the normal came from (for the file's comments).
        tilt_deg: Angle the given normal was turned to be perpendicular to the line [deg].
        line_source: The Line markup (``"<file>: markups[i]"``).
        entry_lps, end_lps: (3,) the line on the image, LPS [mm].
    """

    entry_mm: np.ndarray
    end_mm: np.ndarray
    normal: np.ndarray
    normal_source: str
    tilt_deg: float
    line_source: str
    entry_lps: np.ndarray
    end_lps: np.ndarray


@dataclass(frozen=True)
class SlicerCurve:
    """A curved cut read from a Curve markup, in the robot base frame, on a plane surface.

    Attributes:
        control_mm: (P, 3) the Curve's control points in the base [mm], in order.
        points_mm: (M, 3) the path resampled (:func:`resample_curve`), every control point
            among them [mm].
        normal: (3,) unit outward normal of the surface plane in the base.
        normal_source: Where the normal came from (for the file's comments).
        tilt_deg: Angle the given normal was turned to the control points' plane [deg].
        curve_source: The Curve markup (``"<file>: markups[i]"``).
        curve: ``"cardinal"`` or ``"linear"``.
        spacing_mm: Largest arc length between two resampled points [mm].
        control_lps: (P, 3) the control points on the image, LPS [mm].
        labels: (P,) the control points' labels.
        model: The surface model in the base frame, ``(vertices (V, 3) [mm], faces (F, 3))``,
            or ``None`` (the plane of :attr:`normal`).
        model_source: The model file (``""`` without one).
    """

    control_mm: np.ndarray
    points_mm: np.ndarray
    normal: np.ndarray
    normal_source: str
    tilt_deg: float
    curve_source: str
    curve: str
    spacing_mm: float
    control_lps: np.ndarray
    labels: tuple[str, ...]
    model: tuple[np.ndarray, np.ndarray] | None = None
    model_source: str = ""


def read_surface_model(path: str | Path, registration: ImageRegistration):
    """A surface model exported from Slicer (STL, OBJ or PLY, mm) in the robot base frame.

    Its coordinate system is read from the file's header as Slicer writes it (``SPACE=RAS`` or
    ``SPACE=LPS``; LPS, Slicer's default since 4.11, when it says neither).

    Returns:
        ``(vertices (V, 3) [mm], faces (F, 3))`` in the base.

    Raises:
        DataError: not readable, no triangle mesh, or non-finite (naming the file).
    """
    import trimesh  # only a surface model needs it (about 0.3 s to import)

    path = Path(path)
    try:
        head = path.read_bytes()[:1024]
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises what its readers raise
        reason = getattr(e, "strerror", None) or f"{type(e).__name__}: {e}"
        raise DataError(
            f"{path}: cannot read the surface model: {shown(str(reason), 120)}; allowed: an "
            "STL, OBJ or PLY model in mm, as Slicer exports it"
        ) from e
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=float)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=int)
    if not len(faces) or not np.all(np.isfinite(vertices)):
        raise DataError(
            f"{path}: the surface model has no triangles or non-finite vertices; allowed: a "
            "triangle mesh in mm"
        )
    if b"SPACE=RAS" in head:
        vertices = vertices * [-1.0, -1.0, 1.0]
    return registration.to_base(vertices), faces


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not n > 0.0 or not math.isfinite(n):
        raise DataError(f"{what}: the normal is zero or not finite ({v.tolist()})")
    return v / n


def _by_type(markups: list[Markup]) -> tuple[dict[str, list[Markup]], str]:
    """The markups by type, refusing a ClosedCurve and unknown types; and the files' names."""
    by_type: dict[str, list[Markup]] = {}
    for m in markups:
        by_type.setdefault(m.type, []).append(m)
    sources = ", ".join(sorted({m.source.split(": markups")[0] for m in markups}))
    if "ClosedCurve" in by_type:
        closed = by_type["ClosedCurve"][0]
        raise DataError(
            f"{closed.source}: a ClosedCurve markup: a kerf is open, it has two ends; allowed: "
            "a Curve (open) or a Line markup"
        )
    unknown = sorted(set(by_type) - set(SUPPORTED))
    if unknown:
        m = by_type[unknown[0]][0]
        raise DataError(
            f"{m.source}: markup type {shown(m.type)} not allowed; allowed: {list(SUPPORTED)} "
            "(a Line or a Curve for the cut, a Plane or a one-point Fiducial for the normal)"
        )
    return by_type, sources


def _given_normal(
    by_type: dict[str, list[Markup]],
    registration: ImageRegistration,
    normal_base: np.ndarray | None,
    entry: np.ndarray,
    along: np.ndarray,
    sources: str,
) -> tuple[np.ndarray, str]:
    """The outward normal in the base as given (module docstring: --normal, a Plane or a third
    point; a third point's offset from ``entry`` less its component along ``along``) and where
    it came from."""
    planes, fiducials = by_type.get("Plane", []), by_type.get("Fiducial", [])
    if normal_base is not None:
        unit = _unit(np.asarray(normal_base, dtype=float), "the given normal")
        return unit, "the given normal (base frame)"
    if len(planes) + len(fiducials) != 1:
        given = ", ".join(m.source for m in planes + fiducials) or "none"
        raise DataError(
            f"{sources}: the surface normal needs exactly one source: a Plane markup, a "
            f"Fiducial markup with one point (outside the bone), or a given normal; found: {given}"
        )
    if planes:
        plane = planes[0]
        if plane.normal is not None:
            n_lps = plane.normal
        elif len(plane.points) >= 3:
            p = plane.points
            n_lps = np.cross(p[1] - p[0], p[2] - p[0])
        else:
            raise DataError(
                f"{plane.source}: the Plane has no normal and {len(plane.points)} points; "
                "allowed: a normal, or 3 points"
            )
        R = registration.image_in_base[:3, :3]
        return _unit(R @ n_lps, plane.source), f"plane {plane.source}"
    fid = fiducials[0]
    if len(fid.points) != 1:
        raise DataError(
            f"{fid.source}: the Fiducial markup has {len(fid.points)} points; allowed: "
            "exactly one (a point outside the bone, on the blade's side)"
        )
    off = registration.to_base(fid.points)[0] - entry
    off = off - float(off @ along) * along
    if float(np.linalg.norm(off)) < 1.0:
        raise DataError(
            f"{fid.source}: the point is {np.linalg.norm(off):.3g} mm from the cut; "
            "allowed: at least 1 mm (it gives the normal's direction)"
        )
    return _unit(off, fid.source), f"third point {fid.source}"


def _perpendicular(n: np.ndarray, d: np.ndarray, source: str, cut_source: str) -> tuple:
    """``n`` made perpendicular to the direction ``d`` (unit) and the angle it turned [deg];
    refused when parallel or more than :data:`MAX_NORMAL_TILT_DEG` off."""
    perpendicular = n - float(n @ d) * d
    if float(np.linalg.norm(perpendicular)) < 1e-9:
        raise DataError(f"{source}: the normal is parallel to the line ({cut_source})")
    n_perp = perpendicular / float(np.linalg.norm(perpendicular))
    tilt = angle_deg(n, n_perp)
    if tilt > MAX_NORMAL_TILT_DEG:
        raise DataError(
            f"{source}: the normal is {tilt:.1f} deg off perpendicular to the line "
            f"({cut_source}); allowed: at most {MAX_NORMAL_TILT_DEG:g} deg (the line must run "
            "along the surface)"
        )
    return n_perp, tilt


def planned_cut(
    markups: list[Markup],
    registration: ImageRegistration,
    normal_base: np.ndarray | None = None,
    curve: str = DEFAULT_CURVE,
    spacing_mm: float = DEFAULT_CURVE_SPACING_MM,
    surface_model: str | Path | None = None,
) -> SlicerCut | SlicerCurve:
    """The planned cut of the markups: a :class:`SlicerCurve` when they hold a Curve, else the
    Line's :class:`SlicerCut` (:func:`curve_from_markups`, :func:`cut_from_markups`).

    Raises:
        DataError: a surface model for a Line (a straight cut lies on a plane), or the
            refusals of those two.
    """
    if any(m.type == "Curve" for m in markups):
        return curve_from_markups(
            markups, registration, normal_base, curve, spacing_mm, surface_model
        )
    if surface_model is not None:
        raise DataError(
            f"surface model {surface_model}: for a Curve markup; a Line's surface is the plane "
            "of its normal"
        )
    return cut_from_markups(markups, registration, normal_base)


def cut_from_markups(
    markups: list[Markup], registration: ImageRegistration, normal_base: np.ndarray | None = None
) -> SlicerCut:
    """The planned line and normal in the base frame (module docstring).

    Raises:
        DataError: no Line or more than one, a Line without exactly 2 points, a Curve (see
            :func:`curve_from_markups`), a ClosedCurve, no normal or two different sources, a
            degenerate or too tilted normal (naming the file and the markup).
    """
    by_type, sources = _by_type(markups)
    if "Curve" in by_type:
        raise DataError(
            f"{by_type['Curve'][0].source}: a Curve markup: a curved cut "
            "(planned_cut, curve_from_markups); allowed here: one Line markup"
        )
    lines = by_type.get("Line", [])
    if len(lines) != 1:
        found = ", ".join(f"{m.source} ({shown(m.type, 40)})" for m in markups[:5])
        if len(markups) > 5:
            found += f", ... ({len(markups)} markups)"
        raise DataError(
            f"{sources}: {len(lines)} Line markups; allowed: exactly one Line or one Curve "
            f"(the planned cut); found: {found}"
        )
    line = lines[0]
    if len(line.points) != 2:
        raise DataError(
            f"{line.source}: the Line has {len(line.points)} defined control points; allowed: "
            "exactly 2 (entry, end)"
        )
    entry_lps, end_lps = line.points[0], line.points[1]
    if float(np.linalg.norm(end_lps - entry_lps)) == 0.0:
        raise DataError(f"{line.source}: the Line's two points coincide: it has no length")
    entry, end = registration.to_base(np.vstack([entry_lps, end_lps]))
    d = (end - entry) / float(np.linalg.norm(end - entry))
    n, source = _given_normal(by_type, registration, normal_base, entry, d, sources)
    n_perp, tilt = _perpendicular(n, d, source, line.source)
    return SlicerCut(entry, end, n_perp, source, tilt, line.source, entry_lps, end_lps)


def resample_curve(control: np.ndarray, curve: str, spacing_mm: float) -> np.ndarray:
    r"""Points along the curve through ``control`` (P, 3), at most ``spacing_mm`` of chord
    apart, every control point among them (the path passes through each).

    ``cardinal``: a cubic spline through the control points parametrised by chord length,
    :math:`u_i = \sum_{j<i} \|p_{j+1} - p_j\|`, with not-a-knot ends (scipy's
    ``CubicSpline``; a straight line through two points, a parabola through three), the
    constraint set's ``"spline"``. ``linear``: straight segments between them.
    """
    P = np.asarray(control, dtype=float)
    steps = np.linalg.norm(np.diff(P, axis=0), axis=1)
    u = np.concatenate([[0.0], np.cumsum(steps)])
    params = [u[0:1]]
    for i in range(len(steps)):
        pieces = max(1, math.ceil(steps[i] / spacing_mm - 1e-9))
        params.append(np.linspace(u[i], u[i + 1], pieces + 1)[1:])
    t = np.concatenate(params)
    if curve == "cardinal" and len(P) >= 3:
        out = CubicSpline(u, P, bc_type="not-a-knot")(t)
    else:
        out = np.column_stack([np.interp(t, u, P[:, a]) for a in range(3)])
    at_control = np.searchsorted(t, u)
    out[at_control] = P  # exactly through every control point
    return out


def _plane_normal(points: np.ndarray) -> np.ndarray | None:
    """Unit normal of the best-fit plane of points (N, 3), ``None`` when they (nearly) lie on
    a straight line (:data:`COLLINEAR_SPREAD_MM`)."""
    C = points - points.mean(axis=0)
    _, s, Vt = np.linalg.svd(C, full_matrices=False)
    if len(points) < 3 or float(s[1]) / math.sqrt(len(points)) < COLLINEAR_SPREAD_MM:
        return None
    return Vt[2] / float(np.linalg.norm(Vt[2]))


def curve_from_markups(
    markups: list[Markup],
    registration: ImageRegistration,
    normal_base: np.ndarray | None = None,
    curve: str = DEFAULT_CURVE,
    spacing_mm: float = DEFAULT_CURVE_SPACING_MM,
    surface_model: str | Path | None = None,
) -> SlicerCurve:
    """The curved cut of the one Curve markup among ``markups`` on a plane surface, or on a
    surface model.

    The control points are mapped to the base in order. The surface is the plane through
    the first one whose normal is the given one (:func:`_given_normal`: ``--normal``, a
    Plane, or a third point) turned onto the normal of the control points' best-fit plane
    (at most :data:`MAX_NORMAL_TILT_DEG`; control points on a straight line: the given normal
    made perpendicular to it). Every control point must lie within
    :data:`usoctl.plan.MAX_PLANE_OFFSET_MM` of that plane: a point off it is refused, never
    projected. The path is :func:`resample_curve` of the control points.

    With ``surface_model`` (:func:`read_surface_model`) the surface is that model instead (no
    normal source may be given): the path is the control points themselves, each within
    0.1 mm of the model, and the constraint set samples the curve between them and places it
    on the model (its ``mesh`` surface: a height field, the robot above, the bone below).

    Raises:
        DataError: a Line besides the Curve, more than one Curve, fewer than 2 control points,
            two equal consecutive ones, a point off the plane, an unknown ``curve`` or a
            spacing outside :data:`CURVE_SPACING_MM`, more path points than a constraint set
            holds, or the normal's refusals of :func:`cut_from_markups`.
    """
    by_type, sources = _by_type(markups)
    c = _the_curve(by_type, sources, curve, spacing_mm)
    name = f"{c.source} ({shown(c.name)})"
    control = registration.to_base(c.points)
    chord = control[-1] - control[0]
    if float(np.linalg.norm(chord)) < 1.0:
        raise DataError(
            f"{name}: the Curve ends {np.linalg.norm(chord):.3g} mm from where it starts; "
            "allowed: at least 1 mm (a kerf is open, it has two ends)"
        )
    along = chord / float(np.linalg.norm(chord))
    if surface_model is not None:
        given = [m.source for m in by_type.get("Plane", []) + by_type.get("Fiducial", [])]
        if normal_base is not None or given:
            raise DataError(
                f"{sources}: a surface model ({surface_model}) and a normal "
                f"({', '.join(given) or 'the given normal'}); allowed: one of them (the model's "
                "normals are the surface's)"
            )
        model = read_surface_model(surface_model, registration)
        return SlicerCurve(
            control, control.copy(), np.zeros(3), f"the model {surface_model}", 0.0,
            c.source, curve, spacing_mm, c.points, c.labels, model, str(surface_model),
        )  # fmt: skip
    n, source = _given_normal(by_type, registration, normal_base, control[0], along, sources)
    n_surface, tilt = _curve_plane_normal(control, n, along, source, c)
    off = (control - control[0]) @ n_surface
    worst = int(np.argmax(np.abs(off)))
    if abs(off[worst]) > MAX_PLANE_OFFSET_MM:
        raise DataError(
            f"{name}: control point {worst} ({shown(c.labels[worst])}) is "
            f"{abs(off[worst]):.3g} mm off the surface plane (through the first point, normal "
            f"of the control points' plane); allowed: at most {MAX_PLANE_OFFSET_MM:g} mm (a "
            "curve on a plane surface: place the points on one plane; points are not projected)"
        )
    points = resample_curve(control, curve, spacing_mm)
    if len(points) > MAX_PATH_POINTS:
        raise DataError(
            f"{name}: {len(points)} path points at a curve spacing of {spacing_mm:g} mm; allowed: "
            f"at most {MAX_PATH_POINTS} (a larger spacing)"
        )
    return SlicerCurve(
        control, points, n_surface, source, tilt, c.source, curve, spacing_mm, c.points, c.labels
    )


def _the_curve(
    by_type: dict[str, list[Markup]], sources: str, curve: str, spacing_mm: float
) -> Markup:
    """The one Curve markup (no Line beside it), its points usable; the curve options."""
    curves, lines = by_type.get("Curve", []), by_type.get("Line", [])
    if len(curves) != 1 or lines:
        found = ", ".join(m.source for m in curves + lines)
        raise DataError(
            f"{sources}: {len(curves)} Curve and {len(lines)} Line markups; allowed: exactly "
            f"one Curve or one Line (the planned cut); found: {found}"
        )
    if curve not in CURVES:
        raise DataError(f"curve type {shown(curve)} not allowed; allowed: {list(CURVES)}")
    low, high = CURVE_SPACING_MM
    if not low <= spacing_mm <= high:
        raise DataError(
            f"curve spacing {spacing_mm:g} mm not allowed; allowed: {low:g} to {high:g} mm"
        )
    c = curves[0]
    name = f"{c.source} ({shown(c.name)})"
    if len(c.points) < 2:
        raise DataError(
            f"{name}: the Curve has {len(c.points)} defined control points; allowed: at least 2, "
            "in the order of the cut (entry first)"
        )
    steps = np.linalg.norm(np.diff(c.points, axis=0), axis=1)
    if not np.all(steps > 0.0):
        j = int(np.argmin(steps))
        raise DataError(
            f"{name}: control points {j} ({shown(c.labels[j])}) and {j + 1} "
            f"({shown(c.labels[j + 1])}) coincide; allowed: distinct consecutive points"
        )
    return c


def _curve_plane_normal(
    control: np.ndarray, n: np.ndarray, along: np.ndarray, source: str, c: Markup
) -> tuple[np.ndarray, float]:
    """The given normal ``n`` turned onto the normal of the control points' plane (or made
    perpendicular to the chord ``along`` for points on a straight line) and the angle [deg]."""
    fit = _plane_normal(control)
    if fit is None:
        return _perpendicular(n, along, source, c.source)
    n_surface = fit if float(fit @ n) >= 0.0 else -fit
    tilt = angle_deg(n, n_surface)
    if tilt > MAX_NORMAL_TILT_DEG:
        raise DataError(
            f"{source}: the normal is {tilt:.1f} deg off the normal of the plane of the "
            f"Curve's control points ({c.source}); allowed: at most "
            f"{MAX_NORMAL_TILT_DEG:g} deg (the curve must run along the surface)"
        )
    return n_surface, tilt


def _vec(v: np.ndarray, digits: int = 6) -> str:
    return "[" + ", ".join(f"{float(x):.{digits}f}" for x in v) + "]"


def _path_table_text(
    cut: SlicerCurve, name: str, registration_source: str, source: str, model_file: str
) -> str:
    """The comments, ``[procedure]`` and ``[path]`` tables of a curved cut's set."""
    tilt = f"; turned {cut.tilt_deg:.2f} deg onto the control points' plane" * (cut.tilt_deg > 0)
    rows = ",\n".join(f"    {_vec(p)}" for p in cut.points_mm)
    interpolation = "spline" if cut.curve == "cardinal" else "polyline"
    if cut.model is not None:
        sampled = (
            "the control points, sampled by the constraint set\n# (0.25 mm stations) and "
            "placed on the model"
        )
        surface = f'surface = "mesh"\nmesh = "{model_file}"  # the surface model, base [mm]'
        surface_comment = f"the model {cut.model_source}, in the base: {model_file}"
    else:
        sampled = f"resampled at most {cut.spacing_mm:g} mm apart\n# (--curve-spacing)"
        surface = (
            f'surface = "plane"\nnormal = {_vec(cut.normal, 9)}  # outward unit surface normal'
        )
        surface_comment = f"the plane through the first point; normal: {cut.normal_source}{tilt}"
    return f"""# Curve: {cut.curve_source},
# mapped to the robot base with {registration_source}.
# On the image (LPS [mm]), its {len(cut.control_lps)} control points: first
# {_vec(cut.control_lps[0], 3)}, last {_vec(cut.control_lps[-1], 3)}.
# Between them: {cut.curve} (--curve; Slicer's own default curve is a cardinal spline, and the
# markups file does not say which type it drew), {sampled}, every control point on the path.
# Surface: {surface_comment}.
# Speeds and tolerances: {source}.
# Every key's meaning and allowed range: see the shipped constraints/sacral_s_curve.toml.
# Positions and the normal are in the ROBOT BASE frame [mm].

[procedure]
name = "{name.replace('"', "'")}"

[path]
points_mm = [
{rows},
]
interpolation = "{interpolation}"
{surface}
"""


def _line_table_text(cut: SlicerCut, name: str, registration_source: str, source: str) -> str:
    """The comments, ``[procedure]`` and ``[line]`` tables of a straight cut's set."""
    tilt = f"; turned {cut.tilt_deg:.2f} deg to be perpendicular to the line" * (cut.tilt_deg > 0)
    mapped = f"mapped to the robot base with {registration_source}"
    return f"""# Line: {cut.line_source}, {mapped}.
# On the image (LPS [mm]): entry {_vec(cut.entry_lps, 3)}, end {_vec(cut.end_lps, 3)}.
# Normal: {cut.normal_source}{tilt}.
# Speeds and tolerances: {source}.
# Every key's meaning and allowed range: see the shipped constraints/sacral_transverse.toml.
# Positions and the normal are in the ROBOT BASE frame [mm].

[procedure]
name = "{name.replace('"', "'")}"

[line]
entry_mm = {_vec(cut.entry_mm)}  # start of the line on the bone surface [mm]
end_mm = {_vec(cut.end_mm)}  # its end [mm]
normal = {_vec(cut.normal, 9)}  # outward unit surface normal
"""


def constraint_set_text(
    cut: SlicerCut | SlicerCurve,
    template: Plan,
    depth_mm: float,
    pass_depth_mm: float | None,
    speed_mm_s: float | None,
    name: str,
    registration_source: str,
    model_file: str = "",
) -> str:
    """The commented TOML of the constraint set (values not given come from ``template``): a
    ``[line]`` table for a :class:`SlicerCut`, a ``[path]`` table for a :class:`SlicerCurve`
    (on the surface model ``model_file`` next to the set when the curve has one,
    :func:`write_surface_model`)."""
    s, t = template.summary_dict()["speeds"], template.summary_dict()["tolerances"]
    per_pass = pass_depth_mm if pass_depth_mm is not None else template.pass_depth * MM_PER_M
    cutting = speed_mm_s if speed_mm_s is not None else s["cutting_mm_s"]
    source = template.source or "built in"
    if isinstance(cut, SlicerCurve):
        geometry = _path_table_text(cut, name, registration_source, source, model_file)
    else:
        geometry = _line_table_text(cut, name, registration_source, source)
    return f"""# usoctl constraint set written by `usoctl plan` from a 3D Slicer plan.
#
{geometry}
[depth]
target_mm = {depth_mm!r}  # final depth below the surface [mm]
per_pass_mm = {float(per_pass)!r}  # depth added per pass [mm]
approach_height_mm = {template.approach_height * MM_PER_M!r}  # insertion starts here [mm]

[speeds]
approach_mm_s = {s["approach_mm_s"]!r}
insertion_mm_s = {s["insertion_mm_s"]!r}
cutting_mm_s = {float(cutting)!r}  # feed along the cut [mm/s]
retraction_mm_s = {s["retraction_mm_s"]!r}
max_acceleration_mm_s2 = {s["max_acceleration_mm_s2"]!r}
max_jerk_mm_s3 = {s["max_jerk_mm_s3"]!r}

[tolerances]
lateral_mm = {t["lateral_mm"]!r}  # corridor half-width around the cut surface [mm]
floor_margin_mm = {t["floor_margin_mm"]!r}  # floor below the target depth [mm]
orientation_deg = {t["orientation_deg"]!r}  # max blade tilt from the cut surface [deg]
surface_clearance_mm = {t["surface_clearance_mm"]!r}
end_overrun_mm = {t["end_overrun_mm"]!r}
"""


def write_surface_model(vertices_mm: np.ndarray, faces: np.ndarray, out: str | Path) -> Path:
    """Write a surface model (base frame [mm]) as a binary STL for a constraint set's ``mesh``.

    Raises:
        DataError: ``out`` cannot be written (naming it).
    """
    import trimesh  # only a surface model needs it

    out = Path(out)
    mesh = trimesh.Trimesh(vertices_mm, faces, process=False)
    try:
        mesh.export(out, file_type="stl")
    except OSError as e:
        raise DataError(
            f"{out}: cannot write the surface model: {e.strerror or type(e).__name__}"
        ) from e
    return out


def write_constraint_set(text: str, out: str | Path, tool: ToolSpec | None = None) -> Plan:
    """Write ``text`` to ``out`` and load it back; a file that does not load is removed.

    Raises:
        DataError: ``out`` cannot be written (naming it), or the written set is not a valid
            plan (the reason of :func:`load_plan`).
    """
    out = Path(out)
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as e:
        raise DataError(
            f"{out}: cannot write the constraint set: {e.strerror or type(e).__name__}; allowed: "
            "a file in a folder you may write to"
        ) from e
    try:
        return load_plan(out, tool=tool)
    except UsoctlError as e:
        out.unlink(missing_ok=True)
        raise DataError(f"the planned cut is not a valid constraint set: {e}") from e
