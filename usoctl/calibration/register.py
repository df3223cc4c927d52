"""Entry-point registration: digitised points -> a constraint set in the robot base frame.

A POINTS.csv has columns ``label, x, y, z``: the digitizer tip in the tracker frame [mm];
``label`` is ``entry`` (required), ``end`` (optional) or ``surface`` (optional). Repeated
labels are averaged. Each point is mapped to the base frame, :math:`{}^S p = {}^S T_{OT}
\\,{}^{OT}p`.

The output constraint set is a textual copy of the input (comments kept) with ``[line]``
rewritten:

* ``entry_mm`` becomes the digitised entry;
* with an ``end`` point: ``end_mm`` (or ``direction`` + ``length_mm``) become the digitised
  line; without one the planned line is translated with the entry;
* with ``surface`` points: ``normal`` becomes the normal of the least-squares plane through
  the surface points and the entry (smallest right singular vector of the centred points),
  signed to agree with the planned normal. At least 3 non-collinear points are required.

The result is validated with :func:`usoctl.plan.load_plan`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import load_toml
from ..errors import DataError, UsoctlError
from .io import Record, points
from .tip import replace_in_table, vector_text

LABELS = ("entry", "end", "surface")
MIN_PLANE_THICKNESS_RATIO = 1e-3
"""Plane fit is refused when the second singular value is below this times the first."""


@dataclass(frozen=True)
class Registration:
    """Digitised geometry in the base frame.

    Attributes:
        entry_mm: (3,) entry point [mm].
        end_mm: (3,) end point [mm] or ``None``.
        normal: (3,) unit plane normal or ``None``.
        plane_rms_mm: RMS distance of the plane points from the fitted plane [mm] (0 if none).
        counts: Number of rows per label.
    """

    entry_mm: np.ndarray
    end_mm: np.ndarray | None
    normal: np.ndarray | None
    plane_rms_mm: float
    counts: dict[str, int]


def register_points(
    record: Record, tracker_in_base: np.ndarray, planned_normal: np.ndarray | None = None
) -> Registration:
    """Map digitised points to the base frame and fit the optional plane.

    Raises:
        DataError: unknown labels, no entry, or a degenerate plane.
    """
    if "label" not in record.labels:
        raise DataError(f"{record.path}: missing column 'label' (entry/end/surface)")
    labels = [s.lower() for s in record.labels["label"]]
    for i, label in enumerate(labels):
        if label not in LABELS:
            raise DataError(f"{record.where(i)}: label {label!r} not allowed; allowed: {LABELS}")
    P = points(record, ("x", "y", "z"))
    T = np.asarray(tracker_in_base, dtype=float)
    P = P @ T[:3, :3].T + T[:3, 3]
    lab = np.array(labels)
    counts = {k: int(np.sum(lab == k)) for k in LABELS}
    if counts["entry"] == 0:
        raise DataError(f"{record.path}: no row labelled 'entry'")
    entry = P[lab == "entry"].mean(axis=0)
    end = P[lab == "end"].mean(axis=0) if counts["end"] else None
    normal = None
    rms = 0.0
    if counts["surface"]:
        Q = np.vstack([entry[None], P[lab == "surface"]])
        if len(Q) < 3:
            raise DataError(
                f"{record.path}: a surface normal needs at least 2 'surface' rows besides the "
                f"entry, got {counts['surface']}"
            )
        C = Q - Q.mean(axis=0)
        _, s, Vt = np.linalg.svd(C)
        if s[1] <= MIN_PLANE_THICKNESS_RATIO * s[0]:
            raise DataError(f"{record.path}: the surface points are collinear; cannot fit a plane")
        normal = Vt[-1]
        ref = planned_normal if planned_normal is not None else np.array([0.0, 0.0, 1.0])
        if normal @ ref < 0:
            normal = -normal
        rms = float(np.sqrt(np.mean((C @ normal) ** 2)))
    return Registration(entry, end, normal, rms, counts)


def write_registered(
    constraints_in: str | Path, out: str | Path, reg: Registration
) -> dict[str, list[float]]:
    """Write a copy of ``constraints_in`` with ``[line]`` moved to the registration.

    Returns:
        The new ``[line]`` values written (key -> list) [mm].

    Raises:
        DataError: the input has no ``[line]`` table or the result is not a valid plan.
    """
    constraints_in, out = Path(constraints_in), Path(out)
    data = load_toml(constraints_in)
    line = data.get("line")
    if not isinstance(line, dict) or "entry_mm" not in line:
        raise DataError(f"{constraints_in}: no [line] table with entry_mm")
    text = constraints_in.read_text(encoding="utf-8")
    old_entry = np.asarray(line["entry_mm"], dtype=float)
    written: dict[str, list[float]] = {"entry_mm": reg.entry_mm.tolist()}
    values: dict[str, str] = {"entry_mm": vector_text(reg.entry_mm)}
    if "end_mm" in line:
        end = (
            reg.end_mm
            if reg.end_mm is not None
            else (np.asarray(line["end_mm"], float) + reg.entry_mm - old_entry)
        )
        values["end_mm"] = vector_text(end)
        written["end_mm"] = end.tolist()
    elif reg.end_mm is not None:
        d = reg.end_mm - reg.entry_mm
        length = float(np.linalg.norm(d))
        if length == 0.0:
            raise DataError("the digitised end point equals the entry point")
        values["direction"] = vector_text(d / length, 9)
        values["length_mm"] = f"{length:.6f}"
        written["direction"] = (d / length).tolist()
        written["length_mm"] = [length]
    if reg.normal is not None:
        values["normal"] = vector_text(reg.normal, 9)
        written["normal"] = reg.normal.tolist()
    try:
        for key, value in values.items():
            text = replace_in_table(text, "line", key, value)
    except DataError as e:
        raise DataError(f"{constraints_in}: {e}") from e
    out.write_text(text, encoding="utf-8")
    from ..plan import load_plan

    try:
        load_plan(out)
    except UsoctlError as e:
        out.unlink(missing_ok=True)
        raise DataError(f"{out}: the registered constraint set is not valid: {e}") from e
    return written
