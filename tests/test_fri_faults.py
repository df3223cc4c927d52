"""FRI faults over loopback, each with its expected safe outcome.

Network faults the protocol tolerates (loss, delay, reordering, duplicates, foreign garbage)
must leave the cut intact; faults it does not (safety stop, session fallback, quality drop, a
silent controller, a refused command) must end in the supervisor's safe state with a driver
fault that says what happened. In every case the simulated controller never received a command
beyond the joint limits or above the velocity limit.

The simulated controller runs on its virtual clock (delay and jitter act on it too), so the
injected fault, not the machine's load, decides each outcome; the tests about lateness itself
(a late client) run the wall clock. The timing preflight is off (it has its own tests).
"""

from __future__ import annotations

import json
import os
import re
import socket
import threading
import time

import numpy as np
import pytest
from scenes import assert_nothing_unsafe_commanded, cut_over_fri, write_short_constraint_set

from usoctl.drivers.fri import DriverFault, FriDriver, MonitoringMessage, encode_monitoring
from usoctl.drivers.fri.messages import CommandEncoder
from usoctl.model.cell import TimingSpec
from usoctl.model.joint_limits import JointLimits
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut
from usoctl.runtime.run import run_cut
from usoctl.safety.supervisor import Fault
from usoctl.sim.fri_process import SimRobotProcess


@pytest.fixture(scope="module")
def plan(tmp_path_factory):
    path = tmp_path_factory.mktemp("plan") / "short.toml"
    write_short_constraint_set(path, length_mm=8.0)
    return load_plan(path)


def run(tmp_path, plan, sim_options=(), **kw):
    """Cut ``plan`` over FRI (:func:`scenes.cut_over_fri`); nothing unsafe may reach the robot."""
    setup, result, summary, driver, stats = cut_over_fri(
        tmp_path, plan, sim_options=sim_options, **kw
    )
    assert summary["floor_violation_mm"] == 0.0
    assert_nothing_unsafe_commanded(setup, stats)
    return result, summary, driver, stats


def assert_held(result, summary, match, min_ticks=1, faults=(Fault.DRIVER,)):
    """The run ended in the safe state with a fault of ``faults`` saying ``match`` (a regex)."""
    assert not result.completed
    assert result.fault in faults, result.fault
    assert result.ticks >= min_ticks
    assert re.search(match, summary["fault_message"]), summary["fault_message"]


#: How a run ends whose client stops answering in time: the controller's quality POOR, the
#: session ended (a driver fault), or messages lost (after a FAIR quality started a retract).
LINK_HOLDS = (Fault.DRIVER, Fault.QUALITY_POOR, Fault.MESSAGES_LOST)
LINK_WORDS = r"quality (FAIR|POOR)|left COMMANDING_ACTIVE|messages lost or unanswered"


@pytest.mark.parametrize("loss", [0.01, 0.05])
def test_packet_loss_is_tolerated(tmp_path, plan, loss):
    result, summary, driver, stats = run(tmp_path, plan, ["--loss", loss])
    assert result.completed, summary["fault_message"]
    t = driver.timing()
    assert t["lost"] > 0 and stats["dropped_out"] > 0 and stats["dropped_in"] > 0
    assert stats["quality_min_active"] >= 2


def test_delayed_and_reordered_packets(tmp_path, plan):
    result, summary, driver, _ = run(tmp_path, plan, ["--delay-ms", 1.0, "--jitter-ms", 6.0])
    assert result.completed, summary["fault_message"]
    assert driver.timing()["out_of_order"] > 0


def test_duplicated_packets_are_ignored(tmp_path, plan):
    result, summary, driver, stats = run(tmp_path, plan, ["--duplicate", 0.2])
    assert result.completed, summary["fault_message"]
    t = driver.timing()
    assert t["duplicate"] > 0.1 * t["messages"]
    assert stats["replies"] <= stats["messages"]  # never answered twice


def test_garbage_and_wrong_identifier_from_another_sender(tmp_path, plan):
    stop = threading.Event()
    port: list[int] = []

    def flood():
        rng = np.random.default_rng(3)
        foreign = MonitoringMessage()
        foreign.session_state = 4
        foreign.quality = 3
        foreign.sequence_counter = 10**6
        packets = [
            CommandEncoder().header_only(1, 2),  # wrong identifier
            encode_monitoring(foreign),  # valid, but not from our controller
            bytes(2000),  # oversized
        ]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.wait(0.002):
                if port:
                    for p in [*packets, rng.bytes(int(rng.integers(1, 300)))]:
                        s.sendto(p, ("127.0.0.1", port[0]))

    def hook(k, sim, driver):
        if k == 0:
            port.append(driver.port)

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        result, summary, driver, stats = run(tmp_path, plan, hook=hook)
    finally:
        stop.set()
        thread.join(5)
    assert result.completed, summary["fault_message"]
    t = driver.timing()
    assert t["garbage"] > 0 and t["wrong_identifier"] > 0 and t["foreign"] > 0
    assert stats["garbage_in"] == 0


def test_safety_stop_mid_cut_holds(tmp_path, plan):
    result, summary, _, stats = run(tmp_path, plan, ["--safety-stop-at", 1.5])
    assert_held(result, summary, "safety state STOP1 .*: holding", faults=(Fault.SAFETY_STOP,))
    assert stats["final_safety"] == "STOP1"
    assert any("safety STOP1" in text for _, text in stats["transitions"])


def test_session_fallback_ends_the_run(tmp_path, plan):
    result, summary, _, stats = run(tmp_path, plan, ["--fallback-at", 1.0])
    assert any("session fallback" in text for _, text in stats["transitions"])
    assert_held(result, summary, "left COMMANDING_ACTIVE: session MONITORING_READY")


def test_late_client_drops_the_quality_and_holds(tmp_path, plan):
    def hook(k, sim, driver):
        if k >= 100:
            time.sleep(0.008)  # the client misses every 5 ms deadline from now on

    result, summary, driver, stats = run(tmp_path, plan, hook=hook, clock="wall")
    # FAIR starts a retract; the client stays late: POOR, or the controller ends the session.
    assert_held(result, summary, LINK_WORDS, faults=LINK_HOLDS)
    assert driver.timing()["late"] > 0
    # Seen by the controller (its quality) or first by the client (messages it left unanswered).
    assert driver.timing()["missed"] > 0 or any("quality" in t for _, t in stats["transitions"])


def test_a_client_slower_than_the_period_completes_on_the_virtual_clock(tmp_path, plan):
    # The same 8 ms per tick at a 5 ms period: the virtual clock waits for every reply, so
    # the cut completes with the controller judging every reply on time (the property that
    # makes these tests independent of the machine's speed).
    def hook(k, sim, driver):
        if 100 <= k < 150:
            time.sleep(0.008)

    result, summary, driver, stats = run(tmp_path, plan, hook=hook)
    assert result.completed, summary["fault_message"]
    assert driver.timing()["late"] >= 50  # late on the wall clock...
    assert stats["quality_min_active"] == 3  # ...on time on the virtual one: EXCELLENT


def test_a_client_that_stops_answering_times_out_on_the_virtual_clock(tmp_path, plan):
    # Past the virtual clock's wait (0.05 s here) a reply is missing: the quality drops and
    # the controller ends the session; the client holds.
    def hook(k, sim, driver):
        if k >= 100:
            time.sleep(0.08)

    result, summary, _, stats = run(
        tmp_path, plan, ["--virtual-timeout-s", 0.05], hook=hook, receive_timeout_ms=5000.0
    )
    assert_held(result, summary, LINK_WORDS, faults=LINK_HOLDS)
    assert stats["virtual_timeouts"] > 0
    assert any("quality" in text for _, text in stats["transitions"])


def test_controller_killed_mid_run_times_out(tmp_path, plan):
    def hook(k, sim, driver):
        if k == 100:
            sim.kill()

    t0 = time.perf_counter()
    result, summary, _, _ = run(tmp_path, plan, hook=hook, receive_timeout_ms=100)
    assert_held(result, summary, "no message for 100 ms")
    assert time.perf_counter() - t0 < 30


def test_controller_tick_not_the_fri_cycle_is_refused(tmp_path, plan):
    # A 5 ms controller step sent every 2 ms would move 2.5 x faster than planned: a jump.
    result, summary, driver, stats = run(tmp_path, plan, period_ms=2, tick_ms=5)
    assert_held(result, summary, "differs from the FRI cycle", min_ticks=0)
    assert driver.timing()["refused"] == 1
    assert stats["commands_applied"] == 0 or stats["max_step_ratio"] == 0.0


def test_wrong_fri_version_never_commands(tmp_path, plan):
    setup = build_cut(plan, tick_s=5e-3)
    # The driver names the version it heard when the session does not start in time: the
    # timeout must cover the sim-robot process starting (seconds on a loaded 2-core machine).
    driver = FriDriver(
        setup.controller.limits, host="127.0.0.1", port=0, version="2.5", start_timeout_s=6.0
    )
    sim = SimRobotProcess(
        driver.port, ["--fri-version", "1.15", "--clock", "wall"], stats_path=tmp_path / "s.json"
    )
    try:
        with pytest.raises(DriverFault, match=r"controller speaks 1\.x"):
            driver.start(setup.cell.home)
    finally:
        driver.stop()
        sim.close()
    assert sim.stats()["commands_applied"] == 0


def _session(tmp_path, limits, period_ms=5):
    driver = FriDriver(limits, host="127.0.0.1", port=0, receive_timeout_ms=2000.0)
    sim = SimRobotProcess(
        driver.port,
        ["--send-period-ms", period_ms, "--clock", "virtual"],
        stats_path=tmp_path / "sim.json",
    )
    return driver, sim


def test_refused_nan_over_limit_and_over_velocity_commands_hold(tmp_path):
    setup = build_cut(load_plan(), tick_s=5e-3)
    lim = setup.controller.limits
    driver, sim = _session(tmp_path, lim)
    out = np.zeros(7)
    dt = 5e-3
    try:
        q = driver.start(setup.cell.home)
        np.testing.assert_allclose(q, setup.cell.home, atol=1e-12)  # no jump: from ipoData
        step = 0.5 * lim.v_max * dt
        driver.command(q + step, dt)  # within the velocity limit: sent
        driver.measured(out)
        held = q + step
        nan = held.copy()
        nan[2] = np.nan
        over_limit = held.copy()
        over_limit[0] = lim.upper[0] + 1e-6
        over_velocity = held + 1.01 * lim.v_max * dt
        for bad, why in (
            (nan, "non-finite"),
            (over_limit, "outside"),
            (over_velocity, "exceeds"),
        ):
            with pytest.raises(DriverFault, match=why):
                driver.command(bad, dt)
            driver.measured(out)
            np.testing.assert_allclose(out, held, atol=1e-12)  # the robot held
        assert driver.timing()["refused"] == 3
    finally:
        driver.stop()
        sim.close()
    stats = sim.stats()
    assert stats["violations"] == []
    np.testing.assert_allclose(stats["q_final"], held, atol=1e-12)


def test_the_controller_ends_the_session_on_a_jump(tmp_path):
    # With the driver's own check loosened, the simulated controller catches the jump and falls
    # back to MONITORING_READY, as a real one would; the driver reports it.
    setup = build_cut(load_plan(), tick_s=5e-3)
    lim = setup.controller.limits
    loose = JointLimits(
        setup.robot.q_lower, setup.robot.q_upper, setup.cell.joint_limit_margin, lim.v_max * 100
    )
    driver, sim = _session(tmp_path, loose)
    out = np.zeros(7)
    try:
        q = driver.start(setup.cell.home)
        driver.command(q + 3.0 * setup.robot.v_max * 5e-3, 5e-3)
        with pytest.raises(DriverFault, match="left COMMANDING_ACTIVE"):
            for _ in range(5):
                driver.measured(out)
                driver.command(driver._q_hold, 5e-3)
    finally:
        driver.stop()
        sim.close()
    stats = sim.stats()
    assert len(stats["violations"]) == 1 and "velocity" in stats["violations"][0][1]
    np.testing.assert_allclose(stats["q_final"], setup.cell.home, atol=1e-12)


def test_bind_failure_is_a_driver_fault():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        setup_limits = JointLimits(-np.ones(7), np.ones(7), 0.0, np.ones(7))
        with pytest.raises(DriverFault, match="cannot bind"):
            FriDriver(setup_limits, host="127.0.0.1", port=port)
    assert os.getpid() > 0


def test_a_silent_controller_during_the_preflight_is_a_driver_fault(tmp_path, plan):
    # Nobody sends: the preflight waits start_timeout_s, the run ends as a failed start would,
    # and the summary is written.
    setup = build_cut(plan, tick_s=5e-3)
    driver = FriDriver(setup.controller.limits, host="127.0.0.1", port=0, start_timeout_s=0.3)
    result, summary = run_cut(setup, driver, tmp_path / "run", timing=TimingSpec(preflight_s=0.5))
    assert not result.completed and result.fault == Fault.DRIVER and result.ticks == 0
    assert "DriverFault" in result.fault_message and "no message" in result.fault_message
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == summary
    assert summary["fault"] == "driver_error" and "preflight" not in summary
