"""Virtual fixtures: gradients, and the hard guarantee at the next tick under random states.

Property tests start from random feasible states anywhere near the working pose (the plan is
built around the blade), send random targets, many far outside the fixtures, and check the
commanded next state with the *full nonlinear* kinematics, not the linearised rows.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scenes import plan_around_blade, random_configuration, random_target

from usoctl.control.backends import make_backend
from usoctl.control.controller import DiffIKController
from usoctl.control.virtual_fixtures import (
    BladeOrientation,
    BoneKeepOut,
    DepthFloor,
    Kerf,
    LineCorridor,
)
from usoctl.errors import ConfigError
from usoctl.geometry import SurfacePath
from usoctl.model.joint_limits import JointLimits
from usoctl.runtime.cut import fixtures_for_plan

DT = 1e-3
FIXTURE_TOL = 1e-9  # [m] or [sin]: the guarantee checked with the nonlinear kinematics
FIXTURE_TYPES = [LineCorridor, DepthFloor, BladeOrientation, BoneKeepOut]
PROPERTY = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def scene(robot, default_plan, seed: int):
    rng = np.random.default_rng(seed)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    return rng, q, plan, fixtures_for_plan(plan, robot.tool)


#: Every guarantee holds on both implementations of the tick: the compiled one (the default)
#: and the reference (Python) one.
TICKS = pytest.mark.parametrize("backend", ["compiled", "daqp"])


def controller(robot, limits, fixtures, backend: str = "compiled") -> DiffIKController:
    ctrl = DiffIKController(
        robot, fixtures, limits, DT, robot.cell.home, backend=make_backend(backend)
    )
    assert ctrl.tick_path == ("compiled" if backend == "compiled" else "reference")
    ctrl.armed = True
    return ctrl


@pytest.mark.parametrize("kind", FIXTURE_TYPES)
def test_fixture_gradient_matches_finite_differences(robot, default_plan, kind):
    for seed in range(5):
        _, q, _, fixtures = scene(robot, default_plan, seed)
        fixture = next(f for f in fixtures if isinstance(f, kind))
        state = robot.state(q)
        fixture.prepare(state, state.pose())  # the keep-out picks its mode (the slot here)
        margins = np.empty(fixture.rows)
        gradient = np.empty((fixture.rows, robot.nq))
        fixture.evaluate(state, margins, gradient)
        np.testing.assert_allclose(margins, fixture.margins(state), atol=1e-15)
        eps = 1e-6
        fd = np.empty_like(gradient)
        for i in range(robot.nq):
            dq = np.zeros(robot.nq)
            dq[i] = eps
            fd[:, i] = (
                fixture.margins(robot.state(q + dq)) - fixture.margins(robot.state(q - dq))
            ) / (2 * eps)
        np.testing.assert_allclose(gradient, fd, atol=1e-8)


def test_scenes_start_strictly_inside_every_fixture(robot, default_plan):
    for seed in range(50):
        _, q, _, fixtures = scene(robot, default_plan, seed)
        state = robot.state(q)
        for f in fixtures:
            assert f.clearance_margin(state) > 0.0, (seed, f.name)


@TICKS
@pytest.mark.parametrize("kind", FIXTURE_TYPES)
@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), far=st.booleans())
def test_next_state_satisfies_the_fixture_for_any_target(
    robot, limits, default_plan, kind, seed, far, backend
):
    rng, q, _, fixtures = scene(robot, default_plan, seed)
    fixture = next(f for f in fixtures if isinstance(f, kind))
    ctrl = controller(robot, limits, [fixture], backend)
    state = robot.state(q)
    q_next = np.zeros(robot.nq)
    for _ in range(25):
        # Far targets (up to 5 cm, 0.6 rad) lie outside the fixture almost always.
        target = random_target(
            state.pose(), rng, reach=0.05 if far else 0.002, angle=0.6 if far else 0.02
        )
        ctrl.update(state, target, q_next)  # raises SolverError if the QP were infeasible
        nxt = robot.state(q_next)
        assert fixture.clearance_margin(nxt) >= -FIXTURE_TOL
        assert np.all(limits.position_margins(q_next) >= -1e-12)
        assert np.all(np.abs(q_next - state.q) <= limits.v_max * DT + 1e-12)
        state = nxt


@TICKS
@PROPERTY
@given(seed=st.integers(0, 2**31 - 1))
def test_all_fixtures_together_hold_and_stay_feasible(robot, limits, default_plan, seed, backend):
    rng, q, _, fixtures = scene(robot, default_plan, seed)
    ctrl = controller(robot, limits, fixtures, backend)
    state = robot.state(q)
    q_next = np.zeros(robot.nq)
    for _ in range(25):
        target = random_target(state.pose(), rng, reach=0.05, angle=0.6)
        ctrl.update(state, target, q_next)
        state = robot.state(q_next)
        assert ctrl.margins(state).min() >= -FIXTURE_TOL


@TICKS
@pytest.mark.parametrize("seed", range(3))
def test_target_below_the_floor_stops_on_the_floor_never_past(
    robot, limits, default_plan, seed, backend
):
    _, q, plan, fixtures = scene(robot, default_plan, seed)
    floor = next(f for f in fixtures if isinstance(f, DepthFloor))
    ctrl = controller(robot, limits, fixtures, backend)
    state = robot.state(q)
    # 3 mm below the floor, straight down along the inward normal, cutting orientation.
    target = state.pose()
    depth_now = -(state.position - plan.entry) @ plan.normal
    target[:3, 3] -= (plan.floor_depth - depth_now + 0.003) * plan.normal
    q_next = np.zeros(robot.nq)
    lowest = []
    for _ in range(4000):
        ctrl.update(state, target, q_next)
        state = robot.state(q_next)
        lowest.append(floor.margins(state).min())
    lowest = np.array(lowest)
    assert lowest.min() >= -FIXTURE_TOL  # never past
    assert lowest[-1] <= 1e-6  # converged onto the boundary (within 1 um)


@TICKS
@pytest.mark.parametrize("seed", range(3))
def test_lateral_target_stops_on_the_corridor(robot, limits, default_plan, seed, backend):
    _, q, plan, fixtures = scene(robot, default_plan, seed)
    corridor = next(f for f in fixtures if isinstance(f, LineCorridor))
    ctrl = controller(robot, limits, fixtures, backend)
    state = robot.state(q)
    lateral = plan.plan_frame[:3, 1]
    target = state.pose()
    target[:3, 3] += 0.002 * lateral
    q_next = np.zeros(robot.nq)
    margins = []
    for _ in range(3000):
        ctrl.update(state, target, q_next)
        state = robot.state(q_next)
        margins.append(corridor.margins(state).min())
    assert min(margins) >= -FIXTURE_TOL
    # It stops on the first lateral boundary it meets: the corridor, or the kerf when the
    # blade is tilted (its upper vertices reach the kerf wall first).
    assert min(margins[-1], ctrl.margins(state).min()) <= 1e-6
    assert ctrl.margins(state).min() >= -FIXTURE_TOL


def test_constructor_errors_name_the_value():
    path = SurfacePath.straight(np.zeros(3), np.array([0.1, 0.0, 0.0]), np.array([0, 0, 1.0]))
    with pytest.raises(ConfigError, match=r"-0\.001"):
        LineCorridor(path, -0.001, np.zeros((2, 3)))
    with pytest.raises(ConfigError, match=r"0\.0"):
        DepthFloor(path, 0.0, np.zeros((4, 3)))
    with pytest.raises(ConfigError, match=r"0\.5"):
        BladeOrientation(path, 0.5)
    with pytest.raises(ConfigError, match="kerf"):
        Kerf(path, -1.0, 0.0, np.zeros((8, 3)))
    with pytest.raises(ConfigError, match="no range"):
        JointLimits(np.zeros(7), np.ones(7), 0.6, np.ones(7))


def test_joint_bounds_never_exceed_velocity_or_margined_limits(limits):
    rng = np.random.default_rng(3)
    lb, ub = np.zeros(7), np.zeros(7)
    for _ in range(200):
        q = rng.uniform(limits.lower, limits.upper)
        limits.bounds(q, DT, lb, ub)
        assert np.all(lb <= ub)
        assert np.all(q + ub <= limits.upper + 1e-15)
        assert np.all(q + lb >= limits.lower - 1e-15)
        assert np.all(ub <= limits.v_max * DT) and np.all(lb >= -limits.v_max * DT)


def press_on_the_floor(robot, limits, default_plan, seed, backend) -> int:
    """300 cutting-speed steps into the floor (with target noise) from a random scene, every
    state checked with the nonlinear kinematics; returns how many steps the Taylor bound
    proved (no second forward kinematics)."""
    rng, q, plan, fixtures = scene(robot, default_plan, seed)
    ctrl = controller(robot, limits, fixtures, backend)
    calls = [0]
    real = robot.update_pose

    def counting(q_, state_):
        calls[0] += 1
        return real(q_, state_)

    ctrl.robot = type("Counting", (), {"update_pose": staticmethod(counting)})()
    state = robot.state(q)
    q_next = np.zeros(robot.nq)
    down = -plan.normal * 3e-6  # 3 mm/s into the floor, at 1 kHz
    skipped = 0
    for _ in range(300):
        target = state.pose()
        target[:3, 3] += down + rng.normal(scale=1e-6, size=3)
        before = calls[0]
        ctrl.update(state, target, q_next)
        skipped += calls[0] == before
        state = robot.state(q_next)
        assert ctrl.margins(state).min() >= -FIXTURE_TOL
    return skipped


@TICKS
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_steps_proven_by_the_taylor_bound_still_hold(robot, limits, default_plan, seed, backend):
    # Cutting-speed steps are proven by the Taylor bound instead of a second forward
    # kinematics; the nonlinear fixtures must hold all the same, also pressed on a boundary.
    # (Whether a scene's steps are small enough for the bound depends on the arm's pose: in a
    # few, e.g. seed 806374, every step takes the nonlinear check; below, ordinary scenes.)
    press_on_the_floor(robot, limits, default_plan, seed, backend)


@TICKS
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_small_steps_skip_the_extra_kinematics(robot, limits, default_plan, seed, backend):
    # On ordinary scenes most cutting-speed steps need no second forward kinematics.
    assert press_on_the_floor(robot, limits, default_plan, seed, backend) > 100
