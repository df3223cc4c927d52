"""The QP controller: DAQP direct vs the mink reference, tracking, posture, solver failures."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from usoctl.controller import ControllerGains, DaqpBackend, DiffIKController, StepStatus
from usoctl.errors import SolverError
from usoctl.fixtures import JointLimits, fixtures_for_plan
from usoctl.kinematics import RobotModel
from usoctl.plan import load_plan
from usoctl.testing import plan_around_blade, random_configuration, random_target
from usoctl.transforms import rotation_log

ROBOT = RobotModel.load()
PLAN = load_plan()
CELL = ROBOT.cell
LIMITS = JointLimits(
    ROBOT.q_lower, ROBOT.q_upper, CELL.joint_limit_margin, ROBOT.v_max * CELL.velocity_scale
)
DT = 1e-3


def pair(fixtures, gains=None):
    daqp = DiffIKController(ROBOT, fixtures, LIMITS, DT, CELL.home, gains, backend="daqp")
    mink = DiffIKController(ROBOT, fixtures, LIMITS, DT, CELL.home, gains, backend="mink")
    return daqp, mink


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), armed=st.booleans(), far=st.booleans())
def test_daqp_and_mink_backends_return_the_same_step(seed, armed, far):
    rng = np.random.default_rng(seed)
    q = random_configuration(ROBOT, rng)
    plan = plan_around_blade(PLAN, ROBOT, q, rng)
    daqp, mink = pair(fixtures_for_plan(plan, ROBOT.tool))
    daqp.armed = mink.armed = armed
    state = ROBOT.state(q)
    target = random_target(
        state.pose(), rng, reach=0.03 if far else 0.001, angle=0.5 if far else 0.01
    )
    step_daqp = daqp.solve(state, target)
    step_mink = mink.solve(state, target)
    np.testing.assert_allclose(step_daqp, step_mink, atol=1e-8, rtol=0)


def test_reachable_target_is_tracked_exactly_in_one_tick():
    rng = np.random.default_rng(0)
    ctrl = DiffIKController(ROBOT, [], LIMITS, DT, CELL.home)
    for _ in range(20):
        q = random_configuration(ROBOT, rng)
        state = ROBOT.state(q)
        target = random_target(state.pose(), rng, reach=3e-6, angle=1e-5)  # a 3 mm/s tick
        q_next = np.zeros(7)
        assert ctrl.update(state, target, q_next) == StepStatus.OK
        reached = ROBOT.tip_pose(q_next)
        # Only the second-order term of the step remains: |e| <= R |dq|_1^2 / 2 with the
        # arm's reach R < 1.5 m (every mixed second derivative of the tip is <= R).
        second_order = 0.5 * 1.5 * np.abs(q_next - q).sum() ** 2
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) <= second_order + 1e-12
        assert np.linalg.norm(rotation_log(reached[:3, :3].T @ target[:3, :3])) < 1e-8


def test_posture_term_does_not_bias_tracking():
    # Far from the posture target, the posture term must not pull the tip off its target.
    rng = np.random.default_rng(1)
    with_posture = DiffIKController(ROBOT, [], LIMITS, DT, CELL.home)
    without = DiffIKController(ROBOT, [], LIMITS, DT, CELL.home, ControllerGains(posture_cost=0.0))
    for _ in range(20):
        q = random_configuration(ROBOT, rng, spread=0.8)
        state = ROBOT.state(q)
        target = random_target(state.pose(), rng, reach=3e-6, angle=1e-5)
        a, b = np.zeros(7), np.zeros(7)
        with_posture.update(state, target, a)
        without.update(state, target, b)
        tip_a, tip_b = ROBOT.tip_pose(a), ROBOT.tip_pose(b)
        assert np.linalg.norm(tip_a[:3, 3] - target[:3, 3]) < 1e-9
        assert np.linalg.norm(tip_a[:3, 3] - tip_b[:3, 3]) < 1e-9


def test_posture_term_resolves_redundancy_toward_home():
    # With a fixed tip target, the null-space motion drifts toward the posture target.
    ctrl = DiffIKController(ROBOT, [], LIMITS, DT, CELL.home, ControllerGains(posture_gain=1e-2))
    rng = np.random.default_rng(2)
    q = random_configuration(ROBOT, rng, spread=0.3)
    state = ROBOT.state(q)
    target = state.pose()
    start = np.linalg.norm(q - CELL.home)
    q_next = np.zeros(7)
    for _ in range(2000):
        ctrl.update(state, target, q_next)
        state = ROBOT.state(q_next)
    assert np.linalg.norm(state.position - target[:3, 3]) < 1e-8  # 100x the default gain
    assert np.linalg.norm(state.q - CELL.home) < start


def test_solver_failure_raises_typed_error_carrying_the_problem():
    ctrl = DiffIKController(ROBOT, [], LIMITS, DT, CELL.home)
    state = ROBOT.state(CELL.home)
    qp = ctrl.build(state, state.pose())
    qp.lb[:] = 1.0  # lower bound above the upper bound: infeasible
    qp.ub[:] = -1.0
    with pytest.raises(SolverError, match="exit flag") as info:
        DaqpBackend().solve(qp, np.zeros(7))
    problem = info.value.problem
    assert set(problem) >= {"H", "c", "G", "h", "lb", "ub", "exitflag"}
    assert problem["H"].shape == (7, 7) and problem["exitflag"] < 1


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="allowed: 'daqp', 'mink'"):
        DiffIKController(ROBOT, [], LIMITS, DT, CELL.home, backend="proxqp")
