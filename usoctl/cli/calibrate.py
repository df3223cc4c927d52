"""``usoctl calibrate {hand-eye, pivot, tip}`` and ``usoctl register``.

Handlers return an exit code: 0 success, 2 bad input (one line on stderr naming the file, row
or flag and the value). Output files are checked before any work: not a folder, in an existing
folder.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..calibration import handeye, io, pivot, tip
from ..calibration.calibration_file import (
    CellCalibration,
    load_cell_calibration,
    save_cell_calibration,
)
from ..calibration.register import register_points, write_registered
from ..errors import UsageError, UsoctlError
from .common import number_in, output_file, report_error

#: Argument types of the per-axis noise options.
NOISE_MM = number_in(0.0, handeye.MAX_NOISE_MM, "mm")
NOISE_DEG = number_in(0.0, handeye.MAX_NOISE_DEG, "deg")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    if getattr(args, "json", False):
        json.dump(payload, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(text.rstrip() + "\n")


def _run(fn, args: argparse.Namespace) -> int:
    try:
        for flag in ("out", "tool_out"):
            if getattr(args, flag, None):
                output_file(f"--{flag.replace('_', '-')}", getattr(args, flag))
        return fn(args)
    except UsoctlError as e:
        command = " ".join(filter(None, (args.command, getattr(args, "calibrate_command", None))))
        return report_error(f"usoctl {command}", e)


def _write(flag: str, path: str | Path, write, *write_args) -> Any:
    """``write(*write_args)``; a file that cannot be written is a :class:`UsageError`."""
    try:
        return write(*write_args)
    except OSError as e:
        raise UsageError(f"{flag} {str(path)!r}: cannot write the file: {e.strerror or e}") from e


def _rows(record: io.Record, idx: list[int]) -> list[int]:
    """1-based data row numbers."""
    return [int(i) + 1 for i in idx]


def _labels(record: io.Record) -> list[str]:
    return [record.where(i) for i in range(len(record))]


def _fmt(T: np.ndarray) -> str:
    return "\n".join("  [" + ", ".join(f"{v:12.6f}" for v in row) + "]" for row in T)


# --- hand-eye ------------------------------------------------------------------------------


def _hand_eye(args: argparse.Namespace) -> int:
    rec = io.read_record(args.poses)
    A = io.flange_poses(rec)
    M = io.poses(rec, "tool_")
    noise = handeye.Noise(
        args.tracker_noise_mm, args.tracker_noise_deg, args.robot_noise_mm, args.robot_noise_deg
    )
    r = handeye.solve_hand_eye(
        A,
        M,
        noise=noise,
        refine_solution=not args.no_refine,
        reject_outliers=not args.keep_outliers,
        labels=_labels(rec),
    )
    payload = {
        "marker_in_flange": r.marker_in_flange.tolist(),
        "tracker_in_base": r.tracker_in_base.tolist(),
        "residual_rot_deg": r.residual_rot_deg.tolist(),
        "residual_trans_mm": r.residual_trans_mm.tolist(),
        "rms_rot_deg": r.rms_rot_deg,
        "rms_trans_mm": r.rms_trans_mm,
        "n_poses": r.n_poses,
        "n_used": r.n_used,
        "outlier_rows": _rows(rec, r.outlier_rows),
        "outlier_lines": [int(rec.lines[i]) for i in r.outlier_rows],
        "cond_rot": r.cond_rot,
        "cond_trans": r.cond_trans,
        "refined": r.refined,
        "notes": r.notes,
        "input_sha256": rec.sha256,
    }
    if args.out:
        cal = CellCalibration(
            tracker_in_base=r.tracker_in_base,
            marker_in_flange=r.marker_in_flange,
            tip_in_marker_mm=None,
            created=_now(),
            residuals={
                "hand_eye_rms_rot_deg": r.rms_rot_deg,
                "hand_eye_rms_trans_mm": r.rms_trans_mm,
            },
            inputs={Path(args.poses).name: rec.sha256},
        )
        _write("--out", args.out, save_cell_calibration, cal, args.out)
        payload["out"] = str(args.out)
    text = (
        f"hand-eye: {r.n_used} of {r.n_poses} poses used\n"
        f"marker_in_flange [mm]:\n{_fmt(r.marker_in_flange)}\n"
        f"tracker_in_base [mm]:\n{_fmt(r.tracker_in_base)}\n"
        f"RMS residual: {r.rms_trans_mm:.4f} mm, {r.rms_rot_deg:.4f} deg\n"
    )
    for i in r.outlier_rows:
        text += (
            f"outlier: {rec.where(i)}: {r.residual_trans_mm[i]:.3f} mm, "
            f"{r.residual_rot_deg[i]:.3f} deg\n"
        )
    _emit(args, payload, text)
    return 0


# --- pivot ---------------------------------------------------------------------------------


def _pivot(args: argparse.Namespace) -> int:
    rec = io.read_record(args.poses)
    prefix = "tool_" if rec.has("tool_x") and not rec.has("x") else ""
    T = io.poses(rec, prefix)
    r = pivot.solve_pivot(
        T, noise_trans_mm=args.noise_mm, noise_rot_deg=args.noise_deg, labels=_labels(rec)
    )
    payload = {
        "tip_in_marker_mm": r.tip_in_marker_mm.tolist(),
        "pivot_in_tracker_mm": r.pivot_in_tracker_mm.tolist(),
        "rmse_mm": r.rmse_mm,
        "residual_mm": r.residual_mm.tolist(),
        "spread_deg": r.spread_deg,
        "n_poses": len(T),
        "n_used": r.n_used,
        "outlier_rows": _rows(rec, r.outlier_rows),
        "sphere_center_mm": r.sphere_center_mm.tolist(),
        "sphere_radius_mm": r.sphere_radius_mm,
        "input_sha256": rec.sha256,
    }
    if args.out:
        if args.calibration:
            old = load_cell_calibration(args.calibration)
            cal = CellCalibration(
                old.tracker_in_base,
                old.marker_in_flange,
                r.tip_in_marker_mm,
                created=_now(),
                residuals={**old.residuals, "pivot_rmse_mm": r.rmse_mm},
                inputs={**old.inputs, Path(args.poses).name: rec.sha256},
            )
        else:
            cal = CellCalibration(
                np.eye(4),
                None,
                r.tip_in_marker_mm,
                created=_now(),
                residuals={"pivot_rmse_mm": r.rmse_mm},
                inputs={Path(args.poses).name: rec.sha256},
            )
        _write("--out", args.out, save_cell_calibration, cal, args.out)
        payload["out"] = str(args.out)
    text = (
        f"pivot: {r.n_used} of {len(T)} poses, spread {r.spread_deg:.1f} deg\n"
        f"tip_in_marker_mm = {r.tip_in_marker_mm.round(4).tolist()}\n"
        f"pivot_in_tracker_mm = {r.pivot_in_tracker_mm.round(4).tolist()}\n"
        f"rmse_mm = {r.rmse_mm:.4f}  (sphere fit: radius {r.sphere_radius_mm:.4f} mm vs "
        f"|tip| {np.linalg.norm(r.tip_in_marker_mm):.4f} mm)\n"
    )
    for i in r.outlier_rows:
        text += f"outlier: {rec.where(i)}: {r.residual_mm[i]:.3f} mm\n"
    _emit(args, payload, text)
    return 0


# --- tip -----------------------------------------------------------------------------------


def _tip(args: argparse.Namespace) -> int:
    from ..model.tool import load_tool
    from ..resources import robot_file

    tool_in = args.tool or robot_file("osteotome.toml")
    if args.tool_out:
        load_tool(tool_in)  # the tool file to copy is valid (ConfigError naming it)
    cal = load_cell_calibration(args.calibration)
    rec = io.read_record(args.points)
    A = io.flange_poses(rec)
    p = io.points(rec, ("tip_x", "tip_y", "tip_z"))
    r = tip.solve_tip(A, p, cal.tracker_in_base, labels=_labels(rec))
    payload = {
        "tip_in_flange_mm": r.tip_in_flange_mm.tolist(),
        "residual_mm": r.residual_mm.tolist(),
        "rmse_mm": r.rmse_mm,
        "spread_deg": r.spread_deg,
        "n_points": len(A),
        "n_used": r.n_used,
        "outlier_rows": _rows(rec, r.outlier_rows),
        "input_sha256": rec.sha256,
    }
    if args.tool_out:
        write_args = (tool_in, args.tool_out, r.tip_in_flange_mm)
        _write("--tool-out", args.tool_out, tip.write_tool_tip, *write_args)
        payload["tool_out"] = str(args.tool_out)
    text = (
        f"tip: {r.n_used} of {len(A)} rows, spread {r.spread_deg:.1f} deg\n"
        f"tip_in_flange_mm = {r.tip_in_flange_mm.round(4).tolist()}\n"
        f"rmse_mm = {r.rmse_mm:.4f}\n"
    )
    for i in r.outlier_rows:
        text += f"outlier: {rec.where(i)}: {r.residual_mm[i]:.3f} mm\n"
    _emit(args, payload, text)
    return 0


# --- register ------------------------------------------------------------------------------


def _register(args: argparse.Namespace) -> int:
    from ..config import Table, load_toml

    cal = load_cell_calibration(args.calibration)
    rec = io.read_record(args.points, text_columns=("label",))
    # The [line] values the registration reads from the input, checked as load_plan would.
    line = Table(load_toml(args.constraints), args.constraints).table("line")
    line.vector("entry_mm", 3)
    if line.has("end_mm"):
        line.vector("end_mm", 3)
    planned = line.vector("normal", 3) if line.has("normal") else None
    reg = register_points(rec, cal.tracker_in_base, planned)
    written = _write("--out", args.out, write_registered, args.constraints, args.out, reg)
    payload = {
        "entry_mm": reg.entry_mm.tolist(),
        "end_mm": None if reg.end_mm is None else reg.end_mm.tolist(),
        "normal": None if reg.normal is None else reg.normal.tolist(),
        "plane_rms_mm": reg.plane_rms_mm,
        "counts": reg.counts,
        "written": written,
        "out": str(args.out),
        "input_sha256": rec.sha256,
    }
    text = f"registered entry_mm = {reg.entry_mm.round(4).tolist()} -> {args.out}\n"
    if reg.normal is not None:
        text += f"normal = {reg.normal.round(6).tolist()} (plane RMS {reg.plane_rms_mm:.3f} mm)\n"
    _emit(args, payload, text)
    return 0


# --- parsers -------------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``calibrate`` (hand-eye, pivot, tip) and ``register`` subcommands."""
    cal = subparsers.add_parser("calibrate", help="calibrate the cell from recorded CSVs")
    sub = cal.add_subparsers(dest="calibrate_command", required=True)

    he = sub.add_parser("hand-eye", help="robot-world hand-eye (AX=YB): tracker and marker")
    he.add_argument("poses", help="CSV: ee_x..ee_qz (or q1..q7 [deg]) and tool_x..tool_qz")
    he.add_argument("--json", action="store_true", help="print the result as JSON")
    he.add_argument("--out", help="write a cell calibration file (TOML)")
    he.add_argument("--no-refine", action="store_true", help="closed form (Shah 2013) only")
    he.add_argument("--keep-outliers", action="store_true", help="flag but do not drop")
    d = handeye.Noise()
    he.add_argument("--tracker-noise-mm", type=NOISE_MM, default=d.tracker_trans_mm)
    he.add_argument("--tracker-noise-deg", type=NOISE_DEG, default=d.tracker_rot_deg)
    he.add_argument("--robot-noise-mm", type=NOISE_MM, default=d.robot_trans_mm)
    he.add_argument("--robot-noise-deg", type=NOISE_DEG, default=d.robot_rot_deg)
    he.set_defaults(func=lambda a: _run(_hand_eye, a))

    pv = sub.add_parser("pivot", help="pivot calibration: tip in the marker frame")
    pv.add_argument("poses", help="CSV: x,y,z,qw,qx,qy,qz (marker in tracker) [mm]")
    pv.add_argument("--json", action="store_true")
    pv.add_argument("--out", help="write a cell calibration file with tip_in_marker_mm")
    pv.add_argument("--calibration", help="cell file to copy the other transforms from")
    pv.add_argument("--noise-mm", type=NOISE_MM, default=0.07, help="per-axis [mm] (weights)")
    pv.add_argument("--noise-deg", type=NOISE_DEG, default=0.06, help="per-axis [deg] (weights)")
    pv.set_defaults(func=lambda a: _run(_pivot, a))

    tp = sub.add_parser("tip", help="tip calibration: tip in the flange frame (digitizer)")
    tp.add_argument("points", help="CSV: ee_x..ee_qz (or q1..q7) and tip_x,tip_y,tip_z [mm]")
    tp.add_argument("--calibration", required=True, help="cell calibration file")
    tp.add_argument("--json", action="store_true")
    tp.add_argument("--tool", help="tool file to copy (default: the shipped osteotome.toml)")
    tp.add_argument("--tool-out", help="write the tool file with the new tip_in_flange")
    tp.set_defaults(func=lambda a: _run(_tip, a))

    rg = subparsers.add_parser("register", help="move a constraint set to digitised points")
    rg.add_argument("points", help="CSV: label (entry/end/surface), x, y, z in tracker [mm]")
    rg.add_argument("--calibration", required=True, help="cell calibration file")
    rg.add_argument("--constraints", required=True, help="input constraint set (TOML)")
    rg.add_argument("--out", required=True, help="output constraint set (TOML)")
    rg.add_argument("--json", action="store_true")
    rg.set_defaults(func=lambda a: _run(_register, a))
