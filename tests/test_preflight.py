"""The timing preflight's verdict, its rehearsed tick, the cell's [timing] and real-time requests.

The verdict is tested on given reply timings (deterministic); the end-to-end refusal over FRI is
in test_fri_client.py.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from scenes import write_cell

from usoctl.drivers import KinematicPlant
from usoctl.drivers.base import ReplyTiming
from usoctl.errors import ConfigError, PreflightRefused
from usoctl.model.cell import TimingSpec, load_cell
from usoctl.motion import Phase
from usoctl.realtime import pin_process, request_realtime
from usoctl.runtime.cut import build_cut
from usoctl.runtime.preflight import TickRehearsal, judge, timing_preflight


def timing(latency_us, period_ms=5.0, quality="EXCELLENT") -> ReplyTiming:
    return ReplyTiming(
        period_s=period_ms * 1e-3,
        latency_ns=(np.asarray(latency_us, dtype=float) * 1e3).astype(np.int64),
        quality_min=quality,
        quality_last=quality,
        session_state="MONITORING_READY",
    )


def test_a_p99_within_the_share_of_the_period_passes():
    lat = np.r_[np.full(990, 300.0), np.full(10, 4000.0)]  # 1 % at 4 ms: the p99 is ~300 us
    report = judge(timing(lat), TimingSpec(max_reply_p99_share=0.5), [100, 120])
    assert report["passed"] and "refusal" not in report
    assert report["allowed_p99_us"] == pytest.approx(2500.0)
    assert report["reply_us"]["max"] == pytest.approx(4000.0)
    assert report["replies"] == 1000 and report["period_ms"] == 5.0


def test_a_p99_above_the_share_is_refused_with_the_figures_and_the_period():
    lat = np.r_[np.full(950, 300.0), np.full(50, 3900.0)]  # 5 % at 3.9 ms: p99 = 3.9 ms
    report = judge(timing(lat), TimingSpec(max_reply_p99_share=0.5), [])
    assert not report["passed"]
    assert report["refusal"].startswith(
        "p99 reply 3.90 ms for a 5 ms period: allowed 50% (2.50 ms)"
    )
    assert (
        "use a longer period (--tick-ms), a real-time kernel or fewer background jobs"
        in (report["refusal"])
    )


def test_a_controller_that_judges_the_connection_below_good_is_refused():
    report = judge(timing(np.full(100, 200.0), quality="FAIR"), TimingSpec(), [])
    assert not report["passed"]
    assert "judged the connection FAIR" in report["refusal"]
    assert "needs GOOD or EXCELLENT" in report["refusal"]


def test_no_reply_at_all_is_refused():
    report = judge(timing([]), TimingSpec(), [])
    assert not report["passed"] and "no message to answer" in report["refusal"]


class ScriptedDriver:
    """A networked robot stand-in: ``monitor`` calls the work and returns a given timing."""

    name = "scripted"
    networked = True

    def __init__(self, latency_us):
        self.latency_us = latency_us
        self.calls = 0

    def monitor(self, cycles, work):
        for _ in range(cycles):
            work()
            self.calls += 1
        return timing(self.latency_us)


def test_preflight_rehearses_one_tick_per_reply_and_refuses_with_the_report(default_plan):
    setup = build_cut(default_plan, tick_s=5e-3)
    driver = ScriptedDriver(np.full(50, 3000.0))
    with pytest.raises(PreflightRefused, match=r"p99 reply 3\.00 ms for a 5 ms period") as info:
        timing_preflight(setup, driver, TimingSpec(preflight_s=0.25))
    assert driver.calls == 50  # 0.25 s of 5 ms cycles
    assert len(info.value.report["rehearsed_tick_us"]) == 3
    assert info.value.report["rehearsed_tick_us"]["median"] > 0.0
    # The cut's own controller is untouched: the rehearsal works on a copy.
    assert not setup.controller.armed and setup.controller.trust == setup.controller.max_step
    assert timing_preflight(setup, ScriptedDriver([100.0]), TimingSpec(preflight_s=0.0)) is None
    # A simulated plant has no controller judging its replies: nothing to check.
    assert timing_preflight(setup, KinematicPlant(), TimingSpec(preflight_s=1.0)) is None


def test_the_rehearsal_follows_the_program_from_its_start(default_plan):
    setup = build_cut(default_plan, tick_s=5e-3)
    rehearsal = TickRehearsal(setup)
    insert = next(s for s in setup.program.segments if s.phase == Phase.INSERT).t0
    for _ in range(int(np.ceil(insert / 5e-3)) + 5):
        rehearsal.tick()
    assert rehearsal.controller.armed  # reached the insertion: the fixtures are armed
    # The rehearsal is the run's tick (the engine), its checks included.
    engine = rehearsal.engine
    tip = engine.state.position
    target = np.eye(4)
    phase, _ = setup.program.sample((engine.tick + 1) * 5e-3, target)
    assert phase == Phase.INSERT
    np.testing.assert_allclose(tip, target[:3, 3], atol=1e-6)
    assert rehearsal.controller is not setup.controller


def test_cell_timing_table(tmp_path):
    assert load_cell().timing == TimingSpec(2.0, 0.5, 0, ())
    path = tmp_path / "cell.toml"
    write_cell(path, preflight_s=0.5, max_reply_p99_share=0.25, rt_priority=40, cpus="[1]")
    assert load_cell(path).timing == TimingSpec(0.5, 0.25, 40, (1,))
    for key, value, message in [
        ("max_reply_p99_share", "1.5", "must be <= 1"),
        ("max_reply_p99_share", "0.0", "must be > 0"),
        ("rt_priority", "4.5", "must be an integer"),
        ("cpus", "[-1]", "expected a list of CPU numbers"),
        ("preflight_s", "-1.0", "must be >= 0"),
    ]:
        write_cell(path, **{key: value})
        with pytest.raises(ConfigError, match=message) as info:
            load_cell(path)
        assert f"[timing.{key}]" in str(info.value) and str(path) in str(info.value)


def test_realtime_requests_are_granted_or_refused_and_always_undone():
    policy, cpus = os.sched_getscheduler(0), os.sched_getaffinity(0)
    assert request_realtime().notes == []
    grant = request_realtime(priority=1, cpus=[min(cpus)])
    try:
        assert grant.cpus in ((min(cpus),), ())
        if grant.cpus:
            assert os.sched_getaffinity(0) == {min(cpus)}
        assert grant.priority in (0, 1)
        prefix = "SCHED_FIFO priority 1" if grant.priority else "real-time priority 1 not granted"
        assert any(note.startswith(prefix) for note in grant.notes), grant.notes
    finally:
        grant.restore()
    assert os.sched_getscheduler(0) == policy and os.sched_getaffinity(0) == cpus


def test_pinning_another_process_needs_an_existing_cpu():
    cpus = os.sched_getaffinity(0)
    try:
        assert pin_process(0, {min(cpus)}) and os.sched_getaffinity(0) == {min(cpus)}
        assert not pin_process(0, {(os.cpu_count() or 1) + 7})
        assert not pin_process(0, set())
    finally:
        os.sched_setaffinity(0, cpus)


def test_the_check_table_shows_the_figures_and_the_refusal():
    from usoctl.cli.check import format_report

    spec = TimingSpec(max_reply_p99_share=0.5)
    passed = format_report(judge(timing(np.full(100, 300.0)), spec, [100, 110, 120]))
    assert "timing preflight               passed" in passed
    assert "reply median / p99 / max       300 / 300 / 300 us" in passed
    assert "allowed p99                    2500 us" in passed and "refused" not in passed
    refused = format_report(judge(timing(np.full(100, 3000.0)), spec, []))
    assert "REFUSED" in refused and "p99 reply 3.00 ms for a 5 ms period" in refused
    assert "rehearsed tick median / p99    n/a / n/a us" in refused
