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

The depth, passes and speeds come from the command line and a template constraint set (the
shipped default unless given); the result is a commented constraint set that
:func:`usoctl.plan.load_plan` accepts (checked before it is kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import shown
from ..errors import DataError, UsoctlError
from ..model.tool import ToolSpec
from ..plan import MM_PER_M, Plan, load_plan
from .markups import Markup, angle_deg
from .registration import ImageRegistration

MAX_NORMAL_TILT_DEG = 15.0
"""[deg] Largest angle between the given normal and the plane perpendicular to the line."""
SUPPORTED = ("Line", "Plane", "Fiducial")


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


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not n > 0.0 or not math.isfinite(n):
        raise DataError(f"{what}: the normal is zero or not finite ({v.tolist()})")
    return v / n


def cut_from_markups(
    markups: list[Markup], registration: ImageRegistration, normal_base: np.ndarray | None = None
) -> SlicerCut:
    """The planned line and normal in the base frame (module docstring).

    Raises:
        DataError: no Line or more than one, a Line without exactly 2 points, a Curve (not
            supported yet), no normal or two different sources, a degenerate or too tilted
            normal (naming the file and the markup).
    """
    by_type: dict[str, list[Markup]] = {}
    for m in markups:
        by_type.setdefault(m.type, []).append(m)
    sources = ", ".join(sorted({m.source.split(": markups")[0] for m in markups}))
    if "Curve" in by_type or "ClosedCurve" in by_type:
        curve = (by_type.get("Curve") or by_type["ClosedCurve"])[0]
        raise DataError(
            f"{curve.source}: a Curve markup: curved cuts are not supported yet; allowed: one "
            "Line markup (a straight cut)"
        )
    unknown = sorted(set(by_type) - set(SUPPORTED))
    if unknown:
        m = by_type[unknown[0]][0]
        raise DataError(
            f"{m.source}: markup type {shown(m.type)} not allowed; allowed: {list(SUPPORTED)} "
            "(a Line for the cut, a Plane or a one-point Fiducial for the normal)"
        )
    lines = by_type.get("Line", [])
    if len(lines) != 1:
        found = ", ".join(f"{m.source} ({shown(m.type, 40)})" for m in markups[:5])
        if len(markups) > 5:
            found += f", ... ({len(markups)} markups)"
        raise DataError(
            f"{sources}: {len(lines)} Line markups; allowed: exactly one Line (the planned cut); "
            f"found: {found}"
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
    R = registration.image_in_base[:3, :3]
    entry, end = registration.to_base(np.vstack([entry_lps, end_lps]))
    d = (end - entry) / float(np.linalg.norm(end - entry))

    planes, fiducials = by_type.get("Plane", []), by_type.get("Fiducial", [])
    if normal_base is not None:
        n = _unit(np.asarray(normal_base, dtype=float), "--normal")
        source = "--normal (base frame)"
    else:
        if len(planes) + len(fiducials) != 1:
            given = ", ".join(m.source for m in planes + fiducials) or "none"
            raise DataError(
                f"{sources}: the surface normal needs exactly one source: a Plane markup, a "
                f"Fiducial markup with one point (outside the bone), or --normal; found: {given}"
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
            n = _unit(R @ n_lps, plane.source)
            source = f"plane {plane.source}"
        else:
            fid = fiducials[0]
            if len(fid.points) != 1:
                raise DataError(
                    f"{fid.source}: the Fiducial markup has {len(fid.points)} points; allowed: "
                    "exactly one (a point outside the bone, on the blade's side)"
                )
            off = registration.to_base(fid.points)[0] - entry
            off = off - float(off @ d) * d
            if float(np.linalg.norm(off)) < 1.0:
                raise DataError(
                    f"{fid.source}: the point is {np.linalg.norm(off):.3g} mm from the line; "
                    "allowed: at least 1 mm (it gives the normal's direction)"
                )
            n = _unit(off, fid.source)
            source = f"third point {fid.source}"
    perpendicular = n - float(n @ d) * d
    if float(np.linalg.norm(perpendicular)) < 1e-9:
        raise DataError(f"{source}: the normal is parallel to the line ({line.source})")
    n_perp = perpendicular / float(np.linalg.norm(perpendicular))
    tilt = angle_deg(n, n_perp)
    if tilt > MAX_NORMAL_TILT_DEG:
        raise DataError(
            f"{source}: the normal is {tilt:.1f} deg off perpendicular to the line "
            f"({line.source}); allowed: at most {MAX_NORMAL_TILT_DEG:g} deg (the line must run "
            "along the surface)"
        )
    return SlicerCut(entry, end, n_perp, source, tilt, line.source, entry_lps, end_lps)


def _vec(v: np.ndarray, digits: int = 6) -> str:
    return "[" + ", ".join(f"{float(x):.{digits}f}" for x in v) + "]"


def constraint_set_text(
    cut: SlicerCut,
    template: Plan,
    depth_mm: float,
    pass_depth_mm: float | None,
    speed_mm_s: float | None,
    name: str,
    registration_source: str,
) -> str:
    """The commented TOML of the constraint set (values not given come from ``template``)."""
    s, t = template.summary_dict()["speeds"], template.summary_dict()["tolerances"]
    per_pass = pass_depth_mm if pass_depth_mm is not None else template.pass_depth * MM_PER_M
    cutting = speed_mm_s if speed_mm_s is not None else s["cutting_mm_s"]
    tilt = f"; turned {cut.tilt_deg:.2f} deg to be perpendicular to the line" * (cut.tilt_deg > 0)
    return f"""# usoctl constraint set written by `usoctl plan` from a 3D Slicer plan.
#
# Line: {cut.line_source}, mapped to the robot base with {registration_source}.
# On the image (LPS [mm]): entry {_vec(cut.entry_lps, 3)}, end {_vec(cut.end_lps, 3)}.
# Normal: {cut.normal_source}{tilt}.
# Speeds and tolerances: {template.source or "built in"}.
# Every key's meaning and allowed range: see the shipped constraints/sacral_transverse.toml.
# Positions and the normal are in the ROBOT BASE frame [mm].

[procedure]
name = "{name.replace('"', "'")}"

[line]
entry_mm = {_vec(cut.entry_mm)}  # start of the line on the bone surface [mm]
end_mm = {_vec(cut.end_mm)}  # its end [mm]
normal = {_vec(cut.normal, 9)}  # outward unit surface normal

[depth]
target_mm = {depth_mm!r}  # final depth below the surface [mm]
per_pass_mm = {float(per_pass)!r}  # depth added per pass [mm]
approach_height_mm = {template.approach_height * MM_PER_M!r}  # insertion starts here [mm]

[speeds]
approach_mm_s = {s["approach_mm_s"]!r}
insertion_mm_s = {s["insertion_mm_s"]!r}
cutting_mm_s = {float(cutting)!r}  # feed along the line [mm/s]
retraction_mm_s = {s["retraction_mm_s"]!r}
max_acceleration_mm_s2 = {s["max_acceleration_mm_s2"]!r}
max_jerk_mm_s3 = {s["max_jerk_mm_s3"]!r}

[tolerances]
lateral_mm = {t["lateral_mm"]!r}  # corridor half-width around the cut plane [mm]
floor_margin_mm = {t["floor_margin_mm"]!r}  # floor below the target depth [mm]
orientation_deg = {t["orientation_deg"]!r}  # max blade tilt from the cut plane [deg]
surface_clearance_mm = {t["surface_clearance_mm"]!r}
end_overrun_mm = {t["end_overrun_mm"]!r}
"""


def write_constraint_set(text: str, out: str | Path, tool: ToolSpec | None = None) -> Plan:
    """Write ``text`` to ``out`` and load it back; a file that does not load is removed.

    Raises:
        DataError: the written set is not a valid plan (the reason of :func:`load_plan`).
    """
    out = Path(out)
    out.write_text(text, encoding="utf-8")
    try:
        return load_plan(out, tool=tool)
    except UsoctlError as e:
        out.unlink(missing_ok=True)
        raise DataError(f"the planned cut is not a valid constraint set: {e}") from e
