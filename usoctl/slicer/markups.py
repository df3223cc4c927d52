"""3D Slicer markups files (``.mrk.json``): reading control points, writing review markups.

A markups file is JSON: ``{"@schema": ..., "markups": [M, ...]}``, each markup ``M`` with a
``type`` (``Fiducial``, ``Line``, ``Curve``, ``Plane``, ...), a ``coordinateSystem``
(``"LPS"``, Slicer's file default, or ``"RAS"``), optional ``coordinateUnits`` (``"mm"``)
and ``controlPoints``, each with a ``position`` [mm]. A ``Plane`` may also give its ``normal``.

usoctl works in **LPS** image coordinates throughout (the convention of DICOM and of Slicer's
files): a point written in RAS is turned into LPS on reading, :math:`(x, y, z)_{LPS} =
(-x, -y, z)_{RAS}`; markups are written in LPS.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import shown
from ..errors import DataError

SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
"""The schema id Slicer writes (and expects) in a markups file."""

COORDINATE_SYSTEMS = ("LPS", "RAS")
#: RAS -> LPS (and back): x and y change sign.
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0])
#: The only control point state whose ``position`` is a placed point. Slicer also writes
#: ``"undefined"`` and ``"preview"`` (no position yet) and ``"missing"`` (``PositionMissing``:
#: "placement should not be attempted"; its ``position`` is then typically ``[0, 0, 0]``, the
#: image origin). A point in any state but this one is refused, never skipped or used.
DEFINED_STATE = "defined"
MAX_COORDINATE_MM = 1e5
"""[mm] Largest coordinate of a control point (100 m): a farther one is a unit error."""


@dataclass(frozen=True)
class Markup:
    """One markup of a file, in LPS image coordinates.

    Attributes:
        type: Slicer's markup type (``"Line"``, ``"Fiducial"``, ``"Plane"``, ...).
        name: The markup's ``name`` (``""`` when the file gives none).
        points: (N, 3) defined control points, LPS [mm].
        labels: (N,) control point labels.
        normal: (3,) unit normal of a ``Plane`` in LPS, or ``None``.
        source: ``"<file>: markups[i]"`` (for messages).
        coordinate_system: The file's coordinate system (``"LPS"`` or ``"RAS"``).
    """

    type: str
    name: str
    points: np.ndarray
    labels: tuple[str, ...]
    normal: np.ndarray | None
    source: str
    coordinate_system: str


def _vector(value: Any, where: str, what: str) -> np.ndarray:
    """A list of 3 finite numbers [mm] as an array, else :class:`DataError` naming ``where``."""
    if (
        not isinstance(value, list)
        or len(value) != 3
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
    ):
        raise DataError(f"{where}: {what} must be a list of 3 numbers, got {shown(value)}")
    try:
        arr = np.array(value, dtype=float)
    except OverflowError as e:
        raise DataError(f"{where}: {what} {shown(value)} is too large") from e
    if not np.all(np.isfinite(arr)) or np.max(np.abs(arr)) > MAX_COORDINATE_MM:
        raise DataError(
            f"{where}: {what} {shown(value)} is not finite or beyond +-{MAX_COORDINATE_MM:g} mm; "
            "allowed: finite coordinates in mm"
        )
    return arr


def read_markups_json(path: str | Path) -> list[Markup]:
    """Every markup of a Slicer markups file, control points in LPS [mm].

    Args:
        path: A ``.mrk.json`` file.

    Returns:
        The markups in file order.

    Raises:
        DataError: not readable, not JSON, no ``markups`` list, an unknown coordinate system or
            unit, a control point without a valid position (naming the file, the markup and
            the point).
    """
    path = Path(path)
    name = str(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DataError(f"{name}: cannot read the markups file: {e.strerror or e}") from e
    try:
        doc = json.loads(raw.decode("utf-8-sig"))
    except (ValueError, RecursionError) as e:  # not UTF-8, not JSON, too deep or long numbers
        reason = " ".join(str(e).split())[:120] or type(e).__name__
        if isinstance(e, RecursionError):
            reason = "arrays or objects nested too deeply"
        raise DataError(
            f"{name}: not a Slicer markups file: not UTF-8 JSON ({reason}); allowed: a "
            ".mrk.json file saved by 3D Slicer"
        ) from e
    items = doc.get("markups") if isinstance(doc, dict) else None
    if not isinstance(items, list) or not items:
        raise DataError(
            f'{name}: not a Slicer markups file: no non-empty "markups" list at the top level'
        )
    return [_markup(item, f"{name}: markups[{i}]") for i, item in enumerate(items)]


def _require_defined(cp: dict[str, Any], at: str, label: str) -> None:
    """Refuse a control point whose ``positionStatus`` is not ``"defined"``.

    A file that predates the field (no ``positionStatus``) counts as defined. ``at`` names the
    file, the markup (its index and name) and the point's index.
    """
    status = cp.get("positionStatus", DEFINED_STATE)
    if status != DEFINED_STATE:
        raise DataError(
            f"{at} (label {shown(label)}): positionStatus {shown(status)} is not a placed "
            f'point; allowed: "{DEFINED_STATE}" (place every point in Slicer, or delete it, '
            "and save the file again)"
        )


def _markup(item: Any, where: str) -> Markup:
    if not isinstance(item, dict):
        raise DataError(f"{where}: must be a JSON object, got {shown(item)}")
    kind = item.get("type")
    if not isinstance(kind, str) or not kind:
        raise DataError(f'{where}: missing "type" (e.g. "Line", "Fiducial", "Plane")')
    system = item.get("coordinateSystem", "LPS")
    if system not in COORDINATE_SYSTEMS:
        raise DataError(
            f"{where}: coordinateSystem {shown(system)} not allowed; allowed: "
            f"{list(COORDINATE_SYSTEMS)}"
        )
    units = item.get("coordinateUnits", "mm")
    if units != "mm":
        raise DataError(f'{where}: coordinateUnits {shown(units)} not allowed; allowed: "mm"')
    to_lps = RAS_TO_LPS if system == "RAS" else np.eye(3)
    raw_points = item.get("controlPoints", [])
    if not isinstance(raw_points, list):
        raise DataError(f"{where}: controlPoints must be a list, got {shown(raw_points)}")
    name = item.get("name", "")
    name = name if isinstance(name, str) else str(name)
    points, labels = [], []
    for j, cp in enumerate(raw_points):
        at = f"{where} ({shown(name)}).controlPoints[{j}]"
        if not isinstance(cp, dict):
            raise DataError(f"{at}: must be a JSON object, got {shown(cp)}")
        label = cp.get("label", "")
        label = label if isinstance(label, str) else str(label)
        _require_defined(cp, at, label)
        points.append(to_lps @ _vector(cp.get("position"), at, "position"))
        labels.append(label)
    normal = None
    if kind == "Plane" and "normal" in item:
        n = to_lps @ _vector(item["normal"], where, "normal")
        size = float(np.linalg.norm(n))
        if size == 0.0:
            raise DataError(f"{where}: the plane's normal is zero")
        normal = n / size
    return Markup(
        type=kind,
        name=name,
        points=np.array(points, dtype=float).reshape(-1, 3),
        labels=tuple(labels),
        normal=normal,
        source=where,
        coordinate_system=system,
    )


def markups_document(markups: list[dict[str, Any]]) -> dict[str, Any]:
    """A markups file's JSON object holding ``markups`` (from :func:`markup_object`)."""
    return {"@schema": SCHEMA, "markups": markups}


def markup_object(
    kind: str,
    points_lps: np.ndarray,
    labels: list[str] | None = None,
    name: str = "",
    color: tuple[float, float, float] = (1.0, 0.5, 0.5),
    locked: bool = True,
) -> dict[str, Any]:
    """One markup as Slicer reads it, in LPS [mm].

    Args:
        kind: ``"Line"``, ``"Curve"``, ``"Fiducial"``, ...
        points_lps: (N, 3) control points, LPS [mm].
        labels: One label per point (default ``"<name>-<i>"``).
        name: The markup node's name shown in Slicer.
        color: Display colour (RGB in [0, 1]).
        locked: Whether Slicer locks the points against editing (review data: yes).
    """
    pts = np.asarray(points_lps, dtype=float).reshape(-1, 3)
    if not np.all(np.isfinite(pts)):
        raise DataError(f"markup {name!r}: non-finite control points cannot be written")
    labels = labels if labels is not None else [f"{name or kind}-{i + 1}" for i in range(len(pts))]
    return {
        "type": kind,
        "name": name,
        "coordinateSystem": "LPS",
        "coordinateUnits": "mm",
        "locked": locked,
        "labelFormat": "%N-%d",
        "controlPoints": [
            {
                "id": str(i + 1),
                "label": label,
                "position": [float(v) for v in p],
                "positionStatus": "defined",
                "locked": locked,
                "visibility": True,
            }
            for i, (p, label) in enumerate(zip(pts, labels, strict=True))
        ],
        "display": {"color": list(color), "selectedColor": list(color)},
    }


def write_markups_json(path: str | Path, markups: list[dict[str, Any]]) -> Path:
    """Write a markups file (:func:`markups_document`) and return its path."""
    path = Path(path)
    path.write_text(json.dumps(markups_document(markups), indent=1) + "\n", encoding="utf-8")
    return path


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two vectors [deg] (0 to 180)."""
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
