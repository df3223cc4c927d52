"""``usoctl run --igtl``: a pyigtl client on loopback receives the tip and status as logged."""

from __future__ import annotations

import json
import re
import socket
import threading
import time

import numpy as np
import pyigtl
import pytest
from scenes import write_short_constraint_set
from slicer_scenes import known_transform, write_registration

from usoctl.cli import main
from usoctl.live.handover import LatestRow
from usoctl.live.igtl import STATUS_DEVICE, TIP_DEVICE, TIP_IMAGE_DEVICE
from usoctl.model.kinematics import RobotModel
from usoctl.runtime.runlog import read_log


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
    argv = ["run", str(plan), "--log", str(tmp_path / "log"), "--quiet", "--json"]
    argv += ["--igtl", f"127.0.0.1:{port}", "--igtl-wait", "30", "--registration", str(reg)]
    t0 = time.monotonic()
    code = main(argv)
    wall_s = time.monotonic() - t0
    assert code == 0 and json.loads(capsys.readouterr().out)["completed"]
    assert done.wait(30.0)
    ticks = read_log(tmp_path / "log")
    by_name: dict[str, list] = {}
    for m in got:
        by_name.setdefault(m.device_name, []).append(m)
    assert set(by_name) == {TIP_DEVICE, TIP_IMAGE_DEVICE, STATUS_DEVICE}
    assert by_name[STATUS_DEVICE][-1].string == "state=done completed"
    statuses = [m for m in by_name[STATUS_DEVICE] if m.string.startswith("t_s=")]
    # Rate: one batch per 1/30 s of wall time (the run is faster than real time: every
    # sample is of a new row). The median interval of the sender's time stamps.
    stamps = np.array([m.timestamp for m in statuses])
    assert len(statuses) >= 0.5 * 30 * wall_s * 0.5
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
    from usoctl.runtime.runlog import tick_columns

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
