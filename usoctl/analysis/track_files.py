"""Readers for tracked osteotome trajectories (plain CSV, NDI Track CSV, PLUS sequence metafile).

The format is recognised from the content, never from the file name:

(a) **Plain CSV** ``t,x,y,z``: time [s] and tip position in the robot base frame [mm]. An
    optional header names the columns (``t``, ``x``, ``y``, ``z``; ``t_s``/``x_mm``... and
    ``t [s]``/``x [mm]``... are accepted; extra columns are ignored); without a header the first
    four columns are t, x, y, z. Lines starting with ``#`` are comments. Rows with an empty,
    ``nan`` or infinite value have no valid pose: they are dropped and counted.
(b) **NDI Track CSV export**: every data row starts with the number of tools, then per tool the
    column group ``Port 0xNN: <tool name> s/n:<serial>``, ``Frame``, ``Time [sec]`` (absent in
    older ToolBox exports), ``Face``, ``State``, ``Q0,Qx,Qy,Qz`` (scalar first), ``Tx,Ty,Tz``
    [mm], ``Error``, then optionally ``Markers`` and per marker ``State,Tx,Ty,Tz``. The header
    row (first cell not a number) names the columns; without a header the layout is inferred
    from the first data row. Without a ``Time [sec]`` column, t = Frame / frame rate.
(c) **PLUS sequence metafile** (``.mha``/``.mhd``): header fields
    ``Seq_FrameNNNN_<Tool>ToTrackerTransform`` (16 numbers, row-major, translation [mm]),
    ``Seq_FrameNNNN_Timestamp`` [s] and ``Seq_FrameNNNN_<Tool>ToTrackerTransformStatus``
    (``OK`` or ``INVALID``; a missing status means OK, as in PLUS).

Frames whose state/status is not ``OK``, that carry the NDI sentinel ``-3.697314E28`` (any value
<= -3e28, NDI's ``MAX_NEGATIVE`` test) or that are not finite are skipped and counted in
``dropped_rows``, never interpolated. Malformed input raises :class:`usoctl.errors.DataError`
naming the file, the line, the column and the value and what is allowed.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import shown
from ..errors import DataError
from ..transforms import quat_to_rot

#: NDI's invalid-float sentinel and the threshold NDI uses to test for it.
NDI_BAD_FLOAT = -3.697314e28
NDI_MAX_NEGATIVE = -3.0e28

_QUAT_NORM_TOL = 0.05


@dataclass(frozen=True)
class Track:
    """One tracked trial.

    Attributes:
        t_s: (N,) sample times [s] of the valid rows.
        frame: ``"base"`` (``tip_mm`` holds tip positions in the robot base frame) or
            ``"tracker"`` (``poses_mm`` holds tool-in-tracker poses).
        tip_mm: (N, 3) tip positions in the base frame [mm], or None.
        poses_mm: (N, 4, 4) tool (marker) poses in the tracker frame, translation [mm], or None.
        dropped_rows: Rows/frames without a valid pose (skipped, never interpolated).
        source: Human-readable description (file, format, tool).
        fmt: ``"csv"``, ``"ndi"`` or ``"plus"``.
        tool: Selected tool label (tracker formats), else None.
    """

    t_s: np.ndarray
    frame: str
    tip_mm: np.ndarray | None
    poses_mm: np.ndarray | None
    dropped_rows: int
    source: str
    fmt: str
    tool: str | None = None

    def tip_in_base(
        self,
        tracker_in_base: np.ndarray | None = None,
        tip_in_marker_mm: np.ndarray | None = None,
    ) -> np.ndarray:
        """Tip positions in the robot base frame [mm].

        For tracker-frame tracks: p_base = T_tracker_in_base @ T_tool_in_tracker @ [tip, 1].

        Args:
            tracker_in_base: (4, 4) tracker pose in the base frame, translation [mm].
            tip_in_marker_mm: (3,) tip offset in the tool (marker) frame [mm].

        Returns:
            (N, 3) tip positions [mm].

        Raises:
            DataError: A tracker-frame track without a calibration.
        """
        if self.frame == "base":
            assert self.tip_mm is not None
            return self.tip_mm
        if tracker_in_base is None or tip_in_marker_mm is None:
            raise DataError(
                f"{self.source}: tracker poses need a cell calibration (--calibration FILE with "
                "the tracker-to-base transform and the tip offset) to give base-frame tips"
            )
        assert self.poses_mm is not None
        T = np.asarray(tracker_in_base, dtype=float)
        tip = np.asarray(tip_in_marker_mm, dtype=float).reshape(3)
        p_tracker = self.poses_mm[:, :3, :3] @ tip + self.poses_mm[:, :3, 3]
        tips: np.ndarray = p_tracker @ T[:3, :3].T + T[:3, 3]
        return tips


def _err(path: Path, line: int | None, msg: str, key: str | None = None) -> DataError:
    where = f"{path}" + (f", line {line}" if line is not None else "")
    return DataError(f"{where}: {msg}", key=key)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _parse_float(path: Path, line: int, column: str, s: str) -> float:
    try:
        return float(s)
    except ValueError:
        raise _err(
            path,
            line,
            f"column {shown(column)}: {shown(s)} is not a number (a decimal number is allowed)",
        ) from None


def _bad_value(v: np.ndarray) -> bool:
    return bool(np.any(~np.isfinite(v)) or np.any(v <= NDI_MAX_NEGATIVE))


# --------------------------------------------------------------------------------------------
# Format detection
# --------------------------------------------------------------------------------------------


def detect_format(path: str | Path) -> str:
    """Tell the format from the content: ``"plus"``, ``"ndi"`` or ``"csv"``.

    Raises:
        DataError: Unreadable, empty or unrecognised file.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            head = f.read(65536)
    except OSError as e:
        raise _err(path, None, f"cannot read: {e.strerror or type(e).__name__}") from e
    if head.lstrip().startswith(b"ObjectType") or b"Seq_Frame" in head:
        return "plus"
    text = head.decode("latin-1")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise _err(path, None, "empty file (no data row)")
    first = next(csv.reader([lines[0]]))
    if any(c.strip().startswith("Port ") for c in first[:3]) or (
        first and first[0].strip().lower() in {"tools", "#tools"}
    ):
        return "ndi"
    return "csv"


# --------------------------------------------------------------------------------------------
# Plain CSV
# --------------------------------------------------------------------------------------------

_CSV_NAMES = {
    "t": ("t", "t_s", "t [s]", "time", "time_s"),
    "x": ("x", "x_mm", "x [mm]"),
    "y": ("y", "y_mm", "y [mm]"),
    "z": ("z", "z_mm", "z [mm]"),
}


_CSV_ALLOWED = "allowed: a UTF-8 CSV (plain t,x,y,z or an NDI export)"


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise _err(path, None, f"cannot read: {e.strerror or type(e).__name__}") from e


def _csv_text(path: Path) -> str:
    """The file as UTF-8 text (a leading byte-order mark skipped); errors name the byte."""
    raw = _read_bytes(path)
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise _err(
            path, None, f"not UTF-8: UTF-16 text (byte-order mark {raw[:2]!r}); {_CSV_ALLOWED}"
        )
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise _err(
            path,
            line,
            f"not UTF-8 text: byte {raw[e.start : e.start + 1]!r} is not valid UTF-8 (UTF-16 "
            f"or binary data?); {_CSV_ALLOWED}",
        ) from e


def _csv_rows(path: Path) -> list[tuple[int, list[str]]]:
    lines = io.StringIO(_csv_text(path), newline="")
    try:
        rows = [
            (i, [c.strip() for c in r])
            for i, r in enumerate(csv.reader(lines), start=1)
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")
        ]
    except csv.Error as e:  # a field longer than csv.field_size_limit()
        raise _err(path, None, f"not a CSV file: {e}; {_CSV_ALLOWED}") from e
    if not rows:
        raise _err(path, None, "empty file (no data row)")
    return rows


def _csv_columns(path: Path, line: int, header: list[str]) -> list[int]:
    names = [h.lower() for h in header]
    cols = []
    for key, aliases in _CSV_NAMES.items():
        hits = [i for i, n in enumerate(names) if n in aliases]
        if not hits:
            raise _err(
                path,
                line,
                f"missing column {key!r} in header {shown(header, 120)} (needs t, x, y, z)",
            )
        cols.append(hits[0])
    return cols


def read_plain_csv(path: str | Path) -> Track:
    """Read a plain ``t,x,y,z`` CSV (time [s], base-frame tip position [mm]).

    Raises:
        DataError: Missing column, short row, non-numeric value or no valid row.
    """
    path = Path(path)
    rows = _csv_rows(path)
    if all(_is_number(c) for c in rows[0][1][:4]) and len(rows[0][1]) >= 4:
        cols, names = [0, 1, 2, 3], ["t", "x", "y", "z"]
    else:
        cols, names = _csv_columns(path, rows[0][0], rows[0][1]), rows[0][1]
        names = [names[c] for c in cols]
        rows = rows[1:]
    data, dropped = [], 0
    for line, r in rows:
        if len(r) <= max(cols):
            raise _err(path, line, f"{len(r)} columns, expected at least {max(cols) + 1}")
        cells = [r[c] for c in cols]
        if any(c == "" for c in cells):
            dropped += 1
            continue
        v = [_parse_float(path, line, n, c) for n, c in zip(names, cells, strict=True)]
        if not all(math.isfinite(x) for x in v):
            dropped += 1
            continue
        data.append(v)
    if not data:
        raise _err(path, None, f"no usable row ({dropped} rows without a valid pose)")
    a = np.array(data, dtype=float)
    return Track(a[:, 0], "base", a[:, 1:4], None, dropped, f"{path} (plain CSV)", "csv")


# --------------------------------------------------------------------------------------------
# NDI Track CSV
# --------------------------------------------------------------------------------------------

_NDI_REQUIRED = ("Frame", "State", "Q0", "Qx", "Qy", "Qz", "Tx", "Ty", "Tz")
_NDI_OPTIONAL = ("Time [sec]", "Face", "Error")


def _is_label(cell: str) -> bool:
    return cell.startswith("Port ")


def _ndi_offsets_from_header(
    path: Path, line: int, header: list[str], start: int
) -> dict[str, int]:
    """Column offsets (relative to the label cell) of one tool group of the header."""
    end = next((j for j in range(start + 1, len(header)) if _is_label(header[j])), len(header))
    group = header[start + 1 : end]
    offsets: dict[str, int] = {}
    for j, name in enumerate(group, start=1):
        if name in (*_NDI_REQUIRED, *_NDI_OPTIONAL) and name not in offsets:
            offsets[name] = j
        if name == "Markers":
            break
    for name in _NDI_REQUIRED:
        if name not in offsets:
            raise _err(
                path,
                line,
                f"missing column {name!r} for tool {shown(header[start])} "
                f"(an NDI group needs {', '.join(_NDI_REQUIRED)})",
            )
    return offsets


def _ndi_offsets_from_row(path: Path, line: int, row: list[str], start: int) -> dict[str, int]:
    """Infer offsets without a header: State is the first non-numeric cell after Frame."""
    state = next(
        (j for j in (3, 4) if start + j < len(row) and not _is_number(row[start + j])), None
    )
    if state is None:
        raise _err(path, line, f"cannot find the State column of tool {shown(row[start])}")
    offsets = {"Frame": 1, "Face": state - 1, "State": state}
    if state == 4:
        offsets["Time [sec]"] = 2
    for k, name in enumerate(("Q0", "Qx", "Qy", "Qz", "Tx", "Ty", "Tz", "Error"), start=1):
        offsets[name] = state + k
    return offsets


def _select_tool(path: Path, labels: list[str], tool: str | None) -> str:
    if tool is None:
        if len(labels) == 1:
            return labels[0]
        raise _err(
            path, None, f"several tools {shown(labels, 160)}: pick one by its label", key="tool"
        )
    hits = [lb for lb in labels if tool.lower() in lb.lower()]
    if len(hits) == 1:
        return hits[0]
    what = "ambiguous" if hits else "unknown"
    raise _err(path, None, f"{what} tool {shown(tool)}: the tools are {shown(labels, 160)}")


def _ndi_layout(
    path: Path, rows: list[tuple[int, list[str]]], tool: str | None
) -> tuple[str, dict[str, int], list[tuple[int, list[str]]]]:
    """Return (label, offsets, data rows) for the selected tool."""
    has_header = not _is_number(rows[0][1][0]) if rows[0][1] else False
    ref_line, ref = rows[0]
    labels = [c for c in ref if _is_label(c)]
    if not labels:
        raise _err(path, ref_line, "no tool column 'Port 0xNN: <name> s/n:<serial>' found")
    label = _select_tool(path, labels, tool)
    start = ref.index(label)
    if has_header:
        offsets = _ndi_offsets_from_header(path, ref_line, ref, start)
        data = rows[1:]
    else:
        offsets = _ndi_offsets_from_row(path, ref_line, ref, start)
        data = rows
    return label, offsets, data


def _ndi_row(
    path: Path, line: int, row: list[str], start: int, offsets: dict[str, int], frame_rate: float
) -> tuple[float, np.ndarray | None]:
    """(t [s], 4x4 pose or None if the frame has no valid pose) of one data row."""
    need = max(offsets.values())
    if start + need >= len(row):
        raise _err(path, line, f"row ends after {len(row)} columns, tool group needs {need + 1}")

    def cell(name: str) -> str:
        return row[start + offsets[name]]

    if "Time [sec]" in offsets:
        t = _parse_float(path, line, "Time [sec]", cell("Time [sec]"))
    else:
        t = _parse_float(path, line, "Frame", cell("Frame")) / frame_rate
    if cell("State") != "OK":
        return t, None
    names = ("Q0", "Qx", "Qy", "Qz", "Tx", "Ty", "Tz")
    v = np.array([_parse_float(path, line, n, cell(n)) for n in names])
    if _bad_value(v) or not math.isfinite(t):
        return t, None
    qn = float(np.linalg.norm(v[:4]))
    if abs(qn - 1.0) > _QUAT_NORM_TOL:
        raise _err(path, line, f"quaternion norm {qn:.4f} (a unit quaternion Q0..Qz is allowed)")
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = quat_to_rot(v[:4]), v[4:]
    return t, pose


def read_ndi_csv(path: str | Path, tool: str | None = None, frame_rate_hz: float = 60.0) -> Track:
    """Read an NDI Track (or older ToolBox) CSV export; poses in the tracker frame [mm].

    Args:
        path: The CSV file.
        tool: Part of the tool label (case-insensitive); needed if there are several tools.
        frame_rate_hz: Used for t = Frame / rate when there is no ``Time [sec]`` column [Hz].

    Raises:
        DataError: Missing column, unknown/ambiguous tool, bad value, no usable frame.
    """
    path = Path(path)
    if not (frame_rate_hz > 0):
        raise DataError(f"frame rate must be > 0 Hz, got {frame_rate_hz}")
    rows = _csv_rows(path)
    label, offsets, data = _ndi_layout(path, rows, tool)
    ts, poses, dropped = [], [], 0
    for line, row in data:
        if label not in row:
            dropped += 1  # the tool is not reported in this frame
            continue
        t, pose = _ndi_row(path, line, row, row.index(label), offsets, frame_rate_hz)
        if pose is None:
            dropped += 1
            continue
        ts.append(t)
        poses.append(pose)
    if not poses:
        raise _err(
            path, None, f"no usable frame for tool {shown(label)} ({dropped} frames dropped)"
        )
    layout = "NDI Track CSV" if "Time [sec]" in offsets else "NDI ToolBox CSV (no time)"
    return Track(
        np.array(ts),
        "tracker",
        None,
        np.array(poses),
        dropped,
        f"{path} ({layout}, tool {label!r})",
        "ndi",
        label,
    )


# --------------------------------------------------------------------------------------------
# PLUS sequence metafile
# --------------------------------------------------------------------------------------------

_PLUS_FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$")
_PLUS_TOOL = re.compile(r"^(.+)ToTrackerTransform$")


def _plus_header(path: Path) -> list[tuple[int, str, str]]:
    """(line, key, value) of the header fields (up to ``ElementDataFile``; the image data
    after it is not read)."""
    try:
        with path.open("rb") as f:
            return _plus_fields(path, f)
    except OSError as e:
        raise _err(path, None, f"cannot read: {e.strerror or type(e).__name__}") from e


def _plus_fields(path: Path, f: Iterable[bytes]) -> list[tuple[int, str, str]]:
    fields = []
    for i, raw in enumerate(f, start=1):
        text = raw.decode("latin-1").strip()
        if not text or text.startswith("#"):
            continue
        if "=" not in text:
            raise _err(path, i, f"{text[:60]!r} is not a 'Key = Value' header line")
        key, value = (s.strip() for s in text.split("=", 1))
        fields.append((i, key, value))
        if key == "ElementDataFile":
            break
    return fields


def _plus_frames(
    path: Path, fields: list[tuple[int, str, str]]
) -> dict[int, dict[str, tuple[int, str]]]:
    frames: dict[int, dict[str, tuple[int, str]]] = {}
    for line, key, value in fields:
        m = _PLUS_FIELD.match(key)
        if m:
            frames.setdefault(int(m.group(1)), {})[m.group(2)] = (line, value)
    if not frames:
        raise _err(path, None, "no Seq_FrameNNNN_... field: not a PLUS sequence metafile")
    return frames


def _plus_pose(path: Path, line: int, key: str, value: str) -> np.ndarray | None:
    cells = value.split()
    if len(cells) != 16:
        raise _err(path, line, f"{key}: {len(cells)} numbers, 16 (row-major 4x4) are allowed")
    v = np.array([_parse_float(path, line, key, c) for c in cells])
    if _bad_value(v):
        return None
    return v.reshape(4, 4)


def read_plus_mha(path: str | Path, tool: str | None = None) -> Track:
    """Read a PLUS sequence metafile header; tool poses in the tracker frame [mm].

    Args:
        path: The ``.mha``/``.mhd`` file.
        tool: Part of the tool name of ``<Tool>ToTrackerTransform`` (case-insensitive).

    Raises:
        DataError: Unknown/ambiguous tool, missing timestamp, bad transform, no usable frame.
    """
    path = Path(path)
    frames = _plus_frames(path, _plus_header(path))
    names = sorted({m.group(1) for f in frames.values() for k in f if (m := _PLUS_TOOL.match(k))})
    if not names:
        raise _err(path, None, "no Seq_FrameNNNN_<Tool>ToTrackerTransform field")
    name = _select_tool(path, names, tool)
    key = f"{name}ToTrackerTransform"
    ts, poses, dropped = [], [], 0
    for n in sorted(frames):
        f = frames[n]
        if key not in f:
            dropped += 1
            continue
        line, value = f[key]
        if "Timestamp" not in f:
            raise _err(path, line, f"frame {n}: missing field Seq_Frame{n:04d}_Timestamp")
        t = _parse_float(path, f["Timestamp"][0], f"Seq_Frame{n:04d}_Timestamp", f["Timestamp"][1])
        status = f.get(key + "Status", (line, "OK"))[1]
        pose = _plus_pose(path, line, key, value) if status == "OK" else None
        if pose is None or not math.isfinite(t):
            dropped += 1
            continue
        ts.append(t)
        poses.append(pose)
    if not poses:
        raise _err(path, None, f"no usable frame for tool {shown(name)} ({dropped} frames dropped)")
    return Track(
        np.array(ts),
        "tracker",
        None,
        np.array(poses),
        dropped,
        f"{path} (PLUS sequence metafile, tool {name!r})",
        "plus",
        name,
    )


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def read_track(path: str | Path, tool: str | None = None, frame_rate_hz: float = 60.0) -> Track:
    """Read a tracked trial in any supported format (recognised from the content).

    Args:
        path: Input file.
        tool: Part of the tool label (NDI, PLUS); ignored for plain CSV.
        frame_rate_hz: Frame rate for NDI exports without a time column [Hz].

    Returns:
        The :class:`Track`.

    Raises:
        DataError: Unreadable or malformed input (message names file, line, column, value).
    """
    fmt = detect_format(path)
    if fmt == "plus":
        return read_plus_mha(path, tool)
    if fmt == "ndi":
        return read_ndi_csv(path, tool, frame_rate_hz)
    return read_plain_csv(path)
