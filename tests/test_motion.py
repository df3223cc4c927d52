"""Tests of usoctl.motion: the invariants of a CutProgram (ruckig passes).

Checked on the sampled target poses themselves (finite differences), not on ruckig's own
velocity output, so a wrong direction, a wrong limit or a jump between segments shows up.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from usoctl.model.cell import load_cell
from usoctl.model.kinematics import RobotModel
from usoctl.motion import (
    ANGULAR_ACCELERATION,
    ANGULAR_JERK,
    EDGE_INSET,
    SURFACE_CLEARANCE,
    CutProgram,
    PathSegment,
    Phase,
    Segment,
    cutting_orientation,
)
from usoctl.plan import Plan, load_plan

CONSTRAINTS = Path(__file__).resolve().parents[1] / "constraints"
EXACT = 1e-12
"""[m] / [-] Tolerance of the exact geometric invariants (float round-off only)."""
SPEED_TOL = 1e-9
"""[m/s] A sampled speed may exceed its limit by at most this (finite-difference round-off)."""
DEFAULT_ANGULAR_SPEED: float = inspect.signature(CutProgram).parameters["angular_speed"].default
"""[rad/s] The approach's default rotation speed limit."""


@cache
def home_tip_pose() -> np.ndarray:
    """The tip pose of the shipped cell's home configuration (4, 4) [m].

    Returns:
        A copy, so that callers may modify it.
    """
    cell = load_cell()
    return RobotModel.load(cell).tip_pose(cell.home).copy()


@cache
def base_plan() -> Plan:
    """The shipped default constraint set (100 mm line along base y, 4 mm, 1 pass)."""
    return load_plan()


def short_plan(
    *,
    length_mm: float = 10.0,
    target_mm: float = 1.0,
    pass_mm: float = 1.0,
    approach_mm_s: float = 50.0,
    insertion_mm_s: float = 2.0,
    cutting_mm_s: float = 5.0,
    retraction_mm_s: float = 5.0,
    acceleration_mm_s2: float = 200.0,
    jerk_mm_s3: float = 5000.0,
    approach_height_mm: float = 10.0,
) -> Plan:
    """A short variant of the default plan (same entry and normal, shorter line).

    Depth, pass depth and cutting speed go through :meth:`Plan.with_overrides` (validated);
    the other values must lie within plan.py's allowed ranges (the callers keep them there).

    Args:
        length_mm: Line length from the default entry along the default line [mm].
        target_mm: Target depth [mm].
        pass_mm: Depth per pass [mm].
        approach_mm_s: Approach speed [mm/s].
        insertion_mm_s: Insertion speed [mm/s].
        cutting_mm_s: Cutting speed [mm/s].
        retraction_mm_s: Retraction speed [mm/s].
        acceleration_mm_s2: Acceleration limit [mm/s^2].
        jerk_mm_s3: Jerk limit [mm/s^3].
        approach_height_mm: Approach height above the surface [mm].

    Returns:
        The plan in SI units.
    """
    base = base_plan()
    direction = (base.end - base.entry) / np.linalg.norm(base.end - base.entry)
    speeds = dataclasses.replace(
        base.speeds,
        approach=approach_mm_s / 1e3,
        insertion=insertion_mm_s / 1e3,
        retraction=retraction_mm_s / 1e3,
        max_acceleration=acceleration_mm_s2 / 1e3,
        max_jerk=jerk_mm_s3 / 1e3,
    )
    plan = dataclasses.replace(
        base,
        end=base.entry + length_mm / 1e3 * direction,
        approach_height=approach_height_mm / 1e3,
        speeds=speeds,
    )
    return plan.with_overrides(
        target_depth_mm=target_mm, pass_depth_mm=pass_mm, cutting_speed_mm_s=cutting_mm_s
    )


def sample_positions(seg: Segment, max_samples: int = 4000) -> tuple[np.ndarray, float]:
    """Sample a segment's target position on a uniform grid.

    Args:
        seg: The segment.
        max_samples: Upper bound of the number of samples (the step grows for long segments).

    Returns:
        ((N, 3) positions [m] at ``t = i * dt``, the step ``dt`` [s] (>= 1 ms)).
    """
    dt = max(1e-3, seg.duration / max_samples)
    n = int(seg.duration / dt) + 1
    out = np.eye(4)
    positions = np.empty((n, 3))
    for i in range(n):
        seg.pose_at(i * dt, out)
        positions[i] = out[:3, 3]
    return positions, dt


def derivatives(positions: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Norms of the 1st, 2nd and 3rd finite differences of sampled positions.

    Each is a weighted average of the true derivative over its stencil, so it is bounded by
    the true maximum (plus round-off).

    Returns:
        (speed [m/s], acceleration [m/s^2], jerk [m/s^3]), each (N - k,).
    """
    d1 = np.diff(positions, n=1, axis=0) / dt
    d2 = np.diff(positions, n=2, axis=0) / dt**2
    d3 = np.diff(positions, n=3, axis=0) / dt**3
    return (np.linalg.norm(d, axis=1) for d in (d1, d2, d3))  # type: ignore[return-value]


def rotation_angles(seg: Segment, dt: float, n: int) -> np.ndarray:
    """Rotation angle from the segment's start orientation at ``t = i * dt``, i < n [rad].

    Computed with ``atan2(sin, cos)`` from the relative rotation (accurate at small angles).
    """
    out = np.eye(4)
    angles = np.empty(n)
    for i in range(n):
        seg.pose_at(i * dt, out)
        rel = seg.rotation_start.T @ out[:3, :3]
        sin = 0.5 * np.linalg.norm(
            [rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]]
        )
        cos = 0.5 * (np.trace(rel) - 1.0)
        angles[i] = math.atan2(sin, cos)
    return angles


def segment_speed_limit(plan: Plan, seg: Segment) -> float:
    """The translational speed limit of a segment's phase [m/s]."""
    sp = plan.speeds
    return {
        Phase.APPROACH: sp.approach,
        Phase.INSERT: max(sp.insertion, sp.approach),  # in the bone: checked separately
        Phase.CUT: sp.cutting,
        Phase.RETRACT: sp.retraction,
        Phase.RETURN: sp.approach,
    }[seg.phase]


def expected_cruise_time(length: float, v: float, a: float, j: float) -> float:
    """Cruise time of a time-optimal jerk-limited rest-to-rest profile (0 if never reached).

    Args:
        length: Path length [m].
        v, a, j: Velocity, acceleration and jerk limits.

    Returns:
        Time spent at the velocity limit [s].
    """
    t_ramp = v / a + a / j if v * j >= a * a else 2.0 * math.sqrt(v / j)
    # The ramp 0 -> v is point-symmetric about v/2: it covers v * t_ramp / 2, twice.
    return max(0.0, length / v - t_ramp)


def check_program(
    program: CutProgram,
    plan: Plan,
    max_samples: int = 4000,
    angular_speed: float = DEFAULT_ANGULAR_SPEED,
) -> None:
    """Assert every invariant of a cut program.

    Args:
        program: The program under test.
        plan: The plan it was built from.
        max_samples: Samples per segment for the finite-difference checks.
        angular_speed: The program's approach rotation speed limit [rad/s].
    """
    frame = plan.plan_frame
    entry, x_axis, y_axis, normal = frame[:3, 3], frame[:3, 0], frame[:3, 1], frame[:3, 2]
    rot_cut = cutting_orientation(frame)
    sp = plan.speeds
    segs = program.segments

    # Passes = ceil(target / pass); the last at exactly the target depth.
    depths = plan.pass_depths()
    n_expected = math.ceil(round(plan.target_depth / plan.pass_depth, 9))
    assert program.passes == n_expected
    # APPROACH, then per pass: INSERT (one or more stages) CUT RETRACT, and RETURN between.
    n_approach = 0
    while segs[n_approach].phase == Phase.APPROACH:
        n_approach += 1
    assert 1 <= n_approach <= 3  # lift (when low), travel, descent (when the safe height is higher)
    expected: list[tuple[Phase, int]] = [(Phase.APPROACH, -1)] * n_approach
    i = n_approach
    for k in range(n_expected):
        n_insert = 0
        while i + n_insert < len(segs) and segs[i + n_insert].phase == Phase.INSERT:
            n_insert += 1
        assert n_insert >= 1, f"pass {k}: no insertion"
        expected += [(Phase.INSERT, k)] * n_insert + [(Phase.CUT, k)]
        n_retract = 0
        start = len(expected)
        while start + n_retract < len(segs) and segs[start + n_retract].phase == Phase.RETRACT:
            n_retract += 1
        assert n_retract >= 1, f"pass {k}: no retract"
        expected += [(Phase.RETRACT, k)] * n_retract
        if k + 1 < n_expected:
            expected.append((Phase.RETURN, k))
        i = len(expected)
    assert [(s.phase, s.pass_index) for s in segs] == expected

    # Cutting orientation: tip x along the line, tip z into the bone, right-handed.
    np.testing.assert_allclose(rot_cut[:, 0], x_axis, atol=EXACT)
    np.testing.assert_allclose(rot_cut[:, 2], -normal, atol=EXACT)
    np.testing.assert_allclose(rot_cut.T @ rot_cut, np.eye(3), atol=EXACT)
    assert np.linalg.det(rot_cut) == pytest.approx(1.0, abs=EXACT)

    # The tip cuts from half the edge after the line's start to half of it before its end.
    half_edge = plan.tool.blade_width / 2 + EDGE_INSET
    assert program.tip_start == pytest.approx(half_edge, abs=EXACT)
    assert program.tip_end == pytest.approx(plan.length - half_edge, abs=EXACT)
    cut_start = entry + program.tip_start * x_axis
    cut_end = entry + program.tip_end * x_axis
    vertices = plan.tool.blade_vertices()
    clearance = plan.tolerances.surface_clearance
    start, end = np.eye(4), np.eye(4)
    t = 0.0
    for i, seg in enumerate(segs):
        # Segments are consecutive in time.
        assert seg.t0 == pytest.approx(t, abs=1e-12)
        t += seg.duration
        assert seg.duration >= 0.0
        # A zero-time segment can only be a zero-length one.
        assert seg.duration > 0.0 or seg.length == 0.0, seg.phase
        # Rest to rest (ruckig's exact state at both ends).
        for time_s in (0.0, seg.duration):
            _, vel, acc = seg.trajectory.at_time(time_s)
            assert np.all(np.abs(vel) <= 1e-12), (seg.phase, time_s, vel)
            assert np.all(np.abs(acc) <= 1e-9), (seg.phase, time_s, acc)
        # Continuous: this segment starts where the previous ended.
        seg.pose_at(0.0, start)
        if i > 0:
            np.testing.assert_allclose(start, end, rtol=0, atol=EXACT, err_msg=str(seg.phase))
        seg.pose_at(seg.duration, end)

        positions, dt = sample_positions(seg, max_samples)
        if positions.shape[0] < 4:
            assert seg.length == 0.0 or seg.duration < 4e-3
            continue
        speed, accel, jerk = derivatives(positions, dt)
        v_lim = segment_speed_limit(plan, seg)
        assert speed.max() <= v_lim + SPEED_TOL, (seg.phase, speed.max(), v_lim)
        assert accel.max() <= sp.max_acceleration * (1 + 1e-9) + 1e-9, (seg.phase, accel.max())
        assert jerk.max() <= sp.max_jerk * (1 + 1e-6) + 1e-6, (seg.phase, jerk.max())
        rel = positions - positions[0]
        height = (positions - entry) @ normal

        if seg.phase == Phase.APPROACH:
            assert seg.pass_index == -1
            # The whole blade stays above the clearance (the keep-out is armed).
            pose = np.eye(4)
            for time_s in np.linspace(0.0, seg.duration, 50):
                seg.pose_at(float(time_s), pose)
                lowest = ((vertices @ pose[:3, :3].T + pose[:3, 3]) - entry) @ normal
                assert lowest.min() >= clearance - EXACT, (i, time_s, lowest.min())
            if i == n_approach - 1:
                # Ends above the entry at the approach height, with the cutting orientation.
                np.testing.assert_allclose(
                    end[:3, 3], cut_start + plan.approach_height * normal, rtol=0, atol=EXACT
                )
                np.testing.assert_allclose(end[:3, :3], rot_cut, rtol=0, atol=EXACT)
            # The rotation: geodesic, within the angular limits.
            angles = rotation_angles(seg, dt, positions.shape[0])
            w, dw, ddw = (np.abs(np.diff(angles, n=d)) / dt**d for d in (1, 2, 3))
            assert w.max() <= angular_speed + 1e-6, w.max()
            assert dw.max() <= ANGULAR_ACCELERATION * (1 + 1e-6) + 1e-4, dw.max()
            assert ddw.max() <= ANGULAR_JERK * (1 + 1e-3) + 1e-1, ddw.max()
            assert angles[-1] == pytest.approx(np.linalg.norm(seg.rotation_axis_angle), abs=1e-9)
            assert np.all(np.diff(angles) >= -1e-9), "the approach rotation went backwards"
            continue
        # Off the approach the orientation is exactly the cutting orientation.
        out = np.eye(4)
        for time_s in np.linspace(0.0, seg.duration, 7):
            seg.pose_at(float(time_s), out)
            np.testing.assert_array_equal(out[:3, :3], rot_cut)
        depth = plan.pass_depths()[seg.pass_index]
        along, lateral, up = rel @ x_axis, rel @ y_axis, rel @ normal
        if seg.phase == Phase.INSERT:
            # Along the inward normal only: no lateral or along-line component.
            assert np.abs(along).max() <= EXACT
            assert np.abs(lateral).max() <= EXACT
            assert np.all(np.diff(up) <= EXACT), "insertion moved outward"
            # In the bone (at or below the surface) at most at the insertion speed.
            in_bone = height[1:] <= 0.0
            if in_bone.any():
                assert speed[in_bone].max() <= sp.insertion + SPEED_TOL, speed[in_bone].max()
            first = segs[i - 1].phase != Phase.INSERT
            last = segs[i + 1].phase != Phase.INSERT
            if first:  # the insertion starts above the entry at the approach height
                np.testing.assert_allclose(
                    start[:3, 3], cut_start + plan.approach_height * normal, rtol=0, atol=EXACT
                )
            if last:  # and ends exactly at the pass depth
                bottom = float(np.dot(entry - end[:3, 3], normal))
                assert bottom == pytest.approx(depth, abs=EXACT)
                np.testing.assert_allclose(
                    end[:3, 3], cut_start - depth * normal, rtol=0, atol=EXACT
                )
            else:  # an earlier stage stays out of the bone
                assert height.min() >= -EXACT
        elif seg.phase == Phase.CUT:
            # Along the line at the pass depth, monotonic, over the whole length.
            assert np.abs(lateral).max() <= EXACT
            assert np.abs(up).max() <= EXACT
            assert np.all(np.diff(along) >= -EXACT), "the cut went backwards"
            np.testing.assert_allclose(start[:3, 3], cut_start - depth * normal, rtol=0, atol=EXACT)
            np.testing.assert_allclose(end[:3, 3], cut_end - depth * normal, rtol=0, atol=EXACT)
            # Cruise at exactly the cutting speed, as long as a time-optimal profile does.
            travel = program.tip_end - program.tip_start
            cruise = expected_cruise_time(travel, sp.cutting, sp.max_acceleration, sp.max_jerk)
            at_speed = np.abs(speed - sp.cutting) <= SPEED_TOL
            assert at_speed.sum() * dt == pytest.approx(cruise, abs=2.5 * dt), (cruise, dt)
            if cruise > 5 * dt:
                assert at_speed.sum() > 0
                run = np.flatnonzero(at_speed)
                # One contiguous cruise interval.
                assert run[-1] - run[0] + 1 == run.size
        elif seg.phase == Phase.RETRACT:
            assert np.abs(along).max() <= EXACT
            assert np.abs(lateral).max() <= EXACT
            assert np.all(np.diff(up) >= -EXACT), "retraction moved inward"
            # Out of the bone no faster than the insertion (the servos' lag across the line).
            in_bone = height[1:] <= 0.0
            if in_bone.any():
                out_of_bone = min(sp.insertion, sp.retraction)
                assert speed[in_bone].max() <= out_of_bone + SPEED_TOL, speed[in_bone].max()
            if i + 1 == len(segs) or segs[i + 1].phase != Phase.RETRACT:
                np.testing.assert_allclose(
                    end[:3, 3], cut_end + plan.approach_height * normal, rtol=0, atol=EXACT
                )
            else:  # the slow stage ends just above the surface
                clearance_height = min(SURFACE_CLEARANCE, plan.approach_height)
                np.testing.assert_allclose(
                    end[:3, 3], cut_end + clearance_height * normal, rtol=0, atol=EXACT
                )
        elif seg.phase == Phase.RETURN:
            assert np.abs(lateral).max() <= EXACT
            assert np.abs(up).max() <= EXACT
            np.testing.assert_allclose(
                end[:3, 3], cut_start + plan.approach_height * normal, rtol=0, atol=EXACT
            )
    assert program.duration == pytest.approx(t, abs=1e-12)
    # Every pass bottom; the last exactly the target.
    bottoms = []
    for seg in segs:
        if seg.phase == Phase.CUT:
            seg.pose_at(0.0, start)
            bottoms.append(float(np.dot(entry - start[:3, 3], normal)))
    np.testing.assert_allclose(bottoms, depths, rtol=0, atol=EXACT)
    assert abs(bottoms[-1] - plan.target_depth) <= EXACT


def rotated_start(plan: Plan, angle: float) -> np.ndarray:
    """A start pose 50 mm above and beside the entry, ``angle`` [rad] about the vertical away
    from the cutting orientation (so the approach has to rotate)."""
    start = np.eye(4)
    c, s = math.cos(angle), math.sin(angle)
    about_normal = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    start[:3, :3] = about_normal @ cutting_orientation(plan.plan_frame)
    start[:3, 3] = plan.entry + np.array([0.03, 0.02, 0.05])
    return start


def test_short_single_pass_program():
    plan = short_plan()
    program = CutProgram(plan, home_tip_pose())
    assert program.passes == 1
    check_program(program, plan)


@pytest.mark.parametrize("angle", [0.3, math.pi / 2, 3.0])
def test_approach_rotates_into_the_cutting_orientation(angle: float):
    plan = short_plan()
    program = CutProgram(plan, rotated_start(plan, angle))
    approach = program.segments[0]
    assert np.linalg.norm(approach.rotation_axis_angle) == pytest.approx(angle, abs=1e-9)
    # The rotation takes at least angle / angular speed.
    assert approach.duration >= angle / DEFAULT_ANGULAR_SPEED
    check_program(program, plan)


def test_approach_angular_speed_argument():
    plan = short_plan()
    start = rotated_start(plan, 2.0)
    program = CutProgram(plan, start, angular_speed=0.1)
    assert program.segments[0].duration >= 2.0 / 0.1
    check_program(program, plan, max_samples=2000, angular_speed=0.1)
    with pytest.raises(AssertionError):  # and the checker sees a too slow limit
        check_program(CutProgram(plan, start, angular_speed=0.2), plan, angular_speed=0.1)


def test_multi_pass_last_pass_exactly_at_target():
    # 2.5 / 1.0 -> 3 passes at 1, 2, 2.5 mm.
    plan = short_plan(target_mm=2.5, pass_mm=1.0)
    program = CutProgram(plan, home_tip_pose())
    assert program.passes == 3
    np.testing.assert_allclose(plan.pass_depths(), [1e-3, 2e-3, 2.5e-3], rtol=0, atol=1e-15)
    check_program(program, plan)
    cut = [s for s in program.segments if s.phase == Phase.CUT][-1]
    bottom = np.eye(4)
    cut.pose_at(0.0, bottom)
    assert np.dot(plan.entry - bottom[:3, 3], plan.normal) == pytest.approx(2.5e-3, abs=1e-12)


def test_float_noise_pass_is_merged():
    # 0.3 / 0.1 is 2.9999999999999996 in floats: 3 passes, not a 4th of ~1e-19 m.
    plan = short_plan(target_mm=0.3, pass_mm=0.1)
    program = CutProgram(plan, home_tip_pose())
    assert program.passes == 3
    check_program(program, plan)


def test_sample_follows_segments_and_reports_done():
    plan = short_plan(target_mm=2.0, pass_mm=1.0)
    program = CutProgram(plan, home_tip_pose())
    out, ref = np.eye(4), np.eye(4)
    for seg in program.segments:
        mid = seg.t0 + 0.5 * seg.duration
        phase, pass_index = program.sample(mid, out)
        seg.pose_at(0.5 * seg.duration, ref)
        assert (phase, pass_index) == (seg.phase, seg.pass_index)
        np.testing.assert_allclose(out, ref, rtol=0, atol=EXACT)
    # Going back in time (the index cache must reset).
    phase, _ = program.sample(0.0, out)
    assert phase == Phase.APPROACH
    np.testing.assert_allclose(out, home_tip_pose(), rtol=0, atol=EXACT)
    phase, pass_index = program.sample(program.duration + 1.0, out)
    assert phase == Phase.DONE and pass_index == 1
    last = program.segments[-1]
    last.pose_at(last.duration, ref)
    np.testing.assert_array_equal(out, ref)


def test_approach_without_rotation():
    # A start pose already in the cutting orientation: a pure translation.
    plan = short_plan()
    start = np.eye(4)
    start[:3, :3] = cutting_orientation(plan.plan_frame)
    start[:3, 3] = plan.entry + np.array([0.03, -0.02, 0.05])
    program = CutProgram(plan, start)
    assert np.linalg.norm(program.segments[0].rotation_axis_angle) < 1e-12
    assert program.segments[0].trajectory.duration > 0.0
    check_program(program, plan)


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    target_cmm=st.integers(10, 1890),
    pass_fraction=st.floats(0.2, 2.0),
    length_mm=st.floats(7.0, 30.0),
    cutting=st.floats(0.5, 20.0),
    insertion=st.floats(0.5, 10.0),
    approach=st.floats(5.0, 100.0),
    retraction=st.floats(1.0, 20.0),
    acceleration=st.floats(20.0, 2000.0),
    jerk=st.floats(200.0, 20000.0),
    height=st.floats(1.0, 20.0),
)
def test_program_invariants_property(
    target_cmm: int,
    pass_fraction: float,
    length_mm: float,
    cutting: float,
    insertion: float,
    approach: float,
    retraction: float,
    acceleration: float,
    jerk: float,
    height: float,
):
    target_mm = target_cmm / 100.0
    # Whole 0.01 mm steps: the expected number of passes is exact integer arithmetic.
    pass_cmm = max(10, round(target_cmm * pass_fraction))
    plan = short_plan(
        length_mm=length_mm,
        target_mm=target_mm,
        pass_mm=pass_cmm / 100.0,
        approach_mm_s=approach,
        insertion_mm_s=insertion,
        cutting_mm_s=cutting,
        retraction_mm_s=retraction,
        acceleration_mm_s2=acceleration,
        jerk_mm_s3=jerk,
        approach_height_mm=height,
    )
    program = CutProgram(plan, home_tip_pose())
    assert program.passes == -(-target_cmm // pass_cmm)
    check_program(program, plan, max_samples=500)


def test_check_program_detects_a_wrong_speed():
    """The invariant checker is not a tautology: a cut profile at 2x the speed fails it."""
    plan = short_plan()
    program = CutProgram(plan, home_tip_pose())
    fast = dataclasses.replace(plan, speeds=dataclasses.replace(plan.speeds, cutting=0.010))
    with pytest.raises(AssertionError):
        check_program(CutProgram(fast, home_tip_pose()), plan)
    check_program(program, plan)


@pytest.mark.parametrize("turned", [False, True])
def test_a_path_segments_compiled_pose_is_its_numpy_definition(turned: bool):
    # The target of every tick of a curved cut comes from one compiled call; its definition is
    # SurfacePath.frame_at and local_cutting_orientation (numpy). Before, inside and beyond
    # each segment's ends, both ways along the path, the blade turned or not.
    plan = load_plan(CONSTRAINTS / "sacral_s_curve.toml")
    cell = load_cell()
    program = CutProgram(plan, home_tip_pose(), RobotModel.load(cell).tool, blade_turned=turned)
    cuts = [s for s in program.segments if isinstance(s, PathSegment)]
    assert cuts and {s.turned for s in cuts} == {turned}
    # A return runs back along the path (one pass here: made from the cut).
    segments = [*cuts, *(dataclasses.replace(s, sign=-1.0, s_start=s.s_start + 0.02) for s in cuts)]
    compiled, numpy_pose = np.eye(4), np.eye(4)
    worst = 0.0
    for seg in segments:
        for t in np.linspace(-0.1, seg.duration + 0.1, 301):
            seg.pose_at(t, compiled)
            seg.pose_reference(t, numpy_pose)
            worst = max(worst, float(np.abs(compiled - numpy_pose).max()))
    assert worst <= 1e-15
    # Beyond the path's ends the pose goes on along the end tangent.
    path, seg = plan.path, segments[0]
    assert path is not None
    for s_beyond in (-2e-3, path.length + 2e-3):
        moved = dataclasses.replace(seg, s_start=s_beyond, trajectory=seg.trajectory)
        moved.pose_at(-1.0, compiled)  # t clipped to 0: the pose at s_beyond
        moved.pose_reference(-1.0, numpy_pose)
        assert np.abs(compiled - numpy_pose).max() <= 1e-15


def test_a_fault_retract_leaves_the_bone_no_faster_than_the_insertion():
    """The abort's retract (a fault's, the operator's) from 3 mm deep: along the normal, out of
    the bone at most at the insertion speed, to SURFACE_CLEARANCE above the surface, then at the
    retraction speed to the approach height; from above that height, one stage."""
    from usoctl.motion import retract_segment

    plan = short_plan()
    frame = plan.plan_frame
    entry, normal = frame[:3, 3], frame[:3, 2]
    sp = plan.speeds
    assert sp.insertion < sp.retraction
    pose = np.eye(4)
    pose[:3, :3] = cutting_orientation(frame)
    pose[:3, 3] = entry + 0.005 * frame[:3, 0] - 0.003 * normal
    retract = retract_segment(plan, pose, 0)
    assert retract is not None and len(retract.stages) == 2
    dt = 1e-3
    out = np.eye(4)
    heights = []
    for t in np.arange(0.0, retract.duration + dt, dt):
        retract.pose_at(float(t), out)
        np.testing.assert_array_equal(out[:3, :3], pose[:3, :3])
        heights.append(float((out[:3, 3] - entry) @ normal))
    heights = np.array(heights)
    speed = np.diff(heights) / dt
    assert np.all(speed >= -EXACT)
    in_bone = heights[1:] <= 0.0
    assert in_bone.sum() > 100
    assert speed[in_bone].max() <= sp.insertion + SPEED_TOL
    assert speed.max() > sp.insertion * 2  # the retraction speed above the surface
    retract.stages[0].pose_at(retract.stages[0].duration, out)
    assert float((out[:3, 3] - entry) @ normal) == pytest.approx(SURFACE_CLEARANCE, abs=EXACT)
    assert heights[-1] == pytest.approx(plan.approach_height, abs=EXACT)
    pose[:3, 3] = entry + 0.005 * frame[:3, 0] + 0.002 * normal  # above the surface
    above = retract_segment(plan, pose, 0)
    assert above is not None and len(above.stages) == 1
