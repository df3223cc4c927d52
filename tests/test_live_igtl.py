"""``usoctl run --igtl``: a pyigtl client on loopback receives the tip and status as logged,
the plan and the tool on connect, and pauses, resumes and aborts the run; another client's
commands, unknown commands and malformed messages are refused."""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pyigtl
import pytest
from scenes import write_short_constraint_set
from slicer_scenes import known_transform, write_registration

from usoctl.cli import main
from usoctl.live.handover import LatestRow
from usoctl.live.igtl import STATUS_DEVICE, TIP_DEVICE, TIP_IMAGE_DEVICE
from usoctl.model.kinematics import RobotModel
from usoctl.records.runlog import read_log

#: A test client of OpenIGTLink built on pyigtl's messages: it keeps every message it
#: receives (pyigtl's own client keeps only the latest per device, and pyigtl 0.3.4 cannot
#: decode POLYDATA: its decoder raises), and sends messages as pyigtl packs them.
HEADER = 58


def decode_polydata(body: bytes) -> SimpleNamespace:
    """Points (N, 3) and triangles (F, 3) of a POLYDATA body (OpenIGTLink's layout)."""
    counts = struct.unpack(">10I", body[:40])
    n_points, size_vertices, size_lines, size_polygons = counts[0], counts[2], counts[4], counts[6]
    at = 40
    points = np.frombuffer(body[at : at + 12 * n_points], dtype=">f4").reshape(-1, 3)
    at += 12 * n_points + size_vertices + size_lines
    cells = np.frombuffer(body[at : at + size_polygons], dtype=">u4").astype(int)
    faces, i = [], 0
    while i < len(cells):
        n = cells[i]
        assert n == 3
        faces.append(cells[i + 1 : i + 1 + n])
        i += n + 1
    return SimpleNamespace(points=points.astype(float), faces=np.array(faces))


class RecordingClient:
    """Connect to ``127.0.0.1:port``; every message received lands in :attr:`messages`."""

    def __init__(self, port: int, timeout_s: float = 30.0):
        end = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)
        self.messages: list = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        buf = b""
        self.sock.settimeout(0.05)
        while not self._stop.is_set():
            try:
                data = self.sock.recv(1 << 16)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data
            while len(buf) >= HEADER:
                fields = pyigtl.MessageBase.parse_header(buf[:HEADER])
                size = fields["body_size"]
                if len(buf) < HEADER + size:
                    break
                body, buf = buf[HEADER : HEADER + size], buf[HEADER + size :]
                if fields["message_type"] == "POLYDATA":
                    m = decode_polydata(body)
                    m.device_name, m.message_type = fields["device_name"], "POLYDATA"
                else:
                    m = pyigtl.MessageBase.create_message(fields["message_type"])
                    m.unpack(fields, body)
                m.received = time.monotonic()
                with self._lock:
                    self.messages.append(m)

    def of(self, device: str) -> list:
        with self._lock:
            return [m for m in self.messages if m.device_name == device]

    def wait_for(self, device: str, test, timeout_s: float = 30.0, after: int = 0):
        """The first message of ``device`` (from index ``after`` on) for which ``test``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                for m in self.messages[after:]:
                    if m.device_name == device and test(m):
                        return m
            time.sleep(0.005)
        raise AssertionError(f"no {device} message as expected within {timeout_s} s")

    def count(self) -> int:
        with self._lock:
            return len(self.messages)

    def send(self, message) -> None:
        self.sock.sendall(message.pack())

    def send_bytes(self, data: bytes) -> None:
        self.sock.sendall(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def collect(port: int, done: threading.Event, got: list) -> None:
    """A pyigtl client: the messages received (the latest per device, polled every 5 ms)."""
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    try:
        end = time.monotonic() + 120.0
        while time.monotonic() < end:
            for m in client.get_latest_messages():
                got.append(m)
                if m.device_name == STATUS_DEVICE and m.string.startswith("state=done"):
                    return
            time.sleep(0.005)
    finally:
        client.stop()
        done.set()


@pytest.mark.slow
def test_a_run_streams_tip_and_status_as_logged(tmp_path, capsys):
    """End to end over loopback (a short cut: about 5 s)."""
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    T = known_transform()
    reg = write_registration(tmp_path / "reg.toml", T)
    port, got, done = free_port(), [], threading.Event()
    thread = threading.Thread(target=collect, args=(port, done, got), daemon=True)
    thread.start()
    # Paced to the wall clock (at 4 ms, easy to keep on a loaded machine), as a cut on a robot
    # is: run as fast as it can, the loop streamed for 0.18 s on a quiet 2-core machine and
    # left the streamer's thread too little time for its rate.
    argv = ["run", str(plan), "--log", str(tmp_path / "log"), "--quiet", "--json"]
    argv += ["--realtime", "--tick-ms", "4"]
    argv += ["--igtl", f"127.0.0.1:{port}", "--igtl-wait", "30", "--registration", str(reg)]
    argv += ["--no-igtl-models"]  # pyigtl's own client cannot decode POLYDATA
    t0 = time.monotonic()
    code = main(argv)
    wall_s = time.monotonic() - t0
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["completed"], summary["fault_message"]
    program_s = summary["program_duration_s"]
    assert done.wait(30.0)
    ticks = read_log(tmp_path / "log")
    by_name: dict[str, list] = {}
    for m in got:
        by_name.setdefault(m.device_name, []).append(m)
    assert set(by_name) == {TIP_DEVICE, TIP_IMAGE_DEVICE, STATUS_DEVICE}
    assert by_name[STATUS_DEVICE][-1].string == "state=done completed"
    statuses = [m for m in by_name[STATUS_DEVICE] if m.string.startswith("t_s=")]
    # Rate: one batch per 1/30 s of wall time while the loop runs, over the span of the
    # sender's time stamps (the wall time of main() also holds the loading and the
    # preflight, which on a loaded machine took most of it: the test was flaky), and the
    # median interval of those time stamps.
    stamps = np.array([m.timestamp for m in statuses])
    assert wall_s > stamps[-1] - stamps[0] > 0.5 * program_s
    assert len(statuses) >= 0.5 * 30 * (stamps[-1] - stamps[0])
    assert np.median(np.diff(stamps)) == pytest.approx(1 / 30, rel=0.25)
    # Poses: each status names its tick (t_s); the transforms of the same batch (the same
    # time stamp) hold that tick's measured tip, as logged, and its rotation (kinematics).
    robot = RobotModel.load()
    tips = {round(m.timestamp, 6): m for m in by_name[TIP_DEVICE]}
    images = {round(m.timestamp, 6): m for m in by_name[TIP_IMAGE_DEVICE]}
    t_log = ticks["t_s"]
    checked = 0
    for s in statuses:
        key = round(s.timestamp, 6)
        if key not in tips or key not in images:
            continue  # the client polled between two messages of a batch
        t = float(re.match(r"t_s=([0-9.]+)", s.string).group(1))
        k = int(np.argmin(np.abs(t_log - t)))
        assert abs(t_log[k] - t) < 5e-4
        tip = np.array([ticks[f"tip_meas_{a}_m"][k] for a in "xyz"]) * 1e3
        q = np.array([ticks[f"q_meas_{i + 1}"][k] for i in range(robot.nq)])
        pose = np.asarray(tips[key].matrix, dtype=float)
        np.testing.assert_allclose(pose[:3, 3], tip, atol=1e-3)  # float32 on the wire
        np.testing.assert_allclose(pose[:3, :3], robot.tip_pose(q)[:3, :3], atol=1e-6)
        image = np.asarray(images[key].matrix, dtype=float)
        np.testing.assert_allclose(T @ image, pose, atol=2e-3)
        assert "phase=" in s.string and "depth_mm=" in s.string
        checked += 1
    assert checked >= 0.5 * len(statuses) and checked > 5
    phases = {re.search(r"phase=(\w+)", s.string).group(1) for s in statuses}
    assert {"approach", "insert", "cut"} <= phases


def test_the_streamer_sends_the_latest_row_at_its_rate():
    """The server alone, fed synthetic rows by a writer thread at 1 kHz, for 0.6 s."""
    from usoctl.live.igtl import IgtlStreamer, RowReader
    from usoctl.records.runlog import tick_columns

    columns = tick_columns(7, ["floor"])
    index = {c: i for i, c in enumerate(columns)}
    R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    reader = RowReader(columns, lambda q: R, np.eye(4), {2: "cut"}, {0: "running"})
    buf = LatestRow(len(columns))
    T = known_transform()
    streamer = IgtlStreamer("127.0.0.1", 0, buf, reader, rate_hz=50.0, image_in_base_mm=T)
    got: list = []
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", streamer.port)
    assert streamer.wait_for_client(5.0)
    row = np.zeros(len(columns))
    row[index["phase"]], row[index["pass"]] = 2, 0
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < 0.6:
        k += 1
        row[index["t_s"]] = k * 1e-3
        row[index["tip_meas_x_m"] : index["tip_meas_x_m"] + 3] = [0.5 + k * 1e-6, 0.0, -0.002]
        buf.append(row)
        got += client.get_latest_messages()
        time.sleep(0.001)
    streamer.close("state=done completed")
    end = time.monotonic() + 2.0
    while time.monotonic() < end and not any(
        m.device_name == STATUS_DEVICE and m.string.startswith("state=done") for m in got
    ):
        got += client.get_latest_messages()
        time.sleep(0.005)
    client.stop()
    assert 10 <= streamer.batches <= 35  # 50 Hz for 0.6 s (30), give or take a loaded machine
    status = [m for m in got if m.device_name == STATUS_DEVICE]
    assert status[-1].string == "state=done completed"
    # A batch's messages share the sender's time stamp: pair them by it (the client keeps only
    # the latest message per device between two polls).
    tips = {m.timestamp: m for m in got if m.device_name == TIP_DEVICE}
    images = {m.timestamp: m for m in got if m.device_name == TIP_IMAGE_DEVICE}
    checked = 0
    for st in status[:-1]:
        m = re.match(r"t_s=([0-9.]+) phase=cut pass=1 depth_mm=2.000 state=running", st.string)
        assert m, st.string
        if st.timestamp not in tips or st.timestamp not in images:
            continue
        k_sent = round(float(m.group(1)) * 1e3)
        tip = tips[st.timestamp].matrix
        np.testing.assert_allclose(tip[:3, :3], R, atol=1e-7)
        assert tip[0, 3] == pytest.approx(500.0 + k_sent * 1e-3, abs=1e-4)  # float32
        np.testing.assert_allclose(T @ images[st.timestamp].matrix, tip, atol=2e-3)
        checked += 1
    assert checked >= 3


def test_latest_row_hands_over_whole_rows_only():
    buf = LatestRow(64)
    out = np.empty(64)
    assert buf.latest(out) == 0
    stop = threading.Event()
    torn = []

    def reader():
        while not stop.is_set():
            if buf.latest(out) and not np.all(out == out[0]):
                torn.append(out.copy())

    th = threading.Thread(target=reader)
    th.start()
    row = np.empty(64)
    for k in range(1, 200_000):
        row[:] = k
        buf.append(row)
    stop.set()
    th.join()
    assert torn == [] and buf.latest(out) == 199_999 and out[0] == 199_999


def test_a_taken_port_and_a_registration_without_igtl_exit_2(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    reg = write_registration(tmp_path / "reg.toml", known_transform())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        argv = ["run", str(plan), "--log", str(tmp_path / "a"), "--igtl", f"127.0.0.1:{port}"]
        assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--igtl 127.0.0.1:{port}: cannot listen" in err and err.count("\n") == 1
    argv = ["run", str(plan), "--log", str(tmp_path / "b"), "--registration", str(reg)]
    assert main(argv) == 2
    assert "needs --igtl" in capsys.readouterr().err


def _streamer(on_command=None, on_connect=None):
    from usoctl.live.igtl import IgtlStreamer, RowReader
    from usoctl.records.runlog import tick_columns

    columns = tick_columns(7, ["floor"])
    reader = RowReader(columns, lambda q: np.eye(3), np.eye(4), {2: "cut"}, {0: "running"})
    buf = LatestRow(len(columns))
    streamer = IgtlStreamer(
        "127.0.0.1", 0, buf, reader, 50.0, on_connect=on_connect, on_command=on_command
    )
    return streamer, buf, columns


def _ack(client, after):
    return client.wait_for(STATUS_DEVICE, lambda m: m.string.startswith("command="), 5.0, after)


def test_only_the_connected_clients_known_commands_are_acted_on():
    from usoctl.live.igtl import COMMAND_DEVICE

    calls = []
    streamer, _, _ = _streamer(on_command=lambda c: (calls.append(c) or True, f"did {c}"))
    first = RecordingClient(streamer.port)
    assert streamer.wait_for_client(5.0)
    second = RecordingClient(streamer.port)
    time.sleep(0.1)  # the second is accepted after the first

    def command(client, text, device=COMMAND_DEVICE):
        n = client.count()
        client.send(pyigtl.StringMessage(text, device_name=device))
        return _ack(client, n).string

    try:
        assert command(second, "pause").startswith(
            "command=pause refused: from a client other than the connected one"
        )
        assert calls == []
        assert command(first, "pause") == "command=pause accepted: did pause"
        assert command(first, " resume\n") == "command=resume accepted: did resume"
        assert command(first, "jump").startswith("command=jump refused: unknown command")
        # A message whose CRC does not match: refused, never decoded.
        data = bytearray(pyigtl.StringMessage("abort", device_name=COMMAND_DEVICE).pack())
        data[-1] ^= 0x01  # the body's last byte
        n = first.count()
        first.send_bytes(bytes(data))
        assert "refused: malformed: the CRC does not match" in _ack(first, n).string
        # Another type to the command device: refused.
        n = first.count()
        first.send(pyigtl.TransformMessage(np.eye(4), device_name=COMMAND_DEVICE))
        assert "refused: message type 'TRANSFORM'; allowed: STRING" in _ack(first, n).string
        # A message to another device (Slicer's own): no command, no answer.
        first.send(pyigtl.StringMessage("abort", device_name="SomethingElse"))
        time.sleep(0.2)
        assert calls == ["pause", "resume"]
        # A stream that cannot be framed (a 2 GB body) closes that connection only.
        header = bytearray(pyigtl.StringMessage("x", device_name=COMMAND_DEVICE).pack()[:58])
        header[42:50] = (2**31).to_bytes(8, "big")
        second.send_bytes(bytes(header))
        end = time.monotonic() + 5.0
        while streamer.clients != 1 and time.monotonic() < end:
            time.sleep(0.01)
        assert streamer.clients == 1
        # The connected client leaves: the next to connect takes its place.
        first.close()
        while streamer.clients != 0 and time.monotonic() < end:
            time.sleep(0.01)
        third = RecordingClient(streamer.port)
        time.sleep(0.1)
        assert command(third, "abort") == "command=abort accepted: did abort"
        third.close()
    finally:
        second.close()
        streamer.close()
    outcomes = [(e.command, e.accepted) for e in streamer.events]
    assert outcomes == [
        ("pause", False),
        ("pause", True),
        ("resume", True),
        ("jump", False),
        ("", False),
        ("", False),
        ("", False),
        ("abort", True),
    ]
    assert "connection closed" in streamer.events[6].detail
    assert calls == ["pause", "resume", "abort"]


def test_the_plan_and_the_tool_are_sent_on_connect():
    from usoctl.live.igtl import TOOL_DEVICE, points_message, polydata_message
    from usoctl.model.tool import load_tool
    from usoctl.slicer.export import tool_model

    v, f = tool_model(load_tool())
    path = np.array([[550.0, -50.0, 150.0], [550.0, -40.0, 150.0]])
    greeting = [polydata_message(v, f, TOOL_DEVICE), points_message(path, "UsoctlPlanPath")]
    streamer, _, _ = _streamer(on_connect=greeting)
    client = RecordingClient(streamer.port)
    try:
        tool = client.wait_for(TOOL_DEVICE, lambda m: True, 5.0)
        points = client.wait_for("UsoctlPlanPath", lambda m: True, 5.0)
    finally:
        client.close()
        streamer.close()
    np.testing.assert_allclose(tool.points, v, atol=1e-4)  # float32 on the wire
    np.testing.assert_array_equal(tool.faces, f)
    np.testing.assert_allclose(np.array(points.positions), path, atol=1e-4)
    assert client.messages[0].device_name == TOOL_DEVICE  # before anything else


def test_the_depth_is_positive_into_the_bone_and_zero_above_it():
    from usoctl.live.igtl import RowReader
    from usoctl.records.runlog import tick_columns

    columns = tick_columns(7, ["floor"])
    reader = RowReader(columns, lambda q: np.eye(3), np.eye(4), {2: "cut"}, {0: "running"})
    row = np.zeros(len(columns))
    x = columns.index("tip_meas_x_m")
    for z_m, shown in ((-0.0025, "2.500"), (0.004, "0.000"), (0.0, "0.000")):
        row[x : x + 3] = [0.01, 0.0, z_m]
        assert f"depth_mm={shown} " in reader.status(row)


def test_igtl_listens_on_this_machine_unless_told_and_warns_then():
    from usoctl.cli.live import igtl_address, listen_warning

    assert igtl_address("18944") == ("127.0.0.1", 18944)
    assert igtl_address("0.0.0.0:18944") == ("0.0.0.0", 18944)
    assert listen_warning("127.0.0.1", 18944) == ""
    warning = listen_warning("0.0.0.0", 18944)
    assert "every network interface" in warning and "no authentication" in warning


@pytest.mark.slow
def test_a_client_pauses_resumes_and_aborts_a_running_cut(tmp_path):
    """``usoctl run --igtl --realtime`` in its own process, commanded by a pyigtl client
    (about 15 s): the tip stops while paused, a second client's command is refused, abort
    retracts and the exit status says aborted."""
    from usoctl.live.igtl import COMMAND_DEVICE, PLAN_KERF_DEVICE, PLAN_PATH_DEVICE, TOOL_DEVICE

    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan, length_mm=20.0, cutting_mm_s=3.0)
    port = free_port()
    log = tmp_path / "log"
    argv = [sys.executable, "-m", "usoctl", "run", str(plan), "--log", str(log), "--json"]
    argv += ["--quiet", "--realtime", "--igtl", f"127.0.0.1:{port}", "--igtl-wait", "60"]
    run = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    a = b = None
    try:
        a = RecordingClient(port, timeout_s=60.0)
        # The plan and the tool come first, before the approach.
        kerf = a.wait_for(PLAN_KERF_DEVICE, lambda m: True, 60.0)
        a.wait_for(PLAN_PATH_DEVICE, lambda m: True, 5.0)
        a.wait_for(TOOL_DEVICE, lambda m: True, 5.0)
        assert not a.of(STATUS_DEVICE) and len(kerf.faces) > 0
        b = RecordingClient(port)

        def status(m, **want):
            fields = dict(kv.split("=", 1) for kv in m.string.split() if "=" in kv)
            return all(fields.get(k) == v for k, v in want.items())

        def command(client, text):
            n = client.count()
            client.send(pyigtl.StringMessage(text, device_name=COMMAND_DEVICE))
            ack = client.wait_for(STATUS_DEVICE, lambda m: m.string.startswith("command="), 10, n)
            return ack.string

        a.wait_for(STATUS_DEVICE, lambda m: status(m, phase="cut"), 60.0)
        assert command(a, "pause").startswith("command=pause accepted: pausing")
        paused = a.wait_for(STATUS_DEVICE, lambda m: status(m, state="paused"), 10.0)
        n = a.count()
        time.sleep(0.6)
        tips = [
            np.asarray(m.matrix)[:3, 3]
            for m in a.of(TIP_DEVICE)[-1000:]
            if m.received > paused.received
        ]
        assert len(tips) >= 10
        assert np.ptp(np.array(tips), axis=0).max() < 1e-3  # [mm] the tip stands still
        assert all(status(m, state="paused") for m in a.of(STATUS_DEVICE)[-5:])
        # Another client may watch, not command.
        refused = command(b, "resume")
        assert "refused: from a client other than the connected one" in refused
        time.sleep(0.2)
        assert status(a.of(STATUS_DEVICE)[-1], state="paused")
        assert command(a, "resume").startswith("command=resume accepted: resuming")
        a.wait_for(STATUS_DEVICE, lambda m: status(m, state="running"), 10.0, n)
        moving = a.count()
        time.sleep(0.5)
        tips = [
            np.asarray(m.matrix)[:3, 3]
            for m in a.of(TIP_DEVICE)
            if m.received > a.messages[moving - 1].received
        ]
        assert np.linalg.norm(tips[-1] - tips[0]) > 0.5  # [mm] cutting again at 3 mm/s
        assert command(a, "abort").startswith("command=abort accepted: aborting")
        final = a.wait_for(STATUS_DEVICE, lambda m: m.string.startswith("state=stopped"), 60.0)
        out, err = run.communicate(timeout=60.0)
    finally:
        for client in (a, b):
            if client is not None:
                client.close()
        if run.poll() is None:
            run.kill()
    assert "fault=operator_abort" in final.string
    assert run.returncode == 1, err
    summary = json.loads(out)
    assert summary["fault"] == "operator_abort" and not summary["completed"]
    assert "OpenIGTLink abort" in summary["fault_message"], summary["fault_message"]
    # The abort retracted out of the kerf, then held: the log's last states and the tip.
    ticks = read_log(log)
    from usoctl.engine.procedure import ProcedureState

    states = set(ticks["state"].astype(int))
    assert {ProcedureState.PAUSED, ProcedureState.RESUMING, ProcedureState.RETRACTING} <= states
    # (the loop ends on the hold: its last logged tick is the retract's end)
    assert int(ticks["state"][-1]) in (ProcedureState.RETRACTING, ProcedureState.HELD)
    z_end = ticks["tip_meas_z_m"][-1] * 1e3
    assert z_end >= 150.0 + 3.0 - 0.01  # [mm] back at the approach height above the surface
    # Depth in the stream: never negative, 0 during the approach above the bone.
    depths = [
        float(m.string.split("depth_mm=")[1].split()[0])
        for m in a.of(STATUS_DEVICE)
        if "depth_mm=" in m.string
    ]
    assert min(depths) == 0.0 and max(depths) > 0.9
    approach = [m for m in a.of(STATUS_DEVICE) if status(m, phase="approach")]
    assert approach and all("depth_mm=0.000 " in m.string for m in approach)
    # The commands, accepted and refused, are in the run folder.
    events = json.loads((log / "igtl_commands.json").read_text())
    assert [(e["command"], e["accepted"]) for e in events] == [
        ("pause", True),
        ("resume", False),
        ("resume", True),
        ("abort", True),
    ]
    assert "the connected client" in err and "REFUSED" in err
