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
from path_scenes import path_table, write_path_set

from usoctl import Cut
from usoctl.geometry.path import minimum_radius
from usoctl.motion import ANGULAR_ACCELERATION, ANGULAR_JERK, Phase, path_rate_limits

SHORT_CUT = Path(__file__).resolve().parent.parent / "examples" / "short_cut.toml"
LATERAL_MM = 1.0


def sine_plan(tmp_path, radius_mm: float, passes: int, approach_mm_s: float, length_mm=38.0):
    """A one-period sine path on a plane bending at ``radius_mm`` at its tightest."""
    amplitude = length_mm**2 / (4 * math.pi**2 * radius_mm)
    y = np.linspace(0.0, length_mm, 20)
    x = 550.0 + amplitude * np.sin(2 * math.pi * y / length_mm)
    points = np.column_stack([x, -50.0 + y, np.full_like(y, 150.0)])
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


@pytest.mark.slow
@settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    ratio=st.floats(1.5, 3.0),
    passes=st.integers(1, 3),
    approach=st.floats(5.0, 100.0),
)
def test_random_curved_plans_are_never_refused_for_the_planners_speed(
    tmp_path_factory, ratio: float, passes: int, approach: float
) -> None:
    rule = minimum_radius(LATERAL_MM * 1e-3, 6.4e-3, 1e-3) * 1e3
    plan = sine_plan(tmp_path_factory.mktemp("sine"), ratio * rule, passes, round(approach, 1))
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
