"""The summary of a run: the paper's metrics on the logged tip track, timing, faults."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..analysis.metrics import CutMetrics, compute_metrics
from ..motion import CutProgram
from ..plan import Plan
from .loop import TICK_STAGES, RunResult
from .runlog import read_log

#: Worst ticks broken down in the summary's ``tick_profile``.
WORST_TICKS = 10


def trial_metrics(
    plan: Plan, log_folder: Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray, CutMetrics]:
    """The paper's metrics of a logged run, on the measured tip track.

    Returns:
        (t_s (N,), tip_mm (N, 3) base frame, plan_frame_mm (4, 4), :class:`CutMetrics`).
    """
    ticks = read_log(log_folder)
    tip_mm = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
    frame_mm = plan.plan_frame.copy()
    frame_mm[:3, 3] *= 1e3
    metrics = compute_metrics(
        ticks["t_s"], tip_mm, frame_mm, plan.length * 1e3, plan.target_depth * 1e3
    )
    return ticks["t_s"], tip_mm, frame_mm, metrics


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
    plan: Plan, program: CutProgram, dt: float, result: RunResult, log_folder: Path
) -> dict:
    """The run summary: the paper's metrics on the measured tip track, timing, faults."""
    _, _, _, metrics = trial_metrics(plan, log_folder)
    return {
        "completed": result.completed,
        "fault": result.fault.value if result.fault else None,
        "fault_message": result.fault_message,
        **metrics.to_dict(),
        "floor_violation_mm": result.floor_violation * 1e3,
        "passes": program.passes,
        "ticks": result.ticks,
        "tick_ms": dt * 1e3,
        "tick_us": latency_figures_us(result.tick_ns),
        "tick_profile": tick_profile(result, dt),
        "deadline_misses": result.deadline_misses,
        "steps_shortened": result.shortened,
        "steps_held": result.holds,
        "min_fixture_margin": result.min_margins,
        "program_duration_s": program.duration,
        "log": str(log_folder),
        "plan": plan.summary_dict(),
    }


__all__ = ["latency_figures_us", "summarize", "tick_profile", "trial_metrics"]
