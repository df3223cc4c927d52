"""Fuzz tests of every file parser: a fuzzed file is accepted or refused with a typed error.

Each parser reads files near a valid one (values replaced by random text and numbers, huge
integers, nan/inf, negative numbers, empty lists or nested tables; keys deleted and added;
random byte edits; other encodings) and fully random bytes. A refusal must be a subclass of
:class:`usoctl.errors.UsoctlError` with a short one-line message naming the file; the command
that reads the file exits 2 with that message as its one line on stderr, never a traceback
(:mod:`fuzzing`). FRI packets (random bytes and mutated valid datagrams) must be refused
with the codec's :class:`FriDecodeError` raised by the decoder itself, not by its catch-all.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fuzzing import (
    JSON_VALUES,
    Digits,
    byte_edits,
    check_message,
    cli,
    fuzz_settings,
    json_dumps,
    json_files,
    mutated,
    refusal,
    stop_after_checks,
    text_files,
    toml_dumps,
    toml_files,
    write,
)
from hypothesis import given
from hypothesis import strategies as st

from usoctl import config
from usoctl.analysis.track_files import read_ndi_csv, read_plain_csv, read_plus_mha, read_track
from usoctl.calibration import io
from usoctl.calibration.calibration_file import (
    CellCalibration,
    cell_calibration_text,
    load_cell_calibration,
)
from usoctl.cli.replay import replay
from usoctl.model.cell import load_cell
from usoctl.model.tool import load_tool
from usoctl.plan import load_plan
from usoctl.records.runlog import read_log_checked, tick_columns
from usoctl.resources import default_constraint_set, robot_file, robots_dir
from usoctl.transforms import pose_from_rpy

TOOL = load_tool()

#: The line of the shipped constraint set, for ``usoctl analyze`` on the command line.
LINE_ARGS = ["--start", "550,-50,150", "--end", "550,50,150", "--normal", "0,0,1"]
LINE_ARGS += ["--target-depth", "4"]


def _track_csv(n: int = 12) -> str:
    """A plain t,x,y,z track along the shipped line, 2 mm deep."""
    rows = [f"{0.1 * k:.3f},550.0,{-50.0 + 9.0 * k:.3f},148.0" for k in range(n)]
    return "t,x,y,z\n" + "\n".join(rows) + "\n"


# -- TOML files: constraint sets, tool, cell and calibration files ---------------------------


def _cell_doc() -> dict:
    doc = config.load_toml(robot_file("cell.toml"))
    for key in ("urdf", "mjcf", "tool"):  # absolute: the fuzzed file lives elsewhere
        doc["robot"][key] = (robots_dir() / doc["robot"][key]).as_posix()
    return doc


def _calibration_text() -> str:
    return cell_calibration_text(
        CellCalibration(
            tracker_in_base=pose_from_rpy(np.array([1500.0, -20.0, 300.0]), np.array([0.1, 0, 3])),
            marker_in_flange=pose_from_rpy(np.array([30.0, 0.0, 60.0]), np.array([0, 0.5, 0])),
            tip_in_marker_mm=np.array([1.0, -2.0, 150.0]),
            created="2026-01-01T00:00:00Z",
            residuals={"hand_eye_rms_trans_mm": 0.1, "pivot_rmse_mm": 0.2},
            inputs={"poses.csv": "sha256:00ff"},
        )
    )


def _path_set_doc() -> dict:
    """The shipped S-curve set, its height map by absolute path (the fuzzed file lives
    elsewhere)."""
    from pathlib import Path

    folder = Path(__file__).resolve().parents[1] / "constraints"
    doc = config.load_toml(folder / "sacral_s_curve.toml")
    doc["path"]["height_map"] = (folder / doc["path"]["height_map"]).as_posix()
    return doc


_CELL_TEXT = toml_dumps(_cell_doc())
_PATH_SET = _path_set_doc()
_CALIBRATION_TEXT = _calibration_text()

#: name -> (valid document, its text, the parser, the command that reads the file).
TOML_PARSERS = {
    "constraint set": (
        config.load_toml(default_constraint_set()),
        default_constraint_set().read_text(),
        lambda path: load_plan(path, tool=TOOL),
        lambda path, tmp: ["check", path],
    ),
    "path constraint set": (
        _PATH_SET,
        toml_dumps(_PATH_SET),
        lambda path: load_plan(path, tool=TOOL),
        lambda path, tmp: ["check", path],
    ),
    "tool file": (
        config.load_toml(robot_file("osteotome.toml")),
        robot_file("osteotome.toml").read_text(),
        load_tool,
        # The tool file is read first; the missing files after it refuse a valid one.
        lambda path, tmp: [
            *("calibrate", "tip", tmp / "no.csv", "--calibration", tmp / "no.toml"),
            *("--tool", path, "--tool-out", tmp / "out.toml"),
        ],
    ),
    "cell file": (
        _cell_doc(),
        _CELL_TEXT,
        load_cell,
        lambda path, tmp: ["check", "--cell", path],
    ),
    "calibration file": (
        config.tomllib.loads(_CALIBRATION_TEXT),
        _CALIBRATION_TEXT,
        load_cell_calibration,
        lambda path, tmp: ["analyze", tmp / "track.csv", "--calibration", path, *LINE_ARGS],
    ),
}


@pytest.mark.parametrize("kind", list(TOML_PARSERS))
@fuzz_settings(30)
@given(data=st.data())
def test_toml_files(tmp_path, capsys, kind, data):
    doc, text, parse, command = TOML_PARSERS[kind]
    path = write(tmp_path / "fuzzed.toml", data.draw(toml_files(doc, text), label="file"))
    (tmp_path / "track.csv").write_text(_track_csv())
    message = refusal(lambda: parse(path), str(path))
    with stop_after_checks("usoctl.runtime.cut:build_cut"):
        code, _, err = cli(capsys, command(path, tmp_path))
    if message is not None:
        assert code == 2 and message in err, (message, err)
    else:
        assert code in (0, 2, "accepted"), err
        assert str(path) not in err, err  # a valid file is not what the command refuses


# -- calibration records (CSV of poses) --------------------------------------------------------

_POSE = ("x", "y", "z", "qw", "qx", "qy", "qz")


def _record_csv() -> str:
    from usoctl.calibration import handeye

    d = handeye.simulate_hand_eye(10, np.random.default_rng(3), noise_trans_mm=0.05)
    cols = []
    for T in (d["flange_in_base"], d["marker_in_tracker"]):
        q = np.array([io.rot_to_quat(R) for R in T[:, :3, :3]])
        cols.append(np.hstack([T[:, :3, 3], q]))
    header = [f"ee_{c}" for c in _POSE] + [f"tool_{c}" for c in _POSE]
    rows = [",".join(f"{v:.9f}" for v in row) for row in np.hstack(cols)]
    return ",".join(header) + "\n" + "\n".join(rows) + "\n"


_RECORD = _record_csv()


class _Flange:
    """A robot model for :func:`io.flange_poses` of joint columns (no robot to load)."""

    def flange_pose(self, q):
        return pose_from_rpy(np.zeros(3), q[:3])


@fuzz_settings(30)
@given(data=st.data(), command=st.sampled_from(["hand-eye", "pivot"]))
def test_calibration_records(tmp_path, capsys, data, command):
    path = write(tmp_path / "poses.csv", data.draw(text_files(_RECORD, ","), label="file"))

    def parse():  # what the command reads of the record
        record = io.read_record(path)
        if command == "hand-eye":
            io.flange_poses(record, model=_Flange())
            io.poses(record, "tool_")
        else:
            io.poses(record, "tool_" if record.has("tool_x") and not record.has("x") else "")

    message = refusal(parse, str(path))
    code, _, err = cli(capsys, ["calibrate", command, path, "--json"])
    assert code in (0, 2), err
    if message is not None:
        assert code == 2 and message in err, (message, err)


# -- tracker files: plain CSV, NDI Track CSV, PLUS sequence metafile ---------------------------

_NDI_LABEL = "Port 0x0A: 8700339 osteotome s/n:3A1B2C00"


def _ndi_csv(n: int = 6) -> str:
    group = ["Frame", "Time [sec]", "Face", "State", "Q0", "Qx", "Qy", "Qz", "Tx", "Ty", "Tz"]
    lines = [",".join(["Tools", _NDI_LABEL, *group, "Error", "Markers", "State", "Tx", "Ty"])]
    for k in range(n):
        state = "Missing" if k == 3 else "OK"
        cells = ["1", _NDI_LABEL, str(100 + k), f"{k / 60:.6f}", "1", state]
        cells += ["1.0", "0.0", "0.0", "0.0", f"{10.0 * k:.3f}", "-200.0", "-1500.0", "0.12"]
        cells += ["1", "OK", "1.0", "2.0"]
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def _plus_mha(n: int = 4) -> str:
    lines = ["ObjectType = Image", "NDims = 3", f"DimSize = 1 1 {n}", "BinaryData = True"]
    for k in range(n):
        p = f"Seq_Frame{k:04d}_"
        lines.append(p + f"OsteotomeToTrackerTransform = 1 0 0 {k} 0 1 0 -200 0 0 1 -1500 0 0 0 1")
        lines.append(p + ("OsteotomeToTrackerTransformStatus = " + ("INVALID" if k == 2 else "OK")))
        lines.append(p + f"Timestamp = {12.5 + 0.05 * k:.6f}")
    lines.append("ElementDataFile = LOCAL")
    return "\n".join(lines) + "\n"


#: name -> (valid text, the cell separator to fuzz, the format's own reader).
TRACK_FORMATS = {
    "plain CSV": (_track_csv(), ",", read_plain_csv),
    "NDI CSV": (_ndi_csv(), ",", read_ndi_csv),
    "PLUS metafile": (_plus_mha(), " ", read_plus_mha),
}


@pytest.mark.parametrize("kind", list(TRACK_FORMATS))
@fuzz_settings(30)
@given(data=st.data())
def test_tracker_files(tmp_path, capsys, kind, data):
    text, sep, reader = TRACK_FORMATS[kind]
    path = write(tmp_path / "trial.csv", data.draw(text_files(text, sep), label="file"))
    refusal(lambda: reader(path), str(path))  # the format's own reader refuses typed too
    detected = refusal(lambda: read_track(path), str(path))
    code, _, err = cli(capsys, ["analyze", path, *LINE_ARGS, "--json"])
    assert code in (0, 2), err
    if detected is not None:
        assert code == 2 and detected in err, (detected, err)


# -- run logs -------------------------------------------------------------------------------


def _run_log() -> tuple[dict, np.ndarray, dict]:
    """(ticks.json, the rows of ticks.bin, summary.json) of a short synthetic run."""
    plan = load_plan(tool=TOOL)
    fixtures = ["bone_keep_out", "line_corridor", "depth_floor", "blade_orientation"]
    columns = tick_columns(7, fixtures)
    header = {"format": "float64 rows, little-endian", "columns": columns}
    header |= {"plan": plan.summary_dict(), "tick_s": 0.001, "robot": "kinematic"}
    n = 40
    rows = np.zeros((n, len(columns)))
    col = {c: i for i, c in enumerate(columns)}
    rows[:, col["t_s"]] = 0.001 * np.arange(1, n + 1)
    rows[:, col["phase"]] = np.repeat([0, 1, 2, 3, 5], n // 5)
    rows[:, col["pass"]] = np.where(np.isin(rows[:, col["phase"]], (1, 2, 3)), 0, -1)
    rows[:, col["state"]] = np.r_[np.zeros(n - 8), [1, 2, 2, 3, 0, 0, 0, 7]]
    rows[:, col["generator"]] = np.isin(rows[:, col["phase"]], (1, 2))
    s = np.linspace(0.0, 1.0, n)
    tip = plan.entry + s[:, None] * (plan.end - plan.entry) - 0.002 * plan.normal
    for i, a in enumerate("xyz"):
        rows[:, col[f"tip_meas_{a}_m"]] = tip[:, i]
        rows[:, col[f"tip_cmd_{a}_m"]] = tip[:, i]
    rows[:, col["margin_depth_floor"]] = np.r_[np.full(8, np.nan), np.full(n - 8, 1e-4)]
    summary = {
        "completed": True,
        "fault": None,
        "fault_message": "",
        "rmse_mm": 0.01,
        "ticks": n,
        "procedure": [
            {"t_s": 0.033, "state": "pausing", "reason": "operator"},
            {"t_s": 0.037, "state": "running", "reason": "resumed"},
            {"t_s": 0.041, "state": "done", "reason": "program end"},
        ],
    }
    return header, rows, summary


_HEADER, _ROWS, _SUMMARY = _run_log()
_ODD_FLOATS = st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324, 2.0**63, -1.0])


@st.composite
def tick_files(draw) -> bytes:
    """Bytes of ticks.bin: the valid rows with odd values in some cells, cut short,
    extended by random bytes, or random bytes."""
    kind = draw(st.sampled_from(["cells", "cells", "bytes", "random"]))
    rows = _ROWS.copy()
    if kind == "cells":
        for _ in range(draw(st.integers(1, 6))):
            i = draw(st.integers(0, rows.shape[0] - 1))
            j = draw(st.integers(0, rows.shape[1] - 1))
            rows[i, j] = draw(st.one_of(_ODD_FLOATS, st.floats()))
        return rows.astype("<f8").tobytes()
    if kind == "bytes":
        return draw(byte_edits(rows.astype("<f8").tobytes()[:4000]))
    return draw(st.binary(max_size=400))


@fuzz_settings(50)
@given(
    header=st.one_of(st.just(json.dumps(_HEADER).encode()), json_files(_HEADER)),
    ticks=st.one_of(st.just(_ROWS.astype("<f8").tobytes()), tick_files()),
    summary=st.one_of(
        st.none(),
        st.just(json.dumps(_SUMMARY).encode()),
        json_files(_SUMMARY),
        mutated(_SUMMARY, JSON_VALUES).map(lambda d: json_dumps(d).encode()),
    ),
)
def test_run_logs(tmp_path, capsys, header, ticks, summary):
    folder = tmp_path / "run"
    folder.mkdir(exist_ok=True)
    write(folder / "ticks.json", header)
    write(folder / "ticks.bin", ticks)
    (folder / "summary.json").unlink(missing_ok=True)
    if summary is not None:
        write(folder / "summary.json", summary)
    refusal(lambda: read_log_checked(folder), str(folder))
    message = refusal(lambda: replay(folder), str(folder))
    code, _, err = cli(capsys, ["replay", folder, "--json"])
    if message is not None:
        assert code == 2 and message in err, (message, err)
    else:
        assert code in (0, 1), err
    code, _, err = cli(capsys, ["analyze", folder, "--json"])
    assert code in (0, 2), err


# -- FRI packets ------------------------------------------------------------------------------


def _fri_packets() -> list[bytes]:
    from usoctl.drivers.fri.messages import (
        CommandEncoder,
        CommandMessage,
        IoValue,
        MonitoringMessage,
        encode_command,
        encode_monitoring,
        encode_write_io,
    )

    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7])
    packets = []
    for version in ("1.15", "2.5"):
        m = MonitoringMessage()
        m.sequence_counter, m.reflected_sequence_counter = 7, 6
        m.has_robot_info = True
        m.drive_states[:] = [2] * 7
        m.operation_mode = 2
        for name in ("measured_joint_position", "measured_torque", "external_torque"):
            getattr(m, name)[:] = q
            setattr(m, "has_" + name, True)
        m.has_ipo_joint_position = version == "2.5"
        m.ipo_joint_position[:] = q
        m.has_commanded_joint_position = True
        m.commanded_joint_position[:] = q
        m.has_timestamp = True
        m.timestamp_sec, m.timestamp_nanosec = 1_700_000_000, 5
        m.session_state, m.quality, m.send_period_ms, m.receive_multiplier = 4, 3, 5, 1
        m.client_command_mode, m.overlay_type, m.tracking_performance = 1, 1, 0.9
        m.io_values[:] = [IoValue("Gen.On", 0, 1, digital=1), IoValue("A.B", 2, 0, analog=0.5)]
        packets.append(encode_monitoring(m, version))
    c = CommandMessage()
    c.sequence_counter, c.reflected_sequence_counter = 3, 2
    c.has_joint_position = True
    c.joint_position[:] = q
    packets.append(encode_command(c, with_length=True))
    io_request = encode_write_io([IoValue("Gen.On", 0, 1, digital=0)])
    packets.append(CommandEncoder().joint_position(4, 3, q, io_request))
    return packets


_FRI_PACKETS = _fri_packets()


def _decode_everyway(data: bytes) -> None:
    """Decode ``data`` as a monitoring (both versions) and a command message: each accepts it
    or raises a :class:`FriDecodeError` of its own (not its catch-all's wrapping of another
    exception: no IndexError, struct.error, ValueError, UnicodeDecodeError inside)."""
    from usoctl.drivers.fri.messages import decode_command, decode_monitoring
    from usoctl.drivers.fri.wire import FriDecodeError

    for decode in (
        lambda b: decode_monitoring(b, version="2.5"),
        lambda b: decode_monitoring(b, version="1.15"),
        decode_command,
    ):
        try:
            decode(data)
        except FriDecodeError as e:
            check_message(e)
            assert e.__cause__ is None, f"the decoder's catch-all: {e!r} from {e.__cause__!r}"


@fuzz_settings(40)
@given(
    data=st.one_of(
        st.binary(max_size=1600),
        st.sampled_from(_FRI_PACKETS).flatmap(byte_edits),
    )
)
def test_fri_packets(data):
    _decode_everyway(data)


def test_the_fri_base_packets_decode():
    for packet in _FRI_PACKETS:
        _decode_everyway(packet)


def test_the_base_files_are_valid(tmp_path):
    """Every mutation starts from an accepted file (so the fuzzing reaches past the syntax)."""
    for doc, text, parse, _ in TOML_PARSERS.values():
        parse(write(tmp_path / "a.toml", text.encode()))
        parse(write(tmp_path / "b.toml", toml_dumps(doc).encode()))
    for kind, (text, _, reader) in TRACK_FORMATS.items():
        assert reader(write(tmp_path / "trial", text.encode())).t_s.size >= 3, kind
        assert read_track(tmp_path / "trial").fmt == reader(tmp_path / "trial").fmt, kind
    record = io.read_record(write(tmp_path / "poses.csv", _RECORD.encode()))
    assert io.flange_poses(record).shape == io.poses(record, "tool_").shape == (10, 4, 4)
    folder = tmp_path / "run"
    folder.mkdir()
    write(folder / "ticks.json", json.dumps(_HEADER).encode())
    write(folder / "ticks.bin", _ROWS.astype("<f8").tobytes())
    write(folder / "summary.json", json.dumps(_SUMMARY).encode())
    run, report = replay(folder)
    assert run.completed and report["timeline"]["pauses"], report


# -- what the fuzzing found (each once a traceback) -------------------------------------------


def test_found_tracker_files(tmp_path):
    """Non-UTF-8 tracker CSVs were a UnicodeDecodeError of read_track."""
    utf16 = write(tmp_path / "u16.csv", _track_csv().encode("utf-16"))
    for reader in (read_track, read_plain_csv, read_ndi_csv):
        assert "UTF-16" in check_message(_raises(lambda r=reader: r(utf16)), "u16.csv")
    latin = write(tmp_path / "latin.csv", b"t,x,y,z\n0,1,2,3\n0.1,1,2,3\xe9\n")
    assert "line 3" in check_message(_raises(lambda: read_track(latin)), r"b'\xe9'")


def test_found_run_logs(tmp_path):
    """A JSON number of 5000 digits, a NaN program time, a procedure that is no list and an
    integer beyond a float in the plan were a ValueError, TypeError or OverflowError; a line
    of 1000 km made the metrics allocate without bound."""
    folder = tmp_path / "run"
    folder.mkdir()

    def refused(header=_HEADER, rows=_ROWS, summary=_SUMMARY, *names: str) -> str:
        write(
            folder / "ticks.json",
            header if isinstance(header, bytes) else json_dumps(header).encode(),
        )
        write(folder / "ticks.bin", rows.astype("<f8").tobytes())
        write(
            folder / "summary.json",
            summary if isinstance(summary, bytes) else json_dumps(summary).encode(),
        )
        return check_message(_raises(lambda: replay(folder)), *names)

    digits = b'{"columns": ["t_s"], "plan": ' + b"9" * 5000 + b"}"
    refused(digits, _ROWS, _SUMMARY, "ticks.json", "digits")
    deep = b"[" * 100_000
    refused(_HEADER, _ROWS, deep, "summary.json", "nested too deeply")
    refused(deep, _ROWS, _SUMMARY, "ticks.json", "nested too deeply")
    rows = _ROWS.copy()
    rows[5, 0] = np.nan
    refused(_HEADER, rows, _SUMMARY, "ticks.bin", "row 6", "t_s = nan")
    refused(_HEADER, _ROWS, {**_SUMMARY, "procedure": 1}, "procedure = 1")
    header = json.loads(json.dumps(_HEADER))
    header["plan"]["entry_mm"][0] = Digits("9" * 400)
    refused(header, _ROWS, _SUMMARY, "entry_mm", "three finite numbers")
    header = json.loads(json.dumps(_HEADER))
    header["plan"]["end_mm"][1] = 4000.0  # longer than a plan (1e9 mm took 1e9 depth bins)
    refused(header, _ROWS, _SUMMARY, "entry_mm, end_mm and normal make a line", "500 mm")
    header["plan"]["end_mm"][1] = 1e300
    refused(header, _ROWS, _SUMMARY, "end_mm", "5000 mm")
    rows = _ROWS.copy()
    rows[:, 2] = np.inf  # the pass column
    write(folder / "ticks.json", json.dumps(_HEADER).encode())
    write(folder / "ticks.bin", rows.astype("<f8").tobytes())
    assert replay(folder)[1]["status"] == "completed"


def test_found_toml_files(tmp_path):
    """A key with a control character broke the one line; a robot file name too long for
    the file system was an OSError; a long 4x4 value was shown in full."""
    path = write(tmp_path / "p.toml", b'"\\u001e" = 1\n' + default_constraint_set().read_bytes())
    assert r"['\x1e']" in check_message(_raises(lambda: load_plan(path, tool=TOOL)), "p.toml")
    doc = _cell_doc()
    doc["robot"]["urdf"] = "a" * 5000
    path = write(tmp_path / "cell.toml", toml_dumps(doc).encode())
    assert "too long" in check_message(_raises(lambda: load_cell(path)), "robot.urdf")
    doc = config.tomllib.loads(_CALIBRATION_TEXT)
    doc["calibration"]["tracker_in_base"] = [[1.0] * 4] * 3 + [[10**300] * 400]
    path = write(tmp_path / "cal.toml", toml_dumps(doc).encode())
    check_message(_raises(lambda: load_cell_calibration(path)), "tracker_in_base")


def test_found_calibration_records(tmp_path):
    """Coordinates of 1e19 mm made the hand-eye covariance indefinite (LinAlgError)."""
    from usoctl.calibration import handeye

    text = _RECORD.replace(_RECORD.splitlines()[1].split(",")[0], "9223372036854775808", 1)
    path = write(tmp_path / "poses.csv", text.encode())
    record = io.read_record(path)
    check_message(_raises(lambda: io.flange_poses(record)), "row 1", "ee_x", "100000 mm")
    X = np.eye(4)
    for far in (1e19, 1e200):  # an indefinite covariance; one beyond a float
        X[:3, 3] = far
        check_message(_raises(lambda: handeye.whitening(X, handeye.Noise())), "positive definite")


def _raises(call) -> BaseException:
    """The exception ``call()`` raises (the test fails if it returns)."""
    try:
        call()
    except Exception as e:
        return e
    raise AssertionError("accepted")
