"""Reading calibration records: CSV files of pose rows (positions [mm], unit quaternions).

A record is a CSV file with a header line. Blank lines and lines starting with ``#`` are
skipped. Poses are given as ``<prefix>x, <prefix>y, <prefix>z`` [mm] and
``<prefix>qw, <prefix>qx, <prefix>qy, <prefix>qz`` (unit quaternion, w first), e.g.
``ee_x..ee_qz`` (flange in base), ``tool_x..tool_qz`` (marker in tracker) or ``x..qz``.
Flange poses may instead be joint angles ``q1..q7`` [deg], turned into poses by the robot model.

Rows are numbered from 1 (the first data row); messages also give the file's line number.
"""

from __future__ import annotations

import csv
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ..config import shown
from ..errors import DataError
from ..transforms import quat_to_rot

QUAT_NORM_TOL = 1e-3
"""A quaternion whose norm differs from 1 by more than this is refused (not renormalised)."""

MAX_POSITION_MM = 1e5
"""[mm] Largest coordinate of a recorded position (100 m): trackers and robots record within a
few metres, so a farther one is a unit or format error (and would ruin the solvers' numerics)."""

POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
JOINT_FIELDS = tuple(f"q{i}" for i in range(1, 8))


@dataclass(frozen=True)
class Record:
    """A CSV record.

    Attributes:
        path: File name (for messages).
        columns: Column name -> (N,) float array.
        lines: (N,) line number in the file of each data row.
        labels: Column name -> list of strings, for non-numeric columns (e.g. ``label``).
        sha256: ``"sha256:<hex>"`` of the file's bytes.
    """

    path: str
    columns: dict[str, np.ndarray]
    lines: np.ndarray
    labels: dict[str, list[str]]
    sha256: str

    def __len__(self) -> int:
        return len(self.lines)

    def where(self, i: int) -> str:
        """``"<file>: row <i+1> (line <L>)"`` for data row index ``i`` (0-based)."""
        return f"{self.path}: row {i + 1} (line {int(self.lines[i])})"

    def has(self, *names: str) -> bool:
        return all(n in self.columns for n in names)


def file_hash(path: str | Path) -> str:
    """``"sha256:<hex>"`` of a file's bytes."""
    return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_record(path: str | Path, text_columns: tuple[str, ...] = ()) -> Record:
    """Read a CSV record; every column but ``text_columns`` must hold finite numbers.

    Raises:
        DataError: missing file, no header, ragged rows, non-numeric or non-finite values
            (naming the file, row, column and value).
    """
    path = Path(path)
    name = str(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DataError(
            f"{name}: cannot read the record: {e.strerror or type(e).__name__}; allowed: a CSV "
            "file with a header line"
        ) from e
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise DataError(
            f"{name}: line {line}: not UTF-8 text: byte {raw[e.start : e.start + 1]!r} is not "
            "valid UTF-8 (UTF-16 or binary data?); allowed: a UTF-8 CSV file"
        ) from e
    header: list[str] | None = None
    values: dict[str, list[float]] = {}
    labels: dict[str, list[str]] = {}
    lines: list[int] = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in row]
        if header is None:
            header = cells
            dup = {c for c in header if header.count(c) > 1}
            if dup or any(not c for c in header):
                raise DataError(
                    f"{name}: line {lineno}: bad header {shown(header, 120)} (empty/duplicated)"
                )
            values = {c: [] for c in header if c not in text_columns}
            labels = {c: [] for c in header if c in text_columns}
            continue
        i = len(lines)
        if len(cells) != len(header):
            raise DataError(
                f"{name}: row {i + 1} (line {lineno}): {len(cells)} values, "
                f"header has {len(header)} columns"
            )
        for col, cell in zip(header, cells, strict=True):
            if col in labels:
                labels[col].append(cell)
                continue
            try:
                v = float(cell)
            except ValueError as e:
                raise DataError(
                    f"{name}: row {i + 1} (line {lineno}): column {shown(col)} value {shown(cell)} "
                    "is not a number"
                ) from e
            if not np.isfinite(v):
                raise DataError(
                    f"{name}: row {i + 1} (line {lineno}): column {shown(col)} value {shown(cell)} "
                    "is not finite"
                )
            values[col].append(v)
        lines.append(lineno)
    if header is None:
        raise DataError(f"{name}: empty record (no header line)")
    return Record(
        path=name,
        columns={c: np.array(v, dtype=float) for c, v in values.items()},
        lines=np.array(lines, dtype=int),
        labels=labels,
        sha256="sha256:" + hashlib.sha256(raw).hexdigest(),
    )


class FlangeModel(Protocol):
    """What :func:`flange_poses` needs of a robot model."""

    def flange_pose(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) flange pose [m] at joint angles ``q`` [rad]."""
        ...


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (Shepperd)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    cands = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    quat = np.array(q)
    return quat if quat[0] >= 0 else -quat


def poses(record: Record, prefix: str) -> np.ndarray:
    """(N, 4, 4) poses [mm] from the columns ``<prefix>x .. <prefix>qz``.

    Raises:
        DataError: a missing column, or a quaternion whose norm is not 1 within
            :data:`QUAT_NORM_TOL` (naming the row and the norm).
    """
    names = [prefix + f for f in POSE_FIELDS]
    missing = [n for n in names if n not in record.columns]
    if missing:
        raise DataError(
            f"{record.path}: missing columns {missing}; pose columns are {names}"
            f" (have {shown(sorted(record.columns), 120)})"
        )
    t = _positions(record, names[:3])
    q = np.stack([record.columns[n] for n in names[3:]], axis=1)
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUAT_NORM_TOL)
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"{record.where(i)}: non-unit quaternion ({prefix}qw, {prefix}qx, {prefix}qy, "
            f"{prefix}qz) = {q[i].tolist()} with norm {norms[i]:.6g}; allowed: norm 1 within "
            f"{QUAT_NORM_TOL:g}"
        )
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = quat_to_rot(q)
    T[:, :3, 3] = t
    return T


def flange_poses(
    record: Record, prefix: str = "ee_", model: FlangeModel | None = None
) -> np.ndarray:
    """(N, 4, 4) flange-in-base poses [mm]: from ``ee_*`` pose columns or joints ``q1..q7``.

    Args:
        record: The CSV record.
        prefix: Prefix of the pose columns.
        model: A robot model with ``flange_pose(q_rad) -> (4, 4)`` [m]; ``None`` loads
            :class:`usoctl.model.kinematics.RobotModel` (only when joint columns are used).

    Raises:
        DataError: neither pose nor joint columns, or the robot model refuses a row.
    """
    if record.has(*(prefix + f for f in POSE_FIELDS)):
        return poses(record, prefix)
    if not record.has(*JOINT_FIELDS):
        raise DataError(
            f"{record.path}: no flange poses: need columns "
            f"{[prefix + f for f in POSE_FIELDS]} or joint angles {list(JOINT_FIELDS)} [deg] "
            f"(have {shown(sorted(record.columns), 120)})"
        )
    if model is None:
        from ..model.kinematics import RobotModel  # lazy: pinocchio is slow to import

        model = RobotModel.load()
    q_deg = np.stack([record.columns[n] for n in JOINT_FIELDS], axis=1)
    out = np.empty((len(q_deg), 4, 4))
    for i, q in enumerate(q_deg):
        try:
            T = np.array(model.flange_pose(np.deg2rad(q)), dtype=float)
        except Exception as e:  # the model's own errors (limits) name the joint
            raise DataError(f"{record.where(i)}: joint angles {q.tolist()} [deg]: {e}") from e
        T[:3, 3] *= 1e3  # m -> mm
        out[i] = T
    return out


def points(record: Record, names: tuple[str, str, str]) -> np.ndarray:
    """(N, 3) points [mm] from three columns.

    Raises:
        DataError: a missing column.
    """
    missing = [n for n in names if n not in record.columns]
    if missing:
        raise DataError(
            f"{record.path}: missing columns {missing}; need {list(names)} [mm] "
            f"(have {shown(sorted(record.columns), 120)})"
        )
    return _positions(record, names)


def _positions(record: Record, names: tuple[str, ...] | list[str]) -> np.ndarray:
    """(N, 3) positions [mm] from three columns, each coordinate within
    :data:`MAX_POSITION_MM`.

    Raises:
        DataError: a coordinate beyond the bound (naming the row, column and value).
    """
    p = np.stack([record.columns[n] for n in names], axis=1)
    far = np.argwhere(np.abs(p) > MAX_POSITION_MM)
    if far.size:
        i, j = (int(v) for v in far[0])
        raise DataError(
            f"{record.where(i)}: column {names[j]!r} value {p[i, j]:g} mm is too far; allowed: "
            f"within +-{MAX_POSITION_MM:g} mm (positions in mm, not um)"
        )
    return p
