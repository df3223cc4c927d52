"""Deflection compensation (usoctl.estimation.compensation) against the elastic plant."""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.errors import ConfigError
from usoctl.estimation.compensation import DeflectionCompensator
from usoctl.model.kinematics import RobotModel
from usoctl.model.tool import load_tool
from usoctl.sim import resolve_bench_cell
from usoctl.sim.elastic_plant import ElasticPlant


@pytest.fixture(scope="module")
def setup():
    bench = resolve_bench_cell("default")
    robot = RobotModel.load(bench.cell, load_tool(bench.cell.tool))
    return bench, robot


def test_estimate_is_exact_with_the_true_stiffness(setup):
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    k = bench.joints.stiffness
    F = np.array([1.0, -0.5, 0.7])
    comp = DeflectionCompensator(robot, k, damping=0.0)
    dx = comp.estimate(state, -J.T @ F)
    np.testing.assert_allclose(comp.force, F, atol=1e-9)
    np.testing.assert_allclose(dx, J @ ((J.T @ F) / k), atol=1e-12)


def test_filter_and_no_torques(setup):
    bench, robot = setup

    class NoTorque:
        def deflecting_torque(self, out):
            return False

        def external_torque(self, out):
            return False

    comp = DeflectionCompensator(robot, bench.joints.stiffness, dt=5e-3, filter_time=20e-3)
    defl = np.full(3, 1e-5)
    comp.update(robot.state(bench.cell.home), bench.cell.home, NoTorque(), defl)
    np.testing.assert_array_equal(defl, 1e-5)
    assert comp.alpha == pytest.approx(5e-3 / 25e-3)
    with pytest.raises(ValueError):
        DeflectionCompensator(robot, -bench.joints.stiffness)


@pytest.mark.parametrize(("cell", "bound"), [("default", 0.1), ("stress", 0.2)])
def test_compensated_true_tip_error_below_10_percent(setup, cell, bound):
    """Known static tip force, true stiffness drawn +-20 % (stress: +-40 %) from the nominal one
    the compensator knows: the compensated true tip error is below 10 % of the uncompensated
    one (stress cell: measured 11.9 % for seed 11, bound 20 %: an estimate, not an identity)."""
    bench, robot = setup
    bench = resolve_bench_cell(cell)
    q0 = bench.cell.home
    target = robot.state(q0).position
    F = np.array([1.0, -0.8, 0.5]) * (4.0 if cell == "stress" else 1.0)
    # The estimate's accuracy in free air: the hard limit below the floor (the cell's
    # max_compensation_mm, the default clamp) is not what is tested here.
    comp = DeflectionCompensator(
        robot, bench.joints.stiffness, dt=bench.fri.period, max_deflection=2e-3
    )
    errors = {}
    for compensate in (False, True):
        plant = ElasticPlant(bench, robot.tool, None, seed=11)
        plant.start(q0)
        plant.extra_force[:] = F
        q = q0.copy()
        defl = np.zeros(3)
        for _ in range(12):  # command, settle, re-estimate (the static fixed point)
            for _ in range(200):
                plant.command(q, bench.fri.period)
            if not compensate:
                continue
            state = robot.state(q)
            comp.update(state, plant.measured(np.zeros(7)), plant, defl)
            # Move the command so that (commanded tip + deflection) is on the target:
            # one Gauss-Newton step on the position (what the QP task does per tick).
            err = target - (state.position + defl)
            q = q + np.linalg.pinv(state.jacobian[:3]) @ err
        errors[compensate] = np.linalg.norm(plant.true_tip()[:3, 3] - target)
    assert errors[False] > 5e-5
    assert errors[True] < bound * errors[False], errors


def test_the_estimate_is_clamped_to_the_cells_limit_and_counted(setup):
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    comp = DeflectionCompensator(robot, bench.joints.stiffness, damping=0.0)
    assert comp.max_deflection == pytest.approx(2.5e-4)  # the cell's max_compensation_mm
    small = comp.estimate(state, -J.T @ np.array([0.0, 0.0, 0.1])).copy()
    assert np.linalg.norm(small) < 2.5e-4 and comp.clamped_ticks == 0
    big = comp.estimate(state, -J.T @ np.array([0.0, 0.0, 200.0]))
    assert np.linalg.norm(big) == pytest.approx(2.5e-4, rel=1e-12)
    assert comp.clamped_ticks == 1
    with pytest.raises(ConfigError, match="max_deflection"):
        DeflectionCompensator(robot, bench.joints.stiffness, max_deflection=-1.0)


class _Torques:
    """A robot reporting given external torques and, optionally, the springs' own torque."""

    def __init__(self, external, springs=None):
        self.external, self.springs = external, springs

    def deflecting_torque(self, out):
        if self.springs is None:
            return False
        out[:] = self.springs
        return True

    def external_torque(self, out):
        out[:] = self.external
        return True


def test_the_supervisor_gets_the_estimate_unclamped(setup):
    """A force whose deflection is beyond the commanded blade's limit: the command's shift is
    clamped to it, the supervisor's blade offset is not (it must see how far the blade is)."""
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    k = bench.joints.stiffness
    force = np.array([0.0, 0.0, 200.0])
    comp = DeflectionCompensator(robot, k, damping=0.0)
    deflection = np.zeros(3)
    comp.update(state, state.q, _Torques(-J.T @ force), deflection)
    assert np.linalg.norm(deflection) == pytest.approx(comp.max_deflection, rel=1e-12)
    np.testing.assert_allclose(comp.blade_offset, J @ ((J.T @ force) / k), rtol=1e-9)
    assert np.linalg.norm(comp.blade_offset) > 10 * comp.max_deflection
    assert comp.report()["supervised_with"] == "external"


def test_with_the_springs_torque_the_supervisor_gets_the_deflection_as_it_is(setup):
    """The springs' own torque (an arm ringing: not the external torques' static picture): the
    supervisor's offset is -J K^-1 tau_springs, the command's shift still the external one."""
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    k = bench.joints.stiffness
    external = -J.T @ np.array([1.0, 0.0, 2.0])
    springs = np.linspace(-3.0, 3.0, 7)
    comp = DeflectionCompensator(robot, k, damping=0.0)
    deflection = np.zeros(3)
    comp.update(state, state.q, _Torques(external, springs), deflection)
    np.testing.assert_allclose(comp.blade_offset, -J @ (springs / k), rtol=1e-12)
    np.testing.assert_allclose(deflection, comp.estimate(state, external), rtol=1e-12)
    assert comp.dynamic and comp.report()["supervised_with"] == "springs"
    comp.reset()
    assert not comp.blade_offset.any() and not comp.dynamic


ALONG, NORMAL = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])


def _line_compensator(bench, robot, dt: float = 5e-3, **kwargs) -> DeflectionCompensator:
    """A compensator for a straight cut along x with the floor normal z (no damping of the
    pseudo-inverse, no speed filter), ``kwargs`` added."""
    return DeflectionCompensator(
        robot,
        bench.joints.stiffness,
        dt=dt,
        damping=0.0,
        floor_normal=NORMAL,
        cut_direction=ALONG,
        speed_filter=0.0,
        **kwargs,
    )


def test_no_shift_along_the_cut_and_a_retract_ramps_the_shift_out(setup):
    """With the cut's direction and the floor's normal: the shift is that of the force less its
    part across the kerf, with no component along the cut; while the guarded blade (the
    commanded tip shifted by its shift: the planned motion) rises faster than ``leave_speed``
    the shift ramps out at ``max_rate`` per tick, and back in once it goes down again."""
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    along, normal = ALONG, NORMAL
    dt, max_rate = 5e-3, 2e-3
    comp = _line_compensator(bench, robot, dt, max_rate=max_rate)
    driver = _Torques(-J.T @ np.array([3.0, 1.0, 2.0]))  # drag, sideways, push-out
    deflection = np.zeros(3)
    # The force without its sideways (across the kerf: normal x along = y) part.
    full = comp.estimate(state, -J.T @ np.array([3.0, 0.0, 2.0])).copy()
    full -= (full @ along) * along
    with_across = comp.estimate(state, driver.external)
    assert np.linalg.norm(with_across - (with_across @ along) * along - full) > 1e-5
    p0 = state.position.copy()
    for _ in range(5):  # cutting: the command at the same height
        comp.update(state, state.q, driver, deflection)
    assert abs(deflection @ along) < 1e-15
    np.testing.assert_allclose(deflection, full, rtol=1e-12, atol=1e-15)
    norms = []
    for k in range(1, 200):  # retracting at 5 mm/s: the commanded tip is the target less the shift
        state.position[:] = p0 + normal * 5e-3 * dt * k - deflection
        comp.update(state, state.q, driver, deflection)
        norms.append(float(np.linalg.norm(deflection)))
    steps = -np.diff([np.linalg.norm(full), *norms])
    assert norms[-1] == 0.0 and comp.leave == 0.0
    assert steps.max() <= max_rate * dt * 1.0001  # ramped, never a jump
    top = p0 + normal * 5e-3 * dt * 199
    for k in range(1, 400):  # down again: back in
        state.position[:] = top - normal * 1e-3 * dt * k - deflection
        comp.update(state, state.q, driver, deflection)
    np.testing.assert_allclose(deflection, full, rtol=1e-12, atol=1e-15)


def test_a_shift_that_shrinks_mid_cut_is_not_a_retract(setup):
    """A force drop mid-cut shrinks the shift's push-out at once and raises the commanded tip
    (faster than ``leave_speed``), while the guarded blade stays at the planned depth: the
    shift follows the force and is not ramped out. (Taken for a retract, the ramp raised the
    command further and the stress bench cell's shift collapsed mid-cut.)"""
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    along, normal, dt = ALONG, NORMAL, 5e-3
    comp = _line_compensator(bench, robot, dt)
    strong = _Torques(-J.T @ np.array([-30.0, 0.0, 30.0]))
    weak = _Torques(-J.T @ np.array([-3.0, 0.0, 3.0]))
    deflection = np.zeros(3)
    p0 = state.position.copy()
    for k in range(40):  # the force drops at tick 20; the command is the target less its shift
        state.position[:] = p0 - deflection
        comp.update(state, state.q, strong if k < 20 else weak, deflection)
    rise = 0.9 * float(comp.estimate(state, strong.external) @ normal)
    assert rise / dt > 10 * comp.leave_speed  # the commanded tip rose that fast
    assert comp.leave == 1.0
    expected = comp.estimate(state, weak.external).copy()
    expected -= (expected @ along) * along
    np.testing.assert_allclose(deflection, expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"floor_normal": np.array([0.0, 0.0, 2.0])},
        {"floor_normal": np.zeros(2)},
        {"cut_direction": np.array([1.0, 1.0, 0.0])},
        {"floor_normal": np.array([0.0, 0.0, 1.0]), "leave_speed": 0.0},
        {"floor_normal": np.array([0.0, 0.0, 1.0]), "max_rate": -1.0},
    ],
)
def test_bad_retract_settings_are_refused(setup, kwargs):
    bench, robot = setup
    with pytest.raises(ConfigError):
        DeflectionCompensator(robot, bench.joints.stiffness, **kwargs)


def test_a_force_drop_is_followed_fast_a_spike_slowly(setup):
    """With ``release_filter``: the shift's normal component is the lower of the slow and the
    fast low-pass. A push-out force that drops is followed at the fast pace (the command rises
    before the blade sinks), one that jumps up at the slow pace (a spike does not push the
    command down at once); the in-plane part follows the slow filter either way."""
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    normal = np.array([0.0, 0.0, 1.0])
    dt, slow, fast = 5e-3, 0.1, 0.02

    def run(f0, f1, ticks=10, release=fast):
        comp = DeflectionCompensator(
            robot,
            bench.joints.stiffness,
            dt=dt,
            filter_time=slow,
            damping=0.0,
            floor_normal=normal,
            release_filter=release,
        )
        deflection = np.zeros(3)
        for _ in range(400):  # settled on f0
            comp.update(state, state.q, _Torques(-J.T @ f0), deflection)
        for _ in range(ticks):
            comp.update(state, state.q, _Torques(-J.T @ f1), deflection)
        return deflection.copy(), comp

    before = np.array([0.5, 0.2, 3.0])
    after = np.array([0.5, 0.2, 1.0])
    d_fast, comp = run(before, after)
    d_slow, _ = run(before, after, release=None)
    target = comp.estimate(state, -J.T @ after) @ normal
    start = comp.estimate(state, -J.T @ before) @ normal
    # 10 ticks = 50 ms: the fast filter is 1 - e^(-2.5)-ish of the way, the slow one ~ 40 %.
    assert (d_fast @ normal - target) < 0.15 * (start - target)
    assert (d_slow @ normal - target) > 0.5 * (start - target)
    lateral = d_fast - (d_fast @ normal) * normal
    np.testing.assert_allclose(lateral, d_slow - (d_slow @ normal) * normal, rtol=1e-12)
    d_spike, _ = run(after, before)
    d_spike_slow, _ = run(after, before, release=None)
    np.testing.assert_allclose(d_spike, d_spike_slow, rtol=1e-12)
    with pytest.raises(ConfigError, match="release_filter"):
        DeflectionCompensator(robot, bench.joints.stiffness, filter_time=0.02, release_filter=0.05)


def test_with_a_servo_lag_term_a_retract_ramps_out_the_normal_part_only(setup):
    """With the servo lag term installed (the joints still: no offset of its own) the retract
    ramps out the shift's normal component and keeps its in-plane part."""
    from usoctl.estimation.servo_lag import ServoLag

    bench, robot = setup
    # Away from home, where the forces along the cut and the normal deflect the blade across
    # the kerf too (at home they do not): that part is the in-plane shift kept.
    state = robot.state(bench.cell.home + np.array([0.3, 0.2, -0.3, 0.2, 0.4, -0.3, 0.5]))
    J = state.jacobian[:3]
    along, normal, dt = ALONG, NORMAL, 5e-3
    comp = _line_compensator(
        bench, robot, dt, servo_lag=ServoLag(bench.servo.kp, bench.servo.zeta, dt)
    )
    driver = _Torques(-J.T @ np.array([3.0, 0.0, 2.0]))
    full = comp.estimate(state, driver.external).copy()
    full -= (full @ along) * along
    deflection = np.zeros(3)
    p0 = state.position.copy()
    for k in range(1, 200):  # retracting at 5 mm/s (the joints still: no lag offset)
        state.position[:] = p0 + normal * 5e-3 * dt * k - deflection
        comp.update(state, state.q, driver, deflection)
    assert comp.leave == 0.0
    # What is left of the normal part is the lag term's answer to the ramp itself (the model
    # sees the command's planned motion change with it): below 1e-8 m.
    assert abs(deflection @ normal) < 1e-8
    in_plane = full - (full @ normal) * normal
    assert np.linalg.norm(in_plane) > 1e-6
    np.testing.assert_allclose(deflection, in_plane, atol=1e-8)


def test_along_a_curved_path_the_shift_loses_its_part_along_the_local_tangent(setup):
    """With a curved ``cut_path`` the directions follow the commanded tip: at each point of an
    arc the shift has no component along the path's tangent at the tip's foot (the constant
    entry direction would leave one), and the retract ramp measures the rise along the local
    normal."""
    from usoctl.geometry import PlaneSurface, build_path

    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    centre, radius = state.position + np.array([0.0, -0.06, -0.01]), 0.06
    angles = np.linspace(-0.6, 0.6, 25)
    stations = centre + radius * np.column_stack([np.sin(angles), np.cos(angles), 0 * angles])
    path = build_path(stations, PlaneSurface(centre, np.array([0.0, 0.0, 1.0])))
    assert path.curved
    entry = path.entry_frame
    comp = DeflectionCompensator(
        robot,
        bench.joints.stiffness,
        damping=0.0,
        floor_normal=entry[:3, 2],
        cut_direction=entry[:3, 0],
        cut_path=path,
    )
    fixed = DeflectionCompensator(
        robot, bench.joints.stiffness, damping=0.0, floor_normal=entry[:3, 2],
        cut_direction=entry[:3, 0],
    )  # fmt: skip
    driver = _Torques(-J.T @ np.array([3.0, 1.0, 2.0]))
    along_fixed = []
    for s in np.linspace(0.0, path.length, 7):
        point, tangent, _, _ = path.frame_at(s)
        state.position[:] = point + np.array([0.0, 0.0, -0.002])  # 2 mm in the bone
        deflection, other = np.zeros(3), np.zeros(3)
        comp.update(state, state.q, driver, deflection)
        fixed.update(state, state.q, driver, other)
        unit = tangent / np.linalg.norm(tangent)
        assert abs(float(deflection @ unit)) < 1e-12 * np.linalg.norm(deflection)
        along_fixed.append(abs(float(other @ unit)))
    assert max(along_fixed) > 1e-2 * np.linalg.norm(deflection)  # the entry's would not do
    with pytest.raises(ConfigError, match="cut_path"):
        DeflectionCompensator(robot, bench.joints.stiffness, cut_path=path)


def test_a_planned_slowdown_scales_the_shift_down_and_a_stop_brings_it_back(setup):
    """With ``command_lag``: at a constant planned speed the shift is the force's; while the
    planned motion (the guarded blade) decelerates to a stop the shift drops with the planned
    over the lagged planned speed (never above the force's); once at rest it returns (a static
    force stays compensated)."""
    from usoctl.estimation.compensation import SLOWDOWN_MIN_SPEED, slowdown_scale

    assert slowdown_scale(1e-3, 1e-3) == 1.0 and slowdown_scale(2e-3, 1e-3) == 1.0
    assert slowdown_scale(0.0, 1e-3) == pytest.approx(SLOWDOWN_MIN_SPEED / (1e-3 + 1e-4))
    bench, robot = setup
    state = robot.state(bench.cell.home)
    J = state.jacobian[:3]
    along, dt = ALONG, 5e-3
    comp = _line_compensator(bench, robot, dt, command_lag=0.1)
    driver = _Torques(-J.T @ np.array([-3.0, 0.0, 2.0]))
    full = comp.estimate(state, driver.external).copy()
    full -= (full @ along) * along
    deflection = np.zeros(3)
    p0, x = state.position.copy(), 0.0
    speeds = [3e-3] * 200 + list(np.linspace(3e-3, 0.0, 20)) + [0.0] * 400
    norms = []
    for v in speeds:  # the guarded blade moves along the cut at v
        x += v * dt
        state.position[:] = p0 + x * along - deflection
        comp.update(state, state.q, driver, deflection)
        assert comp.slowdown <= 1.0
        norms.append(float(np.linalg.norm(deflection)))
    np.testing.assert_allclose(norms[199], np.linalg.norm(full), rtol=1e-9)
    assert min(norms[200:230]) < 0.2 * np.linalg.norm(full)  # dropped while slowing
    np.testing.assert_allclose(norms[-1], np.linalg.norm(full), rtol=1e-6)  # back at rest
    with pytest.raises(ConfigError, match="command_lag"):
        DeflectionCompensator(robot, bench.joints.stiffness, command_lag=-1.0)
