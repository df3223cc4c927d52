"""The summary of a run: the paper's metrics on the logged tip track, timing, faults."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..analysis.metrics import CutMetrics, compute_path_metrics
from ..model.kinematics import RobotModel
from ..motion import CutProgram, Phase
from ..plan import Plan
from .result import TICK_STAGES, RunResult
from .runlog import read_log

#: Worst ticks broken down in the summary's ``tick_profile``.
WORST_TICKS = 10
#: [mm] The bench's true blade past a tolerance by less than this is on it.
BREACH_RESOLUTION_MM = 1e-3


def trial_metrics(
    plan: Plan, log_folder: Path, ticks: dict | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, CutMetrics]:
    """The paper's metrics of a logged run, on the measured tip track (``ticks``: the log
    already read, else it is read from ``log_folder``).

    Returns:
        (t_s (N,), tip_mm (N, 3) base frame, plan_frame_mm (4, 4), :class:`CutMetrics`).
    """
    ticks = ticks if ticks is not None else read_log(log_folder)
    tip_mm = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
    frame_mm = plan.plan_frame.copy()
    frame_mm[:3, 3] *= 1e3
    # Along the cut's path (a straight line's coordinates are its plan frame's).
    metrics = compute_path_metrics(ticks["t_s"], tip_mm, plan.cut_path, plan.target_depth * 1e3)
    return ticks["t_s"], tip_mm, frame_mm, metrics


def blade_edge_metrics(
    plan: Plan, robot: RobotModel, log_folder: Path, ticks: dict | None = None
) -> dict[str, float]:
    """The bone cut by the blade's edge (not only its tip), from the logged measured joints.

    For every logged tick the four corners of the cutting edge are placed with the robot's
    kinematics; those below the surface plane span the kerf along the line.

    Returns:
        ``kerf_start_mm`` / ``kerf_end_mm`` (along the line from the entry; 0 and the line's
        length when the edge stayed within its ends), ``kerf_length_mm`` (their difference;
        0 when the edge never went below the surface) and ``edge_max_depth_mm`` (the deepest
        edge corner below the surface). ``ticks``: the log already read (else read).
    """
    ticks = ticks if ticks is not None else read_log(log_folder)
    q = np.column_stack([ticks[f"q_meas_{i + 1}"] for i in range(robot.nq)])
    q = q[np.all(np.isfinite(q), axis=1)]
    corners = robot.tool.edge_corners()
    reach = float(np.linalg.norm(corners, axis=1).max())
    poses = np.array([robot.tip_pose(qk) for qk in q]).reshape(-1, 4, 4)
    path = plan.cut_path  # path coordinates: arc length, lateral, height over the surface
    # Only a tip within the edge's reach of the surface can put an edge corner below it.
    near = poses[path.coordinates(poses[:, :3, 3])[:, 2] <= reach]
    points = np.einsum("kj,tij->tki", corners, near[:, :3, :3]) + near[:, None, :3, 3]
    coords = path.coordinates(points.reshape(-1, 3)).reshape(points.shape)
    below = coords[..., 2] < 0.0
    x_min = float(coords[..., 0][below].min()) if below.any() else np.inf
    x_max = float(coords[..., 0][below].max()) if below.any() else -np.inf
    cutting = below.any(axis=1)
    deepest = max(0.0, float(-coords[cutting, :, 2].min())) if cutting.any() else 0.0
    if not np.isfinite(x_min):
        return {
            "kerf_start_mm": 0.0,
            "kerf_end_mm": 0.0,
            "kerf_length_mm": 0.0,
            "edge_max_depth_mm": 0.0,
        }
    return {
        "kerf_start_mm": x_min * 1e3,
        "kerf_end_mm": x_max * 1e3,
        "kerf_length_mm": (x_max - x_min) * 1e3,
        "edge_max_depth_mm": deepest * 1e3,
    }


def breach_rows(plan: Plan, result: RunResult, ticks: dict) -> list[dict]:
    """The run's tolerance breaches in the plan's terms, for the summary.

    Each: ``what`` (in words), ``concern`` (``lateral``, ``depth``, ``keep_out``,
    ``orientation``), ``blade`` (``measured``, ``estimated true``, or the bench's ``true``),
    ``worst`` and ``limit`` with their ``unit`` (``mm`` or ``deg``; the lateral offset of the
    cutting edge against the lateral tolerance, the depth below the surface against the pass's
    floor, the tilt against the orientation tolerance, the depth into the bone outside the
    kerf against 0), and where: ``t_s``, ``phase``, ``along_mm`` (the commanded tip's arc length
    along the path from the entry).
    """
    if not result.tolerance_breaches:
        return []
    tol = plan.tolerances
    floors = plan.pass_floor_depths()
    rows = []
    for b in result.tolerance_breaches:
        k = min(int(b["tick"]), len(ticks["t_s"]) - 1)
        tip = np.array([ticks[f"tip_cmd_{a}_m"][k] for a in "xyz"])
        row = {"concern": b["concern"], "blade": b["blade"], "fixture": b["fixture"]}
        excess = float(b["excess"])
        if b["concern"] == "lateral":
            row.update(what="lateral offset of the cutting edge", unit="mm")
            row.update(worst=(tol.lateral + excess) * 1e3, limit=tol.lateral * 1e3)
        elif b["concern"] == "depth":
            floor = float(floors[max(0, min(int(ticks["pass"][k]), len(floors) - 1))])
            row.update(what="depth of the blade below the surface", unit="mm")
            row.update(worst=(floor + excess) * 1e3, limit=floor * 1e3)
        elif b["unit"] == "rad":
            row.update(what="tilt of the blade from the cut plane", unit="deg")
            row.update(
                worst=float(np.rad2deg(tol.orientation + excess)),
                limit=float(np.rad2deg(tol.orientation)),
            )
        else:
            row.update(what="blade in the bone outside the kerf", unit="mm")
            row.update(worst=excess * 1e3, limit=0.0)
        row.update(
            t_s=float(ticks["t_s"][k]),
            phase=Phase(int(ticks["phase"][k])).name.lower(),
            along_mm=along_path_mm(plan, tip),
        )
        rows.append(row)
    return rows


def true_blade_breaches(plan: Plan, true_blade: dict) -> list[dict]:
    """Breaches of the bench plant's true (link-side) blade, from its figures
    (``max_lateral_mm``, ``below_floor_mm``), as :func:`breach_rows` (no time or place: the
    figures are the run's worst); a resolution of :data:`BREACH_RESOLUTION_MM`."""
    rows = []
    lateral = plan.tolerances.lateral * 1e3
    if true_blade["max_lateral_mm"] > lateral + BREACH_RESOLUTION_MM:
        rows.append(
            {
                "concern": "lateral",
                "blade": "true",
                "fixture": None,
                "what": "lateral offset of the blade tip from the line",
                "unit": "mm",
                "worst": true_blade["max_lateral_mm"],
                "limit": lateral,
                "t_s": None,
                "phase": None,
                "along_mm": None,
            }
        )
    if true_blade["below_floor_mm"] > BREACH_RESOLUTION_MM:
        floor = plan.floor_depth * 1e3
        rows.append(
            {
                "concern": "depth",
                "blade": "true",
                "fixture": None,
                "what": "depth of the blade below the surface",
                "unit": "mm",
                "worst": floor + true_blade["below_floor_mm"],
                "limit": floor,
                "t_s": None,
                "phase": None,
                "along_mm": None,
            }
        )
    return rows


def add_breaches(summary: dict, rows: list[dict]) -> None:
    """Add tolerance breaches to a summary; a completed run becomes
    ``"completed_out_of_tolerance"``."""
    summary["tolerance_breaches"] = [*summary.get("tolerance_breaches", []), *rows]
    if summary["completed"] and summary["tolerance_breaches"]:
        summary["outcome"] = "completed_out_of_tolerance"


def along_path_mm(plan: Plan, point: np.ndarray) -> float:
    """Arc length [mm] of ``point``'s foot on the plan's path (line or curve) from the entry."""
    return float(plan.cut_path.locate(point[None]).coords[0, 0]) * 1e3


def obstacle_clearances(plan: Plan, ticks: dict) -> dict[str, dict]:
    """Per obstacle of the plan's scene, the smallest clearance of the commanded arm beyond its
    margin over the run (the tick log's ``margin_clearance_<name>`` column): ``mm``,
    ``margin_mm``, the tick time ``t_s`` and the ``phase`` of it (``{}`` without obstacles)."""
    out: dict[str, dict] = {}
    for obstacle in plan.scene.obstacles:
        column = ticks.get(f"margin_clearance_{obstacle.name}")
        if column is None or not np.isfinite(column).any():
            continue
        k = int(np.nanargmin(column))
        out[obstacle.name] = {
            "mm": float(column[k]) * 1e3,
            "margin_mm": obstacle.margin * 1e3,
            "t_s": float(ticks["t_s"][k]),
            "phase": Phase(int(ticks["phase"][k])).name.lower(),
        }
    return out


def latency_figures_us(ns: np.ndarray) -> dict[str, float | None]:
    """Median, p99 and max [us] of durations ``ns`` [ns] (``None`` each when there are none)."""
    us = np.asarray(ns, dtype=float) * 1e-3
    if not us.size:
        return {"median": None, "p99": None, "max": None}
    median, p99, worst = (float(v) for v in np.percentile(us, [50, 99, 100]))
    return {"median": median, "p99": p99, "max": worst}


def tick_profile(result: RunResult, dt: float, worst: int = WORST_TICKS) -> dict:
    """Where the worst ticks' latency went: per stage, on and off the CPU.

    Args:
        result: The run's result.
        dt: Control period [s] (the program time of tick k is (k + 1) dt).
        worst: How many of the slowest ticks to list.

    Returns:
        ``{"stages": [...], "worst": [{tick, t_s, latency_us, <stage>_us, cpu_us,
        off_cpu_us}, ...]}`` slowest first; ``off_cpu_us`` is the time after the driver's
        receive stage that the loop's thread was not running (preempted by another process or
        thread, or waiting for the GIL). The thread CPU clock of a virtual machine is off by up
        to ~0.1 ms now and then (measured on the development machine): off-CPU times below
        that say little.
    """
    lat = result.tick_ns
    order = np.argsort(lat)[::-1][:worst]
    rows = []
    for k in order:
        row = {"tick": int(k), "t_s": round((int(k) + 1) * dt, 6), "latency_us": lat[k] * 1e-3}
        for name, v in zip(TICK_STAGES, result.tick_stages_ns[k], strict=True):
            row[f"{name}_us"] = v * 1e-3
        on_path = int(lat[k]) - int(result.tick_stages_ns[k][0])  # after the driver returned
        cpu = min(int(result.tick_cpu_ns[k]), on_path)
        row["cpu_us"] = cpu * 1e-3
        row["off_cpu_us"] = (on_path - cpu) * 1e-3
        rows.append(row)
    return {"stages": list(TICK_STAGES), "worst": rows}


def summarize(
    plan: Plan,
    program: CutProgram,
    dt: float,
    result: RunResult,
    log_folder: Path,
    robot: RobotModel | None = None,
) -> dict:
    """The run summary: the paper's metrics on the measured tip track, the kerf cut by the
    blade's edge (with ``robot``), timing, faults."""
    ticks = read_log(log_folder)  # once, for every figure below
    _, _, _, metrics = trial_metrics(plan, log_folder, ticks)
    edge = blade_edge_metrics(plan, robot, log_folder, ticks) if robot is not None else {}
    scene: dict[str, dict] = {}
    if plan.scene.obstacles:  # the arm's clearance of the scene (none without obstacles)
        scene["min_clearance_mm"] = obstacle_clearances(plan, ticks)
    return {
        "completed": result.completed,
        "outcome": result.outcome,
        "tolerance_breaches": breach_rows(plan, result, ticks),
        "fault": result.fault.value if result.fault else None,
        "fault_message": result.fault_message,
        **metrics.to_dict(),
        **edge,
        **scene,
        "floor_violation_mm": result.floor_violation * 1e3,
        "measured_floor_violation_mm": result.measured_floor_violation * 1e3,
        "command_below_floor_mm": result.command_below_floor * 1e3,
        "max_blade_force_n": result.max_blade_force,
        "joint_headroom_deg": [float(v) for v in np.rad2deg(result.joint_headroom)],
        "passes": program.passes,
        "ticks": result.ticks,
        "tick_ms": dt * 1e3,
        "tick_us": latency_figures_us(result.tick_ns),
        "tick_profile": tick_profile(result, dt),
        "deadline_misses": result.deadline_misses,
        "steps_shortened": result.shortened,
        "steps_held": result.holds,
        "min_fixture_margin": result.min_margins,
        "procedure": [{"t_s": t, "state": st, "reason": why} for t, st, why in result.transitions],
        "generator": [{"t_s": t, "on": on} for t, on in result.generator_switchings],
        "generator_notes": [{"t_s": t, "note": text} for t, text in result.generator_notes],
        "program_duration_s": program.duration,
        "log": str(log_folder),
        "plan": plan.summary_dict(),
    }


__all__ = [
    "add_breaches",
    "along_path_mm",
    "blade_edge_metrics",
    "breach_rows",
    "latency_figures_us",
    "obstacle_clearances",
    "summarize",
    "tick_profile",
    "trial_metrics",
    "true_blade_breaches",
]
