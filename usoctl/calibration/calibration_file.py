"""The cell calibration file (TOML, mm): where the tracker, the marker and the tip are.

Format (all translations in [mm]; ``A_in_B`` is the pose of frame A in frame B, the paper's
:math:`{}^B T_A`)::

    [calibration]
    created = "2026-12-14T10:00:00Z"          # optional string (ISO 8601)
    tracker_in_base = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]   # 4x4, required
    marker_in_flange = [[...], ...]           # optional 4x4
    tip_in_marker_mm = [0.0, 0.0, 0.0]        # optional tip offset in the marker frame

    [calibration.residuals]                   # optional: numbers, e.g. hand_eye_rms_trans_mm
    [calibration.inputs]                      # optional: input file name -> "sha256:..."

Every 4x4 must be a rigid transform: last row ``0 0 0 1`` and a proper rotation
(:math:`\\|R^T R - I\\|_\\infty \\le 10^{-6}`, :math:`\\det R = +1 \\pm 10^{-6}`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Table, load_toml, provenance, rigid_matrix
from ..errors import ConfigError

# Shared with the image registration file (usoctl.model.registration).
from ..transforms import ROTATION_TOL as ROTATION_TOL
from ..transforms import check_rigid as check_rigid


@dataclass(frozen=True)
class CellCalibration:
    """The calibrated geometry of the cell.

    Attributes:
        tracker_in_base: (4, 4) pose of the optical tracker in the robot base [mm].
        marker_in_flange: (4, 4) pose of the tracked marker in the flange [mm], or ``None``.
        tip_in_marker_mm: (3,) tip (osteotome or digitizer) in the marker frame [mm], or
            ``None``.
        source: File the calibration was read from (``""`` when built in memory).
        created: Creation time (ISO 8601 string) or ``None``.
        residuals: Named residual numbers (e.g. ``hand_eye_rms_trans_mm``) [unit in the name].
        inputs: Input file name -> ``"sha256:<hex>"`` hash of the data the result came from.
    """

    tracker_in_base: np.ndarray
    marker_in_flange: np.ndarray | None
    tip_in_marker_mm: np.ndarray | None
    source: str = ""
    created: str | None = None
    residuals: dict[str, float] = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)

    def base_in_tracker(self) -> np.ndarray:
        """(4, 4) inverse of :attr:`tracker_in_base` [mm]."""
        return _inverse(self.tracker_in_base)


def _inverse(T: np.ndarray) -> np.ndarray:
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def _matrix(t: Table, key: str, required: bool) -> np.ndarray | None:
    if not t.has(key):
        if required:
            raise t.error(key, "missing required key (a 4x4 matrix, translation in mm)")
        t.allow(key)
        return None
    return rigid_matrix(t, key)


def load_cell_calibration(path: str | Path) -> CellCalibration:
    """Read and validate a cell calibration file.

    Args:
        path: TOML file in the format of this module.

    Returns:
        The calibration, translations in [mm].

    Raises:
        ConfigError: naming the file, the key, the value and what is allowed.
    """
    path = Path(path)
    root = Table(load_toml(path), str(path))
    cal = root.table("calibration")
    created = cal.string("created") if cal.has("created") else None
    if not cal.has("created"):
        cal.allow("created")
    tracker_in_base = _matrix(cal, "tracker_in_base", required=True)
    marker_in_flange = _matrix(cal, "marker_in_flange", required=False)
    tip = cal.vector("tip_in_marker_mm", 3) if cal.has("tip_in_marker_mm") else None
    if tip is None:
        cal.allow("tip_in_marker_mm")
    residuals, inputs = provenance(cal)
    cal.finish()
    root.finish()
    assert tracker_in_base is not None
    return CellCalibration(
        tracker_in_base=tracker_in_base,
        marker_in_flange=marker_in_flange,
        tip_in_marker_mm=tip,
        source=str(path),
        created=created,
        residuals=residuals,
        inputs=inputs,
    )


def _num(x: float) -> str:
    """A TOML float that reads back bit-exactly."""
    x = float(x)
    if not math.isfinite(x):
        raise ConfigError(f"cannot write non-finite value {x!r}")
    if x == 0.0:
        return "0.0"
    return repr(x)


def _toml_string(s: str) -> str:
    escaped = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'


def _toml_key(k: str) -> str:
    if k and all(c.isalnum() or c in "_-" for c in k):
        return k
    return _toml_string(k)


def _matrix_text(T: np.ndarray) -> str:
    rows = ",\n    ".join("[" + ", ".join(_num(v) for v in row) + "]" for row in T)
    return "[\n    " + rows + ",\n]"


def cell_calibration_text(cal: CellCalibration) -> str:
    """The TOML text of a calibration (hand-written; no TOML writer dependency)."""
    lines = [
        "# Cell calibration written by usoctl (translations in mm).",
        "# A_in_B is the pose of frame A in frame B.",
        "",
        "[calibration]",
    ]
    if cal.created is not None:
        lines.append(f"created = {_toml_string(cal.created)}")
    lines.append(
        f"tracker_in_base = {_matrix_text(check_rigid(cal.tracker_in_base, 'tracker_in_base'))}"
    )
    if cal.marker_in_flange is not None:
        T = check_rigid(cal.marker_in_flange, "marker_in_flange")
        lines.append(f"marker_in_flange = {_matrix_text(T)}")
    if cal.tip_in_marker_mm is not None:
        tip = np.asarray(cal.tip_in_marker_mm, dtype=float).reshape(3)
        lines.append("tip_in_marker_mm = [" + ", ".join(_num(v) for v in tip) + "]")
    if cal.residuals:
        lines += ["", "[calibration.residuals]"]
        lines += [f"{_toml_key(k)} = {_num(v)}" for k, v in sorted(cal.residuals.items())]
    if cal.inputs:
        lines += ["", "[calibration.inputs]"]
        lines += [f"{_toml_key(k)} = {_toml_string(v)}" for k, v in sorted(cal.inputs.items())]
    return "\n".join(lines) + "\n"


def save_cell_calibration(cal: CellCalibration, path: str | Path) -> None:
    """Write a calibration as TOML (floats written with ``repr``, so they read back exactly).

    Raises:
        ConfigError: if a transform is not rigid or a value is not finite.
    """
    path = Path(path)
    try:
        text = cell_calibration_text(cal)
    except ValueError as e:
        raise ConfigError(f"cannot write calibration: {e}", path=str(path)) from e
    path.write_text(text, encoding="utf-8")
