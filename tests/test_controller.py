"""The QP controller: its backends (DAQP direct, mink, qpsolvers), tracking, posture, failures."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scenes import plan_around_blade, random_configuration, random_target

from usoctl.control.backends import BACKENDS, DaqpBackend, make_backend
from usoctl.control.controller import DiffIKController, StepStatus
from usoctl.control.qp import ControllerGains
from usoctl.errors import ConfigError, SolverError
from usoctl.runtime.cut import fixtures_for_plan
from usoctl.transforms import rotation_log

DT = 1e-3


def controller(robot, limits, fixtures=(), gains=None, backend=None):
    return DiffIKController(robot, fixtures, limits, DT, robot.cell.home, gains, backend=backend)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), armed=st.booleans(), far=st.booleans())
def test_daqp_and_mink_backends_return_the_same_step(robot, limits, default_plan, seed, armed, far):
    rng = np.random.default_rng(seed)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    fixtures = fixtures_for_plan(plan, robot.tool)
    daqp = controller(robot, limits, fixtures, backend=make_backend("daqp"))
    mink = controller(robot, limits, fixtures, backend=make_backend("mink"))
    daqp.armed = mink.armed = armed
    state = robot.state(q)
    target = random_target(
        state.pose(), rng, reach=0.03 if far else 0.001, angle=0.5 if far else 0.01
    )
    np.testing.assert_allclose(daqp.solve(state, target), mink.solve(state, target), atol=1e-8)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_qpsolvers_backend_returns_the_direct_step(robot, limits, default_plan, solver):
    # The same QP through qpsolvers: DAQP exactly, OSQP (ADMM) to its tolerance.
    rng = np.random.default_rng(7)
    atol = 1e-9 if solver == "daqp" else 1e-6
    for _ in range(5):
        q = random_configuration(robot, rng)
        plan = plan_around_blade(default_plan, robot, q, rng)
        fixtures = fixtures_for_plan(plan, robot.tool)
        direct = controller(robot, limits, fixtures)
        through = controller(robot, limits, fixtures, backend=make_backend("qpsolvers", solver))
        direct.armed = through.armed = True
        state = robot.state(q)
        target = random_target(state.pose(), rng, reach=0.002, angle=0.02)
        step_direct, step_through = direct.solve(state, target), through.solve(state, target)
        np.testing.assert_allclose(step_direct, step_through, atol=atol)


def test_only_backends_with_exact_rows_skip_the_full_kinematics(robot, limits):
    # The Taylor-bound shortcut needs a backend whose solutions are known to meet the rows.
    assert make_backend("daqp").row_tolerance == pytest.approx(1e-10)
    assert make_backend("qpsolvers", "daqp").row_tolerance == pytest.approx(1e-10)
    assert make_backend("qpsolvers", "osqp").row_tolerance is None
    assert make_backend("mink").row_tolerance is None
    tiny = np.full(7, 1e-8)
    assert controller(robot, limits)._within_taylor_bound(tiny)
    osqp = controller(robot, limits, backend=make_backend("qpsolvers", "osqp"))
    assert not osqp._within_taylor_bound(tiny)


def test_mink_refuses_deflection_compensation(robot, limits):
    ctrl = controller(robot, limits, backend=make_backend("mink"))
    ctrl.deflection[:] = [1e-4, 0.0, 0.0]
    state = robot.state(robot.cell.home)
    with pytest.raises(ConfigError, match="deflection compensation needs a backend"):
        ctrl.update(state, state.pose(), np.zeros(7))


def test_reachable_target_is_tracked_exactly_in_one_tick(robot, limits):
    rng = np.random.default_rng(0)
    ctrl = controller(robot, limits)
    for _ in range(20):
        q = random_configuration(robot, rng)
        state = robot.state(q)
        target = random_target(state.pose(), rng, reach=3e-6, angle=1e-5)  # a 3 mm/s tick
        q_next = np.zeros(7)
        assert ctrl.update(state, target, q_next) == StepStatus.OK
        reached = robot.tip_pose(q_next)
        # Only the second-order term of the step remains: |e| <= R |dq|_1^2 / 2 with the
        # arm's reach R < 1.5 m (every mixed second derivative of the tip is <= R).
        second_order = 0.5 * 1.5 * np.abs(q_next - q).sum() ** 2
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) <= second_order + 1e-12
        assert np.linalg.norm(rotation_log(reached[:3, :3].T @ target[:3, :3])) < 1e-8


def test_posture_term_does_not_bias_tracking(robot, limits):
    # Far from the posture target, the posture term must not pull the tip off its target.
    rng = np.random.default_rng(1)
    with_posture = controller(robot, limits)
    without = controller(robot, limits, gains=ControllerGains(posture_cost=0.0))
    for _ in range(20):
        q = random_configuration(robot, rng, spread=0.8)
        state = robot.state(q)
        target = random_target(state.pose(), rng, reach=3e-6, angle=1e-5)
        a, b = np.zeros(7), np.zeros(7)
        with_posture.update(state, target, a)
        without.update(state, target, b)
        tip_a, tip_b = robot.tip_pose(a), robot.tip_pose(b)
        assert np.linalg.norm(tip_a[:3, 3] - target[:3, 3]) < 1e-9
        assert np.linalg.norm(tip_a[:3, 3] - tip_b[:3, 3]) < 1e-9


def test_posture_term_resolves_redundancy_toward_home(robot, limits):
    # With a fixed tip target, the null-space motion drifts toward the posture target.
    home = robot.cell.home
    ctrl = controller(robot, limits, gains=ControllerGains(posture_gain=1e-2))
    rng = np.random.default_rng(2)
    q = random_configuration(robot, rng, spread=0.3)
    state = robot.state(q)
    target = state.pose()
    start = np.linalg.norm(q - home)
    q_next = np.zeros(7)
    for _ in range(2000):
        ctrl.update(state, target, q_next)
        state = robot.state(q_next)
    assert np.linalg.norm(state.position - target[:3, 3]) < 1e-8  # 100x the default gain
    assert np.linalg.norm(state.q - home) < start


def test_per_fixture_margins_are_the_minimum_of_each_fixtures_rows(robot, limits, default_plan):
    rng = np.random.default_rng(3)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    ctrl = controller(robot, limits, fixtures_for_plan(plan, robot.tool))
    ctrl.armed = True
    state = robot.state(q)
    ctrl.update(state, random_target(state.pose(), rng, reach=1e-4, angle=1e-3), np.zeros(7))
    out = ctrl.fixture_margins(np.zeros(len(ctrl.fixtures)))
    assert ctrl.fixture_names == [
        "bone_keep_out",  # armed from the start: first
        "line_corridor",
        "depth_floor",
        "blade_orientation",
    ]
    start = 0
    for fixture, value in zip(ctrl.fixtures, out, strict=True):
        assert value == ctrl.last_margins[start : start + fixture.rows].min()
        start += fixture.rows
    assert start == ctrl.rows


def test_solver_failure_raises_typed_error_carrying_the_problem(robot, limits):
    ctrl = controller(robot, limits)
    state = robot.state(robot.cell.home)
    qp = ctrl.build(state, state.pose())
    qp.lb[:] = 1.0  # lower bound above the upper bound: infeasible
    qp.ub[:] = -1.0
    with pytest.raises(SolverError, match="exit flag") as info:
        DaqpBackend().solve(qp, state, state.pose(), np.zeros(7))
    problem = info.value.problem
    assert set(problem) >= {"H", "c", "G", "h", "lb", "ub", "exitflag"}
    assert problem["H"].shape == (7, 7) and problem["exitflag"] < 1


def test_qpsolvers_failure_is_a_solver_error(robot, limits):
    ctrl = controller(robot, limits, backend=make_backend("qpsolvers", "osqp"))
    state = robot.state(robot.cell.home)
    qp = ctrl.build(state, state.pose())
    qp.lb[:] = 1.0
    qp.ub[:] = -1.0
    with pytest.raises(SolverError, match="osqp"):
        ctrl.backend.solve(qp, state, state.pose(), np.zeros(7))


def test_unknown_backends_and_solvers_are_refused():
    with pytest.raises(ConfigError, match="allowed: compiled, daqp, mink, qpsolvers"):
        make_backend("proxqp")
    with pytest.raises(ConfigError, match=r"not installed; available: \["):
        make_backend("qpsolvers", "no-such-solver")
    with pytest.raises(ConfigError, match="only chosen with the 'qpsolvers' backend"):
        make_backend("daqp", "osqp")
    assert BACKENDS == ("compiled", "daqp", "mink", "qpsolvers")


def test_bad_control_period_is_refused(robot, limits):
    with pytest.raises(ConfigError, match=r"dt = 0\.0 s not allowed"):
        DiffIKController(robot, [], limits, 0.0, robot.cell.home)
