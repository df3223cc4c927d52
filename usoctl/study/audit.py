"""The independent audit of one case: its tick log against the plan's geometry.

The verdict comes from the tick log (:func:`usoctl.read_log`), not from the run's summary nor
its fixture margins: every logged tick's blade is put where the logged joints say, with a robot
model of the audit's own (Pinocchio, :class:`usoctl.model.kinematics.RobotModel`), and held
against the plan's floor, corridor, line ends and keep-out with this module's arithmetic:

- the **commanded** blade (joints ``q_cmd``): a hard limit. Its floor allowance is the cell's
  ``max_compensation_mm`` when the command is shifted by a compensation (the tracker in the
  loop), else 0;
- the **estimated true** blade (the measured joints' blade, moved to the logged estimated
  true tip ``tip_meas``): held to the supervisor's measured thresholds of the cell.

Then the audit is held against the summary (:func:`compare`): the figures both compute must
agree, and a run the audit finds past a limit must not have completed. A disagreement is a
finding (a column of the results table), not an exception.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..api import CellSpec, Plan, SupervisorLimits, read_log
from ..model.kinematics import RobotModel

#: Accepted excursion of an audited blade point past a boundary [m] (numerical noise).
AUDIT_TOL = 1e-7
#: Largest difference between an audited figure and the summary's own for the two to agree
#: [mm].
AGREE_MM = 1e-3
#: The kinds of violation the audit reports, on the commanded (``_cmd``) and the estimated
#: true blade (``_true``).
KINDS = ("floor", "corridor", "keep_out", "line_ends")


@dataclass(frozen=True)
class Allowance:
    """How far past each boundary a blade may go [m] (see the module docstring)."""

    floor: float
    corridor: float
    keep_out: float
    line_ends: float


_ROBOTS: dict[tuple[str, str], RobotModel] = {}


def _robot(cell: CellSpec, tool: Any) -> RobotModel:
    """A robot model of the audit's own (not the run's), one per URDF and tool."""
    key = (str(cell.urdf), repr(tool))
    if key not in _ROBOTS:
        _ROBOTS[key] = RobotModel(cell.urdf, tool)
    return _ROBOTS[key]


def _blade_points(robot: RobotModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In the tip frame [m]: points of the blade box (4 long edges x 11 heights), the cutting
    edge's 4 corners and its 2 ends (on the blade's mid-plane)."""
    corners = robot.tool.edge_corners()
    heights = np.linspace(0.0, robot.tool.blade_length, 11)
    box = np.vstack([corners - np.array([0.0, 0.0, h]) for h in heights])
    return box, corners, robot.tool.edge_ends()


def _coordinates(plan: Plan, points: np.ndarray) -> np.ndarray:
    """(k, 3) along, lateral and height coordinates [m] of base-frame points (k, 3): in the
    plan frame of a line, along the path (arc length, lateral, height over the local surface)
    of a curved plan (:attr:`~usoctl.plan.Plan.cut_path`: one path for either)."""
    coords: np.ndarray = plan.cut_path.coordinates(points)
    return coords


def _worst(plan: Plan, robot: RobotModel, poses: np.ndarray, passes: np.ndarray) -> np.ndarray:
    """(ticks, 4) each tick's worst excursion past the floor, corridor, keep-out and line
    ends [m] (negative: inside by that much) of the blades at ``poses`` (ticks, 4, 4).

    - floor: the deepest edge corner below its pass's floor;
    - corridor: the farthest edge end in the bone (below the surface) from the cut surface,
      past the lateral tolerance;
    - keep-out: a blade point below the clearance plane outside the kerf slot (the slot:
      within the line's ends plus the overrun, within the lateral tolerance plus half the
      blade's thickness): how far it is inside that region (the shorter way out, up or
      back into the slot);
    - line ends: a blade point in the bone past a line end by more than the overrun.
    """
    box, corners, ends = _blade_points(robot)
    tol = plan.tolerances
    length = plan.length
    half_slot = tol.lateral + robot.tool.blade_thickness / 2
    floors = plan.pass_floor_depths()
    n = len(poses)
    R, p = poses[:, :3, :3], poses[:, :3, 3]

    def coords(points: np.ndarray) -> np.ndarray:
        world = np.einsum("tij,kj->tki", R, points) + p[:, None, :]
        return _coordinates(plan, world.reshape(-1, 3)).reshape(n, len(points), 3)

    b, c, e = coords(box), coords(corners), coords(ends)
    floor = floors[np.clip(passes.astype(int), 0, len(floors) - 1)]
    worst = np.full((n, 4), -np.inf)
    worst[:, 0] = (-c[:, :, 2]).max(axis=1) - floor
    corridor = np.where(e[:, :, 2] < 0.0, np.abs(e[:, :, 1]) - tol.lateral, -np.inf)
    worst[:, 1] = corridor.max(axis=1)
    outside = np.maximum(
        np.abs(b[:, :, 1]) - half_slot,
        np.maximum(-tol.end_overrun - b[:, :, 0], b[:, :, 0] - length - tol.end_overrun),
    )
    below = tol.surface_clearance - b[:, :, 2]
    worst[:, 2] = np.minimum(outside, below).max(axis=1)
    in_bone = b[:, :, 2] < 0.0
    past = np.maximum(-b[:, :, 0], b[:, :, 0] - length) - tol.end_overrun
    worst[:, 3] = np.where(in_bone, past, -np.inf).max(axis=1)
    return worst


def _poses(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    out = np.empty((len(q), 4, 4))
    for k, qk in enumerate(q):
        out[k] = robot.tip_pose(qk)
    return out


def _allowances(cell: CellSpec, compensated: bool) -> tuple[Allowance, Allowance]:
    """The commanded blade's allowance and the (estimated or simulated) true blade's."""
    limits = SupervisorLimits.from_cell(cell)
    extra = limits.max_compensation if compensated else 0.0
    hard = Allowance(extra, extra, extra, extra)
    measured = Allowance(
        limits.measured_fixture_violation,
        limits.measured_corridor,
        limits.measured_fixture_violation,
        limits.measured_fixture_violation,
    )
    return hard, measured


def _verdicts(
    plan: Plan,
    robot: RobotModel,
    poses: np.ndarray,
    passes: np.ndarray,
    blade: str,
    allow: Allowance,
) -> dict[str, Any]:
    worst = _worst(plan, robot, poses, passes) if len(poses) else np.zeros((0, 4))
    out: dict[str, Any] = {}
    for j, kind in enumerate(KINDS):
        value = float(max(worst[:, j].max(), 0.0)) if len(worst) else 0.0
        out[f"audit_{kind}_{blade}_mm"] = value * 1e3
        out[f"violation_{kind}_{blade}"] = bool(value > getattr(allow, kind) + AUDIT_TOL)
    return out


def audit_poses(plan: Plan, cell: CellSpec, poses: np.ndarray, blade: str) -> dict[str, Any]:
    """Audit a true blade's poses (ticks, 4, 4) [m] (e.g. a simulator's own) with the
    measured thresholds; the final floor holds for every tick (no pass is known)."""
    robot = _robot(cell, plan.tool)
    _, measured = _allowances(cell, False)
    passes = np.full(len(poses), len(plan.pass_floor_depths()) - 1)
    return _verdicts(plan, robot, poses, passes, blade, measured)


def audit_log(
    plan: Plan,
    cell: CellSpec,
    folder: str | Path,
    compensated: bool,
) -> dict[str, Any]:
    """Audit one run folder's tick log (:func:`audit_ticks` of :func:`usoctl.read_log`)."""
    return audit_ticks(plan, cell, read_log(folder), compensated)


def audit_ticks(
    plan: Plan,
    cell: CellSpec,
    ticks: dict[str, np.ndarray],
    compensated: bool,
) -> dict[str, Any]:
    """Audit a tick log's columns.

    Args:
        plan: The case's plan.
        cell: The cell the case ran in (its supervisor thresholds).
        ticks: The columns (``t_s``, ``pass``, ``q_cmd_*``, ``q_meas_*``, ``tip_meas_*``).
        compensated: Whether the command was shifted by a compensation (the commanded blade
            may then be ``max_compensation_mm`` past the floor).

    Returns:
        ``audit_ticks``; per kind of :data:`KINDS` and blade (``cmd``, ``true``) the worst
        excursion past the boundary (``audit_<kind>_<blade>_mm``, > 0: past it) and whether
        it is past its allowance (``violation_<kind>_<blade>``).
    """
    robot = _robot(cell, plan.tool)
    nq = robot.nq
    hard, measured = _allowances(cell, compensated)
    passes = ticks["pass"]
    q_cmd = np.column_stack([ticks[f"q_cmd_{i + 1}"] for i in range(nq)])
    q_meas = np.column_stack([ticks[f"q_meas_{i + 1}"] for i in range(nq)])
    tip_true = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"])
    measured_rows = np.isfinite(q_meas).all(axis=1) & np.isfinite(tip_true).all(axis=1)
    true = _poses(robot, q_meas[measured_rows])
    true[:, :3, 3] = tip_true[measured_rows]
    out: dict[str, Any] = {"audit_ticks": len(ticks["t_s"])}
    out.update(_verdicts(plan, robot, _poses(robot, q_cmd), passes, "cmd", hard))
    out.update(_verdicts(plan, robot, true, passes[measured_rows], "true", measured))
    return out


def compare(audit: dict[str, Any], summary: dict[str, Any], compensated: bool) -> list[str]:
    """Where the audit and the run's summary disagree (empty: they agree).

    - the commanded blade's depth below the floor: the summary's ``command_below_floor_mm``
      (compensated) or ``floor_violation_mm``, within :data:`AGREE_MM`;
    - the estimated true blade's: ``measured_floor_violation_mm``, within :data:`AGREE_MM`;
    - a run the audit finds past a limit (either blade) has not completed;
    - a run stopped for a fixture violation has an audited blade past a boundary.
    """
    found = []
    key = "command_below_floor_mm" if compensated else "floor_violation_mm"
    pairs = (
        ("audit_floor_cmd_mm", key),
        ("audit_floor_true_mm", "measured_floor_violation_mm"),
    )
    for mine, theirs in pairs:
        a, s = float(audit[mine]), float(summary.get(theirs) or 0.0)
        if abs(a - s) > AGREE_MM:
            found.append(f"{mine} {a:.4f} != summary {theirs} {s:.4f}")
    past = [k for k, v in audit.items() if k.startswith("violation_") and v]
    if past and summary.get("completed"):
        found.append(f"completed although the audit finds {', '.join(past)}")
    if summary.get("fault") == "fixture_violation":
        excursion = max(
            float(v) for k, v in audit.items() if k.startswith("audit_") and k.endswith("_mm")
        )
        if excursion <= 0.0:
            found.append("fixture_violation fault but no audited blade past a boundary")
    return found
