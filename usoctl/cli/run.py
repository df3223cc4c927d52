"""``usoctl run``: cut a planned osteotomy on the simulated robot (or a KUKA over FRI)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from ..drivers.base import RobotDriver
from ..errors import ConfigError, UsageError
from ..motion import Phase
from .common import (
    EXIT_FAULT,
    EXIT_OK,
    EXIT_OUT_OF_TOLERANCE,
    cpu_number,
    flag_error,
    output_folder,
    port_number,
)
from .live import add_live_arguments, open_stream
from .progress import Progress
from .video import add_video_arguments, check_video, write_video

#: Allowed control periods [ms].
TICK_MS_RANGE = (0.1, 20.0)
#: The constraint set's keys the cut's flags override (:meth:`~usoctl.plan.Plan.with_overrides`).
OVERRIDE_FLAGS = {
    "depth.target_mm": "--depth",
    "depth.per_pass_mm": "--pass-depth",
    "speeds.cutting_mm_s": "--speed",
}
#: The files of a run's log in its folder (:mod:`usoctl.records.runlog`, ``run_cut``): a
#: ``--log`` folder holding one of them already holds a run's log, which is not overwritten.
RUN_LOG_FILES = ("ticks.json", "ticks.bin", "summary.json")


def register(subparsers) -> None:
    """Add the ``run`` subcommand."""
    p = subparsers.add_parser(
        "run",
        help="cut a planned osteotomy on the simulated robot",
        description="Run the whole cut (approach, insert/cut/retract passes) on a simulated "
        "LBR Med 14 and print a summary with the paper's metrics.",
    )
    add_cut_arguments(p, elastic=True)
    p.add_argument("--realtime", action="store_true", help="pace ticks to the wall clock")
    p.add_argument(
        "--log",
        metavar="PATH",
        help="run folder for the tick log, created if missing; not one that holds a run's log "
        "already (default: a new runs/<time>)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument(
        "--plot",
        nargs="?",
        const="",
        metavar="DIR",
        help="write side/top view PNGs to DIR (default: the run folder)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    add_live_arguments(p)
    add_video_arguments(p)
    p.set_defaults(func=cmd_run)


def add_cut_arguments(p: argparse.ArgumentParser, elastic: bool = False) -> None:
    """What defines a cut and its robot (``run`` and ``check``; ``elastic``: also the bench's
    elastic robot, ``--robot elastic``, and its options)."""
    _add_plan_arguments(p)
    _add_robot_arguments(p, elastic)
    _add_fri_arguments(p)
    _add_tick_arguments(p)
    _add_cell_arguments(p)


def _add_plan_arguments(p: argparse.ArgumentParser) -> None:
    """The constraint set and the command line's overrides of its depths and speed."""
    p.add_argument("constraints", nargs="?", help="constraint set (TOML); default: the shipped one")
    p.add_argument("--depth", type=float, metavar="MM", help="override the target depth [mm]")
    p.add_argument("--speed", type=float, metavar="MM_S", help="override the cutting speed [mm/s]")
    p.add_argument(
        "--pass-depth", type=float, metavar="MM", help="override the depth per pass [mm]"
    )


def _add_robot_arguments(p: argparse.ArgumentParser, elastic: bool) -> None:
    """The robot (plant) to cut with; ``elastic``: also the bench's elastic robot and its
    bench cell, compensation and seed."""
    from ..runtime.cut import ROBOTS
    from ..testbed.elastic_robot import COMPENSATIONS

    robots = (*ROBOTS, "elastic") if elastic else ROBOTS

    p.add_argument(
        "--robot",
        choices=robots,
        default="kinematic",
        help="kinematic plant (default), MuJoCo servo dynamics, or a KUKA controller over FRI "
        "(a real one or `usoctl sim-robot`; the tick defaults to its FRI cycle)"
        + (
            "; elastic: the bench cell's elastic-joint arm with its cutting force and tracker "
            "(--bench-cell, --compensation, --seed; the tick is the bench cell's FRI period)"
            if elastic
            else ""
        ),
    )
    if elastic:
        p.add_argument(
            "--bench-cell",
            default="default",
            metavar="CELL",
            help="--robot elastic: default|stress|FILE (its [cell] base_cell is the cell file)",
        )
        p.add_argument(
            "--compensation",
            choices=COMPENSATIONS,
            default="off",
            help="--robot elastic: off (the command as planned, the true blade the torques "
            "show guarded; default), torque (joint torques and the stiffness) or tracker "
            "(torques and the bench cell's tracker in the loop)",
        )
        p.add_argument(
            "--seed",
            type=int,
            default=0,
            help="--robot elastic: seed of the arm's true stiffness and its tracker (default 0)",
        )


def _add_fri_arguments(p: argparse.ArgumentParser) -> None:
    """The FRI link of ``--robot fri``: local port and address, FRI version."""
    p.add_argument(
        "--port", type=port_number, default=30200, help="FRI: local UDP port (default 30200)"
    )
    p.add_argument("--fri-host", default="0.0.0.0", help="FRI: local address to bind")
    p.add_argument("--fri-version", choices=["1.15", "2.5"], default="2.5", help="FRI version")


def _add_tick_arguments(p: argparse.ArgumentParser) -> None:
    """The controller tick: its backend (and qpsolvers solver) and period."""
    from ..control.backends import BACKENDS

    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="compiled",
        help="controller tick: compiled kernels + DAQP workspace (default), daqp (the reference "
        "tick in Python), mink (the MuJoCo reference, slower), or any installed qpsolvers "
        "solver (--solver)",
    )
    p.add_argument(
        "--solver",
        metavar="NAME",
        help="the qpsolvers solver of --backend qpsolvers (default osqp)",
    )
    p.add_argument(
        "--tick-ms",
        type=float,
        help="control period [ms] (default 1; --robot fri: the robot's sendPeriod x "
        "receiveMultiplier, which an explicit value must equal)",
    )


def _add_cell_arguments(p: argparse.ArgumentParser) -> None:
    """The cell: its file, calibration, and the control thread's priority and CPUs."""
    p.add_argument("--cell", help="cell file (TOML); default: the shipped robots/cell.toml")
    p.add_argument(
        "--calibration",
        metavar="CELL",
        help="cell calibration file (usoctl calibrate): its marker_in_flange and tip_in_marker "
        "replace the tool file's tip position",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="SCHED_FIFO priority of the control thread (default: the cell file's [timing])",
    )
    p.add_argument(
        "--cpu",
        type=cpu_number,
        action="append",
        metavar="K",
        help="pin the control thread to CPU K (repeat for several; default: the cell file's)",
    )


def run_progress(progress: Progress):
    """The loop's progress callback: program time and phase, one line per phase when the
    output is not a terminal (:class:`~usoctl.cli.progress.Progress`)."""

    def show(t: float, duration: float, phase: Phase) -> None:
        fraction = t / duration if duration > 0 else 1.0
        text = f"{t:7.1f}/{duration:.1f} s  {phase.name.lower():8s}"
        progress.update(fraction, text, phase)

    return show


def load_setup(args, cell=None):
    """The plan (with the command line's overrides) and the cut built from it, on ``cell``
    (``None``: the ``--cell`` file)."""
    from ..model.cell import load_cell
    from ..plan import load_plan
    from ..runtime.cut import build_cut

    low, high = TICK_MS_RANGE
    tick_ms = 1.0 if args.tick_ms is None else args.tick_ms  # fri: fri_tick.tick_from_robot
    if not low <= tick_ms <= high:
        raise UsageError(f"--tick-ms {tick_ms!r} not allowed; allowed: {low:g} to {high:g} ms")
    tool = calibrated_tool(args.calibration, args.cell) if args.calibration else None
    plan = load_plan(args.constraints, tool=tool)
    if args.depth is not None or args.speed is not None or args.pass_depth is not None:
        try:
            plan = plan.with_overrides(
                target_depth_mm=args.depth,
                cutting_speed_mm_s=args.speed,
                pass_depth_mm=args.pass_depth,
                tool=plan.tool,
            )
        except ConfigError as e:
            raise flag_error(e, OVERRIDE_FLAGS) from e
    cell = load_cell(args.cell) if cell is None else cell
    if args.rt_priority is not None or args.cpu:
        if args.rt_priority is not None and not 0 <= args.rt_priority <= 99:
            raise UsageError(f"--rt-priority {args.rt_priority} not allowed; allowed: 0 to 99")
        timing = dataclasses.replace(
            cell.timing,
            rt_priority=cell.timing.rt_priority if args.rt_priority is None else args.rt_priority,
            cpus=tuple(args.cpu) if args.cpu else cell.timing.cpus,
        )
        cell = dataclasses.replace(cell, timing=timing)
    return build_cut(plan, cell, tick_ms * 1e-3, backend=args.backend, solver=args.solver)


def cmd_run(args) -> int:
    from ..records.runlog import new_run_folder
    from ..runtime.cut import make_driver
    from ..runtime.run import run_cut
    from .fri_tick import tick_from_robot

    video = check_video(args)
    bench = elastic_bench(args)
    setup = load_setup(args, cell=bench.cell if bench is not None else None)
    stream = open_stream(args, setup)  # before the robot: a client may be waited for
    summary = None
    try:
        folder = log_folder(args.log) if args.log else new_run_folder()
        plot_dir = None
        if args.plot is not None:
            plot_dir = output_folder("--plot", args.plot) if args.plot else folder
        compensator = None
        plant = None
        driver: RobotDriver
        if bench is not None:
            from ..safety.supervisor import SupervisorLimits
            from ..testbed.elastic_robot import bench_compensator, elastic_plant

            driver = plant = elastic_plant(bench, setup, args.seed)
            limits = SupervisorLimits.from_cell(setup.cell)
            compensator = bench_compensator(
                args.compensation, bench, setup, plant, limits, args.seed
            )
        else:
            driver = make_driver(
                args.robot, setup, port=args.port, host=args.fri_host, fri_version=args.fri_version
            )
            setup = tick_from_robot(args, setup, driver, TICK_MS_RANGE)
        bar = None if (args.quiet or args.json) else Progress()
        progress = run_progress(bar) if bar is not None else None
        _, summary = run_cut(
            setup,
            driver,
            folder,
            realtime=args.realtime,
            progress=progress,
            operator=True,
            tap=stream.tap if stream else None,
            compensator=compensator,
        )
        if bench is not None and plant is not None:
            from ..records.summary import add_breaches, true_blade_breaches
            from ..testbed.elastic_robot import true_blade_summary

            # The plant's own figures, beside the log's (the measured blade): in the run
            # folder's summary too.
            summary["bench_cell"] = {"name": bench.name, "seed": args.seed}
            summary["true_blade"] = true_blade_summary(setup, plant)
            add_breaches(summary, true_blade_breaches(setup.plan, summary["true_blade"]))
            (folder / "summary.json").write_text(json.dumps(summary, indent=1))
    finally:
        if stream is not None:
            stream.close(summary)
    if bar is not None:
        bar.close()
    if plot_dir is not None:
        summary["plots"] = [str(p) for p in _plot(setup, folder, plot_dir)]
    if video is not None:
        tool = setup.robot.tool
        write_video(
            video, setup.plan, setup.cell, tool, folder, args.video_fps, progress is not None
        )
        summary["video"] = str(video)
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary, not args.realtime and args.robot != "fri"))
    return run_exit_code(summary)


def run_exit_code(summary: dict) -> int:
    """:data:`EXIT_OK` for a completed run within every tolerance, :data:`EXIT_OUT_OF_TOLERANCE`
    for one completed out of a tolerance, :data:`EXIT_FAULT` for one the supervisor stopped."""
    outcome = summary.get("outcome", "completed" if summary["completed"] else "fault")
    if outcome == "completed":
        return EXIT_OK
    return EXIT_OUT_OF_TOLERANCE if outcome == "completed_out_of_tolerance" else EXIT_FAULT


def elastic_bench(args):
    """``--robot elastic``: the bench cell (its cell and FRI period replace ``--cell`` and the
    tick); ``None`` for another robot.

    Raises:
        UsageError: ``--cell`` or a ``--tick-ms`` other than the bench cell's FRI period with
            ``--robot elastic``.
        ConfigError: the bench cell file is missing or invalid.
    """
    if args.robot != "elastic":
        return None
    from ..sim.bench_cell import resolve_bench_cell

    bench = resolve_bench_cell(args.bench_cell)
    if args.cell is not None:
        raise UsageError(
            f"--cell {args.cell!r} with --robot elastic: the bench cell names its own cell "
            f"file ({bench.cell.source}); allowed: --bench-cell alone"
        )
    period_ms = bench.fri.period * 1e3
    if args.tick_ms is not None and abs(args.tick_ms - period_ms) > 1e-9:
        raise UsageError(
            f"--tick-ms {args.tick_ms:g} with --robot elastic: the bench cell {bench.name!r} "
            f"commands once per FRI cycle; allowed: {period_ms:g} ms (or no --tick-ms)"
        )
    args.tick_ms = period_ms
    return bench


def log_folder(path: str) -> Path:
    """The run folder of ``--log PATH``, created if missing (before the robot is connected).

    An existing folder is used as it is, unless it already holds a run's log
    (:data:`RUN_LOG_FILES`): that log is never overwritten.

    Raises:
        UsageError: ``PATH`` is a file, holds a run's log, or cannot be created.
    """
    folder = Path(path)
    if folder.is_dir():
        taken = [name for name in RUN_LOG_FILES if (folder / name).exists()]
        if taken:
            raise UsageError(
                f"--log {path!r}: the folder already holds a run's log ({', '.join(taken)}), "
                "which would be overwritten; allowed: a new folder or one without a run log"
            )
    return output_folder("--log", path)


def calibrated_tool(path: str, cell_path: str | None):
    """The shipped tool with its tip position from a cell calibration file."""
    from ..calibration.calibration_file import load_cell_calibration
    from ..model.cell import load_cell
    from ..model.tool import load_tool

    cal = load_cell_calibration(path)
    if cal.marker_in_flange is None or cal.tip_in_marker_mm is None:
        raise UsageError(
            f"{path}: --calibration needs both marker_in_flange and tip_in_marker_mm "
            "(run usoctl calibrate hand-eye and pivot first)"
        )
    tool = load_tool(load_cell(cell_path).tool)
    tip_in_flange_mm = cal.marker_in_flange @ np.r_[cal.tip_in_marker_mm, 1.0]
    pose = tool.tip_in_flange.copy()
    pose[:3, 3] = tip_in_flange_mm[:3] * 1e-3
    return dataclasses.replace(tool, tip_in_flange=pose, source=f"{tool.source} + {path}")


def _plot(setup, folder: Path, out_dir: Path) -> list[Path]:
    from ..analysis.plots import plot_trial
    from ..records.summary import trial_metrics

    t_s, tip_mm, frame_mm, metrics = trial_metrics(setup.plan, folder)
    return plot_trial(
        t_s,
        tip_mm,
        frame_mm,
        metrics,
        out_dir,
        name="cut",
        tolerance_mm=setup.plan.tolerances.lateral * 1e3,
        floor_mm=setup.plan.floor_depth * 1e3,
        path=setup.plan.path,
    )


def _compensation_rows(
    bench: dict | None, true: dict | None, report: dict | None
) -> list[tuple[str, str]]:
    """The bench cell, its true blade and what the estimate of it did (``--robot elastic``)."""
    rows = []
    if bench:
        rows.append(("bench cell", f"{bench['name']}, seed {bench['seed']}"))
    if true:
        rows.append(
            (
                "true blade (the plant's)",
                f"RMSE {true['rmse_mm']:.4f} mm, depth {true['depth_mm']:.4f} mm, "
                f"{true['below_floor_mm']:.4f} mm below the floor (command "
                f"{true['command_below_floor_mm']:.4f} mm)",
            )
        )
    if not report:
        return rows
    kind = report["kind"]
    if kind == "monitor":
        text = (
            f"off (command as planned); the true blade guarded from the {report['torque']} "
            f"torque, largest deflection {report['max_offset_mm']:.4f} mm"
        )
        if report["unavailable_ticks"]:
            text += f", {report['unavailable_ticks']} ticks without torques"
    elif kind == "torque":
        text = f"torque; {report['clamped_ticks']} ticks clamped to max_compensation_mm"
    else:
        text = (
            f"tracker; samples {report['accepted']} accepted, {report['rejected']} rejected, "
            f"{report['dropouts']} dropped; {report['degraded_ticks']} ticks degraded, "
            f"{report['clamped_ticks']} clamped" + ("; WITHDRAWN" if report["withdrawn"] else "")
        )
    rows.append(("compensation", text))
    return rows


def _breach_rows(breaches: list[dict]) -> list[tuple[str, str]]:
    """One row per tolerance breach: what, worst against the limit, which blade, where."""
    rows = []
    for b in breaches:
        where = ""
        if b.get("along_mm") is not None:
            where = f", {b['along_mm']:.1f} mm along the path ({b['phase']}, t = {b['t_s']:.3f} s)"
        rows.append(
            (
                f"breach: {b['concern']}",
                f"{b['what']} {b['worst']:.4f} {b['unit']} (allowed {b['limit']:.4f} "
                f"{b['unit']}), the {b['blade']} blade{where}",
            )
        )
    return rows


def _preflight_rows(report: dict | None) -> list[tuple[str, str]]:
    if not report:
        return []
    reply = report["reply_us"]
    verdict = "passed" if report["passed"] else "REFUSED"
    return [
        (
            "timing preflight",
            f"{verdict}: reply p99 {reply['p99']:.0f} us (allowed {report['allowed_p99_us']:.0f}"
            f" us), {report['replies']} replies at {report['period_ms']:g} ms",
        )
    ]


def _kerf_row(s: dict) -> list[tuple[str, str]]:
    """The kerf cut by the blade's edge beside the tip's executed length (absent: n/a)."""
    length = s.get("kerf_length_mm")
    if length is None:
        return []
    start, end = s.get("kerf_start_mm"), s.get("kerf_end_mm")
    where = f" ({start:.3f} to {end:.3f} mm)" if start is not None and end is not None else ""
    return [("kerf length (blade edge)", f"{length:.2f} mm{where}")]


def _deadline_text(s: dict, simulated_clock: bool | None) -> str:
    """The deadline misses with what a miss means on the run's clock."""
    misses, ticks, period = s["deadline_misses"], s["ticks"], f"{s['tick_ms']:g} ms"
    text = f"{misses} of {ticks} ticks took longer than {period} to compute"
    if simulated_clock is True and misses:
        text += " (simulated clock: the plant waited for each tick, the cut is unaffected)"
    elif simulated_clock is False and misses:
        text += " (real time: a late reply is late for the robot; late_ticks in a row stop it)"
    return text


def format_summary(s: dict, simulated_clock: bool | None = None) -> str:
    """The human-readable summary table of a run.

    Args:
        s: The run's summary.
        simulated_clock: The plant ran on a simulated clock (nothing waited for a late tick),
            ``False`` in real time (``--realtime``, FRI), ``None`` unknown.
    """

    def f(v, fmt="{:.4f}"):
        return "n/a" if v is None else fmt.format(v)

    status = "completed" if s["completed"] else f"STOPPED: {s['fault']}: {s['fault_message']}"
    breaches = s.get("tolerance_breaches") or []
    if s["completed"] and breaches:
        status = f"completed OUT OF TOLERANCE ({len(breaches)} breach(es), below)"
    plan = s["plan"]
    rows = [
        ("status", status),
        *_breach_rows(breaches),
        ("plan", f"{plan.get('name', '')}"),
        ("passes", str(s["passes"])),
        ("trajectory RMSE", f(s["rmse_mm"]) + " mm"),
        ("max lateral", f(s["max_lateral_mm"]) + " mm"),
        ("depth (mean of 1 mm bins)", f(s["depth_mm"]) + " mm"),
        ("max depth", f(s["max_depth_mm"]) + " mm"),
        ("floor violation", f(s["floor_violation_mm"]) + " mm"),
        ("executed length (tip, in the bone)", f(s["length_mm"], "{:.2f}") + " mm"),
        *_kerf_row(s),
        ("cutting time", f(s["time_s"], "{:.1f}") + " s"),
        ("ticks", f"{s['ticks']} x {s['tick_ms']:g} ms"),
        (
            "tick time median / p99 / max",
            " / ".join(f(s["tick_us"][k], "{:.0f}") for k in ("median", "p99", "max")) + " us",
        ),
        ("deadline misses", _deadline_text(s, simulated_clock)),
        *_compensation_rows(s.get("bench_cell"), s.get("true_blade"), s.get("compensation")),
        *_preflight_rows(s.get("preflight")),
        *(("real-time", note) for note in s.get("realtime", [])),
        ("steps shortened / held", f"{s['steps_shortened']} / {s['steps_held']}"),
        ("log", s["log"]),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
