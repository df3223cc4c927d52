"""``usoctl register-image``: fiducials picked in 3D Slicer + the same points digitised with the
tracked pointer -> an image-to-robot registration file."""

from __future__ import annotations

import datetime as _dt
import json
import sys

import numpy as np

from ..errors import DataError
from .common import EXIT_OK, output_file


def register(subparsers) -> None:
    """Add the ``register-image`` subcommand."""
    p = subparsers.add_parser(
        "register-image",
        help="register the image (Slicer fiducials) to the robot (digitised points)",
        description="Paired-point rigid registration of fiducials picked in 3D Slicer to the "
        "same points touched with the tracked pointer (tracker frame, mapped to the robot base "
        "by the cell calibration). Pairs by label (the CSV's label column and the control "
        "points' labels), else by order. Prints the FRE of each point and its RMS, the "
        "leave-one-out error (a target registration error estimate) and flags outliers.",
    )
    p.add_argument("fiducials", help="Slicer markups file with the fiducials (.mrk.json)")
    p.add_argument("digitised", help="CSV: [label,] x, y, z: the pointer tip in the tracker [mm]")
    p.add_argument("--calibration", required=True, help="cell calibration (tracker_in_base)")
    p.add_argument("--out", required=True, help="registration file to write (TOML)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_register_image)


def paired_points(fiducials_path: str, digitised_path: str, tracker_in_base: np.ndarray):
    """(image LPS (N, 3), base (N, 3) [mm], labels): the fiducials and their digitised pairs.

    Raises:
        DataError: no fiducials, a label on one side only, or unequal counts without labels.
    """
    from ..calibration.io import points, read_record
    from ..slicer.markups import read_markups_json

    fids = [m for m in read_markups_json(fiducials_path) if m.type == "Fiducial"]
    if not fids:
        raise DataError(f"{fiducials_path}: no Fiducial markup (the points picked on the image)")
    image = np.vstack([m.points for m in fids])
    labels = [label for m in fids for label in m.labels]
    rec = read_record(digitised_path, text_columns=("label",))
    P = points(rec, ("x", "y", "z"))
    base = P @ tracker_in_base[:3, :3].T + tracker_in_base[:3, 3]
    if "label" not in rec.labels:
        if len(base) != len(image):
            raise DataError(
                f"{digitised_path}: {len(base)} rows but {len(image)} fiducials in "
                f"{fiducials_path}; without a label column the rows pair with the fiducials "
                "in order"
            )
        return image, base, tuple(labels)
    if len(set(labels)) != len(labels):
        raise DataError(f"{fiducials_path}: repeated fiducial labels {labels}; allowed: unique")
    rows = rec.labels["label"]
    unknown = sorted(set(rows) - set(labels))
    if unknown:
        raise DataError(
            f"{digitised_path}: labels {unknown} are no fiducial of {fiducials_path} "
            f"(its labels: {labels})"
        )
    paired = [i for i, label in enumerate(labels) if label in rows]
    missing = [labels[i] for i in range(len(labels)) if i not in paired]
    if missing:
        sys.stderr.write(f"register-image: fiducials not digitised, left out: {missing}\n")
    lab = np.array(rows)
    base_mean = np.array([base[lab == labels[i]].mean(axis=0) for i in paired]).reshape(-1, 3)
    return image[paired], base_mean, tuple(labels[i] for i in paired)


def cmd_register_image(args) -> int:
    from ..calibration.calibration_file import load_cell_calibration
    from ..calibration.io import file_hash
    from ..slicer.registration import (
        ImageRegistration,
        register_paired_points,
        save_registration,
    )

    out = output_file("--out", args.out)
    cal = load_cell_calibration(args.calibration)
    image, base, labels = paired_points(args.fiducials, args.digitised, cal.tracker_in_base)
    result = register_paired_points(image, base, labels)
    residuals = {"fre_rms_mm": result.fre_rms_mm, "fiducials": float(len(labels))}
    if result.loo_mm.size:
        residuals["loo_rms_mm"] = result.loo_rms_mm
    reg = ImageRegistration(
        result.image_in_base,
        created=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        residuals=residuals,
        inputs={p: file_hash(p) for p in (args.fiducials, args.digitised, args.calibration)},
    )
    save_registration(out, reg, result)
    payload = {
        "image_in_base": result.image_in_base.tolist(),
        "labels": list(labels),
        "fre_mm": result.fre_mm.tolist(),
        "fre_rms_mm": result.fre_rms_mm,
        "loo_mm": result.loo_mm.tolist(),
        "loo_rms_mm": None if not result.loo_mm.size else result.loo_rms_mm,
        "outliers": [labels[i] for i in result.outliers],
        "out": str(out),
    }
    if args.json:
        print(json.dumps(payload))
        return EXIT_OK
    lines = [f"registered {len(labels)} fiducials -> {out}", "point      FRE [mm]  LOO [mm]"]
    for i, label in enumerate(labels):
        loo = f"{result.loo_mm[i]:8.3f}" if result.loo_mm.size else "     n/a"
        flag = "  OUTLIER" if i in result.outliers else ""
        lines.append(f"{label:<10} {result.fre_mm[i]:8.3f}  {loo}{flag}")
    tre = "n/a (needs 4 points)" if not result.loo_mm.size else f"{result.loo_rms_mm:.3f} mm"
    lines.append(f"FRE RMS {result.fre_rms_mm:.3f} mm; leave-one-out (TRE estimate) RMS {tre}")
    if result.outliers:
        lines.append(
            "warning: outliers "
            + ", ".join(labels[i] for i in result.outliers)
            + ": re-digitise them (or remove them from the files) and register again"
        )
    sys.stdout.write("\n".join(lines) + "\n")
    return EXIT_OK
