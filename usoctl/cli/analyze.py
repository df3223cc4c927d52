"""``usoctl analyze``: the paper's metrics, plots and a Table-I style report for tracked trials.

Usage::

    usoctl analyze FILE... [--constraints FILE | --start X,Y,Z --end X,Y,Z --normal NX,NY,NZ]
                   [--target-depth MM] [--bin-mm MM] [--calibration FILE] [--tool NAME]
                   [--frame-rate HZ] [--group] [--json] [--plot DIR] [--tolerance-mm MM]

Each FILE is a plain ``t,x,y,z`` CSV (base frame, [s], [mm]), an NDI Track/ToolBox CSV export,
a PLUS sequence metafile (see :mod:`usoctl.analysis.track_files`) or a run folder of ``usoctl
run`` (a folder holding ``ticks.json``: its measured tip track; a torn last row is dropped);
tracker-frame formats need ``--calibration``. Without a plan on the command line, the plan of
the first run folder among the FILEs is used. The metric definitions are in
:mod:`usoctl.analysis.metrics`.

Negative values are typed as they are: ``--start -550,-50,150 --normal -0.05,0,1`` (the
``--normal=-0.05,0,1`` form works too; :class:`~usoctl.cli.common.OneLineParser`).

Exit codes: 0 success, 2 bad input (a file, a value in it, an argument), reported as one line
on stderr naming the file or flag and the value.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..analysis import metrics as mt
from ..analysis import plots
from ..analysis.track_files import Track, read_track
from ..config import shown
from ..errors import DataError, UsageError, UsoctlError
from ..geometry.path import SurfacePath
from ..plan import WORKSPACE_MM
from .common import number_in, output_folder, positive_float, report_error

MM_PER_M = 1000.0
#: [mm] Allowed ``--bin-mm``: the depth profile of the longest line the workspace holds has
#: at most a few million bins.
BIN_MM_RANGE = (0.01, 1000.0)


@dataclass(frozen=True)
class PlanMM:
    """The plan as the metrics need it (all [mm]; the path in [m]).

    Attributes:
        frame_mm: (4, 4) plan frame in the base frame, translation [mm].
        length_mm: Line length L [mm].
        target_depth_mm: Target depth D [mm].
        tolerance_mm: Corridor half-width for the top view [mm], or None.
        floor_mm: Floor fixture depth for the side view [mm], or None.
        source: Where the plan came from.
    """

    frame_mm: np.ndarray
    length_mm: float
    target_depth_mm: float
    tolerance_mm: float | None
    floor_mm: float | None
    source: str
    path: SurfacePath | None = None

    @functools.cached_property
    def cut_path(self) -> SurfacePath:
        """The cut as a path: the curved one, or the line as a path of zero curvature (its
        coordinates are the plan frame's), in metres; built once."""
        if self.path is not None:
            return self.path
        origin, x_axis = self.frame_mm[:3, 3] / 1e3, self.frame_mm[:3, 0]
        end = origin + self.length_mm / 1e3 * x_axis
        return SurfacePath.straight(origin, end, self.frame_mm[:3, 2])


@dataclass(frozen=True)
class Trial:
    """One analysed file."""

    name: str
    track: Track
    tip_mm: np.ndarray
    metrics: mt.CutMetrics


def _vec3(text: str) -> np.ndarray:
    parts = text.split(",")
    try:
        v = np.array([float(p) for p in parts])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{shown(text)}: expected three numbers X,Y,Z") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{shown(text)}: expected three finite numbers X,Y,Z")
    return v


def _point(text: str) -> np.ndarray:
    """A point X,Y,Z [mm] within the workspace bound of the constraint sets."""
    v = _vec3(text)
    if not np.all(np.abs(v) <= WORKSPACE_MM):
        raise argparse.ArgumentTypeError(
            f"{shown(text)}: allowed: every coordinate within -{WORKSPACE_MM:g} to "
            f"{WORKSPACE_MM:g} mm of the robot base"
        )
    return v


def _normal(text: str) -> np.ndarray:
    """A normal NX,NY,NZ, scaled by its largest entry (so that its norm cannot overflow)."""
    v = _vec3(text)
    scale = float(np.max(np.abs(v)))
    return v / scale if scale > 0.0 else v


def register(subparsers) -> None:
    """Add the ``analyze`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "analyze",
        help="metrics, plots and a Table-I report of tracked osteotomy trials",
        description=(
            "Compute the paper's metrics (lateral RMSE, length, time, depth profile) of tracked "
            "trials: plain CSV t,x,y,z [s, mm, base frame], NDI Track/ToolBox CSV, PLUS .mha/.mhd."
        ),
    )
    p.add_argument(
        "files", nargs="+", metavar="FILE", help="tracked trial(s), or run folder(s) of usoctl run"
    )
    plan = p.add_argument_group(
        "plan (either --constraints or --start/--end/--normal; default: a run folder's plan)"
    )
    plan.add_argument(
        "--constraints",
        "--path",
        metavar="FILE",
        help="constraint set (TOML) of the cut, a [line] or a [path] (--path: the same flag; "
        "a curved path's metrics are along its arc length, depth below the local surface)",
    )
    plan.add_argument("--start", type=_point, metavar="X,Y,Z", help="line start, base [mm]")
    plan.add_argument("--end", type=_point, metavar="X,Y,Z", help="line end, base [mm]")
    plan.add_argument("--normal", type=_normal, metavar="NX,NY,NZ", help="outward normal")
    plan.add_argument(
        "--target-depth",
        type=positive_float,
        metavar="MM",
        help="target depth D [mm] (required with --start; overrides the constraint set's)",
    )
    p.add_argument(
        "--bin-mm",
        type=number_in(*BIN_MM_RANGE, "mm"),
        default=1.0,
        metavar="MM",
        help=f"depth bin [mm] (1; {BIN_MM_RANGE[0]:g} to {BIN_MM_RANGE[1]:g})",
    )
    p.add_argument("--calibration", metavar="FILE", help="cell calibration (tracker formats)")
    p.add_argument("--tool", metavar="NAME", help="tool to use: part of its label")
    p.add_argument(
        "--frame-rate",
        type=positive_float,
        default=60.0,
        metavar="HZ",
        help="frame rate of NDI exports without a time column [Hz] (60)",
    )
    p.add_argument(
        "--group",
        action="store_true",
        help="group trials by file-name prefix before the first '_' (M1_3.csv -> M1)",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    p.add_argument(
        "--tolerance-mm",
        type=positive_float,
        metavar="MM",
        help="tolerance band of the top view [mm] (default: the constraint set's lateral_mm)",
    )
    p.set_defaults(func=run_analyze)


def _plan_mm(plan, args, source: str) -> PlanMM:
    """The :class:`PlanMM` of a :class:`~usoctl.plan.Plan`, with ``--target-depth`` and
    ``--tolerance-mm`` applied."""
    depth = args.target_depth if args.target_depth is not None else plan.target_depth * MM_PER_M
    frame = np.array(plan.plan_frame, dtype=float)
    frame[:3, 3] *= MM_PER_M
    tol = args.tolerance_mm
    if tol is None:
        tol = plan.tolerances.lateral * MM_PER_M
    floor = depth + plan.tolerances.floor_margin * MM_PER_M
    return PlanMM(frame, plan.length * MM_PER_M, depth, tol, floor, source, plan.path)


def _plan_from_args(args) -> PlanMM:
    line_args = (args.start, args.end, args.normal)
    if args.constraints is not None:
        if any(a is not None for a in line_args):
            raise UsageError("give either --constraints or --start/--end/--normal, not both")
        from ..plan import load_plan

        return _plan_mm(load_plan(args.constraints), args, str(args.constraints))
    if all(a is None for a in line_args):
        from ..records.run_folder import is_run_folder, plan_from_log_header, read_json_object

        folder = next((Path(f) for f in args.files if is_run_folder(f)), None)
        if folder is not None:
            header = read_json_object(folder / "ticks.json", "a tick log header of usoctl run")
            plan = plan_from_log_header(header, folder / "ticks.json")
            return _plan_mm(plan, args, f"{folder / 'ticks.json'} (the run's plan)")
    if any(a is None for a in (*line_args, args.target_depth)):
        raise UsageError(
            "the plan is missing: give --constraints FILE, or all of --start X,Y,Z --end X,Y,Z "
            "--normal NX,NY,NZ --target-depth MM"
        )
    frame, length = mt.plan_frame_from_points(args.start, args.end, args.normal)
    return PlanMM(frame, length, args.target_depth, args.tolerance_mm, None, "command line")


def _calibration(args):
    if args.calibration is None:
        return None, None
    from ..calibration.calibration_file import load_cell_calibration

    cal = load_cell_calibration(args.calibration)
    return cal.tracker_in_base, cal.tip_in_marker_mm


def read_run_log_track(folder: str | Path) -> Track:
    """The measured tip track of a run folder of ``usoctl run`` (base frame, [mm]).

    A torn last row (a killed run) is dropped and said in the track's ``source``.

    Raises:
        DataError: the folder holds no readable tick log or no measured tip columns.
    """
    from ..records.runlog import read_log_checked

    ticks, dropped = read_log_checked(folder)
    columns = ["t_s", *(f"tip_meas_{a}_m" for a in "xyz")]
    missing = [c for c in columns if c not in ticks]
    if missing:
        raise DataError(
            f"{Path(folder) / 'ticks.json'}: no column {', '.join(missing)}; allowed: the tick "
            "log of usoctl run"
        )
    tip_mm = np.column_stack([ticks[c] for c in columns[1:]]) * MM_PER_M
    source = f"{folder} (usoctl run log, {ticks['t_s'].size} ticks, measured tip"
    source += f"; a torn last row ({dropped} bytes) was dropped)" if dropped else ")"
    return Track(ticks["t_s"], "base", tip_mm, None, 0, source, "runlog")


def _analyse_file(path: str, args, plan: PlanMM, cal) -> Trial:
    from ..records.run_folder import is_run_folder

    if is_run_folder(path):
        track = read_run_log_track(path)
    else:
        try:
            track = read_track(path, tool=args.tool, frame_rate_hz=args.frame_rate)
        except DataError as e:
            if e.key != "tool":
                raise
            raise DataError(f"{e} (--tool NAME: part of it)") from e
    if track.frame == "tracker" and args.calibration is not None and cal[1] is None:
        raise UsageError(f"{args.calibration}: no tip_in_marker_mm, needed for {path}")
    tip = track.tip_in_base(*cal)
    m = mt.compute_path_metrics(
        track.t_s,
        tip,
        plan.cut_path,
        plan.target_depth_mm,
        bin_mm=args.bin_mm,
        dropped_rows=track.dropped_rows,
    )
    return Trial(Path(path).stem, track, tip, m)


def group_name(name: str) -> str:
    """Group of a trial: its file-name stem up to the first ``_`` (``M1_3`` -> ``M1``)."""
    return name.split("_", 1)[0]


def _groups(trials: list[Trial], by_prefix: bool) -> dict[str, list[mt.CutMetrics]]:
    groups: dict[str, list[mt.CutMetrics]] = {}
    for tr in trials:
        groups.setdefault(group_name(tr.name) if by_prefix else "all", []).append(tr.metrics)
    return groups


def _unique_names(trials: list[Trial]) -> list[Trial]:
    seen: dict[str, int] = {}
    out = []
    for tr in trials:
        n = seen.get(tr.name, 0)
        seen[tr.name] = n + 1
        out.append(tr if n == 0 else Trial(f"{tr.name}#{n + 1}", tr.track, tr.tip_mm, tr.metrics))
    return out


def _write_plots(trials: list[Trial], groups, plan: PlanMM, out_dir: str) -> list[Path]:
    paths: list[Path] = []
    for tr in trials:
        paths += plots.plot_trial(
            tr.track.t_s,
            tr.tip_mm,
            plan.frame_mm,
            tr.metrics,
            out_dir,
            tr.name,
            plan.tolerance_mm,
            plan.floor_mm,
            path=plan.path,
        )
    if len(trials) > 1:
        paths.append(plots.plot_groups(groups, Path(out_dir) / "groups.png"))
    return paths


def _trial_dict(tr: Trial) -> dict:
    return {"name": tr.name, "source": tr.track.source, **tr.metrics.to_dict()}


def _output(trials: list[Trial], groups, args) -> str:
    if args.json:
        if len(trials) == 1:
            return json.dumps(_trial_dict(trials[0]), indent=2)
        return json.dumps(
            {
                "trials": [_trial_dict(tr) for tr in trials],
                "groups": {g: mt.summarize(ms) for g, ms in groups.items()},
            },
            indent=2,
        )
    rows = [(tr.name, tr.metrics) for tr in trials]
    text = mt.format_table(rows, groups if len(trials) > 1 else None, markdown=True)
    sources = "\n".join(f"- {tr.name}: {tr.track.source}" for tr in trials)
    return text + "\n" + sources


def run_analyze(args) -> int:
    """Run ``usoctl analyze``; print the table or JSON to stdout, errors to stderr.

    Returns:
        0 on success, 2 for bad input (a file or an argument; one line on stderr).
    """
    try:
        if args.plot:
            output_folder("--plot", args.plot)
        plan = _plan_from_args(args)
        cal = _calibration(args)
        trials = _unique_names([_analyse_file(f, args, plan, cal) for f in args.files])
        groups = _groups(trials, args.group)
        print(_output(trials, groups, args))
        if args.plot:
            for p in _write_plots(trials, groups, plan, args.plot):
                print(f"wrote {p}", file=sys.stderr)
    except UsoctlError as e:  # UsageError, DataError, ConfigError: all bad input
        return report_error("usoctl analyze", e)
    return 0
