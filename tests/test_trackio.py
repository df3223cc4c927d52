"""Readers of the three tracked-trajectory formats, on realistic synthetic files."""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.analysis.track_files import NDI_BAD_FLOAT, detect_format, read_track
from usoctl.errors import DataError
from usoctl.transforms import quat_to_rot, rotation_exp

BAD = "-3.697314E28"
PROBE = "Port 0x0A: 8700339 osteotome s/n:3A1B2C00"
REF = "Port 0x0B: 8700449 reference s/n:3A1B2C01"


def _quat(R: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternion of a rotation (for rotations away from 180 deg)."""
    w = np.sqrt(max(0.0, 1.0 + np.trace(R))) / 2.0
    return np.array(
        [
            w,
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
        ]
    )


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        P[k, :3, :3] = rotation_exp(0.4 * rng.normal(size=3))
        P[k, :3, 3] = [10.0 * k, -200.0 + rng.normal(), -1500.0 + rng.normal()]
    return P


def _ndi_group(label, frame, t, pose, state="OK", with_time=True, markers=True):
    cells = [label, str(frame)] + ([f"{t:.9f}"] if with_time else []) + ["1", state]
    if pose is None:
        cells += [BAD] * 7 + ["0.0000000"]
    else:
        q = _quat(pose[:3, :3])
        cells += [f"{v:.7f}" for v in q] + [f"{v:.3f}" for v in pose[:3, 3]] + ["0.1234567"]
    if markers:
        cells += ["3"] + ["OK", "1.000", "2.000", "3.000"] * 3
    return cells


def _ndi_header(labels, with_time=True, markers=True):
    group = ["Frame"] + (["Time [sec]"] if with_time else []) + ["Face", "State"]
    group += ["Q0", "Qx", "Qy", "Qz", "Tx", "Ty", "Tz", "Error"]
    if markers:
        group += ["Markers"] + ["State", "Tx", "Ty", "Tz"] * 3
    out = ["Tools"]
    for lb in labels:
        out += [lb, *group]
    return ",".join(out)


def write_ndi(
    path, probe_poses, states, t0=1778067471.3, rate=60.0, with_time=True, markers=True, header=True
):
    """Two tools (probe + reference); ``states[k]`` is the probe state of frame k."""
    ref = _poses(len(probe_poses), seed=9)
    lines = [_ndi_header([PROBE, REF], with_time, markers)] if header else []
    for k, (pose, state) in enumerate(zip(probe_poses, states, strict=True)):
        frame = 650512279 + k
        t = t0 + k / rate
        probe = _ndi_group(
            PROBE, frame, t, pose if state == "OK" else None, state, with_time, markers
        )
        refg = _ndi_group(REF, frame, t, ref[k], "OK", with_time, markers)
        lines.append(",".join(["2", *probe, *refg]))
    path.write_text("\n".join(lines) + "\n")
    return path


def _tips(poses, tip, T):
    p = poses[:, :3, :3] @ tip + poses[:, :3, 3]
    return p @ T[:3, :3].T + T[:3, 3]


CAL = np.eye(4)
CAL[:3, :3] = rotation_exp(np.array([0.1, -0.2, 0.3]))
CAL[:3, 3] = [400.0, 20.0, 1800.0]
TIP = np.array([1.5, -2.0, 180.0])


def test_quat_to_rot_roundtrip():
    R = rotation_exp(np.array([0.3, -0.5, 0.8]))
    np.testing.assert_allclose(quat_to_rot(_quat(R)), R, atol=1e-12)


def test_plain_csv_with_header_comments_and_invalid_rows(tmp_path):
    f = tmp_path / "M1_1.csv"
    f.write_text(
        "# manual trial\nt,x,y,z\n0.0,1,2,3\n0.1,1.5,2,-1\n0.2,,,\n0.3,nan,0,0\n0.4,2,2,-2\n"
    )
    assert detect_format(f) == "csv"
    tr = read_track(f)
    assert tr.frame == "base" and tr.dropped_rows == 2
    np.testing.assert_allclose(tr.t_s, [0.0, 0.1, 0.4])
    np.testing.assert_allclose(tr.tip_in_base(), [[1, 2, 3], [1.5, 2, -1], [2, 2, -2]])


def test_plain_csv_headerless_and_unit_names(tmp_path):
    a = tmp_path / "a.csv"
    a.write_text("0,1,2,3\n1,4,5,6\n")
    np.testing.assert_allclose(read_track(a).tip_mm, [[1, 2, 3], [4, 5, 6]])
    b = tmp_path / "b.csv"
    b.write_text("z_mm,t_s,x_mm,y_mm,force_n\n3,0,1,2,9\n")
    tr = read_track(b)
    np.testing.assert_allclose(tr.tip_mm, [[1, 2, 3]])
    np.testing.assert_allclose(tr.t_s, [0.0])


def test_ndi_two_tools_missing_frames_and_sentinel(tmp_path):
    poses = _poses(8)
    states = ["OK", "OK", "Too Few Markers", "OK", "Missing", "OK", "OK", "OK"]
    f = write_ndi(tmp_path / "ndi.csv", poses, states)
    assert detect_format(f) == "ndi"
    tr = read_track(f, tool="osteotome")
    ok = [k for k, s in enumerate(states) if s == "OK"]
    assert tr.dropped_rows == 2 and tr.tool == PROBE and tr.fmt == "ndi"
    np.testing.assert_allclose(tr.t_s - tr.t_s[0], (np.array(ok) - ok[0]) / 60.0, atol=1e-6)
    np.testing.assert_allclose(tr.tip_in_base(CAL, TIP), _tips(poses[ok], TIP, CAL), atol=5e-3)
    ref = read_track(f, tool="REFERENCE")
    assert ref.dropped_rows == 0 and len(ref.t_s) == 8


def test_ndi_ok_state_with_sentinel_or_nan_is_dropped(tmp_path):
    f = write_ndi(tmp_path / "ndi.csv", _poses(3), ["OK"] * 3)
    lines = f.read_text().splitlines()
    lines[2] = lines[2].replace(lines[2].split(",")[6], BAD, 1)  # Q0 of frame 1 -> sentinel
    cells = lines[3].split(",")
    cells[10] = "nan"  # Tx of frame 2
    lines[3] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")
    tr = read_track(f, tool="0x0A")
    assert tr.dropped_rows == 2 and len(tr.t_s) == 1
    assert float(BAD) == pytest.approx(NDI_BAD_FLOAT)


def test_ndi_toolbox_layout_without_time_uses_frame_rate(tmp_path):
    poses = _poses(5)
    states = ["OK", "Too Few Markers", "OK", "OK", "OK"]
    for header in (True, False):
        f = write_ndi(
            tmp_path / f"tb{header}.csv",
            poses,
            states,
            with_time=False,
            markers=False,
            header=header,
        )
        tr = read_track(f, tool="osteotome", frame_rate_hz=40.0)
        assert tr.dropped_rows == 1
        np.testing.assert_allclose(tr.t_s, (650512279 + np.array([0, 2, 3, 4])) / 40.0)
        np.testing.assert_allclose(
            tr.tip_in_base(CAL, TIP), _tips(poses[[0, 2, 3, 4]], TIP, CAL), atol=5e-3
        )


def test_ndi_tool_selection_errors(tmp_path):
    f = write_ndi(tmp_path / "ndi.csv", _poses(2), ["OK", "OK"])
    with pytest.raises(DataError, match="several tools"):
        read_track(f)
    with pytest.raises(DataError, match="ambiguous tool 'Port'"):
        read_track(f, tool="Port")
    with pytest.raises(DataError, match="unknown tool 'femur'"):
        read_track(f, tool="femur")


def test_ndi_missing_column_names_file_line_and_column(tmp_path):
    f = write_ndi(tmp_path / "ndi.csv", _poses(2), ["OK", "OK"])
    text = f.read_text().replace(",Tz,", ",Tq,", 1)
    f.write_text(text)
    with pytest.raises(DataError, match=r"ndi\.csv, line 1: missing column 'Tz'"):
        read_track(f, tool="osteotome")


def test_ndi_bad_value_names_file_line_column_and_value(tmp_path):
    f = write_ndi(tmp_path / "ndi.csv", _poses(3), ["OK"] * 3)
    lines = f.read_text().splitlines()
    cells = lines[3].split(",")
    cells[11] = "12.3.4"  # Ty of frame 2, line 4
    lines[3] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"ndi\.csv, line 4: column 'Ty': '12\.3\.4' is not a"):
        read_track(f, tool="osteotome")


def test_ndi_no_usable_frame(tmp_path):
    f = write_ndi(tmp_path / "ndi.csv", _poses(2), ["Too Few Markers"] * 2)
    with pytest.raises(DataError, match=r"no usable frame.*2 frames dropped"):
        read_track(f, tool="osteotome")


def test_tracker_track_needs_calibration(tmp_path):
    f = write_ndi(tmp_path / "ndi.csv", _poses(2), ["OK", "OK"])
    with pytest.raises(DataError, match="calibration"):
        read_track(f, tool="osteotome").tip_in_base()


def write_plus(path, poses, statuses, t0=12.5, dt=0.05, tool="Osteotome", binary=True):
    lines = [
        "ObjectType = Image",
        "NDims = 3",
        "AnatomicalOrientation = RAI",
        "BinaryData = True",
        "CompressedData = False",
        f"DimSize = 1 1 {len(poses)}",
        "ElementSpacing = 1 1 1",
        "Offset = 0 0 0",
        "TransformMatrix = 1 0 0 0 1 0 0 0 1",
        "ElementType = MET_UCHAR",
        "Kinds = domain domain list",
    ]
    for k, (pose, status) in enumerate(zip(poses, statuses, strict=True)):
        p = f"Seq_Frame{k:04d}_"
        lines.append(p + "FrameNumber = " + str(k))
        lines.append(p + "ReferenceToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1")
        lines.append(p + "ReferenceToTrackerTransformStatus = OK")
        vals = (
            pose.reshape(-1) if status in ("OK", None) else np.r_[np.eye(4).reshape(-1)[:15], 1.0]
        )
        lines.append(p + f"{tool}ToTrackerTransform = " + " ".join(f"{v:.10g}" for v in vals))
        if status is not None:
            lines.append(p + f"{tool}ToTrackerTransformStatus = {status}")
        lines.append(p + f"Timestamp = {t0 + k * dt:.6f}")
        lines.append(p + "ImageStatus = INVALID")
    lines.append("ElementDataFile = LOCAL")
    data = ("\n".join(lines) + "\n").encode()
    path.write_bytes(data + (bytes(range(256)) * 2 if binary else b""))
    return path


def test_plus_metafile_with_invalid_frames(tmp_path):
    poses = _poses(6, seed=3)
    statuses = ["OK", "INVALID", "OK", None, "INVALID", "OK"]  # None: no status = OK
    f = write_plus(tmp_path / "R1_1.mha", poses, statuses)
    assert detect_format(f) == "plus"
    tr = read_track(f, tool="osteo")
    ok = [0, 2, 3, 5]
    assert tr.dropped_rows == 2 and tr.fmt == "plus" and tr.tool == "Osteotome"
    np.testing.assert_allclose(tr.t_s, 12.5 + 0.05 * np.array(ok), atol=1e-9)
    np.testing.assert_allclose(tr.tip_in_base(CAL, TIP), _tips(poses[ok], TIP, CAL), atol=1e-6)
    with pytest.raises(DataError, match="several tools"):
        read_track(f)


def test_plus_bad_transform_names_line(tmp_path):
    f = write_plus(tmp_path / "bad.mhd", _poses(2), ["OK", "OK"], binary=False)
    lines = f.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("Seq_Frame0001_OsteotomeToTracker"))
    lines[k] = lines[k].rsplit(" ", 1)[0]
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"bad\.mhd, line {k + 1}: .*15 numbers, 16"):
        read_track(f, tool="Osteotome")


def test_plain_csv_errors_name_file_line_value(tmp_path):
    f = tmp_path / "x.csv"
    f.write_text("t,x,y,z\n0,1,2,3\n0.1,1,abc,3\n")
    with pytest.raises(DataError, match=r"x\.csv, line 3: column 'y': 'abc' is not a number"):
        read_track(f)
    g = tmp_path / "g.csv"
    g.write_text("time,x,y\n0,1,2\n")
    with pytest.raises(DataError, match=r"g\.csv, line 1: missing column 'z'"):
        read_track(g)
    e = tmp_path / "e.csv"
    e.write_text("# nothing\n")
    with pytest.raises(DataError, match="empty"):
        read_track(e)
    with pytest.raises(DataError, match="cannot read"):
        read_track(tmp_path / "missing.csv")
    n = tmp_path / "n.csv"
    n.write_text("t,x,y,z\n0,nan,1,1\n")
    with pytest.raises(DataError, match="no usable row"):
        read_track(n)
