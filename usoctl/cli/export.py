"""``usoctl export``: a run (or a tracked trial) as 3D Slicer files in image coordinates; a
constraint set (``.toml``) as a preview of the planned cut before cutting."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..errors import UsageError
from .common import EXIT_OK, output_folder, positive_float

MM_PER_M = 1000.0


def register(subparsers) -> None:
    """Add the ``export`` subcommand."""
    p = subparsers.add_parser(
        "export",
        help="a plan, a run or a tracked trial as Slicer markups and a kerf model, in image "
        "coordinates",
        description="For a constraint set (.toml), before cutting: write the planned line or "
        "path and the floor under it as Slicer markups files and the kerf volume as an OBJ "
        "model. For a run or a tracked trial, for review: the planned line, the executed tip "
        "path and the deepest-point profile as markups and the kerf cut as an OBJ model. "
        "Everything in the image frame of an image registration (usoctl register-image).",
    )
    p.add_argument(
        "source",
        metavar="PLAN_LOG_OR_TRIAL",
        help="constraint set (.toml), run folder of usoctl run, or a track",
    )
    p.add_argument("--registration", required=True, help="image registration (TOML)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    p.add_argument(
        "--constraints", help="constraint set of a tracked trial (a run folder has its own)"
    )
    p.add_argument("--calibration", help="cell calibration (tracker-frame track formats)")
    p.add_argument("--tool", metavar="NAME", help="track file: the tool to use (part of a label)")
    p.add_argument("--bin-mm", type=positive_float, default=1.0, help="depth bin [mm] (1)")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from ..analysis.track_files import read_track
    from ..model.tool import load_tool
    from ..plan import load_plan
    from ..records.run_folder import is_run_folder, plan_from_log_header, read_json_object
    from ..slicer.export import review_geometry, write_review
    from ..slicer.registration import load_registration
    from .analyze import read_run_log_track

    folder = output_folder("--out", args.out)
    registration = load_registration(args.registration)
    if Path(args.source).suffix.lower() == ".toml" and not is_run_folder(args.source):
        return export_plan(args, registration, folder)
    if is_run_folder(args.source):
        track = read_run_log_track(args.source)
        header = read_json_object(Path(args.source) / "ticks.json", "the tick log of usoctl run")
        plan = (
            load_plan(args.constraints)
            if args.constraints
            else plan_from_log_header(header, Path(args.source) / "ticks.json")
        )
    else:
        if not args.constraints:
            raise UsageError(
                f"{args.source}: a tracked trial needs --constraints (its plan); a run folder "
                "of usoctl run holds its own"
            )
        plan = load_plan(args.constraints)
        track = read_track(args.source, tool=args.tool)
    cal: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
    if track.frame == "tracker":
        if not args.calibration:
            raise UsageError(f"{args.source}: a tracker-frame track needs --calibration")
        from ..calibration.calibration_file import load_cell_calibration

        c = load_cell_calibration(args.calibration)
        cal = (c.tracker_in_base, c.tip_in_marker_mm)
    tip_mm = track.tip_in_base(*cal)
    frame = np.array(plan.plan_frame, dtype=float)
    frame[:3, 3] *= MM_PER_M
    tool = plan.tool if plan.tool is not None else load_tool()
    geometry = review_geometry(
        frame,
        plan.length * MM_PER_M,
        tip_mm,
        registration,
        kerf_width_mm=tool.blade_thickness * MM_PER_M,
        edge_width_mm=tool.blade_width * MM_PER_M,
        near_mm=max(plan.approach_height * MM_PER_M, 1.0),
        bin_mm=args.bin_mm,
    )
    files = write_review(geometry, folder, name=Path(args.source).stem or "cut")
    depth = geometry.profile_depth_mm
    payload = {
        "files": [str(f) for f in files],
        "path_points": len(geometry.path),
        "profile_bins": len(depth),
        "max_depth_mm": float(depth.max()) if depth.size else None,
    }
    if args.json:
        print(json.dumps(payload))
    else:
        sys.stdout.write(
            f"wrote {len(files)} files to {folder} (image frame LPS, load them in 3D Slicer): "
            + ", ".join(f.name for f in files)
            + "\n"
        )
    return EXIT_OK


def export_plan(args, registration, folder: Path) -> int:
    """``usoctl export PLAN.toml``: the preview of a constraint set's cut."""
    from ..model.tool import load_tool
    from ..plan import load_plan
    from ..slicer.export import mesh_volume, plan_preview, write_plan_preview

    plan = load_plan(args.source)
    tool = plan.tool if plan.tool is not None else load_tool()
    preview = plan_preview(
        plan, registration.base_in_image(), kerf_width_mm=tool.blade_thickness * MM_PER_M
    )
    files = write_plan_preview(preview, folder, name=Path(args.source).stem or "plan")
    payload = {
        "files": [str(f) for f in files],
        "path_points": len(preview.path),
        "length_mm": plan.length * MM_PER_M,
        "floor_depth_mm": preview.floor_depth_mm,
        "kerf_volume_mm3": mesh_volume(preview.kerf_vertices, preview.kerf_faces),
    }
    if args.json:
        print(json.dumps(payload))
    else:
        sys.stdout.write(
            f"wrote the plan preview to {folder} (image frame LPS, load it in 3D Slicer): "
            + ", ".join(f.name for f in files)
            + f"; kerf {payload['kerf_volume_mm3']:.1f} mm3\n"
        )
    return EXIT_OK
