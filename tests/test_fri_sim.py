"""``usoctl sim-robot`` as KUKA's own client library sees it, over loopback UDP.

An SDK-style joint sine overlay client (:class:`usoctl.sim.sdk_client.SdkOverlayClient`:
"interpolator position + offset" every cycle) must neither drift nor lose its session; the
session opens as on a cell (or with an IDLE preamble); the commanded position is the
interpolator's plus the overlay and is reported per FRI version; digital outputs set through
FRI come back in the next monitoring message; ``usoctl run --robot fri`` takes its tick from
the robot. The simulated controller runs on its virtual clock, so the machine's load cannot
decide an outcome.
"""

from __future__ import annotations

import json
import re
import socket
import threading

import numpy as np
import pytest
from scenes import write_cell, write_short_constraint_set

from usoctl.cli import main
from usoctl.drivers.fri import DriverFault, FriDriver, MonitoringMessage, encode_monitoring
from usoctl.drivers.fri.messages import decode_command
from usoctl.errors import ConfigError
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut
from usoctl.sim.fri_process import SimRobotProcess
from usoctl.sim.ipo_motion import parse_ipo_motion
from usoctl.sim.sdk_client import SdkOverlayClient

AMPLITUDE = 0.04  # the SDK example's overlay amplitude [rad]
A4 = 3


def sdk_session(tmp_path, period_ms, seconds, version="2.5", options=(), period_s=2.0):
    """Run the SDK-style client against sim-robot for ``seconds`` of controller time."""
    with SdkOverlayClient(A4, AMPLITUDE, period_s, version) as client:
        sim = SimRobotProcess(
            client.port,
            [
                "--send-period-ms",
                period_ms,
                "--fri-version",
                version,
                "--clock",
                "virtual",
                "--duration",
                seconds,
                *options,
            ],
            stats_path=tmp_path / "sim.json",
        )
        try:
            report = client.run(timeout_s=10.0)
        finally:
            sim.close()
    return report, sim.stats()


def assert_no_drift_no_drop(report, stats, period_ms, seconds, ipo_step=0.0):
    """The SDK client commanded all along, within its overlay of the interpolator."""
    assert report.ended == "idle"  # the controller closed the session at its end
    assert report.drops == 0 and report.decode_errors == 0
    assert report.transitions == [
        "MONITORING_WAIT",
        "MONITORING_READY",
        "COMMANDING_WAIT",
        "COMMANDING_ACTIVE",
        "IDLE",
    ]
    assert report.active_s >= seconds - 1.0
    assert report.commanded == pytest.approx(report.active_s / (period_ms * 1e-3))
    # No drift: the measured position stays within the sine's amplitude of the interpolator
    # (plus one interpolator step when it moves: it is one cycle further than the overlay).
    dev = report.max_deviation_rad
    assert dev[A4] == pytest.approx(AMPLITUDE, abs=ipo_step + 1e-6)
    assert np.all(np.delete(dev, A4) <= 1e-12)
    assert stats["violations"] == [] and stats["virtual_timeouts"] == 0
    assert stats["commands_applied"] >= report.commanded - 2
    assert stats["max_overlay_rad"] == pytest.approx(AMPLITUDE, abs=1e-9)
    assert stats["quality_min_active"] == 3 and stats["tracking_min_active"] == 1.0
    assert stats["final_state"] == "COMMANDING_ACTIVE"


def test_sdk_overlay_client_60_s_at_5_ms_over_a_moving_interpolator(tmp_path):
    # The robot program moves A4 on a slow sine of its own; the client's overlay rides on it.
    motion = parse_ipo_motion("sine:A4:0.05rad:10s")
    report, stats = sdk_session(tmp_path, 5, 60.5, options=["--ipo-motion", motion.text])
    step = motion.peak_velocity * 5e-3
    assert_no_drift_no_drop(report, stats, 5, 60.5, ipo_step=step)
    span = report.ipo_max - report.ipo_min
    assert span[A4] == pytest.approx(2 * motion.amplitude_rad, rel=1e-3)  # it did move
    assert np.all(np.delete(span, A4) == 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("version", ["2.5", "1.15"])
def test_sdk_overlay_client_60_s_at_1_ms(tmp_path, version):
    report, stats = sdk_session(tmp_path, 1, 60.5, version)
    assert_no_drift_no_drop(report, stats, 1, 60.5)


def test_sdk_overlay_client_at_1_ms_fri_1_15_reports_the_commanded_position(tmp_path):
    # The short variant of the 60 s case (slow); 1.15 reports the commanded position
    # (interpolator + overlay) separately from the interpolator's.
    report, stats = sdk_session(tmp_path, 1, 6.0, "1.15")
    assert_no_drift_no_drop(report, stats, 1, 6.0)
    cdev = report.max_commanded_deviation_rad
    assert cdev[A4] == pytest.approx(AMPLITUDE, abs=1e-6)
    assert np.all(np.delete(cdev, A4) <= 1e-12)
    np.testing.assert_allclose(stats["q_ipo_final"], build_cut(load_plan()).cell.home)


def test_2_5_has_no_commanded_joint_position(tmp_path):
    report, _ = sdk_session(tmp_path, 5, 2.0, "2.5")
    assert report.commanded > 0
    assert np.all(report.max_commanded_deviation_rad == 0.0)  # never reported


def test_an_idle_preamble_ends_an_sdk_style_client_at_once(tmp_path):
    # Why sim-robot opens its session with MONITORING_WAIT: KUKA's example application takes
    # IDLE as "the session was closed". The old preamble is still there for clients that
    # expect it.
    report, stats = sdk_session(tmp_path, 5, 1.0, options=["--idle-preamble", 10])
    assert report.ended == "idle" and report.transitions == ["IDLE"] and report.replies == 0
    assert stats["idle_preamble"] == 10 and stats["replies"] == 0


def _limits():
    return build_cut(load_plan(), tick_s=5e-3).controller.limits


@pytest.mark.parametrize("preamble", [0, 10])
def test_usoctl_client_starts_with_or_without_an_idle_preamble(tmp_path, preamble):
    home = build_cut(load_plan()).cell.home
    driver = FriDriver(_limits(), host="127.0.0.1", port=0, receive_timeout_ms=2000.0)
    sim = SimRobotProcess(
        driver.port,
        ["--clock", "virtual", "--idle-preamble", preamble],
        stats_path=tmp_path / "sim.json",
    )
    out = np.zeros(7)
    try:
        assert driver.wait_for_cycle() == pytest.approx(5e-3)
        q = driver.start(home)
        np.testing.assert_allclose(q, home, atol=1e-12)
        for _ in range(20):
            driver.command(q, 5e-3)
            driver.measured(out)
    finally:
        driver.stop()
        sim.close()
    stats = sim.stats()
    assert stats["transitions"][0] == [preamble * 5e-3, "MONITORING_WAIT (session opened)"]
    assert stats["violations"] == [] and stats["commands_applied"] >= 20


def test_usoctl_client_refuses_an_interpolator_that_moves(tmp_path):
    # usoctl commands absolute targets over a position hold: a robot program that moves
    # under the overlay would drag the robot off the plan. The driver holds and says why.
    home = build_cut(load_plan()).cell.home
    driver = FriDriver(_limits(), host="127.0.0.1", port=0, receive_timeout_ms=2000.0)
    sim = SimRobotProcess(
        driver.port,
        ["--clock", "virtual", "--ipo-motion", "sine:A2:0.05rad:10s"],
        stats_path=tmp_path / "sim.json",
    )
    out = np.zeros(7)
    try:
        q = driver.start(home)
        with pytest.raises(DriverFault, match=r"ipoData\.jointPosition A2 moved .* holding"):
            for _ in range(100):
                driver.command(q, 5e-3)
                driver.measured(out)
    finally:
        driver.stop()
        sim.close()
    assert sim.stats()["violations"] == []


def test_after_a_session_ends_the_interpolator_holds_where_the_robot_was_commanded(tmp_path):
    home = build_cut(load_plan()).cell.home
    lim = _limits()
    driver = FriDriver(lim, host="127.0.0.1", port=0, receive_timeout_ms=2000.0)
    sim = SimRobotProcess(
        driver.port, ["--clock", "virtual", "--fallback-at", 1.0], stats_path=tmp_path / "s.json"
    )
    out = np.zeros(7)
    q = np.array(home)
    try:
        q = driver.start(home)
        with pytest.raises(DriverFault, match="left COMMANDING_ACTIVE"):
            for _ in range(400):
                q = q + 0.3 * lim.v_max * 5e-3
                driver.command(q, 5e-3)
                driver.measured(out)
    finally:
        driver.stop()
        sim.close()
    stats = sim.stats()
    assert stats["final_state"] == "MONITORING_READY"
    assert not np.allclose(stats["q_final"], home)
    np.testing.assert_allclose(stats["q_ipo_final"], stats["q_final"], atol=1e-12)
    np.testing.assert_allclose(stats["q_meas_final"], stats["q_final"], atol=1e-12)


# -- receiveMultiplier 0 from a controller: answered as 1 --------------------------------------


def test_a_controller_sending_receive_multiplier_0_is_answered(tmp_path):
    m = MonitoringMessage()
    m.session_state, m.quality, m.send_period_ms, m.receive_multiplier = 1, 0, 2, 1
    m.has_measured_joint_position = True
    replies: list[int] = []
    driver = FriDriver(_limits(), host="127.0.0.1", port=0, start_timeout_s=5.0)
    done = threading.Event()

    def controller():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(1.0)
            for k in range(12):
                if done.is_set():
                    return
                m.sequence_counter = k
                data = encode_monitoring(m).replace(b"\x18\x02\x20\x01", b"\x18\x02\x20\x00")
                s.sendto(data, ("127.0.0.1", driver.port))
                try:
                    replies.append(decode_command(s.recv(2048)).reflected_sequence_counter)
                except TimeoutError:
                    pass

    thread = threading.Thread(target=controller, daemon=True)
    thread.start()
    try:
        assert driver.wait_for_cycle() == pytest.approx(2e-3)  # 2 ms x (0 means 1)
        timing = driver.monitor(5, lambda: None)
    finally:
        done.set()
        driver.stop()
        thread.join(10)
    assert timing.period_s == pytest.approx(2e-3)
    assert replies[:6] == list(range(6))  # every message answered


# -- digital IO over FRI -----------------------------------------------------------------------


def test_a_digital_output_set_through_fri_comes_back_in_the_next_message(tmp_path):
    home = build_cut(load_plan()).cell.home
    driver = FriDriver(_limits(), host="127.0.0.1", port=0, receive_timeout_ms=2000.0)
    sim = SimRobotProcess(
        driver.port,
        [
            "--clock",
            "virtual",
            "--digital-output",
            "USGenerator.On",
            "--digital-input",
            "USGenerator.Ready=1",
        ],
        stats_path=tmp_path / "sim.json",
    )
    out = np.zeros(7)
    seen = []
    try:
        with pytest.raises(DriverFault, match="no monitoring message yet"):
            driver.set_digital_output("USGenerator.On", True)
        q = driver.start(home)
        assert driver.digital_inputs() == {"USGenerator.Ready": True}
        assert driver.digital_outputs() == {"USGenerator.On": False}
        with pytest.raises(DriverFault, match=r"allowed: USGenerator\.On"):
            driver.set_digital_output("USGenerator.Ready", True)  # an input
        with pytest.raises(ConfigError, match=r"IOGroupName\.IOName"):
            driver.set_digital_output("generator on", True)
        for value in (True, False, True):
            driver.set_digital_output("USGenerator.On", value)
            driver.command(q, 5e-3)  # the output rides on this command...
            driver.measured(out)  # ...and the next message reports it
            seen.append(driver.digital_outputs()["USGenerator.On"])
    finally:
        driver.stop()
        sim.close()
    assert seen == [True, False, True]
    stats = sim.stats()
    assert [change[1:] for change in stats["io_changes"]] == [
        ["USGenerator.On", 1],
        ["USGenerator.On", 0],
        ["USGenerator.On", 1],
    ]
    assert stats["io_final"] == {"USGenerator.On": 1, "USGenerator.Ready": 1}
    assert stats["io_refused"] == []


# -- the tick from the robot ------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_run_over_fri_takes_its_tick_from_the_robot(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan, length_mm=8.0)
    cell = tmp_path / "cell.toml"
    write_cell(cell, preflight_s=0.0)  # the timing preflight is not under test here
    port = _free_port()
    sim = SimRobotProcess(
        port, ["--send-period-ms", 5, "--clock", "virtual"], stats_path=tmp_path / "sim.json"
    )
    try:
        fri = ["--robot", "fri", "--fri-host", "127.0.0.1", "--port", str(port)]
        log = ["--log", str(tmp_path / "run"), "--quiet"]
        code = main(["run", str(plan), *fri, "--cell", str(cell), *log])  # no --tick-ms
    finally:
        sim.close()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert code == 0 and summary["completed"], summary["fault_message"]
    assert summary["tick_ms"] == 5.0 and summary["fri"]["period_ms"] == 5.0
    assert summary["fri"]["refused"] == 0
    assert sim.stats()["violations"] == []
    capsys.readouterr()


def test_check_over_fri_takes_its_tick_from_the_robot(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan, length_mm=8.0)
    cell = tmp_path / "cell.toml"
    write_cell(cell, preflight_s=0.5, max_reply_p99_share=1.0)  # p99 within the period
    port = _free_port()
    sim = SimRobotProcess(port, ["--send-period-ms", 10, "--clock", "virtual"])
    try:
        fri = ["--robot", "fri", "--fri-host", "127.0.0.1", "--port", str(port)]
        code = main(["check", str(plan), *fri, "--cell", str(cell), "--json"])
    finally:
        sim.close()
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["passed"]
    assert out["preflight"]["period_ms"] == 10.0 and out["preflight"]["replies"] == 50


def test_a_silent_robot_without_tick_ms_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    wait = FriDriver.wait_for_cycle
    monkeypatch.setattr(FriDriver, "wait_for_cycle", lambda self, timeout_s=None: wait(self, 0.3))
    fri = ["--robot", "fri", "--fri-host", "127.0.0.1", "--port", str(_free_port())]
    assert main(["check", *fri]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no message with a sendPeriod within 0.3 s" in err[0], err


# -- sim-robot's own input ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--ipo-motion", "circle:A4"], "not understood; allowed: sine:A<joint>"),
        (["--ipo-motion", "sine:A9:0.05rad:10s"], "joint A9; allowed: A1 to A7"),
        (["--ipo-motion", "sine:A4:0.5rad:0.1s"], "peak velocity .* allowed: at most"),
        (["--ipo-motion", "sine:A4:3rad:100s"], "would reach .* allowed: within"),
        (["--digital-output", "NoDot"], "--digital-output 'NoDot' not allowed"),
        (["--digital-output", "A.B", "--digital-input", "A.B=1"], "A.B configured twice"),
        (["--digital-input", "A.B=2"], "expected NAME=0 or NAME=1"),
        (["--idle-preamble", "-1"], "allowed: 0 or more"),
    ],
)
def test_sim_robot_refuses_bad_options_in_one_line(args, match, capsys):
    try:
        code = main(["sim-robot", "--duration", "0", *args])
    except SystemExit as e:  # an argument error
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and re.search(match, err[0]), err
