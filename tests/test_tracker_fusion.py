"""Tracker in the loop (usoctl.estimation.tracker_fusion): the Kalman filter on the compliance and
the tracker's offset, against a synthetic arm whose true deflection is known exactly.

The synthetic cell: the blade at a fixed pose near the cut (the cell's home), a tip force that
varies like a cut's (a ramp, then a noisy plateau), external torques -J^T f, a true joint
stiffness off the nominal one by up to +-40 %, and a tracker that sees the true tip late, noisy,
biased and through a rotated registration. Then the estimate can be compared with the truth
tick by tick.
"""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from usoctl.errors import ConfigError
from usoctl.estimation.compensation import DeflectionCompensator
from usoctl.estimation.tracker_fusion import FusionSpec, TrackedDeflection
from usoctl.model.kinematics import RobotModel
from usoctl.model.tool import load_tool
from usoctl.safety.supervisor import Fault
from usoctl.sim import resolve_bench_cell

DT = 5e-3


@pytest.fixture(scope="module")
def cell():
    bench = resolve_bench_cell("stress")
    robot = RobotModel.load(bench.cell, load_tool(bench.cell.tool))
    return bench, robot


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


class SyntheticArm:
    """Torques and a tracker for a blade held at ``q`` under a known tip force.

    The tracker samples every ``1/rate`` s, ``latency`` s late; ``age_error`` is added to the
    ages it reports (a tracker whose latency is misreported); ``jump`` (3,) [m] is added to the
    samples taken after ``jump_at`` [s]; ``silent_after`` [s]: no samples after that.
    """

    def __init__(self, robot, q, k_true, seed, noise=0.15e-3, rate=20.0, latency=0.03):
        self.robot = robot
        self.state = robot.state(q)
        self.q = np.array(q, dtype=float)
        self.J = self.state.jacobian[:3].copy()
        self.k_true = k_true
        self.rng = np.random.default_rng(seed)
        self.noise, self.rate, self.latency = noise, rate, latency
        self.bias = self.rng.normal(scale=0.2e-3, size=3)
        self.R_reg = _rotation(self.rng.normal(size=3), math.radians(0.15))
        self.center = self.state.position + np.array([0.02, 0.0, 0.0])
        self.age_error = 0.0
        self.jump = np.zeros(3)
        self.jump_at = math.inf
        self.silent_after = math.inf
        self.t = 0.0
        self.force = np.zeros(3)
        self.history = collections.deque(maxlen=400)  # (t, true tip)
        self.pending: collections.deque = collections.deque()
        self.next_sample = 0.0

    def deflection(self, f):
        """True tip deflection (3,) [m] under tip force f (static, true stiffness)."""
        return self.J @ ((self.J.T @ f) / self.k_true)

    def step(self, f):
        """Advance one tick with tip force f (3,) [N]."""
        self.t += DT
        self.force[:] = f
        self.history.append((self.t, self.state.position + self.deflection(f)))
        while self.next_sample <= self.t - self.latency + 1e-12:
            ts = self.next_sample
            self.next_sample += 1.0 / self.rate
            if ts > self.silent_after:
                continue
            times = np.array([h[0] for h in self.history])
            i = int(np.clip(np.searchsorted(times, ts), 0, len(times) - 1))
            p = self.history[i][1]
            z = (p - self.center) @ self.R_reg.T + self.center + self.bias
            z = z + self.rng.normal(scale=self.noise, size=3)
            if ts >= self.jump_at:
                z = z + self.jump
            self.pending.append((self.history[i][0], z))

    # -- the driver's and the tracker's side -------------------------------------------------
    def external_torque(self, out):
        out[:] = -self.J.T @ self.force
        return True

    def deflecting_torque(self, out):
        """The springs' torque: not reported (the external torques are the static ones)."""
        return False

    def poll(self, out):
        if not self.pending:
            return math.nan
        ts, z = self.pending.popleft()
        out[:] = z
        return self.t - ts + self.age_error


#: Free air before the blade touches the bone [s] (the approach: the tracker's offset alone).
APPROACH_S = 3.0


def _cut_force(t, rng_noise):
    """A cut's tip force [N] (base frame): free air, a 2 s ramp, then a plateau with 10 %
    noise."""
    scale = min(max(t - APPROACH_S, 0.0) / 2.0, 1.0) * (1.0 + 0.1 * rng_noise)
    return scale * np.array([-4.0, 0.5, 3.0])


def _run(arm, fusion, seconds, rng=None, deflection=None):
    rng = rng or np.random.default_rng(0)
    deflection = np.zeros(3) if deflection is None else deflection
    errors, sigmas = [], []
    for _ in range(int(seconds / DT)):
        f = _cut_force(arm.t, rng.normal())
        arm.step(f)
        fusion.update(arm.state, arm.q, arm, deflection)
        errors.append(arm.deflection(f) - fusion.estimate)
        sigmas.append(np.sqrt(np.diag(fusion.covariance)))
    return np.array(errors), np.array(sigmas), deflection


def _fusion(robot, bench, arm, **spec):
    spec.setdefault("speed_scaling", False)  # the synthetic blade does not move
    return TrackedDeflection(
        robot,
        bench.joints.stiffness,
        arm,
        floor_normal=np.array([0.0, 0.0, 1.0]),
        dt=DT,
        spec=FusionSpec(**spec),
        max_compensation=1e-3,
    )


def _true_stiffness(bench, seed):
    rng = np.random.default_rng(seed)
    return bench.joints.stiffness * (1.0 + 0.4 * rng.uniform(-1.0, 1.0, 7))


@pytest.mark.parametrize("stiffness", ["0.6x", "1.4x", "seed 1", "seed 2"])
@pytest.mark.parametrize("tracker", ["stress", "default"])
def test_unbiased_whatever_the_stiffness_error(cell, stiffness, tracker):
    """True stiffness 0.6 or 1.4 times the nominal one, or drawn +-40 % per joint; the tracker
    biased 0.2 mm per axis, rotated 0.15 deg, with the stress cell's noise, rate and latency
    (0.15 mm, 20 Hz, 30 ms) or the default cell's (0.05 mm, 60 Hz, 15 ms). After 12 s of
    cutting the fused estimate of the true deflection is inside 3 sigma of its own uncertainty
    on every axis, and that uncertainty is at the tracker's noise over its samples (stress:
    0.15 mm / sqrt(~240 + ~60 in free air), ~20 um per axis). With a stiffness off by a factor,
    the torque-only estimate is off by that factor: at the default cell's tracker, more than
    3x the fused worst error."""
    bench, robot = cell
    spec = resolve_bench_cell(tracker).tracker
    if stiffness.endswith("x"):
        k_true, seed = bench.joints.stiffness * float(stiffness[:-1]), 4
    else:
        seed = int(stiffness.split()[1])
        k_true = _true_stiffness(bench, seed)
    arm = SyntheticArm(robot, bench.cell.home, k_true, seed, spec.noise, spec.rate, spec.latency)
    fusion = _fusion(robot, bench, arm, torque_filter=0.0)
    errors, sigmas, _ = _run(arm, fusion, APPROACH_S + 12.0)
    late, late_sigma = errors[-400:], sigmas[-400:]  # the last 2 s
    assert np.all(np.abs(late) <= 3 * late_sigma + 1e-7)
    assert late_sigma.max() < (30e-6 if tracker == "stress" else 8e-6)
    assert late_sigma.max() < 0.75 * sigmas[int((APPROACH_S + 2.0) / DT)].max()  # it learns
    if stiffness.endswith("x") and tracker == "default":
        torque_only = DeflectionCompensator(robot, bench.joints.stiffness, max_deflection=math.inf)
        f = arm.force
        nominal_error = arm.deflection(f) - torque_only.estimate(arm.state, -arm.J.T @ f)
        assert np.linalg.norm(nominal_error) > 3 * np.linalg.norm(late, axis=1).max()
    assert fusion.accepted > 200 and fusion.rejected <= 3


def test_the_latency_is_taken_into_account(cell):
    """The same arm with the tracker's latency misreported by 30 ms (the samples matched with
    the wrong ticks while the force ramps): the estimate during the ramp is worse."""
    bench, robot = cell
    k = _true_stiffness(bench, 5)
    worst = []
    for age_error in (0.0, -0.03):
        arm = SyntheticArm(robot, bench.cell.home, k, 5, noise=0.01e-3, latency=0.03)
        arm.age_error = age_error
        fusion = _fusion(robot, bench, arm, torque_filter=0.0)
        errors, _, _ = _run(arm, fusion, APPROACH_S + 2.0)
        ramp = int((APPROACH_S + 1.0) / DT)
        worst.append(np.abs(errors[ramp : ramp + 200]).max())  # the ramp's second half
    assert worst[0] < 0.5 * worst[1]


def test_dropouts_are_counted_and_skipped(cell):
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, _true_stiffness(bench, 7), 7)
    poll = arm.poll

    def lossy(out):
        age = poll(out)
        if age == age and arm.rng.uniform() < 0.3:
            out[:] = np.nan
        return age

    arm.poll = lossy
    fusion = _fusion(robot, bench, arm, torque_filter=0.0)
    errors, sigmas, _ = _run(arm, fusion, APPROACH_S + 12.0)
    assert fusion.dropouts > 50
    assert np.all(np.abs(errors[-200:]) <= 3 * sigmas[-200:] + 1e-7)
    assert fusion.fault() is None


def test_a_silent_tracker_degrades_then_faults_once(cell):
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, _true_stiffness(bench, 8), 8)
    arm.silent_after = APPROACH_S + 4.0
    fusion = _fusion(robot, bench, arm, stale_after=0.25, lost_after=1.0)
    _run(arm, fusion, APPROACH_S + 4.0 + 0.03 + 0.2)
    assert not fusion.degraded and fusion.fault() is None
    spread = np.trace(fusion.P[:7, :7])
    _run(arm, fusion, 0.2)
    assert fusion.degraded  # the torques alone, with the compliance found so far
    assert np.trace(fusion.P[:7, :7]) > spread  # its uncertainty grows
    _run(arm, fusion, 0.7)
    report = fusion.fault()
    assert report is not None and report.fault is Fault.TRACKER_LOST
    assert "no tracker sample accepted" in report.message
    assert fusion.fault() is None  # reported once


def test_a_jump_is_rejected_then_a_disagreement_withdraws_the_compensation(cell):
    """The tracker jumps by 1 mm (a marker re-registered): its samples fail the gate; the
    tenth in a row is a disagreement; the shift then ramps to zero at the withdraw rate."""
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, _true_stiffness(bench, 9), 9)
    arm.jump = np.array([1e-3, 0.0, 0.0])
    arm.jump_at = APPROACH_S + 6.0
    fusion = _fusion(robot, bench, arm, max_rejected=10, withdraw_rate=1e-3)
    _, _, deflection = _run(arm, fusion, APPROACH_S + 6.0)
    before = deflection.copy()
    assert np.linalg.norm(before) > 0.1e-3 and fusion.fault() is None
    shifts = []
    for _ in range(int(1.5 / DT)):
        arm.step(_cut_force(arm.t, 0.0))
        fusion.update(arm.state, arm.q, arm, deflection)
        shifts.append(deflection.copy())
    report = fusion.fault()
    assert report is not None and report.fault is Fault.TRACKER_DISAGREEMENT
    assert "compensation withdrawn" in report.message
    assert fusion.rejected >= 10 and fusion.withdrawn
    shifts = np.array(shifts)
    steps = np.linalg.norm(np.diff(shifts, axis=0), axis=1)
    assert steps.max() <= 1e-3 * DT * 1.5 + 1e-9  # the ramp, not a jump
    np.testing.assert_allclose(shifts[-1], 0.0, atol=1e-9)
    # The supervisor still guards the blade by the estimate, not by the withdrawn shift.
    assert np.linalg.norm(fusion.blade_offset) > 0.1e-3


def test_the_normal_shift_never_exceeds_the_cells_limit(cell):
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness * 0.5, 10)
    fusion = TrackedDeflection(
        robot,
        bench.joints.stiffness,
        arm,
        floor_normal=np.array([0.0, 0.0, 1.0]),
        dt=DT,
        spec=FusionSpec(speed_scaling=False),
        max_compensation=0.1e-3,
        max_lateral=0.2e-3,
    )
    deflection = np.zeros(3)
    normal, lateral = [], []
    for _ in range(int((APPROACH_S + 4.0) / DT)):
        arm.step(_cut_force(arm.t, 0.0) * 3.0)
        fusion.update(arm.state, arm.q, arm, deflection)
        normal.append(deflection[2])
        lateral.append(np.linalg.norm(deflection[:2]))
    assert max(normal) <= 0.1e-3 + 1e-12 and max(normal) == pytest.approx(0.1e-3)
    assert max(lateral) <= 0.2e-3 + 1e-12
    assert fusion.clamped_ticks > 100


def test_a_deeper_command_is_rate_limited_a_shallower_one_is_not(cell):
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness, 11, noise=0.01e-3)
    fusion = _fusion(robot, bench, arm, max_rate=1e-3, torque_filter=0.0, speed_scaling=False)
    deflection = np.zeros(3)
    f_high = np.array([0.0, 0.0, 10.0])  # pushes the blade up: the command must go deeper
    changes = []
    for _ in range(50):
        arm.step(f_high)
        before = deflection[2]
        fusion.update(arm.state, arm.q, arm, deflection)
        changes.append(deflection[2] - before)
    assert max(changes) <= 1e-3 * DT + 1e-12  # deeper: at most max_rate
    assert fusion.estimate[2] > deflection[2] + 1e-5  # still catching up
    arm.step(np.zeros(3))
    before = deflection[2]
    fusion.update(arm.state, arm.q, arm, deflection)
    assert deflection[2] < before - 10 * 1e-3 * DT  # shallower: at once


def test_no_shift_along_the_cut(cell):
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness, 12)
    along = np.array([1.0, 0.0, 0.0])
    fusion = TrackedDeflection(
        robot,
        bench.joints.stiffness,
        arm,
        floor_normal=np.array([0.0, 0.0, 1.0]),
        dt=DT,
        spec=FusionSpec(speed_scaling=False),
        max_compensation=1e-3,
        cut_direction=along,
    )
    _, _, deflection = _run(arm, fusion, APPROACH_S + 3.0)
    assert abs(fusion.estimate[0]) > 50e-6  # the drag deflects the blade along the cut
    assert abs(deflection @ along) < 1e-12
    assert np.linalg.norm(deflection) > 20e-6
    # The sideways 0.5 N is across the kerf (normal x along = y): left out of the shift; at
    # home the drag and the push-out deflect the blade in the x-z plane only.
    assert abs(fusion.estimate[1]) > 1e-6 and abs(deflection[1]) < 1e-12


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("compliance_prior", 0.0),
        ("offset_prior", -1.0),
        ("gate", math.nan),
        ("margin_sigmas", -1.0),
        ("torque_filter", -0.1),
        ("max_rejected", 0),
        ("withdraw_rate", 0.0),
        ("max_rate", 0.0),
    ],
)
def test_spec_errors_name_the_value(field, value):
    with pytest.raises(ConfigError, match=field):
        FusionSpec(**{field: value})


def test_spec_stale_before_lost():
    with pytest.raises(ConfigError, match="stale_after"):
        FusionSpec(stale_after=2.0, lost_after=1.0)


def test_constructor_errors(cell):
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness, 0)
    k = bench.joints.stiffness
    with pytest.raises(ConfigError, match="floor normal"):
        TrackedDeflection(robot, k, arm, np.zeros(3), DT)
    with pytest.raises(ConfigError, match="cut direction"):
        TrackedDeflection(robot, k, arm, np.array([0, 0, 1.0]), DT, cut_direction=[0, 0, 2.0])
    arm.noise = 0.0
    with pytest.raises(ConfigError, match="tracker noise"):
        TrackedDeflection(robot, k, arm, np.array([0, 0, 1.0]), DT)


def test_the_shift_follows_the_commanded_over_the_measured_speed(cell):
    """The command slows to a stop while the blade still moves (a servo lag): the shift goes
    with the speed ratio, ahead of the force that will vanish with the blade's speed."""
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness, 13, noise=0.01e-3)
    fusion = _fusion(robot, bench, arm, speed_scaling=True, speed_filter=0.0, max_rate=1.0)
    f = np.array([0.0, 0.0, 5.0])
    cmd, meas = robot.state(arm.q), robot.state(arm.q)
    scales = []
    for k in range(200):
        arm.step(f)
        v_cmd = 1e-3 if k < 100 else 0.5e-3  # [m/s]: the command halves its speed
        cmd.position[0] += v_cmd * DT
        meas.position[0] += 1e-3 * DT  # the blade has not slowed yet
        fusion._speed_scale(cmd.position, meas.position, np.zeros(3))
        scales.append(fusion.speed_scale)
    assert scales[50] == pytest.approx(1.0)
    assert scales[150] == pytest.approx(0.5)


def test_a_command_raised_by_its_own_shift_is_not_a_retract(cell):
    """The retract test reads the guarded blade (the commanded tip shifted by the shift it was
    commanded with), not the commanded tip: a shift whose push-out shrinks raises the command
    at 20 mm/s while the guarded blade stays put (no retract), and a guarded blade rising at
    5 mm/s is one."""
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness, 13)
    fusion = _fusion(robot, bench, arm, speed_scaling=True, speed_filter=0.0)
    n = np.array([0.0, 0.0, 1.0])
    cmd, meas = robot.state(arm.q), robot.state(arm.q)
    p0 = cmd.position.copy()
    for k in range(40):  # the shift's normal part shrinks by 0.1 mm per tick
        shift = (0.5e-3 - 0.1e-3 * DT / 5e-3 * k) * n
        cmd.position[:] = p0 - shift
        fusion._k += 1  # what update() counts
        fusion._speed_scale(cmd.position, meas.position, shift)
        assert fusion._v_up == pytest.approx(0.0, abs=1e-12)
    for _ in range(40):  # the planned motion rises at 5 mm/s
        cmd.position += 5e-3 * DT * n
        fusion._k += 1
        fusion._speed_scale(cmd.position, meas.position, shift)
    assert fusion._v_up == pytest.approx(5e-3)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    forces=st.lists(
        st.tuples(*[st.floats(-60.0, 60.0) for _ in range(3)]), min_size=20, max_size=120
    ),
    junk=st.lists(st.sampled_from(["ok", "nan", "jump", "late"]), min_size=20, max_size=120),
    max_comp=st.floats(0.0, 1e-3),
)
def test_the_shift_keeps_its_limits_on_every_tick(cell, forces, junk, max_comp):
    """Any force sequence (up to 60 N per axis, changing every tick) and any tracker data
    (dropouts, 5 mm jumps, samples older than the buffer): on every tick the shift's normal
    component is at most the cell's maximum compensation, its in-plane part at most
    max_lateral, a deeper or sideways change at most max_rate x dt, and every value finite."""
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness * 0.7, 0)
    poll = arm.poll
    kinds = iter(junk * 10)

    def messy(out):
        age = poll(out)
        if age == age:
            kind = next(kinds, "ok")
            if kind == "nan":
                out[:] = np.nan
            elif kind == "jump":
                out += 5e-3
            elif kind == "late":
                age += 10.0
        return age

    arm.poll = messy
    spec = FusionSpec(max_rate=2e-3, speed_scaling=False, max_rejected=3)
    fusion = TrackedDeflection(
        robot,
        bench.joints.stiffness,
        arm,
        floor_normal=np.array([0.0, 0.0, 1.0]),
        dt=DT,
        spec=spec,
        max_compensation=max_comp,
        max_lateral=0.5e-3,
    )
    deflection = np.zeros(3)
    for f in forces * 3:
        arm.step(np.array(f))
        before = deflection.copy()
        fusion.update(arm.state, arm.q, arm, deflection)
        assert np.isfinite(deflection).all() and np.isfinite(fusion.estimate).all()
        assert deflection[2] <= max_comp + 1e-12
        assert np.linalg.norm(deflection[:2]) <= 0.5e-3 + 1e-12
        change = deflection - before
        assert max(change[2], 0.0) <= spec.max_rate * DT + 1e-12
        assert np.linalg.norm(change[:2]) <= spec.max_rate * DT + 1e-12


def test_a_force_drop_is_followed_fast_a_rise_slowly(cell):
    """The normal shift is the lower of the slow and the fast low-pass: after a step down of
    the push-out it has gone most of the way within 5 ticks (release_filter 10 ms), after a
    step up only a fraction of it (torque_filter 100 ms)."""
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness, 14)
    arm.silent_after = -1.0  # the torque terms alone (the tracker's faults are not at issue)
    fusion = _fusion(robot, bench, arm, torque_filter=0.1, release_filter=0.01, max_rate=1.0)
    deflection = np.zeros(3)
    push = np.array([0.0, 0.0, 6.0])
    for f in (push, np.zeros(3), push):
        for _ in range(200):  # settle
            arm.step(f)
            fusion.update(arm.state, arm.q, arm, deflection)
    high = deflection[2]
    for _ in range(5):
        arm.step(np.zeros(3))
        fusion.update(arm.state, arm.q, arm, deflection)
    assert high > 20e-6 and deflection[2] < 0.25 * high  # dropped fast
    for _ in range(200):
        arm.step(np.zeros(3))
        fusion.update(arm.state, arm.q, arm, deflection)
    low = deflection[2]
    for _ in range(5):
        arm.step(push)
        fusion.update(arm.state, arm.q, arm, deflection)
    assert deflection[2] - low < 0.3 * (high - low)  # rises slowly


def test_the_shift_ramps_out_while_the_command_leaves_the_bone(cell):
    """The command rising along the floor normal (a retract) faster than leave_speed: the
    shift ramps to zero at max_rate; going down again it ramps back."""
    bench, robot = cell
    arm = SyntheticArm(robot, bench.cell.home, bench.joints.stiffness, 15)
    arm.silent_after = -1.0
    spec = FusionSpec(speed_filter=0.0, leave_speed=0.5e-3, max_rate=2e-3)
    fusion = TrackedDeflection(
        robot, bench.joints.stiffness, arm, np.array([0.0, 0.0, 1.0]), DT, spec=spec
    )
    deflection = np.zeros(3)
    f = np.array([-4.0, 0.5, 3.0])
    cmd, meas = robot.state(arm.q), robot.state(arm.q)
    norms = []
    for k in range(600):
        arm.step(f)
        v = np.array([1e-3, 0.0, 0.0]) if k < 200 or k >= 400 else np.array([0.0, 0.0, 2e-3])
        cmd.position += v * DT
        meas.position += v * DT
        fusion.update(cmd, arm.q, arm, deflection)
        norms.append(np.linalg.norm(deflection))
    along = norms[199]
    assert along > 0.05e-3
    assert norms[399] == 0.0  # out, while rising
    steps = np.abs(np.diff(norms[200:400]))
    assert steps.max() <= 2e-3 * DT * 1.01  # ramped, not dropped
    assert norms[-1] == pytest.approx(along, rel=0.05)  # back in when cutting again


class TurningArm(SyntheticArm):
    """The synthetic arm whose tool turns during the approach (A7 by 90 deg, A6 by 10 deg, in
    free air), with a tracker tip calibration error ``tip`` (3,) [m] in the tool frame: the
    sample is the true tip plus ``R_tool @ tip`` plus the registration error, bias and noise."""

    def __init__(self, *args, tip, **kwargs):
        super().__init__(*args, **kwargs)
        self.q0 = self.q.copy()
        self.tip = np.asarray(tip, dtype=float)

    def step(self, f):
        turn = min(self.t / (APPROACH_S - 0.5), 1.0)  # turned before the blade touches
        self.q[:] = self.q0
        self.q[6] += math.radians(90.0) * turn
        self.q[5] += math.radians(10.0) * turn
        self.robot.update_pose(self.q, self.state)
        self.J = self.state.jacobian[:3].copy()
        self.t += DT
        self.force[:] = f
        tracked = self.state.position + self.deflection(f) + self.state.rotation @ self.tip
        self.history.append((self.t, tracked))
        while self.next_sample <= self.t - self.latency + 1e-12:
            ts = self.next_sample
            self.next_sample += 1.0 / self.rate
            times = np.array([h[0] for h in self.history])
            i = int(np.clip(np.searchsorted(times, ts), 0, len(times) - 1))
            z = (self.history[i][1] - self.center) @ self.R_reg.T + self.center + self.bias
            self.pending.append((self.history[i][0], z + self.rng.normal(scale=self.noise, size=3)))


def test_a_tip_calibration_error_turns_with_the_tool_and_is_not_taken_for_compliance(cell):
    """The tool turns in free air with a 0.3 mm tip calibration error (the stress cell's) in
    the tool frame: the filter identifies it as such (within 3 sigma), and the compliance and the
    estimate of the true deflection stay within 3 sigma (lumped into the base-frame offset, a
    random plan's turning tool made the compliance go negative on three joints, seed 1321)."""
    bench, robot = cell
    spec = resolve_bench_cell("default").tracker
    k_true = _true_stiffness(bench, 3)
    tip = np.array([0.2e-3, -0.15e-3, 0.15e-3])
    arm = TurningArm(
        robot, bench.cell.home, k_true, 3, spec.noise, spec.rate, spec.latency, tip=tip
    )
    fusion = _fusion(robot, bench, arm, torque_filter=0.0)
    errors, sigmas, _ = _run(arm, fusion, APPROACH_S + 8.0)
    tip_sigma = np.sqrt(np.diag(fusion.P)[-3:])
    assert np.all(np.abs(fusion.tip_offset - tip) <= 3 * tip_sigma)
    s_true = bench.joints.stiffness / k_true - 1.0
    s_sigma = np.sqrt(np.diag(fusion.P)[:7])
    assert np.all(np.abs(fusion.compliance_scale - 1.0 - s_true) <= 3 * s_sigma)
    assert np.all(fusion.compliance_scale > 0.0)
    late, late_sigma = errors[-400:], sigmas[-400:]
    assert np.all(np.abs(late) <= 3 * late_sigma + 1e-7)
    assert fusion.accepted > 200 and fusion.rejected <= 3


def test_along_a_curved_path_no_shift_along_the_local_tangent(cell):
    """The same with a curved ``cut_path`` and the blade where the arc's tangent is not the
    entry's: the shift loses its part along the tangent at the commanded tip's foot, which the
    entry's direction would have left."""
    from usoctl.geometry import PlaneSurface, build_path

    bench, robot = cell
    # Away from home, where the drag and the push-out deflect the blade across the kerf too.
    q = bench.cell.home + np.array([0.3, 0.2, -0.3, 0.2, 0.4, -0.3, 0.5])
    arm = SyntheticArm(robot, q, bench.joints.stiffness, 12)
    tip = arm.state.position
    # An arc whose tangent at the blade is 0.5 rad from its entry's.
    centre, radius = tip + np.array([-0.06 * math.sin(0.5), -0.06 * math.cos(0.5), 0.002]), 0.06
    angles = np.linspace(0.0, 0.9, 30)
    stations = centre + radius * np.column_stack([np.sin(angles), np.cos(angles), 0 * angles])
    path = build_path(stations, PlaneSurface(centre, np.array([0.0, 0.0, 1.0])))
    entry = path.entry_frame
    fused = []
    for cut_path in (path, None):
        fusion = TrackedDeflection(
            robot,
            bench.joints.stiffness,
            SyntheticArm(robot, q, bench.joints.stiffness, 12),
            floor_normal=entry[:3, 2],
            dt=DT,
            spec=FusionSpec(speed_scaling=False),
            max_compensation=1e-3,
            cut_direction=entry[:3, 0],
            cut_path=cut_path,
        )
        arm = fusion.tracker
        fused.append(_run(arm, fusion, APPROACH_S + 3.0)[2])
    query = path.locate(tip[None])
    local = query.tangent[0] / np.linalg.norm(query.tangent[0])
    assert abs(float(local @ entry[:3, 0])) < math.cos(0.4)  # the tangents differ here
    assert abs(float(fused[0] @ local)) < 1e-12
    assert abs(float(fused[1] @ local)) > 10e-6  # the entry's direction leaves a part


class _RingingArm(SyntheticArm):
    """A SyntheticArm whose springs' torque is not the tip force's: the link still moving (a
    ringing arm, a blade that has not caught up with a force change)."""

    def __init__(self, *args, lag=0.5, **kwargs):
        super().__init__(*args, **kwargs)
        self.lag = lag  # the springs carry this fraction of the force's torque

    def deflecting_torque(self, out):
        out[:] = -self.lag * (self.J.T @ self.force)
        return True


@pytest.mark.parametrize("from_force", [True, False])
def test_the_command_follows_the_force_and_the_supervisor_the_springs(cell, from_force):
    """With both torques reported the shift is built from the tip force (the deflection it
    will cause), the supervisor's estimate and the tracker's regressors from the springs'
    torque (the deflection the joints have now); ``command_from_force=False``: both from the
    springs'."""
    bench, robot = cell
    arm = _RingingArm(robot, bench.cell.home, bench.joints.stiffness, 3, lag=0.5)
    fusion = _fusion(robot, bench, arm, command_from_force=from_force)
    force = np.array([-4.0, 0.0, 3.0])
    deflection = np.zeros(3)
    for _ in range(3):
        arm.step(force)
        fusion.update(arm.state, arm.q, arm, deflection)
    static = arm.J @ ((arm.J.T @ force) / bench.joints.stiffness)  # nominal = the arm's here
    assert fusion.dynamic
    np.testing.assert_allclose(fusion.blade_offset, 0.5 * static, rtol=1e-9, atol=1e-12)
    expected = static if from_force else 0.5 * static
    np.testing.assert_allclose(fusion.estimate, expected, rtol=1e-6, atol=1e-12)
