"""The deflection monitor (usoctl.estimation.deflection_monitor): without compensation, the
supervisor guards the true blade the joint torques show, and the command is not shifted."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scenes import short_default_plan

from usoctl.control.virtual_fixtures import BoneKeepOut, DepthFloor
from usoctl.drivers.kinematic import KinematicPlant
from usoctl.engine.loop import ControlLoop
from usoctl.errors import ConfigError
from usoctl.estimation.deflection_monitor import DeflectionMonitor
from usoctl.motion import Phase
from usoctl.runtime.cut import build_cut
from usoctl.safety.supervisor import REACTIONS, Fault, Reaction, SupervisorLimits
from usoctl.sim import resolve_bench_cell
from usoctl.sim.elastic_plant import ElasticPlant

LINE_M = 0.015
#: The lateral push [N] of the injected fault: on the default bench cell, unguarded, it moves
#: the true blade 0.86 mm out of the kerf and 0.55 mm below the floor in a run that completes.
PUSH_N = 15.0


def _cut(seed=3):
    bench = resolve_bench_cell("default")
    plan = short_default_plan(
        LINE_M, target_depth_mm=4.0, cutting_speed_mm_s=3.0, pass_depth_mm=4.0
    )
    setup = build_cut(plan, bench.cell, tick_s=bench.fri.period)
    plant = ElasticPlant(bench, setup.robot.tool, plan.plan_frame, seed=seed)
    limits = dataclasses.replace(SupervisorLimits.from_cell(bench.cell), blade_force=math.inf)
    loop = ControlLoop(setup.robot, setup.controller, plant, setup.program, None, limits)
    return bench, plan, setup, plant, loop


def _true_blade_past(setup, plant) -> tuple[float, float]:
    """The plant's true blade, worst over the run: past the keep-out, past the floor [m]."""
    keep_out = next(f for f in setup.controller.fixtures if isinstance(f, BoneKeepOut))
    floor = next(f for f in setup.controller.fixtures if isinstance(f, DepthFloor))
    st = setup.robot.new_state()
    h = plant.history()
    past_keep_out = past_floor = 0.0
    for p, R in zip(h["tip"], h["rot"], strict=True):
        st.position[:] = p
        st.rotation[:] = R
        past_keep_out = max(past_keep_out, -max(keep_out.mode_margins(st)))
        past_floor = max(past_floor, -float(floor.margins(st).min()))
    return past_keep_out, past_floor


def _push_mid_cut(setup, plan, plant, loop) -> None:
    push_at = next(s for s in setup.program.segments if s.phase == Phase.CUT).t0 + 1.0

    def push(_tick):
        if plant.t > push_at:
            plant.extra_force[:] = PUSH_N * plan.plan_frame[:3, 1]  # across the line

    loop.before_tick = push


def test_with_the_true_stiffness_it_is_the_true_blade_and_the_command_is_unchanged():
    """Springs' torque and the plant's own stiffness: measured blade plus the estimate is the
    true blade on every tick (to the linearisation, under a micrometre), and the commands are
    those of the same run without the monitor, bit for bit."""
    _bench, _plan, setup, plant, loop = _cut()
    result = loop.run(setup.cell.home)
    assert result.completed, result.fault_message
    commands = plant.history()["q_cmd"]

    _bench, _plan, setup, plant, loop = _cut()
    monitor = DeflectionMonitor(setup.robot, plant.k, dt=loop.controller.dt)
    estimated = setup.robot.new_state()
    errors, update = [], monitor.update

    def check(state_cmd, q_meas, driver, deflection):
        update(state_cmd, q_meas, driver, deflection)
        assert not deflection.any()  # the command's shift is left at zero
        setup.robot.update_pose(q_meas, estimated)
        true_tip = driver.true_tip()[:3, 3]
        errors.append(np.linalg.norm(estimated.position + monitor.blade_offset - true_tip))

    monitor.update = check
    loop.compensator = monitor
    result = loop.run(setup.cell.home)
    assert result.completed, result.fault_message
    np.testing.assert_array_equal(plant.history()["q_cmd"], commands)
    assert monitor.dynamic and monitor.available
    assert max(errors) < 1e-6
    assert monitor.max_offset > 50e-6  # the cut does deflect the blade, and it was seen
    assert monitor.report()["kind"] == "monitor"


def test_a_push_out_of_the_kerf_is_a_fixture_violation_not_a_completed_run():
    """15 N across the line mid-cut: unguarded, the run completes with the true blade deep in
    the bone outside the kerf; with the monitor it holds on ``fixture_violation``."""
    _bench, plan, setup, plant, loop = _cut()
    _push_mid_cut(setup, plan, plant, loop)
    result = loop.run(setup.cell.home)
    assert result.completed  # the blind spot the monitor closes
    blind_keep_out, blind_floor = _true_blade_past(setup, plant)
    assert blind_keep_out > 0.5e-3 and blind_floor > 0.3e-3

    bench, plan, setup, plant, loop = _cut()
    _push_mid_cut(setup, plan, plant, loop)
    loop.compensator = DeflectionMonitor(
        setup.robot, bench.compensation_stiffness, dt=loop.controller.dt
    )
    result = loop.run(setup.cell.home)
    assert REACTIONS[Fault.FIXTURE_VIOLATION] is Reaction.HOLD  # moving could cut deeper
    assert not result.completed and result.fault is Fault.FIXTURE_VIOLATION, result.fault_message
    assert "measured blade" in result.fault_message and "bone_keep_out" in result.fault_message
    assert result.fault_phase == Phase.CUT
    assert result.generator_switchings[-1][1] is False
    guarded_keep_out, guarded_floor = _true_blade_past(setup, plant)
    assert guarded_keep_out < 0.5 * blind_keep_out and guarded_floor < 0.1e-3


class _ExternalOnly(KinematicPlant):
    """A robot that reports external torques only (as over FRI): those of a tip force."""

    def __init__(self, nq, jacobian, force):
        super().__init__(nq)
        self.tau = -jacobian.T @ force

    def external_torque(self, out):
        out[:] = self.tau
        return True


def test_from_external_torques_the_static_deflection_low_passed(cell, robot):
    state = robot.state(cell.home)
    stiffness = np.linspace(4000.0, 12000.0, 7)
    force = np.array([2.0, -1.0, 3.0])
    driver = _ExternalOnly(robot.nq, state.jacobian[:3], force)
    dt, filter_time = 1e-3, 0.01
    monitor = DeflectionMonitor(robot, stiffness, dt=dt, filter_time=filter_time)
    J = state.jacobian[:3]
    static = J @ np.diag(1.0 / stiffness) @ J.T @ force
    deflection = np.zeros(3)
    monitor.update(state, state.q, driver, deflection)
    alpha = dt / (filter_time + dt)
    np.testing.assert_allclose(monitor.blade_offset, alpha * static, rtol=1e-6)
    for _ in range(200):
        monitor.update(state, state.q, driver, deflection)
    np.testing.assert_allclose(monitor.blade_offset, static, rtol=1e-6)
    assert not monitor.dynamic and not deflection.any()
    assert monitor.report()["torque"] == "external"


def test_without_torques_the_ticks_are_counted_and_the_estimate_kept(cell, robot):
    state = robot.state(cell.home)
    monitor = DeflectionMonitor(robot, np.full(7, 8000.0))
    monitor.blade_offset[:] = (1e-5, 0.0, 0.0)
    monitor.update(state, state.q, KinematicPlant(robot.nq), np.zeros(3))
    assert monitor.unavailable_ticks == 1 and not monitor.available
    np.testing.assert_array_equal(monitor.blade_offset, (1e-5, 0.0, 0.0))
    monitor.reset()
    assert monitor.available and not monitor.blade_offset.any() and monitor.max_offset == 0.0


@pytest.mark.parametrize(
    "stiffness, kwargs",
    [
        (np.full(6, 8000.0), {}),
        (np.full(7, -1.0), {}),
        (np.full(7, math.nan), {}),
        (np.full(7, 8000.0), {"dt": 0.0}),
        (np.full(7, 8000.0), {"filter_time": -1.0}),
    ],
)
def test_constructor_errors(robot, stiffness, kwargs):
    with pytest.raises(ConfigError):
        DeflectionMonitor(robot, stiffness, **kwargs)
