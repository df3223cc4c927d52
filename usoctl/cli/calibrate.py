"""``usoctl calibrate {hand-eye, pivot, tip, plan-poses, capture, verify}`` and ``usoctl register``.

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
from .common import number_in, output_file, port_number, report_error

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
    r = handeye.solve_hand_eye(
        A,
        M,
        noise=_noise(args),
        refine_solution=not args.no_refine,
        reject_outliers=not args.keep_outliers,
        labels=_labels(rec),
    )
    dropped = set(r.outlier_rows) if r.n_used < r.n_poses else set()
    used = [i for i in range(r.n_poses) if i not in dropped]
    e = handeye.expected_error(A[used], r.marker_in_flange, r.tracker_in_base, _noise(args))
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
        "expected_error": _expected(e),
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
                "hand_eye_expected_marker_in_flange_mm": e.marker_in_flange_trans_mm,
                "hand_eye_expected_tracker_in_base_mm": e.tracker_in_base_trans_mm,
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
        f"expected error (propagated noise, RMS): marker_in_flange "
        f"{e.marker_in_flange_trans_mm:.3f} mm, tracker_in_base "
        f"{e.tracker_in_base_trans_mm:.3f} mm\n"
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


# --- plan-poses, capture, verify ---------------------------------------------------------


def _noise(args: argparse.Namespace) -> handeye.Noise:
    return handeye.Noise(
        args.tracker_noise_mm, args.tracker_noise_deg, args.robot_noise_mm, args.robot_noise_deg
    )


def _expected(e: handeye.ExpectedError) -> dict[str, float]:
    return {
        "marker_in_flange_trans_mm": e.marker_in_flange_trans_mm,
        "marker_in_flange_rot_deg": e.marker_in_flange_rot_deg,
        "tracker_in_base_trans_mm": e.tracker_in_base_trans_mm,
        "tracker_in_base_rot_deg": e.tracker_in_base_rot_deg,
    }


def _plan_poses(args: argparse.Namespace) -> int:
    from ..calibration import capture, poses
    from ..calibration.setup import load_setup
    from ..model.kinematics import RobotModel

    if args.verify and not args.verify_out:
        raise UsageError("--verify N needs --verify-out FILE (the held-out poses' plan)")
    if args.verify_out:
        output_file("--verify-out", args.verify_out)
    setup = load_setup(args.setup, args.volume)
    plan = poses.plan_poses(
        RobotModel.load(),
        setup,
        args.poses,
        n_verify=args.verify,
        noise=_noise(args),
        seed=args.seed,
    )
    e = plan.expected
    summary = (
        f"expected error (propagated noise, RMS): marker_in_flange "
        f"{e.marker_in_flange_trans_mm:.3f} mm / {e.marker_in_flange_rot_deg:.4f} deg, "
        f"tracker_in_base {e.tracker_in_base_trans_mm:.3f} mm / {e.tracker_in_base_rot_deg:.4f} deg"
    )
    feas = plan.feasibility
    comments = [
        f"usoctl calibrate plan-poses: {len(plan.q)} hand-eye poses, setup {setup.source}",
        f"{len(feas.q)} of {feas.n_candidates} candidates feasible; refused {feas.refused}",
        f"relative rotations: RMS {plan.spread_deg:.1f} deg; {summary}",
    ]
    _write("--out", args.out, capture.write_plan, args.out, plan.q, comments)
    if args.verify_out:
        held = [f"usoctl calibrate plan-poses: {args.verify} held-out poses for verify"]
        _write(
            "--verify-out",
            args.verify_out,
            capture.write_plan,
            args.verify_out,
            plan.verify_q,
            held,
        )
    payload = {
        "out": str(args.out),
        "verify_out": args.verify_out,
        "q_deg": np.rad2deg(plan.q).tolist(),
        "verify_q_deg": np.rad2deg(plan.verify_q).tolist(),
        "expected_error": _expected(e),
        "relative_rotation_rms_deg": plan.spread_deg,
        "candidates": feas.n_candidates,
        "feasible": len(feas.q),
        "refused": feas.refused,
    }
    text = (
        f"plan-poses: {len(plan.q)} poses -> {args.out}"
        + (f", {args.verify} held-out -> {args.verify_out}" if args.verify_out else "")
        + f"\n{comments[1]}\n{comments[2]}\n"
    )
    _emit(args, payload, text)
    return 0


def _marker_source(args: argparse.Namespace):
    from ..calibration import tracker_sources

    if args.tracker == "ndi":
        if not args.ndi_rom:
            raise UsageError("--tracker ndi needs --ndi-rom FILE (the marker's ROM file)")
        return tracker_sources.NdiMarkerSource(
            args.ndi_rom, args.ndi_type, args.ndi_serial_port, args.ndi_ip
        )
    if not args.igtl_device:
        raise UsageError("--tracker igtl needs --igtl-device NAME (e.g. MarkerToTracker)")
    return tracker_sources.IgtlMarkerSource(args.igtl_device, args.igtl_host, args.igtl_port)


def _capture(args: argparse.Namespace) -> int:
    from ..calibration import capture
    from ..calibration.setup import load_setup
    from ..model.kinematics import RobotModel

    setup = load_setup(args.setup)
    model = RobotModel.load()
    margin = model.cell.joint_limit_margin if model.cell else 0.0
    if (args.robot == "sim") != (args.tracker == "sim"):
        raise UsageError(
            f"--robot {args.robot} with --tracker {args.tracker}: the simulated tracker sees "
            "only the simulated robot; allowed: --robot sim --tracker sim, or --robot fri "
            "with --tracker ndi or igtl"
        )
    job = capture.CaptureJob(
        plan=args.plan,
        out=args.out,
        setup=setup,
        model=model,
        v_max=model.v_max * (model.cell.velocity_scale if model.cell else 1.0),
        dt=args.dt_ms * 1e-3,
        log=args.log,
        limits=(model.q_lower + margin, model.q_upper - margin),
        progress=lambda line: print(line, file=sys.stderr, flush=True),
    )
    source: Any
    robot: Any
    if args.robot == "sim":
        from ..drivers.kinematic import KinematicPlant

        numbers, plan_q, _ = capture.read_plan(args.plan)
        hidden = [
            plan_q[i] for i, k in enumerate(numbers) if int(k) in setup.simulation.hidden_poses
        ]
        cell = capture.SimulatedCell(
            KinematicPlant(), model, setup, np.array(hidden).reshape(-1, 7)
        )
        robot, source = cell.robot, cell
    else:
        from ..drivers.fri import FriDriver
        from ..model.joint_limits import JointLimits

        limits = JointLimits(model.q_lower, model.q_upper, margin, job.v_max)
        robot = FriDriver(limits, host=args.fri_host, port=args.fri_port, version=args.fri_version)
        try:
            source = _marker_source(args)
        except BaseException:
            robot.stop()  # nothing commanded yet: closes the socket
            raise
    try:
        summary = capture.run_capture(job, robot, source)
    except KeyboardInterrupt:
        _, _, sha = capture.read_plan(args.plan)
        n = len(capture.recorded_poses(Path(args.out), sha))
        print(
            f"usoctl calibrate capture: interrupted; {n} poses are in {args.out}: run the same "
            "command again to resume",
            file=sys.stderr,
        )
        return 130
    finally:
        if hasattr(source, "close"):
            source.close()
    payload = {
        "out": summary.out,
        "log": summary.log,
        "recorded": summary.recorded,
        "skipped": summary.skipped,
    }
    text = (
        f"capture: {len(summary.recorded)} poses recorded, {len(summary.skipped)} already in "
        f"{summary.out} (log {summary.log})\n"
    )
    _emit(args, payload, text)
    return 0


def _verify(args: argparse.Namespace) -> int:
    from ..calibration.setup import load_setup
    from ..calibration.verify import verify_calibration
    from .common import EXIT_FAULT, EXIT_OK

    if not args.poses and not args.divots:
        raise UsageError("verify needs --poses (held-out poses), --divots (pointer divots) or both")
    cal = load_cell_calibration(args.calibration)
    threshold = (
        args.threshold_mm if args.threshold_mm is not None else load_setup(args.setup).tre_mm
    )
    kw: dict[str, Any] = {}
    if args.poses:
        rec = io.read_record(args.poses)
        kw["flange_in_base"], kw["marker_in_tracker"] = io.flange_poses(rec), io.poses(rec, "tool_")
    if args.divots:
        drec = io.read_record(args.divots, text_columns=("label",))
        kw["divot_in_base"] = io.points(drec, ("divot_x", "divot_y", "divot_z"))
        kw["tip_in_tracker"] = io.points(drec, ("tip_x", "tip_y", "tip_z"))
    r = verify_calibration(cal.tracker_in_base, cal.marker_in_flange, threshold, **kw)
    verdict = "PASS" if r.passed else "FAIL"
    payload = {
        "passed": r.passed,
        "threshold_mm": r.threshold_mm,
        "pose_tre_mm": r.pose_tre_mm.tolist(),
        "pose_rot_deg": r.pose_rot_deg.tolist(),
        "divot_tre_mm": r.divot_tre_mm.tolist(),
        "rms_pose_tre_mm": None if not len(r.pose_tre_mm) else r.rms_pose_mm,
        "rms_divot_tre_mm": None if not len(r.divot_tre_mm) else r.rms_divot_mm,
    }
    text = f"verify: {verdict} (acceptance: RMS TRE <= {r.threshold_mm:g} mm)\n"
    if len(r.pose_tre_mm):
        text += (
            f"held-out poses: {len(r.pose_tre_mm)}, TRE RMS {r.rms_pose_mm:.3f} mm, max "
            f"{np.max(r.pose_tre_mm):.3f} mm; rotation RMS "
            f"{np.sqrt(np.mean(r.pose_rot_deg**2)):.4f} deg\n"
        )
    if len(r.divot_tre_mm):
        text += (
            f"divots: {len(r.divot_tre_mm)}, TRE RMS {r.rms_divot_mm:.3f} mm, max "
            f"{np.max(r.divot_tre_mm):.3f} mm\n"
        )
    _emit(args, payload, text)
    return EXIT_OK if r.passed else EXIT_FAULT


def _noise_flags(p: argparse.ArgumentParser) -> None:
    d = handeye.Noise()
    p.add_argument("--tracker-noise-mm", type=NOISE_MM, default=d.tracker_trans_mm)
    p.add_argument("--tracker-noise-deg", type=NOISE_DEG, default=d.tracker_rot_deg)
    p.add_argument("--robot-noise-mm", type=NOISE_MM, default=d.robot_trans_mm)
    p.add_argument("--robot-noise-deg", type=NOISE_DEG, default=d.robot_rot_deg)


def _pose_count(text: str) -> int:
    """An argparse type: a number of poses, 0 to 10000."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v <= 10000:
        raise argparse.ArgumentTypeError(f"{v}: allowed: 0 to 10000 poses")
    return v


def _register_workflow(sub: argparse._SubParsersAction) -> None:
    pp = sub.add_parser("plan-poses", help="plan hand-eye poses (joint limits, volume, collisions)")
    pp.add_argument("--poses", type=_pose_count, default=25, help="hand-eye poses")
    pp.add_argument(
        "--verify",
        type=_pose_count,
        default=0,
        help="held-out poses for verify (needs --verify-out)",
    )
    pp.add_argument("--out", required=True, help="pose plan CSV (pose, q1..q7 [deg])")
    pp.add_argument("--verify-out", help="held-out pose plan CSV")
    pp.add_argument("--setup", help="calibration setup (default: the shipped one)")
    pp.add_argument("--volume", help="tracker volume file (default: the setup's)")
    pp.add_argument("--seed", type=int, default=0)
    pp.add_argument("--json", action="store_true")
    _noise_flags(pp)
    pp.set_defaults(func=lambda a: _run(_plan_poses, a))

    cp = sub.add_parser("capture", help="drive through a pose plan and record robot + tracker")
    cp.add_argument("plan", help="pose plan CSV (usoctl calibrate plan-poses)")
    cp.add_argument("--out", required=True, help="record CSV (resumed when it exists)")
    cp.add_argument("--log", help="JSON-lines log (default: <out>.log.jsonl)")
    cp.add_argument("--setup", help="calibration setup (default: the shipped one)")
    cp.add_argument("--robot", choices=("sim", "fri"), default="sim")
    cp.add_argument("--tracker", choices=("sim", "ndi", "igtl"), default="sim")
    cp.add_argument(
        "--dt-ms",
        type=number_in(0.5, 100.0, "ms"),
        default=10.0,
        help="command period [ms] (over FRI: the controller's send period)",
    )
    cp.add_argument("--fri-host", default="0.0.0.0")
    cp.add_argument("--fri-port", type=port_number, default=30200)
    cp.add_argument("--fri-version", default="2.5")
    cp.add_argument("--ndi-rom", help="the marker's ROM file (--tracker ndi)")
    cp.add_argument("--ndi-type", default="polaris", choices=("polaris", "vega"))
    cp.add_argument("--ndi-serial-port")
    cp.add_argument("--ndi-ip")
    cp.add_argument("--igtl-host", default="127.0.0.1")
    cp.add_argument("--igtl-port", type=port_number, default=18944)
    cp.add_argument("--igtl-device", help="TRANSFORM device name of the marker")
    cp.add_argument("--json", action="store_true")
    cp.set_defaults(func=lambda a: _run(_capture, a))

    vf = sub.add_parser("verify", help="target registration error against the acceptance")
    vf.add_argument("--calibration", required=True, help="cell calibration file")
    vf.add_argument("--poses", help="held-out record CSV (ee_* or q1..q7, tool_*)")
    vf.add_argument("--divots", help="CSV: divot_x..z (base), tip_x..z (tracker) [mm]")
    vf.add_argument("--setup", help="calibration setup with [acceptance] tre_mm")
    vf.add_argument(
        "--threshold-mm",
        type=number_in(0.0, 100.0, "mm"),
        help="acceptance threshold (default: the setup's)",
    )
    vf.add_argument("--json", action="store_true")
    vf.set_defaults(func=lambda a: _run(_verify, a))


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
    _noise_flags(he)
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

    _register_workflow(sub)

    rg = subparsers.add_parser("register", help="move a constraint set to digitised points")
    rg.add_argument("points", help="CSV: label (entry/end/surface), x, y, z in tracker [mm]")
    rg.add_argument("--calibration", required=True, help="cell calibration file")
    rg.add_argument("--constraints", required=True, help="input constraint set (TOML)")
    rg.add_argument("--out", required=True, help="output constraint set (TOML)")
    rg.add_argument("--json", action="store_true")
    rg.set_defaults(func=lambda a: _run(_register, a))
