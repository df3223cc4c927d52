"""The compiled tick equals the reference tick: SE(3) log, random states, a whole cut.

The compiled kernels (:mod:`usoctl.control.compiled`) re-implement the reference tick's maths;
these tests hold them together on random states (hypothesis) and at every tick of a cut, check
the fallback for fixtures the kernel does not compile, the persistent DAQP workspace's
failures, and that the steady-state tick allocates nothing.

**How equal.** From the same state the QP data (H, c, G, h, bounds) agree to 1e-13 relative
(round-off: the kernels sum in another order than numpy's BLAS). The commands agree to
:data:`EQUAL_RAD` = 5e-9 rad and the commanded tip to :data:`EQUAL_M` = 5e-9 m, not 1e-12: the
QP is ill-conditioned by design (the redundant self-motion is held only by the posture weight,
:math:`w_p^2 = 10^{-8}`, and active fixture rows meet at small angles), so it amplifies a
round-off of 1e-16 in its data by up to ~1e6-1e8, mostly along the self-motion, which does not
move the blade (measured: up to 2e-10 rad and 1.5e-10 m on random states, 1.2e-11 rad along 9000
ticks of the default cut). 1e-9 m is 1 nm. One random state found since (seed 2319, a far target
whose step ends on the trust region) gives 2.7e-9 rad and 1.1e-9 m, the hot-started and the cold
DAQP solve stopping at their primal tolerance on different active sets: the bounds are 5e-9.
"""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from path_scenes import path_plan_around_blade
from scenes import plan_around_blade, random_configuration, random_target

from usoctl.control.backends import make_backend
from usoctl.control.compiled import CompiledTick, kernels
from usoctl.control.controller import MIN_TRUST, VERIFY_TOLERANCE, DiffIKController, StepStatus
from usoctl.control.virtual_fixtures import DepthFloor, Fixture
from usoctl.errors import SolverError
from usoctl.geometry.path import new_pose_key, pose_buffer_size
from usoctl.motion import Phase
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut, fixtures_for_plan

DT = 1e-3
S_CURVE = Path(__file__).resolve().parent.parent / "constraints" / "sacral_s_curve.toml"
EQUAL_RAD = 5e-9  # [rad] (module docstring)
EQUAL_M = 5e-9  # [m] the commanded tip position
PROPERTY = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def pair(robot, limits, fixtures):
    """The same controller twice: compiled and reference."""
    made = []
    for backend in ("compiled", "daqp"):
        ctrl = DiffIKController(
            robot, fixtures, limits, DT, robot.cell.home, backend=make_backend(backend)
        )
        made.append(ctrl)
    assert made[0].tick_path == "compiled" and made[1].tick_path == "reference"
    return made


@PROPERTY
@given(
    angle=st.floats(0.0, 3.14159),
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 1e-3),
    translation=st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    tiny=st.booleans(),
)
def test_se3_log_and_its_jacobian_equal_pinocchios(angle, axis, translation, tiny):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    pose = pin.SE3(pin.exp3(axis * (angle * 1e-7 if tiny else angle)), np.asarray(translation))
    R, p = pose.rotation.copy(), pose.translation.copy()
    twist, w, jl, c = np.zeros(6), np.zeros(3), np.zeros((6, 6)), np.zeros((3, 3))
    kernels.log6(R, p, twist, w)
    kernels.jlog6(R, p, jl, w, c)
    # Near pi the angle from the trace is ill-conditioned (d acos / dx = -1 / sin): both
    # implementations are then only as exact as 1e-16 / sin(angle).
    tol = 1e-12 if angle <= 3.0 else 1e-9
    np.testing.assert_allclose(twist, pin.log6(pose).vector, rtol=0, atol=tol)
    np.testing.assert_allclose(jl, pin.Jlog6(pose), rtol=0, atol=10 * tol)


def test_log_of_a_rotation_whose_trace_rounds_above_three_is_finite():
    # A product of rotations can have trace 3 + 1 ulp: the expansion must stay real.
    R = np.eye(3) + np.array([[2e-16, 1.2e-12, 3e-14], [-1.2e-12, 2e-16, 1e-13], [0, 0, 2e-16]])
    w = np.zeros(3)
    assert np.trace(R) > 3.0
    theta = kernels.log3(R, w)
    assert np.isfinite(theta) and np.all(np.isfinite(w))


@PROPERTY
@given(
    seed=st.integers(0, 2**31 - 1),
    armed=st.booleans(),
    far=st.booleans(),
    deflected=st.booleans(),
)
# An H entry of 2.6e-3 that the two ticks sum to within 1.1e-14 (round-off of entries ~1.6).
@example(seed=10659284, armed=True, far=True, deflected=True)
@example(seed=2319, armed=True, far=True, deflected=False)  # 2.7e-9 rad (module docstring)
def test_compiled_step_equals_the_reference_on_random_states(
    robot, limits, default_plan, seed, armed, far, deflected
):
    rng = np.random.default_rng(seed)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    compare_on_random_targets(robot, limits, plan, q, rng, armed, far, deflected)


@PROPERTY
@given(
    seed=st.integers(0, 2**31 - 1),
    armed=st.booleans(),
    far=st.booleans(),
    deflected=st.booleans(),
)
def test_compiled_step_equals_the_reference_along_a_curved_path(
    robot, limits, default_plan, seed, armed, far, deflected
):
    # Every fixture along an arc (keep-out, tube, local floor, path orientation): the path's
    # coordinates and gradients in the kernels, the tip's moving frame in the orientation rows.
    rng = np.random.default_rng(seed)
    q = random_configuration(robot, rng)
    plan = path_plan_around_blade(default_plan, robot, q, rng)
    compare_on_random_targets(robot, limits, plan, q, rng, armed, far, deflected)


def compare_on_random_targets(robot, limits, plan, q, rng, armed, far, deflected) -> None:
    """Compiled and reference controllers of ``plan`` step from the same states toward random
    targets: the same QP data, statuses, commands and margins."""
    compiled, reference = pair(robot, limits, fixtures_for_plan(plan, robot.tool))
    deflection = rng.normal(size=3) * 2e-5 if deflected else np.zeros(3)
    state = robot.state(q)
    commands = [np.zeros(robot.nq), np.zeros(robot.nq)]
    for _ in range(12):
        # Both step from the same state (the reference's last command).
        target = random_target(
            state.pose(), rng, reach=0.03 if far else 0.001, angle=0.4 if far else 0.01
        )
        statuses = []
        for ctrl, q_next in zip((compiled, reference), commands, strict=True):
            ctrl.armed = armed
            ctrl.deflection[:] = deflection
            statuses.append(ctrl.update(state, target, q_next))
        assert statuses[0] == statuses[1]
        for name in ("H", "c", "G", "h", "lb", "ub"):
            a, b = getattr(compiled.qp, name), getattr(reference.qp, name)
            m = compiled.qp.active_rows if name in ("G", "h") else len(a)
            # Round-off: 1e-13 of the largest entry (the products sum in another order).
            scale = max(1.0, float(np.abs(b[:m]).max(initial=0.0)))
            np.testing.assert_allclose(a[:m], b[:m], rtol=1e-13, atol=1e-13 * scale, err_msg=name)
        np.testing.assert_allclose(commands[0], commands[1], rtol=0, atol=EQUAL_RAD)
        tips = [robot.tip_pose(c)[:3, 3] for c in commands]
        np.testing.assert_allclose(tips[0], tips[1], rtol=0, atol=EQUAL_M)
        np.testing.assert_allclose(
            # [m or sin]: the orientation rows move with the joints' self-motion difference
            compiled.last_margins,
            reference.last_margins,
            rtol=0,
            atol=EQUAL_RAD,
        )
        assert compiled.trust == pytest.approx(reference.trust, rel=1e-6, abs=1e-15)
        compiled.trust = reference.trust
        robot.update(commands[1], state)


def run_both(plan, ticks: int | None = None) -> tuple[float, float, int]:
    """Both ticks along a cut, each on its own commands; the largest joint difference [rad]
    and tip position difference [m] of the commands, and the number of ticks."""
    setups = [build_cut(plan, backend=b) for b in ("compiled", "daqp")]
    robot = setups[0].robot
    states = [s.robot.state(s.cell.home) for s in setups]
    commands = [np.zeros(robot.nq), np.zeros(robot.nq)]
    targets = [np.eye(4), np.eye(4)]
    dt = setups[0].controller.dt
    n = ticks or int(np.ceil(setups[0].program.duration / dt))
    worst, worst_tip = 0.0, 0.0
    for k in range(n):
        for s, state, q_next, target in zip(setups, states, commands, targets, strict=True):
            phase, _ = s.program.sample((k + 1) * dt, target)
            if phase >= Phase.INSERT:
                s.controller.armed = True
            s.controller.update(state, target, q_next)
            s.robot.update(q_next, state)
        worst = max(worst, float(np.abs(commands[0] - commands[1]).max()))
        worst_tip = max(worst_tip, float(np.abs(states[0].position - states[1].position).max()))
    return worst, worst_tip, n


@pytest.mark.slow
def test_compiled_and_reference_command_the_same_curved_cut():
    # The S-curve on the sacrum patch: the approach (nonlinear checks, keep-out modes), the
    # insertion along the local normal and the first second of the cut along the path (the
    # reference tick makes it slow: 20 s here; the random states above run in the default set).
    worst, worst_tip, n = run_both(load_plan(S_CURVE), ticks=12000)
    assert worst <= EQUAL_RAD, f"largest difference {worst:.3e} rad over {n} ticks"
    assert worst_tip <= EQUAL_M, f"largest tip difference {worst_tip:.3e} m over {n} ticks"


def test_compiled_and_reference_command_the_same_cut(tmp_path):
    # The approach (large steps: the nonlinear check), the insertion and the first millimetres
    # of the cut (Taylor-proven steps), keep-out mode switches included.
    worst, worst_tip, n = run_both(load_plan(), ticks=9000)
    assert worst <= EQUAL_RAD, f"largest difference {worst:.3e} rad over {n} ticks"
    assert worst_tip <= EQUAL_M, f"largest tip difference {worst_tip:.3e} m over {n} ticks"


@pytest.mark.slow
def test_compiled_and_reference_command_the_same_whole_default_cut():
    worst, worst_tip, n = run_both(load_plan())
    assert worst <= EQUAL_RAD, f"largest difference {worst:.3e} rad over {n} ticks"
    assert worst_tip <= EQUAL_M, f"largest tip difference {worst_tip:.3e} m over {n} ticks"


def test_a_pass_floor_change_reaches_the_compiled_tables(robot, limits, default_plan):
    rng = np.random.default_rng(5)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    fixtures = fixtures_for_plan(plan, robot.tool)
    compiled, reference = pair(robot, limits, fixtures)
    floor = next(f for f in fixtures if isinstance(f, DepthFloor))
    floor.set_floor_depth(floor.floor_depth * 0.5)  # after both controllers were built
    for ctrl in (compiled, reference):
        ctrl.armed = True
    state = robot.state(q)
    target = random_target(state.pose(), rng, reach=0.02, angle=0.1)
    q_c, q_r = np.zeros(7), np.zeros(7)
    compiled.update(state, target, q_c)
    reference.update(state, target, q_r)
    np.testing.assert_allclose(q_c, q_r, rtol=0, atol=EQUAL_RAD)
    np.testing.assert_allclose(compiled.qp.h, reference.qp.h, rtol=0, atol=1e-15)


class Sphere(Fixture):
    """A fixture the kernel does not know: the tip inside a ball."""

    name = "sphere"
    rows = 1

    def __init__(self, centre: np.ndarray, radius: float):
        self.centre, self.radius = centre, radius

    def margins(self, state):
        return np.array([self.radius - np.linalg.norm(state.position - self.centre)])

    def evaluate(self, state, margins, gradient):
        d = state.position - self.centre
        margins[0] = self.radius - np.linalg.norm(d)
        gradient[0] = -(d / np.linalg.norm(d)) @ state.jacobian[:3]


def test_a_fixture_the_kernel_does_not_compile_runs_the_reference_tick(robot, limits):
    state = robot.state(robot.cell.home)
    sphere = Sphere(state.position + np.array([0.001, 0, 0]), 0.01)
    ctrl = DiffIKController(robot, [sphere], limits, DT, robot.cell.home)
    assert ctrl.tick_path == "reference"
    assert "sphere" in ctrl.tick_note and "not compiled" in ctrl.tick_note
    ctrl.armed = True
    q_next = np.zeros(7)
    assert ctrl.update(state, state.pose(), q_next) == StepStatus.OK


def test_a_failed_solve_in_the_workspace_is_a_solver_error_and_the_next_solve_recovers(
    robot, limits, default_plan
):
    rng = np.random.default_rng(2)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    ctrl, _ = pair(robot, limits, fixtures_for_plan(plan, robot.tool))
    ctrl.armed = True
    state = robot.state(q)
    outside = state.copy()
    outside.q[:] = limits.upper + 0.2  # far past the limits: the bounds cross
    with pytest.raises(SolverError, match=r"exit flag -1.*bounds of joint A") as failure:
        ctrl.update(outside, state.pose(), np.zeros(7))
    assert "H" in failure.value.problem
    # The next solve is the reference tick's from the same state (no stale working set).
    reference = pair(robot, limits, ctrl.fixtures)[1]
    reference.armed = True
    reference.trust = ctrl.trust
    q_next, q_reference = np.zeros(7), np.zeros(7)
    assert ctrl.update(state, state.pose(), q_next) == StepStatus.OK
    reference.update(state, state.pose(), q_reference)
    np.testing.assert_allclose(q_next, q_reference, rtol=0, atol=EQUAL_RAD)


@pytest.mark.parametrize("plan_file", [None, S_CURVE], ids=["line", "s_curve"])
def test_the_steady_state_tick_allocates_nothing(robot, limits, plan_file):
    # Run alone, 1000 ticks retain 0 B (measured); under pytest numba's dispatcher keeps a
    # few one-off blocks (~2 KB in all, not per tick). So: no growth per tick, measured over
    # two windows: a tick that kept even one float (24 B) would keep 24 KB over 1000 ticks.
    setup = build_cut(load_plan(plan_file))
    ctrl, program = setup.controller, setup.program
    assert ctrl.tick_path == "compiled"
    state = setup.robot.state(setup.cell.home)
    q_next, target = np.zeros(7), np.eye(4)
    dt = ctrl.dt
    insert = next(seg for seg in program.segments if seg.phase is Phase.INSERT)
    start = int(np.ceil(insert.t0 / dt)) + 500  # armed, inserting
    for k in range(start):
        phase, _ = program.sample((k + 1) * dt, target)
        ctrl.armed = ctrl.armed or phase >= Phase.INSERT
        ctrl.update(state, target, q_next)
        setup.robot.update(q_next, state)

    def ticks(first: int, count: int) -> None:
        for k in range(first, first + count):
            program.sample((k + 1) * dt, target)
            ctrl.update(state, target, q_next)
            setup.robot.update(q_next, state)

    def retained(before, after) -> int:
        return sum(
            s.size_diff
            for s in after.compare_to(before, "traceback")
            if s.size_diff > 0 and "tracemalloc.py" not in "".join(s.traceback.format())
        )

    gc.collect()
    gc.disable()
    tracemalloc.start(8)
    try:
        ticks(start, 100)
        first = tracemalloc.take_snapshot()
        ticks(start + 100, 1000)
        second = tracemalloc.take_snapshot()
        ticks(start + 1100, 1000)
        third = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
        gc.enable()
    assert retained(first, second) <= 4096
    assert retained(second, third) <= 4096


@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from([0, 1]), curved=st.booleans())
def test_the_supervisors_compiled_minima_equal_the_reference_set(
    robot, default_plan, seed, mode, curved
):
    # The supervisor checks each command with its own evaluation of every fixture: compiled
    # (CompiledMinima, its own tables; along a path too) when it can, the reference
    # FixtureSet otherwise.
    from usoctl.control.compiled import CompiledMinima, fixture_minima
    from usoctl.control.virtual_fixtures import BoneKeepOut, FixtureSet

    rng = np.random.default_rng(seed)
    q = random_configuration(robot, rng)
    around = path_plan_around_blade if curved else plan_around_blade
    plan = around(default_plan, robot, q, rng)
    fixtures = fixtures_for_plan(plan, robot.tool)
    compiled, reference = fixture_minima(fixtures, robot.nq), FixtureSet(fixtures, robot.nq)
    assert isinstance(compiled, CompiledMinima)
    keep_out = next(f for f in fixtures if isinstance(f, BoneKeepOut))
    keep_out.mode = mode
    for _ in range(10):
        state = robot.state(q + rng.normal(size=7) * 0.01)
        out_c, out_r = np.zeros(len(fixtures)), np.zeros(len(fixtures))
        compiled.minima(state, out_c)
        reference.minima(state, out_r)
        np.testing.assert_allclose(out_c, out_r, rtol=0, atol=1e-14)


def test_the_supervisor_checks_a_curved_plan_with_the_reference_set(robot, limits):
    from usoctl.control.virtual_fixtures import FixtureSet
    from usoctl.safety.supervisor import Supervisor

    state = robot.state(robot.cell.home)
    sphere = Sphere(state.position, 0.01)
    supervisor = Supervisor(robot, limits, [sphere], DT)
    assert isinstance(supervisor._set, FixtureSet)


@pytest.mark.parametrize("c_workspace", [True, False], ids=["daqp_c", "daqp_model"])
def test_the_path_buffer_reuses_a_query_only_for_the_same_pose_bit_for_bit(c_workspace):
    # The accepted trial's query is reused by the next tick's build when (and only when) the
    # pose and the deflection are the same to the bit: a run reusing it commands exactly what
    # a run locating anew every tick commands, along the S-curve's approach, insertion and cut.
    # (With DAQP's C workspace the step kernel compares the pose key itself; with daqp.Model
    # the tick's query call does.)
    plan = load_plan(S_CURVE)
    setups = [build_cut(plan, backend="compiled") for _ in range(2)]
    for s in setups:
        ctrl = s.controller
        ctrl._compiled = CompiledTick(ctrl, VERIFY_TOLERANCE, MIN_TRUST, c_workspace=c_workspace)
        assert ctrl._compiled.solver == ("daqp-c" if c_workspace else "daqp.Model")
    buffered, fresh = (s.controller._compiled.paths for s in setups)
    fresh_tick = setups[1].controller._compiled
    prepare = fresh_tick._prepare

    def forgetting(state, target, locate=True):
        fresh.located[:] = np.nan  # forget the last pose: every tick locates anew
        prepare(state, target, locate)

    fresh_tick._prepare = forgetting
    states = [s.robot.state(s.cell.home) for s in setups]
    commands = [np.zeros(s.robot.nq) for s in setups]
    targets = [np.eye(4), np.eye(4)]
    dt = setups[0].controller.dt
    queries = {id(buffered): 0, id(fresh): 0}

    def counting(paths):
        locate = paths.locate

        def counted(position, rotation, deflection):
            fresh_query = locate(position, rotation, deflection)
            queries[id(paths)] += fresh_query
            return fresh_query

        paths.locate = counted

    counting(buffered)
    counting(fresh)
    ticks = 9000
    for k in range(ticks):
        for s, state, q_next, target in zip(setups, states, commands, targets, strict=True):
            phase, _ = s.program.sample((k + 1) * dt, target)
            s.controller.armed = s.controller.armed or phase >= Phase.INSERT
            s.controller.update(state, target, q_next)
            s.robot.update(q_next, state)
        assert np.array_equal(commands[0], commands[1]), f"tick {k}"
    # The fresh run locates twice a tick (the state and the trial), the reusing run once.
    assert queries[id(fresh)] > 2 * ticks - 100
    assert queries[id(buffered)] < ticks + 100
    # A pose one bit away is located anew.
    path = plan.path
    key = new_pose_key()
    points = np.zeros((1, 3))
    buf = np.zeros(pose_buffer_size(1, 1))
    position, rotation, zero = np.array([0.1, 0.2, 0.3]), np.eye(3), np.zeros(3)
    assert path.locate_buffered(points, (position, rotation, zero), key, buf, 1)
    assert not path.locate_buffered(points, (position, rotation, zero), key, buf, 1)
    moved = np.nextafter(position, 1.0)
    assert path.locate_buffered(points, (moved, rotation, zero), key, buf, 1)
    assert path.locate_buffered(points, (moved, rotation, zero + 1e-9), key, buf, 1)
    assert not path.locate_buffered(points, (moved, rotation, zero + 1e-9), key, buf, 1)
    transform = np.eye(4)
    transform[:3, 3] = moved + 1e-9
    assert not path.locate_buffered(points, transform, key, buf, 1)  # the same pose again
    transform[0, 1] = 1e-300
    assert path.locate_buffered(points, transform, key, buf, 1)


@pytest.mark.parametrize("backend", ["compiled", "daqp"])
@pytest.mark.parametrize("plan_path", [None, S_CURVE], ids=["line", "s_curve"])
def test_the_next_state_the_controller_fills_is_the_kinematics_of_its_command(
    backend, plan_path, monkeypatch
):
    # The engine asks the controller for the blade state at its command (the compiled tick
    # takes it from the trial it accepted). Two controllers along the same cut, one filling the
    # next state and one not: the same commands bit for bit, and the state filled equals the
    # robot's own kinematics at the command, bit for bit, on checked and proven steps alike.
    checks = []
    check_trial = kernels.check_trial

    def counted(*args):
        checks.append(1)
        return check_trial(*args)

    monkeypatch.setattr(kernels, "check_trial", counted)
    plan = load_plan(plan_path) if plan_path else load_plan()
    setups = [build_cut(plan, backend=backend) for _ in range(2)]
    robot = setups[0].robot
    states = [s.robot.state(s.cell.home) for s in setups]
    filled, expected = robot.new_state(), robot.new_state()
    commands = [np.zeros(robot.nq), np.zeros(robot.nq)]
    target = np.eye(4)
    dt = setups[0].controller.dt
    insertion = next(s for s in setups[0].program.segments if s.phase == Phase.INSERT)
    statuses = set()
    for k in range(int(np.ceil(insertion.t0 / dt)) + 600):
        phase, _ = setups[0].program.sample((k + 1) * dt, target)
        for s in setups:
            s.controller.armed = phase >= Phase.INSERT
        statuses.add(setups[0].controller.update(states[0], target, commands[0], filled))
        setups[1].controller.update(states[1], target, commands[1])
        assert np.array_equal(commands[0], commands[1]), f"tick {k}"
        robot.update(commands[1], expected)
        for name in ("q", "position", "rotation", "jacobian"):
            assert np.array_equal(getattr(filled, name), getattr(expected, name)), (k, name)
        states[0], filled = filled, states[0]
        robot.update(commands[1], states[1])
    if backend == "compiled":
        assert setups[0].controller.tick_path == "compiled"
        assert len(checks) > 100  # the nonlinear check ran (the approach's large steps)
    assert StepStatus.OK in statuses


def test_on_a_path_the_target_is_located_only_when_both_keep_out_modes_hold(monkeypatch):
    # The target's lowest vertex decides the keep-out's mode only when both modes hold at the
    # current state: the compiled tick locates it only then, or where they held at the last
    # tick (not in the slot), and its modes are the reference keep-out's (BoneKeepOut.prepare,
    # which locates the target every time), tick by tick, from the approach into the cut.
    from usoctl.control.compiled.tick import CompiledTick

    calls = []
    located = CompiledTick._target_above

    def counted(self, target):
        calls.append(1)
        return located(self, target)

    monkeypatch.setattr(CompiledTick, "_target_above", counted)
    setup = build_cut(load_plan(S_CURVE))
    ctrl, robot = setup.controller, setup.robot
    assert ctrl.tick_path == "compiled"
    keep_out = ctrl._compiled.layout.keep_out
    state, q_next, target = robot.state(setup.cell.home), np.zeros(robot.nq), np.eye(4)
    insertion = next(s for s in setup.program.segments if s.phase == Phase.INSERT)
    ticks = int(np.ceil(insertion.t0 / ctrl.dt)) + 3000
    modes = []
    for k in range(ticks):
        phase, _ = setup.program.sample((k + 1) * ctrl.dt, target)
        ctrl.armed = phase >= Phase.INSERT
        keep_out.prepare(state, target)  # the reference choice at this state and target
        expected = keep_out.mode
        ctrl.update(state, target, q_next)
        if ctrl.armed:
            assert keep_out.mode == expected, f"tick {k}"
            modes.append(expected)
        robot.update(q_next, state)
    assert keep_out.SLOT in modes and keep_out.ABOVE in modes
    assert 0 < len(calls) < ticks - 2000  # located above the path, not in the slot


@pytest.mark.parametrize("plan_file", [None, S_CURVE], ids=["line", "s_curve"])
def test_the_c_workspace_tick_commands_what_the_daqp_model_tick_commands(plan_file):
    # DAQP's C workspace, called from the one compiled step (kernels.step), and daqp.Model's
    # workspace between the build and finish kernels: the same C calls on the same data, so
    # the same commands bit for bit, from the approach through the insertion into the cut.
    setups = [build_cut(load_plan(plan_file)) for _ in range(2)]
    if setups[0].controller._compiled.solver != "daqp-c":
        pytest.skip("no struct layout for this DAQP version: the tick runs daqp.Model only")
    model = setups[1].controller
    model._compiled = CompiledTick(model, VERIFY_TOLERANCE, MIN_TRUST, c_workspace=False)
    assert model._compiled.solver == "daqp.Model"
    states = [s.robot.state(s.cell.home) for s in setups]
    commands = [np.zeros(s.robot.nq) for s in setups]
    targets = [np.eye(4), np.eye(4)]
    insertion = next(seg for seg in setups[0].program.segments if seg.phase == Phase.INSERT)
    dt = model.dt
    ticks = int(np.ceil(insertion.t0 / dt)) + 4000
    statuses = []
    for k in range(ticks):
        for s, state, q_next, target in zip(setups, states, commands, targets, strict=True):
            phase, _ = s.program.sample((k + 1) * dt, target)
            s.controller.armed = phase >= Phase.INSERT
            statuses.append(s.controller.update(state, target, q_next))
            s.robot.update(q_next, state)
        assert np.array_equal(commands[0], commands[1]), f"tick {k}"
        assert statuses[-1] == statuses[-2]
    assert setups[0].controller.armed


def test_a_compiled_step_that_ends_without_a_step_commands_nothing(monkeypatch):
    # The step kernel asks for a path query at most once a tick; should it end without a step
    # all the same (a status the tick does not know), the tick raises and leaves the command.
    setup = build_cut(load_plan(S_CURVE))
    tick = setup.controller._compiled
    if tick.workspace is None:
        pytest.skip("no struct layout for this DAQP version: the tick runs daqp.Model only")
    monkeypatch.setattr(
        tick, "_step_kernel", lambda state, target, q_next: (-1, kernels.NEEDS_LOCATE)
    )
    state = setup.robot.state(setup.cell.home)
    q_next = np.full(setup.robot.nq, 7.0)
    with pytest.raises(SolverError, match="without a step"):
        setup.controller.update(state, state.pose(), q_next)
    assert np.all(q_next == 7.0)
