"""Speeds the arm can follow along a curved path: the return between passes is slowed where the
path's bends need it (``usoctl.motion.path_rate_limits``), so that a plan valid by the rules is
never refused for a speed the planner chose.

The regression case: a sine path of 38 mm bending at 20 mm radius, 2 passes, approach speed
47.8 mm/s, was refused before motion ("the tip is 4.987 mm from its target for 51 ticks ...
0.21 s into the return of pass 1"); the same plan at 5 mm/s completed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from path_scenes import dense_curve, path_table, write_path_set

from usoctl import Cut
from usoctl.geometry.path import minimum_radius
from usoctl.motion import ANGULAR_ACCELERATION, ANGULAR_JERK, Phase, path_rate_limits

SHORT_CUT = Path(__file__).resolve().parent.parent / "examples" / "short_cut.toml"
LATERAL_MM = 1.0


def sine_points(radius_mm: float, length_mm: float = 38.0) -> np.ndarray:
    """The given points [mm] of a one-period sine on the plane z = 150 mm bending at
    ``radius_mm`` at its tightest."""
    amplitude = length_mm**2 / (4 * math.pi**2 * radius_mm)
    y = np.linspace(0.0, length_mm, 20)
    x = 550.0 + amplitude * np.sin(2 * math.pi * y / length_mm)
    return np.column_stack([x, -50.0 + y, np.full_like(y, 150.0)])


def sine_plan(tmp_path, radius_mm: float, passes: int, approach_mm_s: float, length_mm=38.0):
    """A one-period sine path on a plane bending at ``radius_mm`` at its tightest."""
    points = sine_points(radius_mm, length_mm)
    out = tmp_path / f"sine_{radius_mm:.1f}_{passes}_{approach_mm_s:.1f}.toml"
    write_path_set(out, SHORT_CUT, path_table(points), lateral_mm=LATERAL_MM)
    text = out.read_text().replace("target_mm = 1.0", f"target_mm = {float(passes)}")
    out.write_text(text.replace("approach_mm_s = 100.0", f"approach_mm_s = {approach_mm_s}"))
    return out


def test_the_return_turns_the_blade_no_faster_than_the_approach_allows(tmp_path) -> None:
    cut = Cut.from_plan(sine_plan(tmp_path, 20.0, 2, 47.8), tick_s=4e-3)
    setup = cut._setup()
    program, path = setup.program, cut.plan.path
    assert path is not None
    (ret,) = [s for s in program.segments if s.phase is Phase.RETURN]
    kg, _, turn = path.curvatures()
    w = float(np.hypot(kg, turn).max())
    assert 1 / w == pytest.approx(20e-3, rel=0.05)  # the sine's tightest bend
    # Sampled independently: the tip's orientation turns within 0.25 rad/s (+ sampling).
    pose, prev = np.eye(4), None
    worst = 0.0
    for t in np.arange(0.0, ret.duration, 1e-3):
        ret.pose_at(t, pose)
        if prev is not None:
            c = (np.trace(prev.T @ pose[:3, :3]) - 1.0) / 2.0
            worst = max(worst, math.acos(min(1.0, c)) / 1e-3)
        prev = pose[:3, :3].copy()
    assert 0.1 < worst <= 0.25 * 1.02, worst
    limits = path_rate_limits(path, 0.0, path.length, (47.8e-3, 1.0, 20.0), (0.25, 1.0, 10.0))
    assert limits == pytest.approx((0.25 / w, ANGULAR_ACCELERATION / w, ANGULAR_JERK / w))


@pytest.mark.slow  # a curved rehearsal on the reference tick: 14 s here
def test_the_sine_plan_that_was_refused_for_its_return_speed_is_accepted(tmp_path) -> None:
    cut = Cut.from_plan(sine_plan(tmp_path, 20.0, 2, 47.8), tick_s=4e-3)
    report = cut.check()
    assert report["passed"], report["refusal"]


SPEED_WORDS = ("too fast", "from its target")


#: Random valid curved plans: bends 1.5-3x the rules' minimum radius, 1-3 passes, approach
#: speed 5-100 mm/s (:func:`random_sine_plan`).
RANDOM_SINE = {
    "ratio": st.floats(1.5, 3.0),
    "passes": st.integers(1, 3),
    "approach": st.floats(5.0, 100.0),
}


def random_radius_mm(ratio: float) -> float:
    """``ratio`` times the rules' minimum bend radius at the sine plans' corridor [mm]."""
    return ratio * minimum_radius(LATERAL_MM * 1e-3, 6.4e-3, 1e-3) * 1e3


def random_sine_plan(tmp: Path, ratio: float, passes: int, approach: float) -> Path:
    """A sine plan bending at ``ratio`` times the rules' minimum radius."""
    return sine_plan(tmp, random_radius_mm(ratio), passes, round(approach, 1))


@pytest.mark.slow
@settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck))
@given(**RANDOM_SINE)
def test_random_curved_plans_are_never_refused_for_the_planners_speed(
    tmp_path_factory, ratio: float, passes: int, approach: float
) -> None:
    plan = random_sine_plan(tmp_path_factory.mktemp("sine"), ratio, passes, approach)
    report = Cut.from_plan(plan, tick_s=4e-3).check()
    refusal = report["refusal"] or ""
    assert report["passed"] or not any(w in refusal for w in SPEED_WORDS), refusal


def test_a_cut_too_fast_for_a_bend_is_refused_with_a_speed_that_follows(tmp_path) -> None:
    # 20 mm/s along a 10.5 mm bend (the rules allow 10 mm at this corridor): the rehearsal
    # refuses it during the cut and names the speed that keeps the blade's turn within the
    # approach's 0.25 rad/s; at that speed the same plan is accepted.
    plan = sine_plan(tmp_path, 10.5, 1, 20.0)
    plan.write_text(plan.read_text().replace("cutting_mm_s = 5.0", "cutting_mm_s = 20.0"))
    report = Cut.from_plan(plan, tick_s=4e-3).check()
    assert not report["passed"] and "into the cut of pass 1" in report["refusal"]
    words = report["refusal"].split("a cutting speed of at most ")[1]
    speed = float(words.split(" mm/s")[0])
    assert speed == pytest.approx(0.25 * 10.5, rel=0.05)
    plan.write_text(plan.read_text().replace("cutting_mm_s = 20.0", f"cutting_mm_s = {speed}"))
    report = Cut.from_plan(plan, tick_s=4e-3).check()
    assert report["passed"], report["refusal"]


def check_every_tick_along_the_sine(cut, points_mm: np.ndarray, folder: Path) -> dict:
    """Every logged tick (approach, insertion, cut, return, retract), from the commanded joints
    with a robot model of its own, against a dense spline of the given points (scipy, not
    usoctl.geometry): no blade point below the surface plane outside the kerf column (lateral
    half-width, the path's ends); armed, the edge ends within the corridor and the edge corners
    above the pass floor. Returns the worst figures [mm]."""
    from scenes import blade_samples
    from scipy.spatial import cKDTree

    from usoctl.model.kinematics import RobotModel
    from usoctl.records.runlog import read_log

    plan = cut.plan
    curve = dense_curve(points_mm, lambda x, y: np.full_like(x, 150.0))
    tangent = np.gradient(curve, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    lateral_axis = np.cross([0.0, 0.0, 1.0], tangent)
    tree = cKDTree(curve)
    robot = RobotModel.load(None, plan.tool)
    ticks = read_log(folder)
    q = np.column_stack([ticks[f"q_cmd_{i + 1}"] for i in range(robot.nq)])
    armed = ticks["phase"] >= Phase.INSERT
    half_width = (plan.tolerances.lateral + robot.tool.blade_thickness / 2) * 1e3
    samples, ends, corners = blade_samples(robot), robot.tool.edge_ends(), robot.tool.edge_corners()
    floor_mm = plan.floor_depth * 1e3
    worst = {"outside_kerf": -np.inf, "lateral": 0.0, "below_floor": -np.inf, "ticks": len(q)}
    last = len(curve) - 1
    for qk, is_armed in zip(q, armed, strict=True):
        pose = robot.tip_pose(qk)
        p = (samples @ pose[:3, :3].T + pose[:3, 3]) * 1e3
        below = p[p[:, 2] < 150.0]
        if len(below):
            _, j = tree.query(below)
            rel = below - curve[j]
            out_lateral = np.abs((rel * lateral_axis[j]).sum(axis=1)) - half_width
            # Past an end: the foot is the end sample and the point lies beyond it.
            past = np.where(j == 0, -(rel * tangent[0]).sum(axis=1), -np.inf)
            past = np.maximum(past, np.where(j == last, (rel * tangent[last]).sum(axis=1), -np.inf))
            worst["outside_kerf"] = max(worst["outside_kerf"], float(np.max([out_lateral, past])))
        if not is_armed:
            continue
        e = (ends @ pose[:3, :3].T + pose[:3, 3]) * 1e3
        _, j = tree.query(e)
        lat = np.abs(((e - curve[j]) * lateral_axis[j]).sum(axis=1)).max()
        worst["lateral"] = max(worst["lateral"], float(lat))
        c = (corners @ pose[:3, :3].T + pose[:3, 3]) * 1e3
        worst["below_floor"] = max(worst["below_floor"], float(150.0 - c[:, 2].min() - floor_mm))
    return worst


@pytest.mark.slow  # up to 4 curved cuts on the kinematic plant, every tick checked
@settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck))
@given(**RANDOM_SINE)
def test_random_curved_plans_keep_every_tick_inside_the_fixtures(
    tmp_path_factory, ratio: float, passes: int, approach: float
) -> None:
    # The random curved plans above, run (or refused before motion for a reason the rules
    # name), every tick of every phase checked independently.
    tmp = tmp_path_factory.mktemp("sine")
    cut = Cut.from_plan(random_sine_plan(tmp, ratio, passes, approach), tick_s=4e-3)
    outcome = cut.run(log=tmp / "log")
    message = outcome.summary.get("fault_message") or ""
    if outcome.summary.get("fault") == "plan_refused":  # before motion, not for its speed
        assert outcome.summary["ticks"] == 0
        assert not any(w in message for w in SPEED_WORDS), message
        return
    assert outcome.result.completed, message
    worst = check_every_tick_along_the_sine(cut, sine_points(random_radius_mm(ratio)), tmp / "log")
    tol = 1e-3  # [mm]: the spline's own sampling (0.2 um apart) and the path's stations
    assert worst["outside_kerf"] <= tol, worst
    assert worst["lateral"] <= LATERAL_MM + tol, worst
    assert worst["below_floor"] <= tol, worst
