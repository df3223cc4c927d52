"""End to end over loopback UDP: ``usoctl sim-robot`` in a subprocess + FriDriver + run_cut.

The cut over FRI must give the same result as the in-process simulation on the kinematic
plant (the simulated controller applies every command exactly, one cycle later).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scenes import write_short_constraint_set

from usoctl.drivers import KinematicPlant
from usoctl.drivers.fri import FriDriver
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut, run_cut
from usoctl.runtime.runlog import read_log
from usoctl.sim.fri_process import SimRobotProcess

METRICS = ("rmse_mm", "max_lateral_mm", "depth_mm", "max_depth_mm", "length_mm", "time_s")


@pytest.fixture(scope="module")
def short_plan(tmp_path_factory):
    path = tmp_path_factory.mktemp("plan") / "short.toml"
    write_short_constraint_set(path)
    return load_plan(path)


def run_over_fri(tmp_path, plan, period_ms=5, version="2.5", sim_options=(), rt=0):
    setup = build_cut(plan, tick_s=period_ms * 1e-3)
    driver = FriDriver(
        setup.controller.limits, host="127.0.0.1", port=0, version=version, rt_priority=rt
    )
    options = ["--send-period-ms", period_ms, "--fri-version", version, *sim_options]
    if rt:
        options += ["--rt-priority", rt + 10]
    sim = SimRobotProcess(driver.port, options, stats_path=tmp_path / "sim.json")
    try:
        result, summary = run_cut(setup, driver, tmp_path / "run")
    finally:
        driver.stop()
        sim.close()
    return setup, result, summary, driver, sim.stats()


def in_process(tmp_path, plan, period_ms):
    setup = build_cut(plan, tick_s=period_ms * 1e-3)
    return run_cut(setup, KinematicPlant(setup.robot.nq), tmp_path / "inproc")[1]


def check_safe(setup, stats):
    """Nothing the simulated controller received was beyond the limits."""
    assert stats["violations"] == []
    assert stats["max_step_ratio"] <= 1.0
    lim = setup.controller.limits
    if stats["q_cmd_min"] is not None:
        assert np.all(np.asarray(stats["q_cmd_min"]) >= lim.lower - 1e-12)
        assert np.all(np.asarray(stats["q_cmd_max"]) <= lim.upper + 1e-12)


def check_same_metrics(summary, reference, tol_mm=2e-3):
    for key in METRICS:
        assert summary[key] == pytest.approx(reference[key], abs=tol_mm), key


def test_short_cut_at_5_ms_matches_the_in_process_simulation(tmp_path, short_plan):
    setup, result, summary, driver, stats = run_over_fri(tmp_path, short_plan, 5, "2.5")
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    check_same_metrics(summary, in_process(tmp_path, short_plan, 5))
    check_safe(setup, stats)
    t = driver.timing()
    assert t["period_ms"] == 5.0
    assert t["garbage"] == t["foreign"] == t["refused"] == 0
    assert stats["commands_applied"] >= result.ticks - 5
    assert stats["quality_min_active"] >= 2  # GOOD or better throughout
    # The commanded joints in the log are what the controller last applied.
    ticks = read_log(tmp_path / "run")
    q_last = np.array([ticks[f"q_cmd_{j}"][-1] for j in range(1, 8)])
    np.testing.assert_allclose(stats["q_final"], q_last, atol=1e-12)


def test_short_cut_at_1_ms_fri_1_15(tmp_path, short_plan):
    # CI shares its two cores with other tests: the controller accepts replies up to 4 ms late
    # here (the strict 1 ms figures are bench/fri_timing.py's job).
    setup, result, summary, driver, stats = run_over_fri(
        tmp_path, short_plan, 1, "1.15", ["--reply-window-ms", 4], rt=10
    )
    assert result.completed, (summary["fault_message"], driver.timing(), stats["transitions"])
    assert summary["floor_violation_mm"] == 0.0
    check_same_metrics(summary, in_process(tmp_path, short_plan, 1), tol_mm=5e-3)
    check_safe(setup, stats)
    assert driver.timing()["period_ms"] == 1.0


def test_short_cut_on_the_mujoco_plant(tmp_path, short_plan):
    setup, result, summary, _, stats = run_over_fri(
        tmp_path, short_plan, 5, "2.5", ["--plant", "mujoco"]
    )
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    check_safe(setup, stats)


def test_full_default_cut_at_5_ms(tmp_path):
    plan = load_plan()
    t0 = time.perf_counter()
    setup, result, summary, _, stats = run_over_fri(tmp_path, plan, 5, "2.5")
    wall = time.perf_counter() - t0
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    assert summary["passes"] == 1
    check_same_metrics(summary, in_process(tmp_path, plan, 5))
    check_safe(setup, stats)
    assert wall < 70.0
