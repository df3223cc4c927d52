"""The servo-lag term of the compensators (:mod:`usoctl.estimation.servo_lag`): the model against
the ramp formula, no term for a lag the joints share, no answer to its own shift, and closed
loop on the bench's elastic plant: the retract's lag kept the true blade outside the corridor,
the term puts it inside."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scenes import short_default_plan

from usoctl.engine.loop import ControlLoop
from usoctl.errors import ConfigError
from usoctl.estimation.servo_lag import ServoLag, ramp_lag
from usoctl.model.blade import BladeState
from usoctl.runtime.cut import build_cut
from usoctl.safety.supervisor import SupervisorLimits
from usoctl.sim import resolve_bench_cell
from usoctl.testbed.elastic_robot import bench_compensator, elastic_plant, true_blade_metrics

DT = 5e-3


def _state(rng: np.random.Generator, n: int = 7) -> BladeState:
    state = BladeState(n)
    state.jacobian[:] = rng.normal(size=(6, n))
    return state


def _ramp(lag: ServoLag, state: BladeState, qd: np.ndarray, ticks: int) -> np.ndarray:
    """Drive ``lag`` with the joints moving at ``qd`` [rad/s] (no shift) for ``ticks``."""
    zero = np.zeros(3)
    for k in range(ticks):
        state.q[:] = qd * k * DT
        off = lag.update(state, zero)
    return off


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_steady_ramp_gives_the_ramp_formula_across_the_motion(seed):
    """Once a constant joint velocity is steady, the modelled error is (T_j - dt/2) qd_j per
    joint (the held command leads the ramp by half a tick, a lag all joints share), and the
    offset -(I - v v^T/|v|^2) J diag(T) qd (v = J qd)."""
    rng = np.random.default_rng(seed)
    kp = rng.uniform(200.0, 3000.0, 7)
    zeta = float(rng.uniform(0.6, 1.2))
    lag = ServoLag(kp, zeta, DT, min_speed=1e-9)
    state = _state(rng)
    qd = rng.normal(scale=0.05, size=7)
    off = _ramp(lag, state, qd, 300)  # 1.5 s: the slowest servo settles in < 0.6 s
    T = ramp_lag(kp, zeta)
    np.testing.assert_allclose(lag.error, (T - DT / 2) * qd, rtol=1e-4, atol=1e-12)
    J = state.jacobian[:3]
    v = J @ qd
    e = -J @ (T * qd)
    expected = e - (e @ v) / (v @ v) * v
    # The projection is along the modelled servos' tip velocity, which the held command
    # ripples by up to ~1 % at a tick's boundary: within 2 % of the lag before the projection.
    assert np.linalg.norm(off - expected) <= 0.02 * np.linalg.norm(e)
    assert abs(off @ (J @ lag.theta_rate)) <= 1e-9 * np.linalg.norm(off) * np.linalg.norm(v)


def test_a_lag_the_joints_share_is_no_offset():
    """Equal servos lag the blade along its path only: no offset across it."""
    rng = np.random.default_rng(4)
    lag = ServoLag(np.full(7, 900.0), 1.0, DT, min_speed=1e-9)
    state = _state(rng)
    qd = rng.normal(scale=0.05, size=7)
    off = _ramp(lag, state, qd, 200)
    assert np.linalg.norm(lag.error) > 1e-3  # the joints do lag
    assert np.linalg.norm(off) < 1e-9


def test_the_shifts_own_answer_is_not_a_planned_motion():
    """A command that moves only because the shift changed (the controller's answer to the
    offset, J6^+ [ds; 0]) is not planned motion: the model stays at rest and the offset at
    zero; the same joint motion without the shift change is a motion it lags."""
    rng = np.random.default_rng(7)
    kp = np.array([2000.0, 1500.0, 1500.0, 1500.0, 1500.0, 500.0, 500.0])
    state = _state(rng)
    J6 = state.jacobian
    answer = ServoLag(kp, 1.0, DT)
    planned = ServoLag(kp, 1.0, DT)
    shift = np.zeros(3)
    q0 = rng.normal(size=7)
    for k in range(60):
        shift = np.array([1e-4, -2e-4, 5e-5]) * math.sin(0.1 * k)
        # The command the controller answers the shift with: the tip moved by -shift.
        state.q[:] = q0 - J6.T @ np.linalg.solve(J6 @ J6.T, np.r_[shift, 0.0, 0.0, 0.0])
        off_answer = answer.update(state, shift).copy()
        off_planned = planned.update(state, np.zeros(3))
    assert np.linalg.norm(off_answer) < 1e-9
    assert np.linalg.norm(off_planned) > 1e-6


def test_refuses_what_it_cannot_model():
    with pytest.raises(ConfigError, match="servo gains"):
        ServoLag(np.array([1.0, -2.0]), 1.0, DT)
    with pytest.raises(ConfigError, match="zeta"):
        ServoLag(np.ones(7), 0.0, DT)
    with pytest.raises(ConfigError, match="dt"):
        ServoLag(np.ones(7), 1.0, 0.0)


def _retract_run(servo_lag: bool, kind: str = "torque"):
    """The default bench cell on a 15 mm line at 3 mm/s, seed 0, the blade out of the bone at
    5 mm/s (the retract leaves the bone no faster than the insertion: this plan's is 5 mm/s)."""
    bench = resolve_bench_cell("default")
    plan = short_default_plan(0.015, target_depth_mm=4.0, cutting_speed_mm_s=3.0)
    plan = dataclasses.replace(plan, speeds=dataclasses.replace(plan.speeds, insertion=5e-3))
    setup = build_cut(plan, bench.cell, tick_s=bench.fri.period)
    plant = elastic_plant(bench, setup, 0)
    limits = SupervisorLimits.from_cell(bench.cell)
    loop = ControlLoop(setup.robot, setup.controller, plant, setup.program, None, limits)
    loop.compensator = bench_compensator(kind, bench, setup, plant, limits, 0, servo_lag=servo_lag)
    result = loop.run(bench.cell.home)
    return result, true_blade_metrics(setup, plant), plan


def test_default_cell_retract_keeps_the_true_blade_in_the_corridor():
    """Without the term the retract's servo lag takes the true blade past the plan's lateral
    tolerance (the breach the run reports); with it, the run completes within it."""
    result, true, plan = _retract_run(servo_lag=False)
    tolerance_mm = plan.tolerances.lateral * 1e3
    assert true.max_lateral_mm > tolerance_mm
    assert "lateral" in {b["concern"] for b in result.tolerance_breaches}
    result, true, _ = _retract_run(servo_lag=True)
    assert result.completed, result.fault_message
    assert true.max_lateral_mm <= tolerance_mm
    assert "lateral" not in {b["concern"] for b in result.tolerance_breaches}


def test_bench_cells_switch_it():
    """The default cell turns it on (``[compensation] servo_lag``), the stress cell not (it
    did not help there, docs/concepts/true-blade.md); ``off`` never shifts."""
    assert resolve_bench_cell("default").compensation.servo_lag
    assert not resolve_bench_cell("stress").compensation.servo_lag
    bench = resolve_bench_cell("default")
    plan = short_default_plan(0.015)
    setup = build_cut(plan, bench.cell, tick_s=bench.fri.period)
    plant = elastic_plant(bench, setup, 0)
    limits = dataclasses.replace(SupervisorLimits.from_cell(bench.cell))
    assert bench_compensator("torque", bench, setup, plant, limits, 0).servo_lag is not None
    assert not hasattr(bench_compensator("off", bench, setup, plant, limits, 0), "servo_lag")
