"""Workspace map: where the cell can cut, by the envelope preflight and by kinematic runs.

A grid of entry points (x, y in the robot base frame around the default plan's entry, at its
surface height, its normal) times line directions in the surface plane (angle from the base
x axis), each a SHORT plan (12 mm line, 1 mm deep in one pass, fast speeds: approach 50,
insertion 5, cutting 10, retraction 20 mm/s, 500 mm/s^2, 5000 mm/s^3) so that one plan takes a
second or two, at a coarse control tick (``--tick-ms``, default 4 ms). For each plan:

1. :func:`usoctl.runtime.envelope.plan_envelope` (tried with the blade turned when refused;
   timed with ``time.perf_counter_ns``): accepted or refused, and why;
2. for each accepted plan (or every ``--complete-every`` N-th one) the cut on the kinematic
   robot through :func:`usoctl.runtime.run.run_cut` (which rehearses the plan once more) into a
   temporary log folder: whether it completed; from the tick log
   (:func:`usoctl.records.runlog.read_log`) the deepest violation of any fixture, the most
   negative ``margin_<fixture>`` value (m, or sin for the orientation fixture) or
   ``floor_margin_meas_m`` (0 if none negative); the summary's ``floor_violation_mm``.

Reported: the share of plans the preflight accepts, the share of those that complete, the
deepest violation over the completed runs (PASS when within :data:`VIOLATION_TOL_M`), preflight
time per plan (median, p99, max) and its cost ratio to the program's duration (median, max),
the refusals grouped by their ``[fault]`` tag and the words before the first number, and
(``--plot``) one map per direction: entry points accepted and completed / accepted / refused
(by reason), the robot base at the origin.

Directions are directed: a line at 0 deg starts at its entry and runs along +x, the one at
180 deg runs the other way (the wrist turns the other way to reach it; add directions with
``--directions``).

Timing (2026-12-16, 2 cores, with other engineers' jobs running: load average 2 to 6):
``--quick`` (5 x 6 entry points x 4 directions = 120 plans) took 125 s and 144 s wall (about
0.4 s preflight per plan plus 0.9 s per accepted plan's run, which rehearses it again); the
full grid (10 x 13 x 4 = 520 plans) is estimated at 9 to 10 min. Preflight p99 and max are
sensitive to that load.

    python bench/workspace_map.py --quick --save /tmp/wm.json --plot /tmp/wm.png
    python bench/workspace_map.py --save bench/results/workspace_map.json --plot wm.png
    python bench/workspace_map.py --step-mm 25 --directions 0,90 --complete-every 4
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import re
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from usoctl.errors import PreflightRefused
from usoctl.model.cell import CellSpec, load_cell
from usoctl.model.kinematics import RobotModel
from usoctl.plan import MM_PER_M, Plan, load_plan
from usoctl.records.runlog import read_log
from usoctl.runtime.cut import build_cut, make_driver
from usoctl.runtime.envelope import plan_envelope
from usoctl.runtime.run import run_cut

#: [m] A completed run may log a fixture margin this far below 0 (float noise), no farther.
VIOLATION_TOL_M = 1e-9
#: [mm] Grid bounds (base frame) and steps of the full and the quick grid.
X_RANGE_MM, Y_RANGE_MM = (350.0, 800.0), (-300.0, 300.0)
STEP_MM, QUICK_STEP_MM = (50.0, 50.0), (100.0, 100.0)
#: [deg] Line directions in the surface plane, from the base x axis (the default line: 90).
DIRECTIONS_DEG = (0.0, 45.0, 90.0, 135.0)
#: The short plan: line [mm], depth [mm], speeds [mm/s], acceleration, jerk.
LINE_MM, DEPTH_MM = 12.0, 1.0
SPEEDS_MM = {
    "approach": 50.0,
    "insertion": 5.0,
    "cutting": 10.0,
    "retraction": 20.0,
    "max_acceleration": 500.0,
    "max_jerk": 5000.0,
}


@dataclasses.dataclass(frozen=True)
class Site:
    """One plan of the map: an entry point and a line direction."""

    x_mm: float
    y_mm: float
    direction_deg: float


def axis_values(lo: float, hi: float, step: float, centre: float) -> list[float]:
    """Values ``centre + k * step`` within ``[lo, hi]`` (the default entry on the grid).

    Args:
        lo: Lower bound [mm].
        hi: Upper bound [mm].
        step: Grid step [mm], > 0.
        centre: A value the grid passes through [mm].

    Returns:
        The sorted values.
    """
    k0, k1 = math.ceil((lo - centre) / step - 1e-9), math.floor((hi - centre) / step + 1e-9)
    return [round(centre + k * step, 6) for k in range(k0, k1 + 1)]


def short_plan(base: Plan, site: Site) -> Plan:
    """The default plan moved to ``site``: a short, shallow, fast line in its surface plane.

    Args:
        base: The default plan (its surface height, normal, tolerances and tool are kept).
        site: Entry point (x, y in the base frame) and direction.

    Returns:
        The plan (depth and speeds checked against the file's rules by
        :meth:`Plan.with_overrides`).
    """
    n = base.normal
    ex = np.array([1.0, 0.0, 0.0]) - n[0] * n  # the base x axis in the surface plane
    ex /= np.linalg.norm(ex)
    ey = np.cross(n, ex)
    a = math.radians(site.direction_deg)
    direction = math.cos(a) * ex + math.sin(a) * ey
    entry = np.array([site.x_mm / MM_PER_M, site.y_mm / MM_PER_M, base.entry[2]])
    entry = entry - np.dot(entry - base.entry, n) * n  # on the surface plane
    plan = base.with_overrides(
        target_depth_mm=DEPTH_MM, pass_depth_mm=DEPTH_MM, cutting_speed_mm_s=SPEEDS_MM["cutting"]
    )
    speeds = dataclasses.replace(plan.speeds, **{k: v / MM_PER_M for k, v in SPEEDS_MM.items()})
    assert LINE_MM / MM_PER_M > plan.tool.blade_width, "the line must be longer than the edge"
    return dataclasses.replace(
        plan,
        name=f"workspace map x={site.x_mm:g} y={site.y_mm:g} dir={site.direction_deg:g}",
        source="",
        entry=entry,
        end=entry + LINE_MM / MM_PER_M * direction,
        speeds=speeds,
    )


def refusal_group(refusal: str) -> str:
    """The group of a refusal: its ``[fault]`` tag (if any) and the words before a number.

    A number glued to a word (``A4``) belongs to the words: ``"joint A4 reaches its limit
    minus margin (-117.943 deg), 6.60 s into the approach (t = 6.604 s) [joint_limit]"``
    becomes ``"[joint_limit] joint A4 reaches its limit minus margin"``.
    """
    tag = re.search(r"\[([a-z_]+)\]\s*$", refusal)
    head = re.split(r"(?<![A-Za-z])[-+]?\d", refusal, maxsplit=1)[0].strip(" ,:;(")
    return f"[{tag.group(1)}] {head}" if tag else head


def log_violations(folder: Path) -> dict[str, float]:
    """Smallest logged value of each margin column of a run (NaN: never armed).

    Args:
        folder: The run folder.

    Returns:
        Column -> smallest finite value (``margin_<fixture>`` in m or sin, and
        ``floor_margin_meas_m``); a column without a finite value is left out.
    """
    log = read_log(folder)
    out = {}
    for name, values in log.items():
        if name.startswith("margin_") or name == "floor_margin_meas_m":
            finite = values[np.isfinite(values)]
            if finite.size:
                out[name] = float(finite.min())
    return out


class Mapper:
    """Runs the plans of the map on one robot model and cell."""

    def __init__(self, cell: CellSpec, base: Plan, tick_s: float, logs: Path | None):
        self.cell, self.base, self.tick_s, self.logs = cell, base, tick_s, logs
        self.robot = RobotModel.load(cell, base.tool)

    def preflight(self, site: Site) -> tuple[dict, dict]:
        """Build the plan of ``site`` and rehearse it.

        Returns:
            ``(row, setup)``: the row of the map (site, verdict, timing) and the built cut.
        """
        plan = short_plan(self.base, site)
        setup = build_cut(plan, self.cell, self.tick_s, robot=self.robot)
        t0 = time.perf_counter_ns()
        report = plan_envelope(setup)
        wall_s = (time.perf_counter_ns() - t0) * 1e-9
        duration = report["program_duration_s"]
        row = {
            **dataclasses.asdict(site),
            "accepted": bool(report["passed"]),
            "refusal": report["refusal"],
            "group": refusal_group(report["refusal"]) if report["refusal"] else "",
            "preflight_ms": wall_s * 1e3,
            "program_duration_s": duration,
            "cost_ratio": wall_s / duration if duration > 0 else None,
            "min_fixture_margin": report.get("min_fixture_margin"),
            "joint_headroom_deg": report.get("joint_headroom_deg"),
            "ran": False,
        }
        return row, setup

    def run(self, row: dict, setup) -> None:
        """Run the cut of an accepted plan on the kinematic robot; fill in ``row``."""
        name = f"x{row['x_mm']:g}_y{row['y_mm']:g}_d{row['direction_deg']:g}"
        scratch = None
        if self.logs is not None:
            folder = self.logs / name
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True)
        else:
            scratch = tempfile.TemporaryDirectory(prefix="workspace_map_")
            folder = Path(scratch.name)
        try:
            driver = make_driver("kinematic", setup)
            t0 = time.perf_counter_ns()
            try:
                result, summary = run_cut(setup, driver, folder)
                completed, fault, message = result.completed, result.fault, result.fault_message
                floor_mm = summary["floor_violation_mm"]
                refused_again = False
            except PreflightRefused as e:
                completed, fault, message = False, None, str(e)
                floor_mm, refused_again = 0.0, True
            row["run_s"] = (time.perf_counter_ns() - t0) * 1e-9
            mins = log_violations(folder)
        finally:
            if scratch is not None:
                scratch.cleanup()
        row.update(
            ran=True,
            completed=bool(completed),
            fault=fault.value if fault is not None else None,
            fault_message=message,
            refused_by_run=refused_again,
            floor_violation_mm=float(floor_mm),
            log_min_margin=mins,
            deepest_violation=min([0.0, *mins.values()]),
            deepest_column=min(mins, key=mins.get) if mins else None,
        )


def stats(values: list[float]) -> dict[str, float | None]:
    """Median, p99 and max of ``values`` (``None`` for none)."""
    a = np.asarray([v for v in values if v is not None], dtype=float)
    if not a.size:
        return {"median": None, "p99": None, "max": None}
    return {
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def aggregate(rows: list[dict]) -> dict:
    """The figures of the map over all ``rows``."""
    accepted = [r for r in rows if r["accepted"]]
    ran = [r for r in rows if r["ran"]]
    completed = [r for r in ran if r["completed"]]
    deepest = min([0.0, *(r["deepest_violation"] for r in completed)])
    floor = max([0.0, *(r["floor_violation_mm"] for r in completed)])
    worst = min(completed, key=lambda r: r["deepest_violation"], default=None)
    negative = Counter(c for r in completed for c, v in r["log_min_margin"].items() if v < 0)
    groups = Counter(r["group"] for r in rows if not r["accepted"])
    examples = {}
    for r in rows:
        if not r["accepted"] and r["group"] not in examples:
            examples[r["group"]] = r["refusal"]
    per_direction = {}
    for d in sorted({r["direction_deg"] for r in rows}):
        rs = [r for r in rows if r["direction_deg"] == d]
        per_direction[f"{d:g}"] = {
            "plans": len(rs),
            "accepted": sum(r["accepted"] for r in rs),
            "completed": sum(r["ran"] and r["completed"] for r in rs),
        }
    return {
        "plans": len(rows),
        "accepted": len(accepted),
        "accept_share": len(accepted) / len(rows) if rows else None,
        "ran": len(ran),
        "completed": len(completed),
        "complete_share": len(completed) / len(ran) if ran else None,
        "deepest_violation_m": deepest,
        "deepest_violation_site": (
            {k: worst[k] for k in ("x_mm", "y_mm", "direction_deg", "deepest_column")}
            if worst is not None and worst["deepest_violation"] < 0
            else None
        ),
        "completed_with_negative_margin": dict(negative),
        "floor_violation_mm": floor,
        "violation_pass": deepest >= -VIOLATION_TOL_M and floor <= VIOLATION_TOL_M * MM_PER_M,
        "preflight_ms": stats([r["preflight_ms"] for r in rows]),
        "preflight_ms_accepted": stats([r["preflight_ms"] for r in accepted]),
        "cost_ratio": stats([r["cost_ratio"] for r in rows]),
        "program_duration_s": stats([r["program_duration_s"] for r in rows]),
        "run_s": stats([r["run_s"] for r in ran]),
        "refusals": dict(groups.most_common()),
        "refusal_examples": examples,
        "per_direction": per_direction,
    }


def report(agg: dict, rows: list[dict]) -> None:
    """Print the figures, the refusal groups and every run that went wrong."""

    def share(n: int, of: int) -> str:
        return f"{n}/{of} ({n / of:.1%})" if of else f"{n}/0"

    print()
    print(f"{'direction':>9s} {'plans':>6s} {'accepted':>9s} {'completed':>10s}")
    for d, c in agg["per_direction"].items():
        print(f"{d + ' deg':>9s} {c['plans']:6d} {c['accepted']:9d} {c['completed']:10d}")
    print()
    print(f"preflight accepts      {share(agg['accepted'], agg['plans'])}")
    print(f"runs that complete     {share(agg['completed'], agg['ran'])} of the accepted plans run")
    pf, cr = agg["preflight_ms"], agg["cost_ratio"]
    print(
        f"preflight per plan     median {pf['median']:.1f} ms, p99 {pf['p99']:.1f} ms, "
        f"max {pf['max']:.1f} ms"
    )
    print(f"cost ratio (preflight / program)  median {cr['median']:.4f}, max {cr['max']:.4f}")
    deepest, floor = agg["deepest_violation_m"], agg["floor_violation_mm"]
    verdict = "PASS" if agg["violation_pass"] else "FAIL"
    where = agg["deepest_violation_site"]
    print(
        f"deepest fixture violation over completed runs {deepest:.3e} m (logged margins), "
        f"floor violation {floor:.3e} mm (summary); tolerance {VIOLATION_TOL_M:g} m: {verdict}"
        + (f" (at {where})" if where else "")
    )
    for column, count in agg["completed_with_negative_margin"].items():
        low = min(r["log_min_margin"][column] for r in rows if r["ran"] and r["completed"])
        print(f"  {count}/{agg['completed']} completed runs log {column} < 0 (deepest {low:.3e})")
    if agg["refusals"]:
        print()
        print("refusals (count, group; first message of the group):")
        for group, count in agg["refusals"].items():
            print(f"  {count:4d}  {group}")
            print(f"        e.g. {agg['refusal_examples'][group]}")
    odd = [
        r
        for r in rows
        if r["ran"] and (not r["completed"] or r["deepest_violation"] < -VIOLATION_TOL_M)
    ]
    if odd:
        print()
        print("accepted plans whose run went wrong:")
        for r in odd:
            print(
                f"  x={r['x_mm']:g} y={r['y_mm']:g} mm dir={r['direction_deg']:g} deg: "
                f"completed={r['completed']} fault={r['fault']} "
                f"deepest={r['deepest_violation']:.3e} margins={r['log_min_margin']} "
                f"{r['fault_message']}"
            )


def plot(rows: list[dict], meta: dict, path: Path) -> None:
    """One map per direction: entry points by verdict, the robot base at the origin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directions = sorted({r["direction_deg"] for r in rows})
    ncols = 2 if len(directions) > 1 else 1
    nrows = math.ceil(len(directions) / ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(6.2 * ncols, 5.4 * nrows), squeeze=False, sharex=True, sharey=True
    )
    groups = [g for g, _ in Counter(r["group"] for r in rows if not r["accepted"]).most_common()]
    shown = groups[:6]
    palette = ["#d62728", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#bcbd22"]
    colour = dict(zip(shown, palette, strict=False))
    xs = [r["x_mm"] for r in rows]
    ys = [r["y_mm"] for r in rows]
    pad = 40.0
    xlim = (min(-60.0, min(xs) - pad), max(xs) + pad)
    ylim = (min(ys) - pad, max(ys) + pad)
    for ax, d in zip(axes.flat, directions, strict=False):
        rs = [r for r in rows if r["direction_deg"] == d]

        def mark(sel, rs=rs, ax=ax, **style):
            chosen = [r for r in rs if sel(r)]
            if chosen:
                ax.scatter([r["x_mm"] for r in chosen], [r["y_mm"] for r in chosen], **style)

        done = "#2ca02c"
        mark(lambda r: r["ran"] and r["completed"], s=60, c=done, label="accepted, run completed")
        mark(
            lambda r: r["accepted"] and not r["ran"],
            s=60,
            facecolors="none",
            edgecolors=done,
            label="accepted (not run)",
        )
        mark(
            lambda r: r["ran"] and not r["completed"],
            s=90,
            c="k",
            marker="X",
            label="accepted, run FAILED",
        )
        for g in groups:
            mark(
                lambda r, g=g: not r["accepted"] and r["group"] == g,
                s=45,
                c=colour.get(g, "0.6"),
                marker="s",
                label=f"refused: {g[:60]}" if g in colour else "refused: other",
            )
        ax.scatter([0.0], [0.0], s=160, c="k", marker="^", zorder=5, label="robot base")
        hx, hy = meta["home_tip_mm"][:2]
        ax.scatter([hx], [hy], s=80, c="#1f77b4", marker="+", zorder=5, label="tip at home")
        ex, ey = meta["default_entry_mm"][:2]
        ax.scatter(
            [ex],
            [ey],
            s=140,
            facecolors="none",
            edgecolors="#1f77b4",
            marker="*",
            zorder=5,
            label="default entry",
        )
        a = math.radians(d)
        ax.annotate(
            "",
            xy=(xlim[0] + 90 + 60 * math.cos(a), ylim[1] - 70 + 60 * math.sin(a)),
            xytext=(xlim[0] + 90, ylim[1] - 70),
            arrowprops={"arrowstyle": "->", "lw": 2, "color": "#1f77b4"},
        )
        ax.set_title(f"line at {d:g} deg from base x ({LINE_MM:g} mm, arrow)")
        ax.set_aspect("equal")
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.grid(alpha=0.3)
        ax.set_xlabel("x base [mm]")
        ax.set_ylabel("y base [mm]")
    for ax in list(axes.flat)[len(directions) :]:
        ax.axis("off")
    handles, labels = {}, []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    fig.legend([handles[lab] for lab in labels], labels, loc="lower center", ncol=3, fontsize=8)
    fig.suptitle(
        f"Where the cell can cut: surface z = {meta['surface_z_mm']:g} mm, normal +z, "
        f"{LINE_MM:g} mm line {DEPTH_MM:g} mm deep, tick {meta['tick_ms']:g} ms"
    )
    fig.tight_layout(rect=(0, 0.015 + 0.02 * math.ceil(len(labels) / 3), 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_pair(text: str) -> tuple[float, float]:
    """``"350,800"`` -> ``(350.0, 800.0)``; ``"50"`` -> ``(50.0, 50.0)``."""
    parts = [float(v) for v in text.split(",")]
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r}: give one or two numbers")
    return parts[0], parts[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="coarse grid (about 1-2 min)")
    ap.add_argument("--x-mm", type=parse_pair, default=X_RANGE_MM, help="x range LO,HI [mm]")
    ap.add_argument(
        "--y-mm", type=parse_pair, default=Y_RANGE_MM, help="y range LO,HI [mm] (--y-mm=-300,300)"
    )
    ap.add_argument("--step-mm", type=parse_pair, help="grid step DX[,DY] [mm]")
    ap.add_argument("--directions", help="comma-separated line directions [deg from base x]")
    ap.add_argument("--tick-ms", type=float, default=4.0, help="control tick [ms]")
    ap.add_argument(
        "--complete-every", type=int, default=1, metavar="N", help="run every N-th accepted plan"
    )
    ap.add_argument("--seed", type=int, default=0, help="plan order and run subsample")
    ap.add_argument("--progress-every", type=int, default=10, metavar="N", help="plans per line")
    ap.add_argument("--logs", type=Path, help="keep the run folders here (default: deleted)")
    ap.add_argument("--save", type=Path, metavar="JSON", help="write the numbers here")
    ap.add_argument("--plot", type=Path, metavar="PNG", help="write the maps here")
    args = ap.parse_args(argv)
    if args.complete_every < 1:
        ap.error("--complete-every must be >= 1")

    base = load_plan()
    cell = load_cell()
    step = args.step_mm or (QUICK_STEP_MM if args.quick else STEP_MM)
    directions = (
        tuple(float(v) for v in args.directions.split(",")) if args.directions else DIRECTIONS_DEG
    )
    entry_mm = base.entry * MM_PER_M
    xs = axis_values(*args.x_mm, step[0], float(entry_mm[0]))
    ys = axis_values(*args.y_mm, step[1], float(entry_mm[1]))
    sites = [Site(x, y, d) for d in directions for x in xs for y in ys]
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(sites))  # machine drift spread over the map
    offset = int(rng.integers(args.complete_every))
    mapper = Mapper(cell, base, args.tick_ms * 1e-3, args.logs)
    print(
        f"workspace map: {len(xs)} x {len(ys)} entry points x {len(directions)} directions = "
        f"{len(sites)} plans; {LINE_MM:g} mm line, {DEPTH_MM:g} mm deep, tick {args.tick_ms:g} ms"
        f", run every {args.complete_every} accepted plan(s)",
        flush=True,
    )

    # Warm-up (not counted): the default entry, preflight and run.
    warm, setup = mapper.preflight(Site(float(entry_mm[0]), float(entry_mm[1]), 90.0))
    if warm["accepted"]:
        mapper.run(warm, setup)

    t0 = time.perf_counter()
    rows: list[dict] = []
    accepted = 0
    for i, k in enumerate(order, 1):
        row, setup = mapper.preflight(sites[k])
        if row["accepted"]:
            if (accepted + offset) % args.complete_every == 0:
                mapper.run(row, setup)
            accepted += 1
        rows.append(row)
        if i % args.progress_every == 0 or i == len(sites):
            ran = [r for r in rows if r["ran"]]
            done = sum(r["completed"] for r in ran)
            el = time.perf_counter() - t0
            verdict = (
                ("completed" if row["completed"] else f"FAILED ({row['fault']})")
                if row["ran"]
                else ("accepted" if row["accepted"] else f"refused: {row['group']}")
            )
            print(
                f"[{i:4d}/{len(sites)}] {el:6.1f} s (eta {el / i * (len(sites) - i):5.0f} s)  "
                f"accepted {accepted}/{i}, completed {done}/{len(ran)}; last x={row['x_mm']:g} "
                f"y={row['y_mm']:g} dir={row['direction_deg']:g}: {verdict}",
                flush=True,
            )
    wall = time.perf_counter() - t0
    rows.sort(key=lambda r: (r["direction_deg"], r["x_mm"], r["y_mm"]))
    agg = aggregate(rows)
    report(agg, rows)
    print(f"\nwall time {wall:.1f} s ({len(sites)} plans, after the warm-up)")

    home_tip = mapper.robot.tip_pose(cell.home)[:3, 3] * MM_PER_M
    meta = {
        "bench": "workspace_map",
        "argv": sys.argv[1:] if argv is None else list(argv),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "wall_s": wall,
        "tick_ms": args.tick_ms,
        "seed": args.seed,
        "complete_every": args.complete_every,
        "x_mm": xs,
        "y_mm": ys,
        "directions_deg": list(directions),
        "line_mm": LINE_MM,
        "depth_mm": DEPTH_MM,
        "speeds_mm": SPEEDS_MM,
        "surface_z_mm": float(entry_mm[2]),
        "normal": base.normal.tolist(),
        "default_entry_mm": entry_mm.tolist(),
        "home_tip_mm": home_tip.tolist(),
        "violation_tol_m": VIOLATION_TOL_M,
    }
    if args.save:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        doc = {"meta": meta, "summary": agg, "plans": rows}
        args.save.write_text(json.dumps(_clean(doc), indent=1, allow_nan=False))
        print(f"wrote {args.save}")
    if args.plot:
        plot(rows, meta, args.plot)
        print(f"wrote {args.plot}")
    return 0 if agg["violation_pass"] else 1


def _clean(o):
    """JSON-able copy: NaN/inf become None, numpy scalars Python numbers."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o


if __name__ == "__main__":
    sys.exit(main())
