"""Curved paths for the tests: arcs around a blade, [path] constraint sets, an independent
evaluation of blade points against a path."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scenes import _random_unit

from usoctl.geometry import PlaneSurface, build_path
from usoctl.model.kinematics import RobotModel
from usoctl.motion import cutting_orientation
from usoctl.plan import Plan, Tolerances
from usoctl.transforms import rotation_exp

#: [m] Radius and length of the arcs the property tests build around the blade.
ARC_RADIUS = 0.06
ARC_LENGTH = 0.04
#: [m] The lateral tolerance of those plans (a bend of 60 mm needs more than 0.05 mm).
ARC_LATERAL = 0.25e-3


def arc_points(origin, x, y, radius, length, count=9, bend=1.0):
    """Points of a circular arc in the plane (x, y) through ``origin`` with tangent ``x``
    there, bending towards ``bend * y``, centred on ``origin`` in arc length, (count, 3)."""
    phi = np.linspace(-length / (2 * radius), length / (2 * radius), count)
    centre = origin + bend * radius * y
    return centre + radius * (np.sin(phi)[:, None] * x - bend * np.cos(phi)[:, None] * y)


def path_plan_around_blade(
    plan: Plan, robot: RobotModel, q: np.ndarray, rng: np.random.Generator
) -> Plan:
    """A plan along an arc (radius :data:`ARC_RADIUS`) on a plane, placed so that the blade
    at ``q`` is strictly inside its fixtures: as ``scenes.plan_around_blade``, with the tip
    near the arc's middle (its tangent along the tip x axis)."""
    tip = robot.tip_pose(q)
    tol = dataclasses.replace(plan.tolerances, lateral=ARC_LATERAL)
    tilt = rotation_exp(_random_unit(rng) * rng.uniform(0.0, 0.25) * tol.orientation)
    base = cutting_orientation(np.eye(4))
    rotation = tip[:3, :3] @ tilt @ base.T
    y0 = rng.uniform(-0.2, 0.2) * tol.lateral
    z0 = rng.uniform(-0.8 * plan.target_depth, 0.005)
    origin = tip[:3, 3] - rotation @ np.array([0.0, y0, z0])
    bend = 1.0 if rng.uniform() < 0.5 else -1.0
    points = arc_points(origin, rotation[:, 0], rotation[:, 1], ARC_RADIUS, ARC_LENGTH, bend=bend)
    surface = PlaneSurface(origin, rotation[:, 2])
    path = build_path(points, surface)
    return dataclasses.replace(
        plan,
        entry=path.c[0].copy(),
        end=path.c[-1].copy(),
        normal=rotation[:, 2].copy(),
        tolerances=tol,
        path=path,
        surface=surface,
    )


def path_table(points_mm, surface: str = 'surface = "plane"\nnormal = [0.0, 0.0, 1.0]') -> str:
    """A ``[path]`` table through ``points_mm`` (P, 3)."""
    rows = ",\n".join(
        f"    [{float(a)!r}, {float(b)!r}, {float(c)!r}]" for a, b, c in np.asarray(points_mm)
    )
    return f"[path]\npoints_mm = [\n{rows},\n]\n{surface}\n"


def write_path_set(path, line_set: str | Path, table: str, lateral_mm: float = 0.25) -> None:
    """The constraint set ``line_set`` with its [line] table replaced by ``table``."""
    text = Path(line_set).read_text()
    start = text.index("[line]")
    end = text.index("[depth]")
    text = text[:start] + table + "\n" + text[end:]
    text = text.replace("lateral_mm = 0.05", f"lateral_mm = {lateral_mm}")
    Path(path).write_text(text)


def dense_curve(points_mm: np.ndarray, surface_height, samples: int = 200001) -> np.ndarray:
    """The path through ``points_mm`` sampled densely with scipy's spline on its own, on the
    surface ``surface_height(x, y)`` [mm]: an evaluation independent of usoctl.geometry."""
    from scipy.interpolate import CubicSpline

    p = np.asarray(points_mm, dtype=float)
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    u = np.linspace(0.0, chord[-1], samples)
    curve = CubicSpline(chord, p, bc_type="not-a-knot")(u)
    curve[:, 2] = surface_height(curve[:, 0], curve[:, 1])
    return curve


__all__ = [
    "ARC_LATERAL",
    "ARC_LENGTH",
    "ARC_RADIUS",
    "Tolerances",
    "arc_points",
    "dense_curve",
    "path_plan_around_blade",
    "path_table",
    "write_path_set",
]
