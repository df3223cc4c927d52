"""End to end over loopback UDP: ``usoctl sim-robot`` in a subprocess + FriDriver + run_cut.

The cut over FRI must give the same result as the in-process simulation on the kinematic
plant (the simulated controller applies every command exactly, one cycle later). These are
correctness tests: the simulated controller runs on its virtual clock (it waits for each reply
and judges it on time), so that CPU load cannot decide them, and the timing preflight is off
unless a test is about it. One test runs the wall clock, with a relaxed reply window; the
strict timing figures are ``bench/fri_timing.py``'s.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scenes import (
    assert_nothing_unsafe_commanded,
    cut_over_fri,
    write_cell,
    write_short_constraint_set,
)

from usoctl.cli import main
from usoctl.drivers import KinematicPlant
from usoctl.errors import PreflightRefused
from usoctl.model.cell import TimingSpec, load_cell
from usoctl.plan import load_plan
from usoctl.records.runlog import read_log
from usoctl.runtime.cut import build_cut
from usoctl.runtime.run import run_cut
from usoctl.safety.supervisor import SupervisorLimits
from usoctl.sim.fri_process import SimRobotProcess

METRICS = ("rmse_mm", "max_lateral_mm", "depth_mm", "max_depth_mm", "length_mm", "time_s")


@pytest.fixture(scope="module")
def short_plan(tmp_path_factory):
    path = tmp_path_factory.mktemp("plan") / "short.toml"
    write_short_constraint_set(path)
    return load_plan(path)


@pytest.fixture(scope="module")
def shorter_plan(tmp_path_factory):
    """A 5 mm line: for the cases that run many cycles per second of program."""
    path = tmp_path_factory.mktemp("plan") / "shorter.toml"
    write_short_constraint_set(path, length_mm=8.0)
    return load_plan(path)


def run_over_fri(tmp_path, plan, period_ms=5, version="2.5", sim_options=(), **kw):
    return cut_over_fri(tmp_path, plan, period_ms, sim_options, version=version, **kw)


def in_process(tmp_path, plan, period_ms):
    setup = build_cut(plan, tick_s=period_ms * 1e-3)
    return run_cut(setup, KinematicPlant(setup.robot.nq), tmp_path / "inproc")[1]


def check_same_metrics(summary, reference, tol_mm=2e-3):
    for key in METRICS:
        assert summary[key] == pytest.approx(reference[key], abs=tol_mm), key


def test_short_cut_at_5_ms_matches_the_in_process_simulation(tmp_path, short_plan):
    # As `usoctl run --robot fri` runs it: real-time scheduling asked for, the timing preflight,
    # then the cut. The verdict is not under test here (its own tests give it the latencies):
    # any p99 passes, so that a loaded machine cannot fail this test.
    timing = TimingSpec(preflight_s=0.5, max_reply_p99_share=1e6)
    setup, result, summary, driver, stats = run_over_fri(
        tmp_path, short_plan, 5, "2.5", timing=timing
    )
    assert result.completed, summary["fault_message"]
    preflight = summary["preflight"]
    assert preflight["passed"] and preflight["replies"] == 100  # 0.5 s of 5 ms cycles
    assert preflight["rehearsed_tick_us"]["median"] > 0.0
    assert summary["floor_violation_mm"] == 0.0
    check_same_metrics(summary, in_process(tmp_path, short_plan, 5))
    assert_nothing_unsafe_commanded(setup, stats)
    assert stats["clock"] == "virtual"
    t = driver.timing()
    assert t["period_ms"] == 5.0
    assert t["garbage"] == t["foreign"] == t["refused"] == 0
    assert stats["commands_applied"] >= result.ticks - 5
    assert stats["quality_min_active"] >= 2  # GOOD or better throughout
    # The commanded joints in the log are what the controller last applied.
    ticks = read_log(tmp_path / "run")
    q_last = np.array([ticks[f"q_cmd_{j}"][-1] for j in range(1, 8)])
    np.testing.assert_allclose(stats["q_final"], q_last, atol=1e-12)


def test_short_cut_at_1_ms_fri_1_15(tmp_path, shorter_plan):
    setup, result, summary, driver, stats = run_over_fri(tmp_path, shorter_plan, 1, "1.15")
    assert result.completed, (summary["fault_message"], driver.timing(), stats["transitions"])
    assert summary["floor_violation_mm"] == 0.0
    check_same_metrics(summary, in_process(tmp_path, shorter_plan, 1), tol_mm=5e-3)
    assert_nothing_unsafe_commanded(setup, stats)
    assert driver.timing()["period_ms"] == 1.0


def test_short_cut_on_the_mujoco_plant(tmp_path, short_plan):
    setup, result, summary, _, stats = run_over_fri(
        tmp_path, short_plan, 5, "2.5", ["--plant", "mujoco"]
    )
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    assert_nothing_unsafe_commanded(setup, stats)


def test_short_cut_on_the_wall_clock_with_a_relaxed_reply_window(tmp_path, shorter_plan):
    # The controller's real schedule (a message every 5 ms of the wall clock); replies count as
    # on time within 200 ms, so that a loaded machine's scheduling does not decide the test.
    # The client's own count of unanswered messages is off alike (this machine's load stalls
    # the client for up to 200 ms: 40 messages it answers only the newest of).
    limits = dataclasses.replace(SupervisorLimits.from_cell(load_cell()), lost_messages=100000)
    setup, result, summary, _, stats = run_over_fri(
        tmp_path, shorter_plan, 5, "2.5", ["--reply-window-ms", 200], clock="wall", limits=limits
    )
    assert result.completed, (summary["fault_message"], stats["transitions"])
    assert stats["clock"] == "wall"
    check_same_metrics(summary, in_process(tmp_path, shorter_plan, 5))
    assert_nothing_unsafe_commanded(setup, stats)


@pytest.mark.slow
def test_full_default_cut_at_5_ms(tmp_path):
    plan = load_plan()
    setup, result, summary, _, stats = run_over_fri(tmp_path, plan, 5, "2.5")
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    assert summary["passes"] == 1
    check_same_metrics(summary, in_process(tmp_path, plan, 5))
    assert_nothing_unsafe_commanded(setup, stats)


def test_a_pc_too_slow_for_the_period_is_refused_before_any_command(tmp_path, short_plan):
    # Allowed p99: 1e-6 of 5 ms = 5 ns, which no reply meets: the preflight must refuse, with
    # the figures, and nothing may have been commanded (the session never went active).
    timing = TimingSpec(preflight_s=0.2, max_reply_p99_share=1e-6)
    with pytest.raises(PreflightRefused, match=r"p99 reply .* ms for a 5 ms period") as info:
        run_over_fri(tmp_path, short_plan, 5, "2.5", ["--overlay-after-s", 30], timing=timing)
    report = info.value.report
    assert not report["passed"] and report["replies"] == 40
    assert report["reply_us"]["p99"] > report["allowed_p99_us"]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["fault"] == "timing_preflight" and not summary["completed"]
    assert summary["ticks"] == 0 and summary["preflight"] == report
    assert read_log(tmp_path / "run")["t_s"].size == 0
    stats = json.loads((tmp_path / "sim.json").read_text())
    assert stats["commands_applied"] == 0 and stats["max_step_ratio"] == 0.0
    assert stats["final_state"] in ("MONITORING_WAIT", "MONITORING_READY")


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_check_refuses_a_pc_too_slow_for_the_period_without_commanding(tmp_path, capsys):
    # Allowed p99: 1e-6 of the period (the verdict is certain): exit 1, the figures, no command.
    cell = tmp_path / "cell.toml"
    # 0.5 s (100 cycles): the controller judges its quality from 50 replies on.
    write_cell(cell, preflight_s=0.5, max_reply_p99_share=1e-6)
    port = _free_port()
    sim = SimRobotProcess(
        port,
        ["--send-period-ms", 5, "--clock", "virtual", "--overlay-after-s", 30],
        stats_path=tmp_path / "sim.json",
    )
    try:
        fri = ["--robot", "fri", "--tick-ms", "5", "--fri-host", "127.0.0.1", "--port", str(port)]
        code = main(["check", *fri, "--cell", str(cell), "--json"])
    finally:
        sim.close()
    out = json.loads(capsys.readouterr().out)
    report = out["preflight"]
    assert code == 1 and not out["passed"] and not report["passed"]
    assert report["replies"] == 100
    assert "allowed 0%" in report["refusal"] and "use a longer period" in report["refusal"]
    assert sim.stats()["commands_applied"] == 0
