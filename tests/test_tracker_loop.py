"""Tracker in the loop, closed: the control loop on the elastic-joint plant with
:class:`~usoctl.estimation.tracker_fusion.TrackedDeflection` reading the bench tracker online, and
tracker faults injected mid-cut (the source goes silent, the tracker jumps)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st
from scenes import short_default_plan

from usoctl.control.virtual_fixtures import DepthFloor
from usoctl.engine.loop import ControlLoop
from usoctl.estimation.tracker_fusion import TrackedDeflection
from usoctl.motion import Phase
from usoctl.runtime.cut import build_cut
from usoctl.safety.supervisor import REACTIONS, Fault, Reaction, SupervisorLimits
from usoctl.sim import OnlineTracker, Tracker, resolve_bench_cell
from usoctl.sim.elastic_plant import ElasticPlant

LINE_M = 0.015
#: The supervisor's estimate of the true blade (measured joints plus the compensator's
#: ``blade_offset``) is within this many of its own stated std (the root of the trace of
#: ``blade_offset_covariance``) of the plant's true blade; measured at most 2.0 on random plans.
ESTIMATE_SIGMAS = 4.0
#: Plus this much [m] (the plant's integration, the kinematics' rounding).
ESTIMATE_FLOOR = 1e-6


def _cut(cell="default", seed=3, speed=3.0):
    bench = resolve_bench_cell(cell)
    plan = short_default_plan(
        LINE_M, target_depth_mm=4.0, cutting_speed_mm_s=speed, pass_depth_mm=4.0
    )
    setup = build_cut(plan, bench.cell, tick_s=bench.fri.period)
    plant = ElasticPlant(bench, setup.robot.tool, plan.plan_frame, seed=seed)
    limits = dataclasses.replace(SupervisorLimits.from_cell(bench.cell), blade_force=math.inf)
    loop = ControlLoop(setup.robot, setup.controller, plant, setup.program, None, limits)
    source = OnlineTracker(
        Tracker(bench.tracker, bench.calibration, plan.entry, seed=seed + 1000),
        lambda: plant.t,
        plant.true_tip,
    )
    fusion = TrackedDeflection(
        setup.robot,
        bench.joints.stiffness,
        source,
        plan.plan_frame[:3, 2],
        dt=bench.fri.period,
        max_compensation=limits.max_compensation,
        cut_direction=plan.plan_frame[:3, 0],
    )
    loop.compensator = fusion
    return bench, plan, setup, plant, loop, source, fusion


def _cut_start(setup) -> float:
    return next(s for s in setup.program.segments if s.phase == Phase.CUT).t0


def _true_blade_below_floor(setup, plant) -> float:
    floor = next(f for f in setup.controller.fixtures if isinstance(f, DepthFloor))
    st = setup.robot.new_state()
    h = plant.history()
    worst = 0.0
    for p, R in zip(h["tip"], h["rot"], strict=True):
        st.position[:] = p
        st.rotation[:] = R
        worst = max(worst, -float(floor.margins(st).min()))
    return worst


def _assert_retracted(result, fault: Fault) -> None:
    assert REACTIONS[fault] is Reaction.RETRACT
    assert not result.completed and result.fault is fault, result.fault_message
    assert [s for _, s, _ in result.transitions] == ["aborting", "retracting", "held"]
    assert result.fault_phase == Phase.CUT
    assert result.generator_switchings[-1][1] is False  # the generator off


def test_a_cut_with_the_tracker_in_the_loop_completes_within_the_limits():
    """Default bench cell (true stiffness +-20 % off, the tracker biased, late, noisy): the
    run completes, the tracker's samples are used, the true blade stays within 0.02 mm of the
    floor and the commanded blade within its own limit."""
    bench, _plan, setup, plant, loop, source, fusion = _cut()
    result = loop.run(setup.cell.home)
    assert result.completed, result.fault_message
    assert fusion.accepted > 0.9 * source.samples - 5 and fusion.rejected <= 2
    assert _true_blade_below_floor(setup, plant) <= 0.02e-3
    assert result.command_below_floor <= bench.cell.guards.max_compensation + 1e-9


def test_a_silent_tracker_mid_cut_retracts():
    bench, _plan, setup, plant, loop, source, fusion = _cut()
    silent_at = _cut_start(setup) + 0.3
    poll = source.poll

    def silent(out):
        age = poll(out)
        return math.nan if plant.t > silent_at else age

    source.poll = silent
    result = loop.run(setup.cell.home)
    _assert_retracted(result, Fault.TRACKER_LOST)
    lost_after = fusion.spec.lost_after
    assert result.fault_time == pytest.approx(silent_at + lost_after, abs=0.2)
    assert fusion.degraded_ticks > 0  # first degraded, then the fault
    assert result.command_below_floor <= bench.cell.guards.max_compensation + 1e-9


def test_a_tracker_jump_mid_cut_withdraws_the_compensation_and_retracts():
    bench, _plan, setup, plant, loop, source, fusion = _cut()
    jump_at = _cut_start(setup) + 0.3
    poll = source.poll

    def jumping(out):
        age = poll(out)
        if age == age and plant.t > jump_at:
            out += (0.0, 0.0, 1e-3)  # 1 mm: a marker re-registered
        return age

    source.poll = jumping
    shifts = []
    update = fusion.update

    def recording(state_cmd, q_meas, driver, deflection):
        update(state_cmd, q_meas, driver, deflection)
        shifts.append(np.linalg.norm(deflection))

    fusion.update = recording
    result = loop.run(setup.cell.home)
    _assert_retracted(result, Fault.TRACKER_DISAGREEMENT)
    assert fusion.withdrawn and fusion.rejected >= fusion.spec.max_rejected
    assert "compensation withdrawn" in result.fault_message
    k = result.fault_tick
    assert shifts[k] > 0.0 and shifts[-1] == 0.0  # ramped out while retracting
    steps = np.abs(np.diff(shifts[k:]))
    assert (
        steps.max()
        <= max(fusion.spec.withdraw_rate, fusion.spec.max_rate) * bench.fri.period * 1.01
    )
    assert result.command_below_floor <= bench.cell.guards.max_compensation + 1e-9


@pytest.mark.slow  # a few cuts on the elastic plant, about 2-4 s each
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
@example(seed=1506)  # the true blade 0.0010 mm past the allowance, its estimate within it
@example(seed=1321)  # the tool turns: a tip calibration error lumped with the base offset
def test_random_plans_with_the_tracker_in_the_loop_are_clean_on_every_tick(tmp_path_factory, seed):
    """Random valid plans (entry, direction, tilt, depth, passes, speeds, tolerances: the
    envelope test's) on the default bench cell's elastic plant, tracker in the loop: refused
    before motion, or run with every tick checked, approach and return included, on the
    plant's own record: no command past the commanded blade's limit below any pass floor, and a
    run that reports completed never had its true blade past the floor or in the bone outside
    the kerf by more than the supervisor's allowance (``measured_violation_mm``) plus the
    estimate's error, and the estimate was within its stated uncertainty of the true blade on
    every tick.

    The supervisor guards its estimate of the true blade, not the true blade: seed 1506 ends a
    retract with the estimate at 0.0996 mm past the keep-out (allowed 0.100, so no stop) and the
    true blade at 0.1010 mm, the estimate 3 um off (1 std)."""
    from scenes import random_plan, short_base

    from usoctl.control.virtual_fixtures import BoneKeepOut
    from usoctl.errors import PreflightRefused
    from usoctl.runtime.run import run_cut

    tmp = tmp_path_factory.mktemp("plan")
    bench = resolve_bench_cell("default")
    plan = random_plan(short_base(tmp), np.random.default_rng(seed))
    setup = build_cut(plan, bench.cell, tick_s=bench.fri.period)
    plant = ElasticPlant(bench, setup.robot.tool, plan.plan_frame, seed=seed % 1000)
    source = OnlineTracker(
        Tracker(bench.tracker, bench.calibration, plan.entry, seed=seed % 1000 + 1000),
        lambda: plant.t,
        plant.true_tip,
    )
    limits = dataclasses.replace(SupervisorLimits.from_cell(bench.cell), blade_force=math.inf)
    fusion = TrackedDeflection(
        setup.robot,
        bench.joints.stiffness,
        source,
        plan.normal,
        dt=bench.fri.period,
        max_compensation=limits.max_compensation,
        cut_direction=plan.plan_frame[:3, 0],
    )
    # What the supervisor guarded: the measured joints and the estimate, each tick.
    measured_q, blade_offsets, sigmas = [], [], []
    update = fusion.update

    def recording(state_cmd, q_meas, driver, deflection):
        update(state_cmd, q_meas, driver, deflection)
        measured_q.append(q_meas.copy())
        blade_offsets.append(fusion.blade_offset.copy())
        sigmas.append(math.sqrt(np.trace(fusion.blade_offset_covariance)))

    fusion.update = recording
    try:
        result, summary = run_cut(setup, plant, tmp / "log", limits=limits, compensator=fusion)
    except PreflightRefused:
        event("refused before motion")
        return  # nothing commanded (the envelope test's own checks)
    floor = next(f for f in setup.controller.fixtures if isinstance(f, DepthFloor))
    keep_out = next(f for f in setup.controller.fixtures if isinstance(f, BoneKeepOut))
    h = plant.history()
    st = setup.robot.new_state()
    deepest_command = 0.0
    for q in h["q_cmd"]:
        setup.robot.update_pose(q, st)
        deepest_command = max(deepest_command, -float(floor.margins(st).min()))
    assert deepest_command <= limits.max_compensation + 1e-9
    assert summary["compensation"]["kind"] == "tracker"
    completed = result.completed
    if completed:
        event("completed")
    else:
        assert result.fault is not None  # a defined end, never a silent one
        event(f"stopped: {result.fault.value}")
    allowed = limits.measured_fixture_violation
    estimated = setup.robot.new_state()
    # The plant's record starts before the first tick: record k + 1 is tick k's measurement
    # (a stopped run's last commands, the hold's, may have none).
    n = len(measured_q)
    assert len(h["tip"]) == n + 1 if completed else len(h["tip"]) >= n + 1
    for q, offset, sigma, p, R in zip(
        measured_q, blade_offsets, sigmas, h["tip"][1 : n + 1], h["rot"][1 : n + 1], strict=True
    ):
        setup.robot.update_pose(q, estimated)
        estimated.position += offset
        error_bound = ESTIMATE_SIGMAS * sigma + ESTIMATE_FLOOR
        assert np.linalg.norm(estimated.position - p) <= error_bound
        if not completed:
            continue
        st.position[:] = p
        st.rotation[:] = R
        assert -float(floor.margins(st).min()) <= allowed + error_bound
        assert -max(keep_out.mode_margins(st)) <= allowed + error_bound
