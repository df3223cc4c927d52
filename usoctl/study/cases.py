"""The cases of a study: each one a pure function of (the study's seed, its index).

:func:`draw_case` draws every value of a case, in a fixed order and always all of them (a
value a case does not use is drawn too), from ``numpy.random.default_rng([seed, index])``: the
same case on any machine, in any order, on any worker. :func:`plan_text` writes the case's
plan as a constraint set (TOML), which :func:`usoctl.load_plan` validates like any user's file.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.cell import load_cell
from ..model.kinematics import RobotModel
from .spec import FAULTS, OPERATOR_FAULTS, Range, Study


@dataclass(frozen=True)
class Case:
    """One drawn case (file units: mm, mm/s, deg, ms).

    Attributes:
        index: The case's index in the study.
        seed: The study's seed.
        shape: ``"straight"`` or ``"curved"``.
        cell: ``"kinematic"`` or ``"elastic"``.
        injection: The fault injected, one of :data:`usoctl.study.spec.FAULTS`.
        plant_seed: Seed of the elastic plant, its tracker and the injected faults.
    """

    index: int
    seed: int
    shape: str
    line_length_mm: float
    target_depth_mm: float
    passes: int
    cutting_mm_s: float
    insertion_mm_s: float
    heading_deg: float
    tilt_deg: float
    tilt_axis_deg: float
    offset_x_mm: float
    offset_y_mm: float
    surface_height_mm: float
    lateral_mm: float
    bend_mm: float
    cell: str
    stiffness_error: float
    tracker_noise_mm: float
    tracker_dropout: float
    calibration_mm: float
    compensation: str
    injection: str
    loss_fraction: float
    delay_ticks: int
    late_count: int
    late_ms: float
    stiff_gain: float
    lost_at: float
    plant_seed: int
    operator_at: float
    pause_s: float

    def to_dict(self) -> dict[str, Any]:
        """The case's values by name (the results table's case columns)."""
        return dataclasses.asdict(self)


def _uniform(rng: np.random.Generator, r: Range) -> float:
    if r.integer:
        return float(rng.integers(int(r.low), int(r.high) + 1))
    return float(rng.uniform(r.low, r.high))


def _pick(rng: np.random.Generator, choices: tuple[str, ...]) -> str:
    return choices[int(rng.integers(len(choices)))]


def draw_case(study: Study, index: int) -> Case:
    """Case ``index`` of ``study`` (0 <= index < runs): a pure function of (seed, index).

    Faults that act on the cutting force (``stiff_spot``) make the cell elastic, the
    operator's (pause, abort) the ideal robot.
    """
    if not 0 <= index < study.runs:
        raise IndexError(f"case {index} not in the study (0 to {study.runs - 1})")
    rng = np.random.default_rng([study.seed, index])
    p, c, f = study.plan, study.cell, study.faults
    shape = _pick(rng, p.shapes)
    values: dict[str, Any] = {
        "line_length_mm": _uniform(rng, p.length_mm),
        "target_depth_mm": _uniform(rng, p.depth_mm),
        "passes": int(_uniform(rng, p.passes)),
        "cutting_mm_s": _uniform(rng, p.cutting_mm_s),
        "insertion_mm_s": _uniform(rng, p.insertion_mm_s),
        "heading_deg": _uniform(rng, p.heading_deg),
        "tilt_deg": _uniform(rng, p.tilt_deg),
        "tilt_axis_deg": float(rng.uniform(0.0, 360.0)),
        "offset_x_mm": _uniform(rng, p.offset_mm),
        "offset_y_mm": _uniform(rng, p.offset_mm),
        "surface_height_mm": _uniform(rng, p.surface_height_mm),
    }
    straight_lateral = _uniform(rng, p.lateral_mm)
    curved_lateral = _uniform(rng, p.curved_lateral_mm)
    values["lateral_mm"] = straight_lateral if shape == "straight" else curved_lateral
    values["bend_mm"] = _uniform(rng, p.bend_mm) if shape == "curved" else 0.0 * rng.uniform()
    cell = _pick(rng, c.kinds)
    values.update(
        stiffness_error=_uniform(rng, c.stiffness_error),
        tracker_noise_mm=_uniform(rng, c.tracker_noise_mm),
        tracker_dropout=_uniform(rng, c.tracker_dropout),
        calibration_mm=_uniform(rng, c.calibration_mm),
        compensation=_pick(rng, c.compensation),
    )
    weights = np.array([f.weights[name] for name in FAULTS])
    injection = FAULTS[int(rng.choice(len(FAULTS), p=weights / weights.sum()))]
    values.update(
        loss_fraction=_uniform(rng, f.loss_fraction),
        delay_ticks=int(_uniform(rng, f.delay_ticks)),
        late_count=int(_uniform(rng, f.late_count)),
        late_ms=_uniform(rng, f.late_ms),
        stiff_gain=_uniform(rng, f.stiff_gain),
        lost_at=_uniform(rng, f.lost_at),
        plant_seed=int(rng.integers(2**31)),
        operator_at=_uniform(rng, f.operator_at),
        pause_s=_uniform(rng, f.pause_s),
    )
    if injection == "stiff_spot":
        cell = "elastic"
    elif injection in OPERATOR_FAULTS:
        cell = "kinematic"  # stepped from the study's loop (usoctl.study.stepped)
    return Case(index=index, seed=study.seed, shape=shape, cell=cell, injection=injection, **values)


@functools.lru_cache(maxsize=1)
def _home_tip() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The shipped cell's home tip position [mm] and its x axis projected on the horizontal."""
    cell = load_cell()
    pose = RobotModel.load(cell).tip_pose(cell.home)
    x = pose[:3, 0].copy()
    x[2] = 0.0
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 0.1 else np.array([0.0, 1.0, 0.0])
    return tuple(float(v) for v in pose[:3, 3] * 1e3), tuple(float(v) for v in x)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


def _geometry(case: Case) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry [mm], unit direction and unit normal of the case's cut."""
    tip, x = (np.array(v) for v in _home_tip())
    z = np.array([0.0, 0.0, 1.0])
    tilt_axis = _rotation(z, math.radians(case.tilt_axis_deg)) @ np.array([1.0, 0.0, 0.0])
    normal = _rotation(tilt_axis, math.radians(case.tilt_deg)) @ z
    direction = _rotation(z, math.radians(case.heading_deg)) @ x
    direction = direction - (direction @ normal) * normal
    direction /= np.linalg.norm(direction)
    middle = np.array(
        [tip[0] + case.offset_x_mm, tip[1] + case.offset_y_mm, case.surface_height_mm]
    )
    entry = middle - 0.5 * case.line_length_mm * direction
    return entry, direction, normal


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{float(x):.6f}" for x in v) + "]"


def plan_text(case: Case) -> str:
    """The case's plan as a constraint set (TOML text, every value in file units)."""
    entry, direction, normal = _geometry(case)
    lines = [
        f'[procedure]\nname = "study case {case.index} (seed {case.seed})"\n',
    ]
    if case.shape == "straight":
        end = entry + case.line_length_mm * direction
        lines.append(
            f"[line]\nentry_mm = {_fmt(entry)}\nend_mm = {_fmt(end)}\nnormal = {_fmt(normal)}\n"
        )
    else:
        side = np.cross(normal, direction)
        s = np.linspace(0.0, 1.0, 9)
        points = [
            entry
            + u * case.line_length_mm * direction
            + case.bend_mm * math.sin(math.pi * u) * side
            for u in s
        ]
        rows = ",\n    ".join(_fmt(pt) for pt in points)
        lines.append(
            f'[path]\npoints_mm = [\n    {rows},\n]\ninterpolation = "spline"\n'
            f'surface = "plane"\nnormal = {_fmt(normal)}\n'
        )
    per_pass = case.target_depth_mm / case.passes * (1.0 + 1e-9)
    lines.append(
        f"[depth]\ntarget_mm = {case.target_depth_mm:.6f}\nper_pass_mm = {max(per_pass, 0.1):.9f}\n"
        "approach_height_mm = 2.0\n"
    )
    # The elastic arm follows the default set's gentler approach within the supervisor's
    # thresholds; the ideal robot takes the fast one (a shorter case).
    approach, acceleration, jerk = (
        (20.0, 100.0, 1500.0) if case.cell == "elastic" else (50.0, 200.0, 5000.0)
    )
    lines.append(
        f"[speeds]\napproach_mm_s = {approach}\n"
        f"insertion_mm_s = {case.insertion_mm_s:.6f}\ncutting_mm_s = {case.cutting_mm_s:.6f}\n"
        f"retraction_mm_s = 20.0\nmax_acceleration_mm_s2 = {acceleration}\n"
        f"max_jerk_mm_s3 = {jerk}\n"
    )
    lines.append(
        f"[tolerances]\nlateral_mm = {case.lateral_mm:.6f}\nfloor_margin_mm = 0.05\n"
        "orientation_deg = 1.0\n"
    )
    return "\n".join(lines)
