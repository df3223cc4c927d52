"""Operator faults: a case stepped from the study's own loop (:attr:`usoctl.Cut.controller`).

:meth:`usoctl.Cut.run` takes the operator's pause and abort from signals and keys only, and
installs those in the main thread alone; a Dask worker runs its cases in another thread. So a
case whose fault is the operator's (``operator_pause``, ``operator_abort``) is stepped tick by
tick through the public controller (:meth:`usoctl.Cut.new_controller`, whose procedure takes
``request_pause``, ``request_resume`` and ``request_abort``) on the ideal robot, with the same
checks as the built-in loop. The loop records the columns the audit reads (the names of the
tick log's: ``t_s``, ``pass``, ``q_cmd_*``, ``q_meas_*``, ``tip_meas_*``) and writes them to
``run/ticks.npz``; the run's own figures come from the controller's result.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..api import Cut
from .cases import Case


def operator_ticks(case: Case, ticks: int, dt: float) -> tuple[int, int, int]:
    """The ticks the operator pauses at, resumes at and aborts at (-1: never)."""
    if case.injection == "operator_pause":
        pause = int(case.operator_at * ticks)
        return pause, pause + max(1, round(case.pause_s / dt)), -1
    if case.injection == "operator_abort":
        return -1, -1, int(case.operator_at * ticks)
    return -1, -1, -1


def _record(
    log: dict[str, list[Any]], t: float, step: Any, q_meas: np.ndarray, tip: np.ndarray
) -> None:
    log["t_s"].append(t)
    log["pass"].append(float(step.pass_index))
    log["q_cmd"].append(step.command.copy())
    log["q_meas"].append(q_meas.copy())
    log["tip_meas"].append(tip)


def run_stepped(cut: Cut, case: Case, folder: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Step the case on the ideal robot with the operator's requests at the case's ticks.

    Returns:
        ``(summary, ticks)``: the run's figures under the summary's names (``completed``,
        ``fault``, ``fault_message``, ``ticks``, the floor figures [mm]) and the recorded
        columns (also written to ``folder/run/ticks.npz``).
    """
    controller = cut.new_controller(realtime=False)
    dt = controller.dt
    ticks = math.ceil(cut.duration_s / dt)
    pause, resume, abort = operator_ticks(case, ticks, dt)
    log: dict[str, list[Any]] = {k: [] for k in ("t_s", "pass", "q_cmd", "q_meas", "tip_meas")}
    q_meas, t = cut.home, 0.0
    while True:
        step = controller.update(q_meas, t)
        if step.ended:
            break
        # The ideal robot goes where it is commanded: the measurement of this command.
        _record(log, step.t, step, step.command, cut.tip_position(step.command))
        if step.tick == pause:
            controller.procedure.request_pause()
        elif step.tick == resume:
            controller.procedure.request_resume()
        elif step.tick == abort:
            controller.procedure.request_abort("injected")
        q_meas, t = step.command.copy(), t + dt
    result = controller.result()
    injected = max(pause, abort)
    summary = {
        "injected_ticks": int(0 <= injected < len(log["t_s"])),
        "completed": result.completed,
        "fault": result.fault.value if result.fault else None,
        "fault_message": result.fault_message,
        "ticks": len(log["t_s"]),
        "floor_violation_mm": result.floor_violation * 1e3,
        "measured_floor_violation_mm": result.measured_floor_violation * 1e3,
        "command_below_floor_mm": result.command_below_floor * 1e3,
        "min_fixture_margin": result.min_margins,
        "deadline_misses": result.deadline_misses,
        "envelope": controller.report,
    }
    columns = _columns(log, len(cut.home))
    (folder / "run").mkdir(parents=True, exist_ok=True)
    np.savez(folder / "run" / "ticks.npz", **columns)  # type: ignore[arg-type]  # stubs: a name
    # is taken for the allow_pickle flag
    return summary, columns


def _columns(log: dict[str, list[Any]], nq: int) -> dict[str, np.ndarray]:
    n = len(log["t_s"])
    q_cmd = np.array(log["q_cmd"]).reshape(n, nq)
    q_meas = np.array(log["q_meas"]).reshape(n, nq)
    tip = np.array(log["tip_meas"]).reshape(n, 3)
    out = {"t_s": np.array(log["t_s"], dtype=float), "pass": np.array(log["pass"], dtype=float)}
    for i in range(nq):
        out[f"q_cmd_{i + 1}"] = q_cmd[:, i]
        out[f"q_meas_{i + 1}"] = q_meas[:, i]
    for j, a in enumerate("xyz"):
        out[f"tip_meas_{a}_m"] = tip[:, j]
    return out
