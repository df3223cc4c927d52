"""One study case, start to finish, through the public API: plan, cell, faults, run, audit.

:func:`run_case` writes the case's plan as a constraint set, builds it with
:meth:`usoctl.Cut.from_plan`, runs it with :meth:`usoctl.Cut.run` on the case's robot (the
kinematic plant, or the bench cell's elastic plant with its tracker) with the case's faults
injected, writes its tick log, audits the log (:mod:`usoctl.study.audit`) and returns the
case's row of the results table. Everything but the columns of :data:`TIMING_COLUMNS` is a
function of (seed, index).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.metrics import compute_path_metrics
from ..api import (
    CellSpec,
    Cut,
    DeflectionMonitor,
    Plan,
    RobotDriver,
    RunOutcome,
    TrackedDeflection,
    UsoctlError,
    load_cell,
    load_plan,
    read_log,
)
from ..sim.bench_cell import BenchCell, resolve_bench_cell
from ..sim.elastic_plant import ElasticPlant
from ..sim.tracker import OnlineTracker, Tracker
from . import audit
from .cases import Case, draw_case, plan_text
from .faults import FaultyDriver, late_tick_hook
from .spec import OPERATOR_FAULTS, Study
from .stepped import run_stepped

#: Columns that depend on the machine's timing, not only on (seed, index): left out when two
#: tables are compared.
TIMING_COLUMNS = ("wall_s", "cpu_s", "deadline_misses", "worker")
#: The outcome columns of a row, after the case's own (:class:`usoctl.study.cases.Case`).
OUTCOME_COLUMNS = (
    "status",
    "tolerance_breaches",
    "fault",
    "reason",
    "message",
    "ticks",
    "duration_s",
    "injected_ticks",
    "rmse_mm",
    "depth_mm",
    "max_depth_mm",
    "length_mm",
    "depth_error_mm",
    "true_rmse_mm",
    "true_depth_mm",
    "true_max_depth_mm",
    "true_depth_error_mm",
    "floor_violation_mm",
    "measured_floor_violation_mm",
    "command_below_floor_mm",
    "min_floor_margin_mm",
)
#: The audit's columns (:func:`usoctl.study.audit.audit_log`), then the comparison's.
AUDIT_COLUMNS = (
    "audit_ticks",
    *(
        f"{what}_{kind}_{blade}{unit}"
        for blade in ("cmd", "true", "sim")
        for kind in audit.KINDS
        for what, unit in (("audit", "_mm"), ("violation", ""))
    ),
    "audit_agrees",
    "disagreement",
)


def columns() -> tuple[str, ...]:
    """Every column of a row, in table order."""
    case = tuple(f.name for f in dataclasses.fields(Case))
    return (*case, *OUTCOME_COLUMNS, *AUDIT_COLUMNS, *TIMING_COLUMNS)


def _bench(study: Study, case: Case) -> BenchCell:
    """The study's bench cell with the case's stiffness error, tracker, calibration error,
    stiff spot and the study's tick as its FRI period."""
    bench = resolve_bench_cell(study.cell.bench_cell)
    cutting = bench.cutting
    if case.injection == "stiff_spot":
        cutting = dataclasses.replace(
            cutting, spike_gain=case.stiff_gain, spike_rate=2.0, spike_duration=0.1
        )
    return bench.replace(
        fri=dataclasses.replace(bench.fri, period=study.tick_s),
        joints=dataclasses.replace(bench.joints, stiffness_spread=case.stiffness_error),
        tracker=dataclasses.replace(
            bench.tracker, noise=case.tracker_noise_mm * 1e-3, dropout=case.tracker_dropout
        ),
        calibration=dataclasses.replace(
            bench.calibration,
            tip_offset=case.calibration_mm * 1e-3,
            base_translation=case.calibration_mm * 1e-3,
        ),
        cutting=cutting,
    )


def _metrics(plan: Plan, t_s: np.ndarray, tip_m: np.ndarray) -> dict[str, float | None]:
    """rmse, depth, max depth [mm] of tip samples against the plan."""
    m = compute_path_metrics(t_s, tip_m * 1e3, plan.cut_path, plan.target_depth * 1e3)
    d = m.to_dict()
    return {k: d.get(k) for k in ("rmse_mm", "depth_mm", "max_depth_mm")}


def _sim_blade(plan: Plan, cell: CellSpec, plant: ElasticPlant) -> dict[str, Any]:
    """The simulator's own true blade (the plant's link side, every tick): its metrics and
    its audit against the plan, with the measured thresholds."""
    h = plant.history()
    poses = np.tile(np.eye(4), (len(h["t"]), 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = h["rot"], h["tip"]
    out = audit.audit_poses(plan, cell, poses, "sim")
    m = _metrics(plan, h["t"], h["tip"])
    out.update(
        true_rmse_mm=m["rmse_mm"], true_depth_mm=m["depth_mm"], true_max_depth_mm=m["max_depth_mm"]
    )
    return out


def _reason(summary: dict[str, Any]) -> str:
    """A short reason of a refusal before motion (for the report's grouping)."""
    if summary.get("fault") == "plan_refused":
        refusal = str((summary.get("envelope") or {}).get("refusal") or "")
        words = [w for w in refusal.replace(":", " ").split() if not any(c.isdigit() for c in w)]
        return "plan_refused: " + " ".join(words[:8])
    return str(summary.get("fault") or "")


def _build(study: Study, case: Case, folder: Path) -> tuple[Cut, BenchCell | None]:
    path = folder / "plan.toml"
    path.write_text(plan_text(case))
    bench = _bench(study, case) if case.cell == "elastic" else None
    cell = bench.cell if bench is not None else load_cell()
    plan = load_plan(path)
    # The compiled tick, as usoctl run's default (Cut's own default is the reference tick).
    return Cut.from_plan(plan, cell, tick_s=study.tick_s, backend="compiled"), bench


def _run(cut: Cut, case: Case, bench: BenchCell | None, log: Path) -> tuple[RunOutcome, Any]:
    """Run the case on its robot; returns the outcome and the elastic plant (or None)."""
    ticks = math.ceil(cut.duration_s / cut.tick_s)
    plant: ElasticPlant | None = None
    compensator: TrackedDeflection | DeflectionMonitor | None = None
    robot: RobotDriver
    if bench is not None:
        plan = cut.plan
        assert plan.tool is not None  # a loaded plan has its tool
        plant = elastic = ElasticPlant(
            bench, plan.tool, plan.plan_frame, path=plan.path, seed=case.plant_seed
        )
        stiffness = bench.compensation_stiffness
        if case.compensation == "tracker":
            tracker = Tracker(
                bench.tracker, bench.calibration, plan.entry, seed=case.plant_seed + 1
            )
            source = OnlineTracker(tracker, lambda: elastic.t, elastic.true_tip)
            compensator = cut.tracked_deflection(source, stiffness)
        else:
            compensator = cut.deflection_monitor(stiffness)
        robot = plant
    else:
        robot = cut.driver("kinematic")
    driver = FaultyDriver(robot, case, ticks)
    on_tick, _ = late_tick_hook(case, ticks)
    outcome = cut.run(driver, log=log, on_tick=on_tick, compensator=compensator)
    return outcome, (plant, driver)


def _execute(
    cut: Cut, case: Case, bench: BenchCell | None, folder: Path
) -> tuple[bool, dict[str, Any], dict[str, np.ndarray], ElasticPlant | None]:
    """Run the case: with :meth:`usoctl.Cut.run` (its tick log in ``folder/run``), or stepped
    from the study's loop for an operator's fault (:mod:`usoctl.study.stepped`).

    Returns:
        (completed, the summary, the tick log's columns, the elastic plant or ``None``).
    """
    if case.injection in OPERATOR_FAULTS:
        summary, ticks = run_stepped(cut, case, folder)
        if summary["fault"] != "plan_refused":
            tip = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"])
            summary.update(_metrics(cut.plan, ticks["t_s"], tip))
        return bool(summary["completed"]), summary, ticks, None
    outcome, (plant, driver) = _run(cut, case, bench, folder / "run")
    summary = dict(outcome.summary, injected_ticks=driver.injected)
    return outcome.completed, summary, read_log(folder / "run"), plant


def _outcome_columns(cut: Cut, completed: bool, s: dict[str, Any]) -> dict[str, Any]:
    depth = cut.plan.target_depth * 1e3
    margins = s.get("min_fixture_margin") or {}
    floor = [v for k, v in margins.items() if k == "depth_floor"]
    refused = s.get("fault") in ("plan_refused", "timing_preflight")
    row: dict[str, Any] = {
        "status": "completed" if completed else ("refused" if refused else "fault"),
        # The tolerances a blade left within the supervisor's allowance (the run's summary:
        # "completed" with any is "completed out of tolerance"), as "concern (blade)" words.
        "tolerance_breaches": "; ".join(
            f"{b['concern']} ({b['blade']})" for b in s.get("tolerance_breaches") or []
        ),
        "fault": s.get("fault"),
        "reason": _reason(s) if refused else (s.get("fault") or ""),
        "message": str(s.get("fault_message") or "")[:300],
        "ticks": s.get("ticks"),
        "duration_s": cut.duration_s,
        "rmse_mm": s.get("rmse_mm"),
        "depth_mm": s.get("depth_mm"),
        "max_depth_mm": s.get("max_depth_mm"),
        "length_mm": s.get("length_mm"),
        "floor_violation_mm": s.get("floor_violation_mm"),
        "measured_floor_violation_mm": s.get("measured_floor_violation_mm"),
        "command_below_floor_mm": s.get("command_below_floor_mm"),
        "min_floor_margin_mm": min(floor) * 1e3 if floor else None,
        "deadline_misses": s.get("deadline_misses"),
    }
    if row["depth_mm"] is not None:
        row["depth_error_mm"] = row["depth_mm"] - depth
    return row


def run_case(
    study: Study, index: int, folder: str | Path, keep_log: bool = False
) -> dict[str, Any]:
    """Run case ``index`` of ``study`` in ``folder`` (its plan and run log go there).

    Args:
        study: The study.
        index: The case (0 <= index < runs).
        folder: The case's folder (created; removed after the audit unless ``keep_log``).
        keep_log: Keep the plan, the tick log and the summary.

    Returns:
        The case's row (:func:`columns`; a column the case has no value for is ``None``).
        ``status``: ``completed``, ``fault`` (the supervisor stopped it), ``refused`` (before
        motion), ``invalid`` (the drawn plan was refused by the plan's loader) or ``error``
        (an exception out of the run: a bug, reported in ``message``).
    """
    started, cpu = time.perf_counter(), time.process_time()
    case = draw_case(study, index)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    row: dict[str, Any] = dict.fromkeys(columns())
    row.update(case.to_dict())
    try:
        try:
            cut, bench = _build(study, case, folder)
        except UsoctlError as e:
            key = getattr(e, "key", None)
            text = str(e).replace(str(folder / "plan.toml"), "plan.toml")
            row.update(
                status="invalid",
                reason=f"invalid plan: {key or type(e).__name__}",
                message=text[:300],
            )
            return row
        try:
            completed, summary, ticks, plant = _execute(cut, case, bench, folder)
        except Exception as e:  # a bug must not end a campaign: the case's row says it
            row.update(
                status="error",
                reason=f"error: {type(e).__name__}",
                message=f"{type(e).__name__}: {e}"[:300],
            )
            return row
        row.update(_outcome_columns(cut, completed, summary))
        row["injected_ticks"] = summary["injected_ticks"]
        compensated = case.cell == "elastic" and case.compensation == "tracker"
        found = audit.audit_ticks(cut.plan, cut.cell, ticks, compensated)
        row.update(found)
        if plant is not None and row["status"] != "refused":
            row.update(_sim_blade(cut.plan, cut.cell, plant))
        elif row["status"] != "refused":
            row.update(
                true_rmse_mm=row["rmse_mm"],
                true_depth_mm=row["depth_mm"],
                true_max_depth_mm=row["max_depth_mm"],
            )
        if row["true_depth_mm"] is not None:
            row["true_depth_error_mm"] = row["true_depth_mm"] - cut.plan.target_depth * 1e3
        disagreements = audit.compare(found, summary, compensated)
        row.update(audit_agrees=not disagreements, disagreement="; ".join(disagreements))
        return row
    finally:
        row["wall_s"] = time.perf_counter() - started
        row["cpu_s"] = time.process_time() - cpu  # of the whole process (every thread)
        if not keep_log:
            shutil.rmtree(folder, ignore_errors=True)


def reproduce_case(study: Study, index: int, folder: str | Path) -> dict[str, Any]:
    """Rerun case ``index`` into ``folder`` and keep everything: ``plan.toml``, the run log
    (``run/``), ``row.json`` (the row, as the study's table has it) and the side and top views
    of the measured tip (``case_side.png``, ``case_top.png``).

    Returns:
        The case's row.
    """
    import json

    from ..analysis.plots import plot_trial

    folder = Path(folder)
    row = run_case(study, index, folder, keep_log=True)
    (folder / "row.json").write_text(json.dumps(row, indent=1, default=str))
    run = folder / "run"
    if row["status"] in ("completed", "fault"):
        plan = load_plan(folder / "plan.toml")
        if (run / "ticks.json").is_file():
            ticks = read_log(run)
        else:  # stepped from the study's loop (an operator's fault)
            with np.load(run / "ticks.npz") as saved:
                ticks = dict(saved)
        tip_mm = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
        frame = plan.plan_frame.copy()
        frame[:3, 3] *= 1e3
        depth = plan.target_depth * 1e3
        metrics = compute_path_metrics(ticks["t_s"], tip_mm, plan.cut_path, depth)
        plot_trial(
            ticks["t_s"],
            tip_mm,
            frame,
            metrics,
            folder,
            name="case",
            tolerance_mm=plan.tolerances.lateral * 1e3,
            floor_mm=plan.floor_depth * 1e3,
            path=plan.path,
        )
    return row
