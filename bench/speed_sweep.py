"""Tracking error vs cutting speed in the realistic simulated cell (issue 6).

Cutting speeds x target depths x seeded trials x deflection compensation, per bench cell
(``robots/bench_cell_default.toml``, ``robots/bench_cell_stress.toml`` or a file), each run
through the real controller and motion code (:func:`usoctl.runtime.cut.build_cut` +
:class:`usoctl.engine.loop.ControlLoop`) on the elastic-joint MuJoCo plant
(:class:`usoctl.sim.elastic_plant.ElasticPlant`). Compensation (``comp`` column):

- ``off``: no compensation; the supervisor guards the measured blade shifted by the deflection
  the springs' torque shows (:class:`usoctl.estimation.deflection_monitor.DeflectionMonitor`,
  the command unshifted);
- ``torque``: :class:`usoctl.estimation.compensation.DeflectionCompensator` (joint torques and
  the nominal stiffness) as ``loop.compensator``;
- ``tracker``: :class:`usoctl.estimation.tracker_fusion.TrackedDeflection` (torques and the
  optical tracker in the loop: :class:`usoctl.sim.tracker.OnlineTracker`, the cell's tracker
  model with its own seed);
- ``identified``: ``torque`` with the stiffness that ``usoctl identify --quick`` identifies on
  the same seed's plant first (:func:`usoctl.testbed.identification.identify_simulated`).

``torque`` and ``tracker`` start from the bench cell's compensation stiffness (``[compensation]
stiffness_nm_rad`` when the file has one, else the nominal ``[joints]`` one). The full sweep runs
every mode and speed in the default cell, and the issue-14 speeds (0.5-3 mm/s) in the stress
cell.

Metrics (:func:`usoctl.analysis.metrics.compute_metrics`, the paper's definitions):
- ``*_true_*``: on the plant's link-side (true) blade tip, every FRI cycle: the controller's
  own error plus the robot's (elasticity, servo, delay);
- ``*_tracked_*``: on the optical tracker's samples of the true tip (rate, latency, noise,
  bias, dropouts, calibration error): what an experiment like the paper's would measure;
- ``floor_violation_cmd_mm``: deepest blade corner of the *commanded* configuration below the
  depth floor; ``floor_violation_true_mm``: the same for the true blade.

Timing: the controller runs at the bench cell's FRI period (default 5 ms: one command per FRI
cycle, ``tick_s`` = period); ``--period-ms 1`` runs the 1 ms variant (delay still in cycles).

    python bench/speed_sweep.py --quick                   # < 1 min: 1, 3 mm/s, 4 mm, default
    python bench/speed_sweep.py --save bench/results/speed_sweep.json --plot speed_sweep.png
    python bench/speed_sweep.py --cell stress --speeds 1,3 --depths 4 --trials 1
    python bench/speed_sweep.py --constraints constraints/sacral_s_curve.toml --quick
    python bench/speed_sweep.py --tables-from docs/speed_sweep.json   # the README's tables

``--constraints SET.toml`` (repeatable) sweeps those constraint sets beside the straight default
(the ``plan`` column): a curved ``[path]`` set is measured along its path
(:func:`usoctl.analysis.metrics.compute_path_metrics`: lateral distance to the closest path
point, depth below the local surface, bins along the arc length), its floor is the local one
and the plant's cutting force acts by the depth below the local surface.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from usoctl.engine.loop import ControlLoop
from usoctl.estimation.tracker_fusion import TrackedDeflection
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut
from usoctl.safety.supervisor import SupervisorLimits
from usoctl.sim import Tracker, resolve_bench_cell
from usoctl.sim.bench_cell import FriSpec
from usoctl.testbed.elastic_robot import (
    below_floor,
    bench_compensator,
    elastic_plant,
    plan_metrics,
    true_blade_metrics,
)
from usoctl.testbed.identification import identify_simulated

SPEEDS = (0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 10.0)
DEPTHS = (4.0, 8.0)
QUICK_SPEEDS = (1.0, 3.0)
#: Compensation modes (module docstring).
MODES = ("off", "torque", "tracker", "identified")
#: The full sweep: cell -> (speeds, modes).
FULL = {
    "default": (SPEEDS, ("off", "torque", "tracker")),
    "stress": ((0.5, 1.0, 2.0, 3.0), MODES),
}
#: Targets: (cell, compensation) -> bound on the true-tip RMSE and on |depth - target| [mm]
#: (issue 6: default cell, torque compensation; issue 14: tracker in the loop, both cells), at
#: speeds <= TARGET_MAX_SPEED; every row also: the true blade at most TARGET_TRUE_FLOOR_MM below
#: the floor, the commanded blade never below its own limit, every run completed.
TARGETS = {("default", "torque"): 0.02, ("default", "tracker"): 0.02, ("stress", "tracker"): 0.03}
TARGET_TRUE_FLOOR_MM, TARGET_MAX_SPEED = 0.02, 3.0

#: The paper's Table I (mean +- std): name -> (target depth, speed, rmse, length, time, depth).
PAPER_TABLE_I = {
    "M1": (4, "1.68 +- 0.15", "1.10 +- 0.26", "97.4 +- 1.2", "58.25 +- 4.86", "7.0 +- 0.8"),
    "M2": (8, "0.91 +- 0.19", "0.93 +- 0.21", "97.9 +- 1.5", "111.50 +- 27.16", "15.9 +- 2.2"),
    "R1": (4, "1", "0.13 +- 0.01", "100.9 +- 0.2", "127.33 +- 1.15", "4.21 +- 0.12"),
    "R2": (4, "2", "0.11 +- 0.04", "101.3 +- 0.2", "64.33 +- 0.58", "4.20 +- 0.16"),
    "R3": (4, "3", "0.10 +- 0.01", "101.6 +- 0.1", "44.33 +- 0.58", "4.20 +- 0.04"),
    "R4": (8, "3", "0.09 +- 0.05", "102.2 +- 0.1", "90.33 +- 0.58", "8.06 +- 0.01"),
}
PAPER_ROW = {(4.0, 1.0): "R1", (4.0, 2.0): "R2", (4.0, 3.0): "R3", (8.0, 3.0): "R4"}

ROW_KEYS = (
    "rmse_true_mm",
    "depth_true_mm",
    "rmse_tracked_mm",
    "depth_tracked_mm",
    "max_depth_true_mm",
    "floor_violation_cmd_mm",
    "floor_violation_true_mm",
    "length_mm",
    "time_s",
)


@dataclasses.dataclass(frozen=True)
class Case:
    cell: str
    speed: float
    depth: float
    seed: int
    compensation: str
    period_ms: float | None
    line_mm: float | None
    constraints: str | None = None


def run_case(case: Case) -> dict:
    """One cut; returns the metrics of the true and the tracked tip."""
    bench = resolve_bench_cell(case.cell)
    if case.period_ms is not None:
        f = bench.fri
        bench = bench.replace(fri=FriSpec(case.period_ms * 1e-3, f.delay_cycles, f.jitter))
    plan = load_plan(case.constraints).with_overrides(
        target_depth_mm=case.depth, cutting_speed_mm_s=case.speed, pass_depth_mm=4.0
    )
    if case.line_mm is not None and plan.path is None:
        direction = (plan.end - plan.entry) / np.linalg.norm(plan.end - plan.entry)
        plan = dataclasses.replace(plan, end=plan.entry + direction * case.line_mm * 1e-3)
    period = bench.fri.period
    setup = build_cut(plan, bench.cell, tick_s=period)
    robot, ctrl = setup.robot, setup.controller
    plant = elastic_plant(bench, setup, case.seed)
    # The supervisor guards the measured blade shifted by the estimate of the deflection, with
    # the cell's thresholds. Its blade force limit is off: the sweep measures tracking under
    # the load (the stress cell's forces, up to ~64 N, are above the default limit, which
    # would retract the blade).
    limits = dataclasses.replace(SupervisorLimits.from_cell(bench.cell), blade_force=math.inf)
    max_comp = limits.max_compensation
    loop = ControlLoop(robot, ctrl, plant, setup.program, log=None, limits=limits)
    stiffness = bench.compensation_stiffness
    if case.compensation == "identified":
        identified = identify_simulated(bench, case.seed, plan, quick=True)
        stiffness = identified.run.fit.stiffness
    if case.compensation not in MODES:
        raise ValueError(f"compensation {case.compensation!r} not in {MODES}")
    kind = "torque" if case.compensation == "identified" else case.compensation
    comp = bench_compensator(kind, bench, setup, plant, limits, case.seed, stiffness)
    loop.compensator = comp
    t0 = time.perf_counter()
    result = loop.run(bench.cell.home)
    wall = time.perf_counter() - t0
    h = plant.history()
    true = true_blade_metrics(setup, plant)
    tracker = Tracker(bench.tracker, bench.calibration, plan.entry, seed=case.seed)
    t_del, _, p_tr = tracker.track(h["t"], h["tip"], h["rot"])
    tracked = plan_metrics(plan, t_del, p_tr)  # a curved plan: along its path
    cmd_worst, true_worst = below_floor(setup, plant)
    force = np.linalg.norm(h["force"], axis=1)
    return {
        "case": dataclasses.asdict(case),
        "completed": bool(result.completed),
        "fault": result.fault.value if result.fault else None,
        "fault_message": result.fault_message,
        "fault_phase": result.fault_phase.name.lower() if result.fault_phase else None,
        "rmse_true_mm": true.rmse_mm,
        "depth_true_mm": true.depth_mm,
        "max_depth_true_mm": true.max_depth_mm,
        "max_lateral_true_mm": true.max_lateral_mm,
        "rmse_tracked_mm": tracked.rmse_mm,
        "depth_tracked_mm": tracked.depth_mm,
        "floor_violation_cmd_mm": cmd_worst * 1e3,
        "floor_violation_true_mm": true_worst * 1e3,
        "length_mm": true.length_mm,
        "time_s": true.time_s,
        "max_force_n": float(force.max()) if force.size else 0.0,
        "ticks": result.ticks,
        "wall_s": wall,
        "true_stiffness_nm_rad": plant.k.tolist(),
        "compensation_stiffness_nm_rad": stiffness.tolist(),
        "max_compensation_mm": max_comp * 1e3,
        "cmd_within_limit": bool(
            cmd_worst <= (1e-9 if case.compensation == "off" else max_comp + 1e-9)
        ),
        "tracker": _tracker_stats(comp),
    }


def _tracker_stats(comp) -> dict | None:
    """The tracker-in-the-loop filter's counters and what it identified."""
    return comp.report() if isinstance(comp, TrackedDeflection) else None


def _nanmean(values):
    a = np.array([np.nan if v is None else v for v in values], dtype=float)
    return float(np.nanmean(a)) if np.any(np.isfinite(a)) else math.nan


def _nanstd(values):
    a = np.array([np.nan if v is None else v for v in values], dtype=float)
    a = a[np.isfinite(a)]
    return float(np.std(a, ddof=1)) if a.size > 1 else 0.0


def aggregate(results: list[dict]) -> list[dict]:
    """Rows per (plan, cell, compensation, depth, speed): the metrics' mean and std over the
    completed runs (over every run when none completed: how far they got); the floor
    violations, the force and the commanded blade's limit over every run."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        c = r["case"]
        key = (_plan_name(c.get("constraints")), c["cell"], c["compensation"], c["depth"])
        groups.setdefault((*key, c["speed"]), []).append(r)
    rows = []
    for (plan_name, cell, comp, depth, speed), rs in sorted(groups.items()):
        row = {
            "plan": plan_name,
            "speed_mm_s": speed,
            "target_depth_mm": depth,
            "cell": cell,
            "compensation": comp,
            "trials": len(rs),
            "completed": sum(r["completed"] for r in rs),
            "faults": sorted({r["fault_message"] for r in rs if r["fault"]}),
        }
        done = [r for r in rs if r["completed"]] or rs
        for k in ROW_KEYS:
            vals = [r[k] for r in done]
            row[k] = _nanmean(vals)
            row[k + "_std"] = _nanstd(vals)
        row["floor_violation_cmd_mm"] = max(r["floor_violation_cmd_mm"] for r in rs)
        row["floor_violation_true_mm"] = max(r["floor_violation_true_mm"] for r in rs)
        row["max_force_n"] = max(r["max_force_n"] for r in rs)
        row["cmd_within_limit"] = all(r["cmd_within_limit"] for r in rs)
        rows.append(row)
    return rows


def _plan_name(constraints: str | None) -> str:
    """The ``plan`` column: the set's file stem (the default: ``sacral_transverse``)."""
    return Path(constraints).stem if constraints else "sacral_transverse"


def _f(v, fmt="{:.3f}"):
    return "nan" if v is None or not math.isfinite(v) else fmt.format(v)


def target_check(row: dict) -> tuple[bool, str] | None:
    """The target of a row (:data:`TARGETS`, <= 3 mm/s, the straight plan), else ``None``."""
    bound = TARGETS.get((row["cell"], row["compensation"]))
    if bound is None:
        return None
    if row.get("plan", "sacral_transverse") != "sacral_transverse":
        return None
    if row["speed_mm_s"] > TARGET_MAX_SPEED:
        return None
    ok_r = row["rmse_true_mm"] <= bound
    ok_d = abs(row["depth_true_mm"] - row["target_depth_mm"]) <= bound
    ok_c = row["cmd_within_limit"]
    ok_t = row["floor_violation_true_mm"] <= TARGET_TRUE_FLOOR_MM
    ok_run = row["completed"] == row["trials"]
    fails = [
        n
        for n, ok in (
            ("rmse", ok_r),
            ("depth", ok_d),
            ("cmd limit", ok_c),
            ("true floor", ok_t),
            ("completed", ok_run),
        )
        if not ok
    ]
    return (not fails, "yes" if not fails else "NO (" + ", ".join(fails) + ")")


def markdown(rows: list[dict]) -> str:
    out = ["Paper, Table I (tracked, mean +- std):", ""]
    out.append(
        "| row | target (mm) | speed (mm/s) | RMSE (mm) | length (mm) | time (s) | depth (mm) |"
    )
    out.append("|---|---|---|---|---|---|---|")
    for name, (d, s, r, ln, t, dep) in PAPER_TABLE_I.items():
        out.append(f"| {name} | {d} | {s} | {r} | {ln} | {t} | {dep} |")
    out += [
        "",
        "This bench (mean over the completed trials, over every trial when none completed;"
        " *true* = link-side blade tip, *tracked* = tracker model; floor violations are the"
        " worst over every trial):",
        "",
    ]
    out.append(
        "| plan | cell | comp | target (mm) | speed (mm/s) | paper row | paper RMSE / depth"
        " | trials | RMSE true (mm) | depth true (mm) | max depth true (mm) | RMSE tracked (mm)"
        " | depth tracked (mm) | floor viol. cmd (mm) | floor viol. true (mm) | length (mm)"
        " | time (s) | target met |"
    )
    out.append("|" + "---|" * 18)
    for r in rows:
        key = (r["target_depth_mm"], r["speed_mm_s"])
        paper = PAPER_ROW.get(key, "") if r["plan"] == "sacral_transverse" else ""
        pv = f"{PAPER_TABLE_I[paper][2]} / {PAPER_TABLE_I[paper][5]}" if paper else ""
        chk = target_check(r)
        trials = f"{r['completed']}/{r['trials']}"
        out.append(
            f"| {r['plan']} | {r['cell']} | {r['compensation']} | {r['target_depth_mm']:g} | "
            f"{r['speed_mm_s']:g} | {paper} | {pv} | {trials} | "
            f"{_f(r['rmse_true_mm'], '{:.4f}')} | {_f(r['depth_true_mm'], '{:.4f}')} | "
            f"{_f(r['max_depth_true_mm'])} | {_f(r['rmse_tracked_mm'])} | "
            f"{_f(r['depth_tracked_mm'])} | {_f(r['floor_violation_cmd_mm'], '{:.4f}')} | "
            f"{_f(r['floor_violation_true_mm'], '{:.4f}')} | {_f(r['length_mm'], '{:.1f}')} | "
            f"{_f(r['time_s'], '{:.1f}')} | {chk[1] if chk else '-'} |"
        )
    return "\n".join(out)


#: The README's order of (cell, compensation) under each paper row.
README_ORDER = (
    ("default", "off"),
    ("default", "torque"),
    ("default", "tracker"),
    ("stress", "off"),
    ("stress", "torque"),
    ("stress", "identified"),
    ("stress", "tracker"),
)
#: The words for a phase a run stopped in.
PHASE_WORDS = {"approach": "the approach", "insert": "the insertion", "cut": "the cut"}


def _stopped(runs: list[dict], cell: str, comp: str, depth: float, speed: float) -> str:
    """Where and why the runs of a row stopped (each distinct message once)."""
    texts: list[str] = []
    for r in runs:
        c = r["case"]
        if r["completed"] or (c["cell"], c["compensation"], c["depth"], c["speed"]) != (
            cell,
            comp,
            depth,
            speed,
        ):
            continue
        phase = r.get("fault_phase")
        if phase is None:  # a file from before the phase was saved: by the length cut
            phase = "cut" if r["length_mm"] > 0.5 else "insert"
        where = PHASE_WORDS.get(phase, f"the {phase}")
        message = r["fault_message"].removeprefix("the ").replace(" is ", " ", 1)
        text = f"stopped in {where}: {message}"
        if text not in texts:
            texts.append(text)
    return "; ".join(texts)


def beside_table_i(rows: list[dict], runs: list[dict]) -> str:
    """The README's table: the paper's rows R1-R4 beside this sweep's for each cell and mode
    (the straight plan)."""
    by_key = {
        (r["cell"], r["compensation"], r["target_depth_mm"], r["speed_mm_s"]): r
        for r in rows
        if r["plan"] == "sacral_transverse"
    }
    out = [
        "| row | target (mm) | speed (mm/s) | paper: RMSE (mm) | paper: length (mm) | paper: time"
        " (s) | paper: depth (mm) | cell, comp | runs completed | RMSE tracked (mm) | depth"
        " tracked (mm) | RMSE true (mm) | depth true (mm) | true below floor (mm) | cmd below"
        " floor (mm) | length (mm) | time (s) |",
        "|" + "---|" * 17,
    ]
    for name, (depth, speed, rmse, length, time_s, paper_depth) in PAPER_TABLE_I.items():
        if not name.startswith("R"):
            continue
        first = True
        for cell, comp in README_ORDER:
            r = by_key.get((cell, comp, float(depth), float(speed)))
            if r is None:
                continue
            head = (
                f"| {name} | {depth:g} | {speed} | {rmse} | {length} | {time_s} | {paper_depth} |"
                if first
                else "| | | | | | | |"
            )
            first = False
            label = f" {cell}, {comp} | {r['completed']}/{r['trials']} |"
            floors = f" {r['floor_violation_true_mm']:.4f} | {r['floor_violation_cmd_mm']:.4f} |"
            if r["completed"]:
                out.append(
                    head
                    + label
                    + f" {r['rmse_tracked_mm']:.3f} +- {r['rmse_tracked_mm_std']:.3f} |"
                    f" {r['depth_tracked_mm']:.3f} +- {r['depth_tracked_mm_std']:.3f} |"
                    f" {r['rmse_true_mm']:.4f} | {r['depth_true_mm']:.3f} |"
                    + floors
                    + f" {r['length_mm']:.1f} | {r['time_s']:.1f} |"
                )
            else:
                stopped = _stopped(runs, cell, comp, float(depth), float(speed))
                out.append(head + label + f" ({stopped}) | | | |" + floors + " | |")
    return "\n".join(out)


def speed_curve(rows: list[dict]) -> str:
    """The README's curve: true RMSE / mean depth at every speed, per cell, mode and depth."""
    rows = [r for r in rows if r["plan"] == "sacral_transverse"]
    by_key = {
        (r["cell"], r["compensation"], r["target_depth_mm"], r["speed_mm_s"]): r for r in rows
    }
    speeds = sorted({r["speed_mm_s"] for r in rows})
    depths = sorted({r["target_depth_mm"] for r in rows})
    out = [
        "| cell, comp, target | " + " | ".join(f"{s:g} mm/s" for s in speeds) + " |",
        "|---|" + "---|" * len(speeds),
    ]
    for cell, comp in README_ORDER:
        for depth in depths:
            cells = []
            for s in speeds:
                r = by_key.get((cell, comp, depth, s))
                if r is None:
                    cells.append("")
                elif not r["completed"]:
                    cells.append("stopped")
                else:
                    text = f"{r['rmse_true_mm']:.4f} / {r['depth_true_mm']:.3f}"
                    if r["completed"] < r["trials"]:
                        text += f" ({r['completed']}/{r['trials']} completed)"
                    cells.append(text)
            if any(cells):
                out.append(f"| {cell}, {comp}, {depth:g} mm | " + " | ".join(cells) + " |")
    return "\n".join(out)


def plot(rows: list[dict], path: Path) -> None:
    """RMSE and depth error of the true tip vs speed, a line per (plan, cell, compensation,
    depth); rows whose every run stopped are left out (said in the legend), points where only
    some completed are hollow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5))
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["plan"], r["cell"], r["compensation"], r["target_depth_mm"])
        groups.setdefault(key, []).append(r)
    colors = plt.get_cmap("tab10")
    pairs = sorted({(k[1], k[2]) for k in groups})
    stopped = []
    for (plan_name, cell, comp, depth), rs in sorted(groups.items()):
        rs = sorted((r for r in rs if r["completed"] > 0), key=lambda r: r["speed_mm_s"])
        if not rs:
            stopped.append(f"{cell} {comp} {depth:g} mm")
            continue
        color = colors(pairs.index((cell, comp)) % 10)
        style = "-" if depth == 4.0 else "--"
        marker = {"off": "s", "torque": "o", "tracker": "^", "identified": "D"}.get(comp, "x")
        plan_tag = "" if plan_name == "sacral_transverse" else f"{plan_name}, "
        label = f"{plan_tag}{cell}, {comp}, {depth:g} mm"
        v = [r["speed_mm_s"] for r in rs]
        face = [color if r["completed"] == r["trials"] else "none" for r in rs]
        for ax, y in (
            (ax1, [r["rmse_true_mm"] for r in rs]),
            (ax2, [r["depth_true_mm"] - depth for r in rs]),
        ):
            ax.plot(v, y, style, color=color, label=label)
            ax.scatter(v, y, marker=marker, facecolors=face, edgecolors=color, zorder=3)
    for bound in sorted(set(TARGETS.values())):
        ax1.axhline(bound, color="k", lw=0.8, ls=":")
        ax2.axhline(bound, color="k", lw=0.8, ls=":")
        ax2.axhline(-bound, color="k", lw=0.8, ls=":")
    ax1.axhline(0.11, color="r", lw=0.8, ls=":", label="paper 0.11 mm (tracked)")
    ax1.set(xlabel="cutting speed (mm/s)", ylabel="true-tip RMSE (mm)", yscale="log")
    ax2.set(xlabel="cutting speed (mm/s)", ylabel="true depth - target (mm)")
    title = "targets dotted; hollow: some runs stopped"
    if stopped:
        title += "; every run stopped: " + ", ".join(stopped)
    ax1.legend(fontsize=7)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    fig.suptitle("Elastic-joint cell: error and depth vs cutting speed\n" + title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


class Progress:
    def __init__(self, total: int):
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.show(None)

    def show(self, last: dict | None) -> None:
        width = 30
        fill = int(width * self.done / max(self.total, 1))
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else float("nan")
        what = ""
        if last is not None:
            c = last["case"]
            what = (
                f" {c['cell']} {c['speed']:g} mm/s {c['depth']:g} mm comp "
                f"{c['compensation']}: {last['rmse_true_mm']:.4f} mm"
            )
        sys.stderr.write(
            f"\r[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} "
            f"{el:5.0f} s (eta {eta:4.0f} s){what}\033[K"
        )
        sys.stderr.flush()

    def step(self, result: dict) -> None:
        self.done += 1
        self.show(result)
        if self.done == self.total:
            sys.stderr.write("\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", action="append", help="default|stress|FILE (repeatable)")
    ap.add_argument("--speeds", help="comma-separated cutting speeds [mm/s]")
    ap.add_argument("--depths", help="comma-separated target depths [mm]")
    ap.add_argument("--trials", type=int, help="seeded trials per case")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument(
        "--compensation",
        default="all",
        help=f"comma-separated modes of {', '.join(MODES)} (default: all)",
    )
    ap.add_argument("--period-ms", type=float, help="override the FRI period (e.g. 1)")
    ap.add_argument("--line-mm", type=float, help="shorter line (default: the plan's 100 mm)")
    ap.add_argument(
        "--constraints",
        action="append",
        metavar="SET.toml",
        help="also sweep this constraint set (repeatable; a curved [path] set: path metrics)",
    )
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--quick", action="store_true", help="1 and 3 mm/s, 4 mm, default, 1 trial")
    ap.add_argument("--smoke", action="store_true", help="tiny test run: 3 mm/s, 10 mm line")
    ap.add_argument("--save", type=Path, help="write the JSON here")
    ap.add_argument("--plot", type=Path, help="write the PNG here")
    ap.add_argument("--markdown", type=Path, help="write the markdown tables here")
    ap.add_argument(
        "--tables-from",
        type=Path,
        metavar="JSON",
        help="print the README's tables of a saved sweep (--save) and exit",
    )
    args = ap.parse_args(argv)
    if args.tables_from:
        saved = json.loads(args.tables_from.read_text())
        print(readme_tables(saved["rows"], saved["runs"]))
        return 0

    full = not (args.smoke or args.quick)
    if args.smoke:
        speeds, depths, trials, cells, line = (3.0,), (4.0,), 1, ["default"], 10.0
    elif args.quick:
        speeds, depths, trials, cells, line = QUICK_SPEEDS, (4.0,), 1, ["default"], None
    else:
        speeds, depths, trials, cells, line = SPEEDS, DEPTHS, 2, ["default", "stress"], None
    if args.depths:
        depths = tuple(float(s) for s in args.depths.split(","))
    if args.trials:
        trials = args.trials
    if args.cell:
        cells = args.cell
    if args.line_mm:
        line = args.line_mm
    comps = None if args.compensation == "all" else tuple(args.compensation.split(","))
    bad_modes = [m for m in comps or () if m not in MODES]
    if bad_modes:
        ap.error(f"--compensation {args.compensation!r}: {bad_modes} not in {', '.join(MODES)}")
    for c in cells:
        resolve_bench_cell(c)  # fail early on a bad cell

    def grid(cell: str) -> tuple[tuple[float, ...], tuple[str, ...]]:
        """The speeds and modes of a cell: the full sweep's per cell, else the run's."""
        cell_speeds, cell_modes = FULL.get(cell, (SPEEDS, MODES)) if full else (speeds, MODES[:3])
        if args.speeds:
            cell_speeds = tuple(float(s) for s in args.speeds.split(","))
        return cell_speeds, comps or cell_modes

    sets: list[str | None] = [None]
    for name in args.constraints or []:
        load_plan(name)  # fail early on a bad set
        sets.append(str(Path(name).resolve()))
    cases = [
        Case(c, s, d, args.seed + k, comp, args.period_ms, line, constraints)
        for constraints in sets
        for c in cells
        for d in depths
        for s in grid(c)[0]
        for comp in grid(c)[1]
        for k in range(trials)
    ]
    # Longest runs first so that the pool ends together.
    cases.sort(key=lambda c: -(c.depth / c.speed))
    shape = "; ".join(
        f"{c}: {len(depths)} depths x {len(grid(c)[0])} speeds x {len(grid(c)[1])} modes"
        for c in cells
    )
    print(
        f"speed sweep: {len(cases)} runs ({shape}; x {trials} trials), {args.jobs} jobs"
        + (f", SHORT line of {line:g} mm (time budget)" if line else ""),
        flush=True,
    )
    t0 = time.perf_counter()
    progress = Progress(len(cases))
    results = []
    if args.jobs > 1 and len(cases) > 1:
        with mp.get_context("spawn").Pool(args.jobs) as pool:
            for r in pool.imap_unordered(run_case, cases):
                results.append(r)
                progress.step(r)
    else:
        for case in cases:
            r = run_case(case)
            results.append(r)
            progress.step(r)
    wall = time.perf_counter() - t0
    rows = aggregate(results)
    table = markdown(rows)
    print(table)
    print()
    bad = [r for r in results if not r["completed"]]
    for r in bad:
        print(f"NOT COMPLETED: {r['case']}: {r['fault']}: {r['fault_message']}")
    checks = [target_check(r) for r in rows]
    checked = [c for c in checks if c is not None]
    if checked:
        met = all(ok for ok, _ in checked)
        print(
            f"Targets (<= {TARGET_MAX_SPEED:g} mm/s; true RMSE and |depth - target| <= "
            + ", ".join(f"{b} mm ({c}, {m})" for (c, m), b in TARGETS.items())
            + f"; commanded blade never below its limit, true blade <= {TARGET_TRUE_FLOOR_MM} mm"
            " below the floor, every run completed): "
            f"{'MET' if met else 'NOT MET'} ({sum(ok for ok, _ in checked)}/{len(checked)} rows)"
        )
    periods = {c.period_ms for c in cases}
    print(
        f"controller tick = FRI period ({', '.join(str(p or 'cell') for p in periods)} ms); "
        f"wall time {wall:.1f} s"
    )
    cells_info = {c: resolve_bench_cell(c).to_dict() for c in cells}
    if args.save:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        doc = {
            "rows": rows,
            "cells": cells_info,
            "runs": results,
            "meta": {
                "argv": sys.argv[1:] if argv is None else list(argv),
                "wall_s": wall,
                "line_mm": line,
                "period_ms_override": args.period_ms,
                "tick_s": "FRI period of the cell",
                "machine": platform.platform(),
                "cpus": os.cpu_count(),
            },
        }
        args.save.write_text(json.dumps(_clean(doc), indent=1, allow_nan=False))
        print(f"wrote {args.save}")
    if args.plot:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot(rows, args.plot)
        print(f"wrote {args.plot}")
    if args.markdown:
        args.markdown.write_text(readme_tables(rows, results) + "\n\n" + table + "\n")
    return 0


def readme_tables(rows: list[dict], runs: list[dict]) -> str:
    """The README's two tables of a sweep: beside the paper's Table I, and the speed curve."""
    return beside_table_i(rows, runs) + "\n\n" + speed_curve(rows)


def _clean(o):
    """JSON-able copy: NaN/inf become None, numpy scalars Python numbers."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o


if __name__ == "__main__":
    sys.exit(main())
