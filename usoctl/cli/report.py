"""``usoctl report``: one self-contained HTML report of a run or of a tracked trial.

Usage::

    usoctl report RUN_FOLDER [--out F.html] [--cell CELL]
    usoctl report TRIAL_FILE --constraints SET.toml [--calibration CAL] [--out F.html]

A run folder (``usoctl run --log``) is read as ``usoctl replay`` reads it (the summary, the
timeline of states, phases and generator, the plan kept in ``ticks.json``); a tracked trial
(plain CSV, NDI, PLUS) as ``usoctl analyze`` reads it, against the constraint set given. The
report itself is :func:`usoctl.analysis.report.render_report`: figures inline, no external
URL. Exit codes: 0 written, 2 bad input (one line on stderr).
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

import numpy as np

from ..config import shown
from ..errors import DataError, UsageError
from .common import EXIT_OK, positive_float


def register(subparsers) -> None:
    """Add the ``report`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "report",
        help="one self-contained HTML report of a run or a tracked trial",
        description="Write one HTML file (figures inline, no network) of a run folder of usoctl "
        "run or of a tracked trial: the metrics against the plan's tolerances with pass/fail, "
        "depth and lateral error along the path, the kerf from above, the timeline, faults and "
        "operator actions, the plan, the cell, versions and the command that made it.",
    )
    p.add_argument(
        "source",
        metavar="RUN_OR_TRIAL",
        help="a run folder (usoctl run --log) or a tracked trial file (with --constraints)",
    )
    p.add_argument(
        "--out",
        metavar="F.html",
        help="the HTML file to write (default: report.html in the run folder, or the trial "
        "file's name with .html next to it)",
    )
    p.add_argument(
        "--constraints",
        "--path",
        metavar="FILE",
        help="the constraint set of a tracked trial (a run folder: its own plan)",
    )
    p.add_argument("--calibration", metavar="FILE", help="cell calibration (tracker formats)")
    p.add_argument("--tool", metavar="NAME", help="tracker tool to use: part of its label")
    p.add_argument(
        "--frame-rate",
        type=positive_float,
        default=60.0,
        metavar="HZ",
        help="frame rate of NDI exports without a time column [Hz] (60)",
    )
    p.add_argument(
        "--cell",
        metavar="CELL",
        help="the cell file of the run or trial (default: the shipped robots/cell.toml; a run "
        "folder does not record it)",
    )
    p.set_defaults(func=cmd_report)


def _cell(args, plan_tool) -> tuple[str | None, str, tuple[float, float]]:
    """(cell file text, where it comes from, (blade thickness, edge width) [mm])."""
    from ..model.cell import load_cell
    from ..model.tool import load_tool

    cell = load_cell(args.cell)
    tool = plan_tool if plan_tool is not None else load_tool(cell.tool)
    where = (
        f"cell file {cell.source}"
        if args.cell
        else f"the shipped cell file {cell.source} (a run folder does not record its cell; "
        "give --cell for another)"
    )
    try:
        text = Path(cell.source).read_text(encoding="utf-8")
    except OSError:
        text = None
    return text, where, (tool.blade_thickness * 1e3, tool.blade_width * 1e3)


def _samples(plan, t_s: np.ndarray, tip_mm: np.ndarray) -> np.ndarray:
    """The valid tip samples in the cut's path coordinates (a line's: its plan frame's) [mm]."""
    from ..analysis.metrics import valid_rows

    tip = np.asarray(tip_mm, dtype=float)[valid_rows(t_s, tip_mm)]
    coords: np.ndarray = plan.cut_path.coordinates(tip / 1e3) * 1e3
    return coords


def run_report_input(args, command: str):
    """The :class:`~usoctl.analysis.report.ReportInput` of a run folder."""
    from ..analysis.report import ReportInput
    from ..records.run_folder import read_run_folder
    from ..records.summary import trial_metrics
    from .replay import notes, timeline

    run = read_run_folder(args.source)
    plan = run.plan
    if args.constraints is not None:
        from ..plan import load_plan

        plan = load_plan(args.constraints)
    t_s, tip_mm, _, metrics = trial_metrics(plan, run.folder)
    status = "killed" if run.killed else "completed" if run.completed else "stopped"
    cell_text, cell_source, (thickness, edge) = _cell(args, plan.tool)
    events = timeline(run)
    return ReportInput(
        title=f"{plan.name or 'usoctl run'}: {status}",
        source=str(run.folder),
        kind="run",
        metrics=metrics,
        samples_mm=_samples(plan, t_s, tip_mm),
        plan=plan.summary_dict() if args.constraints is not None else run.header["plan"],
        along_path=plan.path is not None,
        summary=run.summary,
        status=status,
        events=events["events"],
        pauses=events["pauses"],
        notes=notes(run),
        cell=cell_text,
        cell_source=cell_source,
        blade_thickness_mm=thickness,
        edge_width_mm=edge,
        command=command,
    )


def trial_report_input(args, command: str):
    """The :class:`~usoctl.analysis.report.ReportInput` of a tracked trial file."""
    from ..analysis import metrics as mt
    from ..analysis.report import ReportInput
    from ..analysis.track_files import read_track
    from ..plan import load_plan

    if args.constraints is None:
        raise UsageError(
            f"{shown(args.source)} is a tracked trial, not a run folder: give --constraints FILE"
            " (its plan)"
        )
    plan = load_plan(args.constraints)
    track = read_track(args.source, tool=args.tool, frame_rate_hz=args.frame_rate)
    cal: tuple[Any, Any] = (None, None)
    if args.calibration is not None:
        from ..calibration.calibration_file import load_cell_calibration

        calibration = load_cell_calibration(args.calibration)
        cal = (calibration.tracker_in_base, calibration.tip_in_marker_mm)
    tip = track.tip_in_base(*cal)
    depth = plan.target_depth * 1e3
    metrics = mt.compute_path_metrics(
        track.t_s, tip, plan.cut_path, depth, dropped_rows=track.dropped_rows
    )
    cell_text, cell_source, (thickness, edge) = _cell(args, plan.tool)
    notes = [f"{track.dropped_rows} invalid rows dropped"] if track.dropped_rows else []
    return ReportInput(
        title=f"{plan.name or 'tracked trial'}: tracked trial {Path(args.source).name}",
        source=str(track.source),
        kind="trial",
        metrics=metrics,
        samples_mm=_samples(plan, track.t_s, tip),
        plan=plan.summary_dict(),
        along_path=plan.path is not None,
        notes=notes,
        cell=cell_text,
        cell_source=cell_source,
        blade_thickness_mm=thickness,
        edge_width_mm=edge,
        command=command,
    )


def report_command(args) -> str:
    """The ``usoctl report`` command line of ``args`` (its source and the options given)."""
    words = ["usoctl", "report", str(args.source)]
    for flag, value in (
        ("--out", args.out),
        ("--constraints", args.constraints),
        ("--calibration", args.calibration),
        ("--tool", args.tool),
        ("--cell", args.cell),
    ):
        if value is not None:
            words += [flag, str(value)]
    if args.frame_rate != 60.0:
        words += ["--frame-rate", f"{args.frame_rate:g}"]
    return shlex.join(words)


def cmd_report(args) -> int:
    """Run ``usoctl report``: write the HTML file, print its path.

    Returns:
        0. Bad input raises a :class:`~usoctl.errors.UsoctlError` (one line, exit 2).
    """
    from ..analysis.report import write_report
    from ..records.run_folder import is_run_folder

    command = report_command(args)
    source = Path(args.source)
    if is_run_folder(source):
        inp = run_report_input(args, command)
        default_out = source / "report.html"
    elif source.is_file():
        inp = trial_report_input(args, command)
        default_out = source.with_suffix(".html")
    else:
        raise DataError(
            f"{shown(args.source)}: no run folder (with ticks.json) and no trial file; allowed: "
            "a run folder of usoctl run --log or a tracked trial file"
        )
    out = Path(args.out) if args.out else default_out
    try:
        write_report(inp, out)
    except OSError as e:
        raise UsageError(f"--out {shown(str(out))}: cannot write: {e.strerror or e}") from e
    print(f"wrote {out}")
    return EXIT_OK
