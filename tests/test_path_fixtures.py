"""The fixtures on a curved path (corridor, floor, orientation, keep-out): on a straight path
given as stations their zero-curvature branch equals the line's, their gradients, and the hard
guarantee at the next tick under random states near the boundary, checked with the full
nonlinear kinematics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from path_scenes import path_plan_around_blade
from scenes import plan_around_blade, random_configuration, random_target

from usoctl.control.controller import DiffIKController
from usoctl.control.virtual_fixtures import BladeOrientation, BoneKeepOut, DepthFloor, LineCorridor
from usoctl.geometry import PlaneSurface, build_path
from usoctl.runtime.cut import fixtures_for_plan

DT = 1e-3
FIXTURE_TOL = 1e-9
PATH_TYPES = [LineCorridor, DepthFloor, BladeOrientation, BoneKeepOut]
PROPERTY = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def curved_scene(robot, default_plan, seed: int):
    rng = np.random.default_rng(seed)
    q = random_configuration(robot, rng)
    plan = path_plan_around_blade(default_plan, robot, q, rng)
    return rng, q, plan, fixtures_for_plan(plan, robot.tool)


def straight_twin(plan):
    """``plan`` with a straight [path] along its line (same entry, end, normal)."""
    surface = PlaneSurface(plan.entry, plan.normal)
    path = build_path(np.array([plan.entry, plan.end]), surface)
    return dataclasses.replace(plan, path=path, surface=surface)


def controller(robot, limits, fixtures) -> DiffIKController:
    ctrl = DiffIKController(robot, fixtures, limits, DT, robot.cell.home)
    ctrl.armed = True
    return ctrl


def test_a_straight_path_given_as_stations_gives_the_rows_of_the_line(robot, default_plan):
    # A plan whose [path] is a straight line (build_path on a plane, stations 0.25 mm apart)
    # and the line itself (SurfacePath.straight): the same fixture classes, both on the
    # zero-curvature branch, with the same rows, gradients and Taylor bound.
    for seed in range(6):
        rng = np.random.default_rng(seed)
        q = random_configuration(robot, rng)
        plan = plan_around_blade(default_plan, robot, q, rng)
        twin = straight_twin(plan)
        assert not twin.cut_path.curved and twin.cut_path.stations > 2
        line, stations = fixtures_for_plan(plan, robot.tool), fixtures_for_plan(twin, robot.tool)
        order = [BoneKeepOut, LineCorridor, DepthFloor, BladeOrientation]
        assert [type(f) for f in stations] == [type(f) for f in line] == order
        for _ in range(5):
            state = robot.state(q + rng.normal(scale=0.002, size=robot.nq))
            for a, b in zip(line, stations, strict=True):
                a.prepare(state, state.pose())
                b.prepare(state, state.pose())
                ma, mb = np.empty(a.rows), np.empty(b.rows)
                ga, gb = np.empty((a.rows, robot.nq)), np.empty((b.rows, robot.nq))
                a.evaluate(state, ma, ga)
                b.evaluate(state, mb, gb)
                np.testing.assert_allclose(mb, ma, atol=1e-15, err_msg=b.name)
                np.testing.assert_allclose(gb, ga, atol=1e-13, err_msg=b.name)
                bound = b.second_derivative_bound(robot.reach)
                assert bound == a.second_derivative_bound(robot.reach) < np.inf


@pytest.mark.parametrize("kind", PATH_TYPES)
def test_curved_fixture_gradient_matches_finite_differences(robot, default_plan, kind):
    for seed in range(4):
        _, q, _, fixtures = curved_scene(robot, default_plan, seed)
        fixture = next(f for f in fixtures if isinstance(f, kind))
        state = robot.state(q)
        fixture.prepare(state, state.pose())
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
        np.testing.assert_allclose(gradient, fd, atol=5e-8)


def test_curved_scenes_start_inside_and_the_controller_checks_every_step(
    robot, limits, default_plan
):
    for seed in range(20):
        _, q, _, fixtures = curved_scene(robot, default_plan, seed)
        state = robot.state(q)
        for f in fixtures:
            assert f.clearance_margin(state) > 0.0, (seed, f.name)
            assert f.second_derivative_bound(robot.reach) == np.inf
    ctrl = controller(robot, limits, fixtures)
    assert not ctrl._within_taylor_bound(np.full(robot.nq, 1e-12))


@pytest.mark.parametrize("kind", PATH_TYPES)
@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), far=st.booleans())
def test_next_state_never_past_a_curved_fixture(robot, limits, default_plan, kind, seed, far):
    rng, q, _, fixtures = curved_scene(robot, default_plan, seed)
    fixture = next(f for f in fixtures if isinstance(f, kind))
    ctrl = controller(robot, limits, [fixture])
    state = robot.state(q)
    q_next = np.zeros(robot.nq)
    for _ in range(20):
        target = random_target(
            state.pose(), rng, reach=0.05 if far else 0.002, angle=0.6 if far else 0.02
        )
        ctrl.update(state, target, q_next)  # raises SolverError if the QP were infeasible
        nxt = robot.state(q_next)
        assert fixture.clearance_margin(nxt) >= -FIXTURE_TOL
        state = nxt


@PROPERTY
@given(seed=st.integers(0, 2**31 - 1))
def test_all_curved_fixtures_together_hold_and_stay_feasible(robot, limits, default_plan, seed):
    rng, q, _, fixtures = curved_scene(robot, default_plan, seed)
    ctrl = controller(robot, limits, fixtures)
    state = robot.state(q)
    q_next = np.zeros(robot.nq)
    for _ in range(20):
        target = random_target(state.pose(), rng, reach=0.05, angle=0.6)
        ctrl.update(state, target, q_next)
        state = robot.state(q_next)
        assert ctrl.margins(state).min() >= -FIXTURE_TOL


@pytest.mark.slow  # 2000 controller steps with the nonlinear check
def test_a_target_below_the_local_floor_stops_on_it_never_past(robot, limits, default_plan):
    _, q, plan, fixtures = curved_scene(robot, default_plan, 0)
    floor = next(f for f in fixtures if isinstance(f, DepthFloor))
    ctrl = controller(robot, limits, fixtures)
    state = robot.state(q)
    query = plan.path.locate(state.position[None])
    target = state.pose()
    normal = query.normal[0] / np.linalg.norm(query.normal[0])
    target[:3, 3] -= (plan.floor_depth + query.coords[0, 2] + 0.003) * normal
    q_next = np.zeros(robot.nq)
    lowest = []
    for _ in range(2000):
        ctrl.update(state, target, q_next)
        state = robot.state(q_next)
        lowest.append(floor.margins(state).min())
    assert min(lowest) >= -FIXTURE_TOL
    assert lowest[-1] <= 1e-6
