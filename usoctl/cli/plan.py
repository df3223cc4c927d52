"""``usoctl plan``: a cut planned in 3D Slicer (markups) -> a constraint set for ``usoctl run``.

The written set is checked as ``usoctl check`` checks it before it is kept: it must load
(:func:`usoctl.plan.load_plan`: the line or path longer than the blade's edge, inside the
workspace, a path the blade can follow) and pass the envelope preflight
(:func:`usoctl.runtime.envelope.plan_envelope`, the same function ``check`` and ``run`` call:
the whole program rehearsed on the kinematic model of the cell, which refuses a normal into the
bone, an end out of the arm's reach, a joint at its limit). A refused plan is not kept: one
line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .common import EXIT_OK, number_in, output_file, positive_float
from .run import TICK_MS_RANGE


def _vector(text: str) -> np.ndarray:
    parts = text.split(",")
    try:
        v = np.array([float(p) for p in parts], dtype=float)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not three numbers x,y,z") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.any(v):
        raise argparse.ArgumentTypeError(f"{text!r}: allowed: three finite numbers x,y,z, not 0")
    return v


def register(subparsers) -> None:
    """Add the ``plan`` subcommand."""
    p = subparsers.add_parser(
        "plan",
        help="turn a 3D Slicer plan (markups) into a constraint set",
        description="Read the planned cut (a Line markup, or a Curve markup for a curved cut "
        "on a plane surface) and the surface normal (a Plane "
        "markup, a one-point Fiducial markup outside the bone, or --normal) from Slicer "
        "markups files, map them to the robot base with an image registration and write a "
        "constraint set that usoctl run accepts.",
    )
    p.add_argument("markups", nargs="+", help="Slicer markups files (.mrk.json)")
    p.add_argument(
        "--registration", required=True, help="image registration (usoctl register-image)"
    )
    p.add_argument("--depth", type=positive_float, required=True, metavar="MM", help="depth [mm]")
    p.add_argument("--pass-depth", type=positive_float, metavar="MM", help="depth per pass [mm]")
    p.add_argument("--speed", type=positive_float, metavar="MM_S", help="cutting speed [mm/s]")
    p.add_argument(
        "--normal",
        type=_vector,
        metavar="X,Y,Z",
        help="outward surface normal in the ROBOT BASE frame (instead of a markup)",
    )
    p.add_argument(
        "--template",
        metavar="TOML",
        help="constraint set to take speeds and tolerances from (default: the shipped one)",
    )
    p.add_argument(
        "--curve",
        choices=("cardinal", "linear"),
        default="cardinal",
        help="how a Curve markup runs between its control points (the file does not say): "
        "cardinal (Slicer's default curve type: a cubic spline through every point; default) "
        "or linear (straight segments)",
    )
    p.add_argument(
        "--curve-spacing",
        type=positive_float,
        default=1.0,
        metavar="MM",
        help="largest distance between two written points of a curved path [mm] (1; 0.1 to 10)",
    )
    p.add_argument(
        "--surface-model",
        metavar="MODEL",
        help="the bone surface of a Curve as a model exported from Slicer (STL, OBJ or PLY, "
        "image frame, mm; SPACE=RAS/LPS as its header says): written next to --out in the "
        "robot base as <out>_surface.stl (instead of a Plane or --normal)",
    )
    p.add_argument("--name", help="procedure name (default: from the markups file)")
    p.add_argument("--out", required=True, help="constraint set to write (TOML)")
    p.add_argument(
        "--cell",
        help="cell file the plan is rehearsed on (as usoctl check; default: the shipped one)",
    )
    p.add_argument(
        "--tick-ms",
        type=number_in(*TICK_MS_RANGE, "ms"),
        default=1.0,
        metavar="MS",
        help="control period of the rehearsal [ms] (1, the default of usoctl run; give the "
        "run's own when it differs)",
    )
    p.add_argument("--json", action="store_true", help="print the plan as JSON")
    p.set_defaults(func=cmd_plan)


def cmd_plan(args) -> int:
    from ..errors import UsoctlError
    from ..plan import load_plan
    from ..slicer.markups import read_markups_json
    from ..slicer.planning import (
        SlicerCurve,
        constraint_set_text,
        planned_cut,
        write_constraint_set,
        write_surface_model,
    )
    from ..slicer.registration import load_registration

    out = output_file("--out", args.out)
    registration = load_registration(args.registration)
    markups = [m for path in args.markups for m in read_markups_json(path)]
    template = load_plan(args.template)
    cut = planned_cut(
        markups, registration, args.normal, args.curve, args.curve_spacing, args.surface_model
    )
    name = args.name or f"Slicer plan {', '.join(args.markups)}"
    model = None
    if isinstance(cut, SlicerCurve) and cut.model is not None:
        model = write_surface_model(*cut.model, out.with_name(f"{out.stem}_surface.stl"))
    text = constraint_set_text(
        cut,
        template,
        args.depth,
        args.pass_depth,
        args.speed,
        name,
        args.registration,
        model.name if model is not None else "",
    )
    try:
        plan = write_constraint_set(text, out, tool=template.tool)
        envelope = check_envelope(plan, args.cell, out, args.tick_ms * 1e-3)
    except UsoctlError:
        if model is not None:
            model.unlink(missing_ok=True)
        raise
    summary = plan.summary_dict()
    summary["envelope"] = envelope
    summary["normal_source"] = cut.normal_source
    summary["normal_tilt_deg"] = cut.tilt_deg
    if args.json:
        print(json.dumps(summary))
    else:
        what = "line"
        if isinstance(cut, SlicerCurve):
            what = f"{cut.curve} path through {len(cut.control_mm)} control points " + (
                f"on the model {model}"
                if model is not None
                else f"({len(cut.points_mm)} points at most {cut.spacing_mm:g} mm apart)"
            )
        sys.stdout.write(
            f"wrote {out}: {summary['length_mm']:.2f} mm {what} from {summary['entry_mm']} mm, "
            f"normal {np.round(plan.normal, 6).tolist()} ({cut.normal_source}"
            + (f", turned {cut.tilt_deg:.2f} deg" if cut.tilt_deg > 0.005 else "")
            + f"), {summary['target_depth_mm']:g} mm in {plan.passes} pass(es); envelope "
            f"preflight passed ({envelope['preflight_s']:.2f} s)\n"
        )
    return EXIT_OK


def check_envelope(plan, cell_file: str | None, out, tick_s: float = 1e-3) -> dict:
    """The envelope preflight of the written plan on the cell at the tick ``tick_s`` [s] (as
    ``usoctl check``); a refused plan's file is removed.

    Raises:
        PreflightRefused: the rehearsal refused the plan (naming the file and the reason).
    """
    from ..errors import PreflightRefused, UsoctlError
    from ..model.cell import load_cell
    from ..runtime.cut import build_cut
    from ..runtime.envelope import plan_envelope

    try:
        report = plan_envelope(build_cut(plan, load_cell(cell_file), tick_s))
    except UsoctlError:
        out.unlink(missing_ok=True)
        raise
    if not report["passed"]:
        out.unlink(missing_ok=True)
        raise PreflightRefused(
            f"{out}: not kept: the planned cut is refused before any motion (the envelope "
            f"preflight of usoctl check and run): {report['refusal']}",
            report,
        )
    return report
