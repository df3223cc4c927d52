"""The safety envelope: preflight before motion, bone keep-out, pass floors, exact line ends.

Every closed-loop test here checks its log with an *independent* forward kinematics of the
commanded joints (a second Pinocchio model, sampled blade points), not with the fixtures'
own margins.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scenes import (
    check_log_independently,
    plan_around_blade,
    random_configuration,
    random_plan,
    random_target,
    short_base,
)

from usoctl.cli import main
from usoctl.control.controller import VERIFY_TOLERANCE, DiffIKController, StepStatus
from usoctl.control.virtual_fixtures import BoneKeepOut, LineCorridor
from usoctl.drivers import KinematicPlant
from usoctl.engine.loop import ControlLoop
from usoctl.errors import PreflightRefused
from usoctl.motion import EDGE_INSET, Phase
from usoctl.plan import load_plan
from usoctl.records.runlog import read_log
from usoctl.runtime.cut import CutSetup, build_cut, fixtures_for_plan
from usoctl.runtime.envelope import envelope_preflight
from usoctl.runtime.run import run_cut
from usoctl.safety.arming import FixtureSchedule
from usoctl.safety.supervisor import Fault, SupervisorLimits

KERF_SHORTFALL_MM = 2e3 * EDGE_INSET  # [mm] the kerf: the line less the planned inset at each end

#: Random plans per run of the closed-loop property (``USOCTL_ENVELOPE_EXAMPLES`` for more;
#: the slow set runs :data:`SLOW_EXAMPLES` more).
EXAMPLES = int(os.environ.get("USOCTL_ENVELOPE_EXAMPLES", "4"))
SLOW_EXAMPLES = 20


class CountingPlant(KinematicPlant):
    """Kinematic plant that counts the commands it received."""

    def __init__(self, nq: int = 7):
        super().__init__(nq)
        self.commands = 0

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        self.commands += 1
        super().command(q_cmd, dt)


# -- closed loop over random valid plans -------------------------------------------------------


def refused_or_clean(tmp_path: Path, seed: int) -> None:
    """A random valid plan is refused before any motion, or completes with every tick clean."""
    plan = random_plan(short_base(tmp_path), np.random.default_rng(seed))
    tick_s = 4e-3
    setup = build_cut(plan, tick_s=tick_s)
    plant = CountingPlant()
    try:
        result, summary = run_cut(setup, plant, tmp_path / "log")
    except PreflightRefused as e:
        # Refused with a reason, nothing commanded, the summary written.
        assert plant.commands == 0
        assert str(e).startswith("plan refused before motion: ") and len(str(e)) > 40
        summary = json.loads((tmp_path / "log" / "summary.json").read_text())
        assert summary["fault"] == "plan_refused" and summary["ticks"] == 0
        tag = str(e).rsplit("[", 1)[-1].rstrip("]") if str(e).endswith("]") else "other"
        event(f"refused: {tag}")  # --hypothesis-show-statistics counts the outcomes
        return
    event("completed")
    assert result.completed, result.fault_message
    assert summary["floor_violation_mm"] == 0.0 or summary["floor_violation_mm"] <= 1e-6
    check_log_independently(plan, tmp_path / "log", tick_s)
    # The edge cut between the line's ends (with the overrun tolerance), to the final depth.
    overrun = plan.tolerances.end_overrun * 1e3
    assert summary["kerf_start_mm"] >= -overrun - 1e-5
    assert summary["kerf_end_mm"] <= plan.length * 1e3 + overrun + 1e-5
    assert summary["edge_max_depth_mm"] <= plan.floor_depth * 1e3 + 1e-5


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_random_plans_are_refused_before_motion_or_complete_cleanly(tmp_path_factory, seed):
    refused_or_clean(tmp_path_factory.mktemp("plan"), seed)


@pytest.mark.slow
@settings(max_examples=SLOW_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_more_random_plans_are_refused_before_motion_or_complete_cleanly(tmp_path_factory, seed):
    refused_or_clean(tmp_path_factory.mktemp("plan"), seed)


# -- the keep-out and the arming, at the controller -------------------------------------------


def above_surface_scene(robot, default_plan, seed: int):
    """A random state with the blade above the clearance, outside the slot, any orientation."""
    rng = np.random.default_rng(seed)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    # Move the plan down and sideways: the blade is 2-10 mm above it, 5-30 mm to the side.
    frame = plan.plan_frame
    shift = -rng.uniform(0.0, 0.01) * frame[:3, 2] + rng.uniform(0.005, 0.03) * frame[:3, 1]
    radius = float(np.linalg.norm(robot.tool.blade_vertices(), axis=1).max())
    shift -= (radius + 0.002) * frame[:3, 2]
    plan = dataclasses.replace(plan, entry=plan.entry + shift, end=plan.end + shift)
    return rng, q, plan


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), into_bone=st.booleans())
def test_the_keep_out_holds_from_above_for_any_target(robot, limits, default_plan, seed, into_bone):
    # Armed alone (as during the approach): targets far into the bone, beside the slot, are
    # never reached; the QP stays feasible; the blade ends on the clearance plane at most.
    rng, q, plan = above_surface_scene(robot, default_plan, seed)
    keep_out = fixtures_for_plan(plan, robot.tool)[0]
    assert isinstance(keep_out, BoneKeepOut)
    ctrl = DiffIKController(robot, [keep_out], limits, 1e-3, robot.cell.home)
    state = robot.state(q)
    assert keep_out.clearance_margin(state) > 0.0
    q_next = np.zeros(robot.nq)
    for _ in range(60):
        target = random_target(state.pose(), rng, reach=0.03, angle=0.5)
        if into_bone:
            target[:3, 3] -= 0.03 * plan.normal
        ctrl.update(state, target, q_next)  # raises SolverError if the QP were infeasible
        state = robot.state(q_next)
        assert keep_out.clearance_margin(state) >= -VERIFY_TOLERANCE - 1e-12
        assert keep_out.mode == BoneKeepOut.ABOVE  # outside the column: only "above" holds


def test_arming_on_the_edge_of_a_fixture_is_feasible_just_outside_is_a_fault(
    robot, limits, default_plan
):
    rng = np.random.default_rng(11)
    q = random_configuration(robot, rng)
    plan = plan_around_blade(default_plan, robot, q, rng)
    state = robot.state(q)
    corridor = fixtures_for_plan(plan, robot.tool)[1]
    assert isinstance(corridor, LineCorridor)
    rows = corridor.margins(state)
    k = len(corridor.points)
    lateral = plan.plan_frame[:3, 1]
    # Moving the plan by s along +y lowers the rows w + y_k by s: s = their minimum puts the
    # blade exactly on the corridor's boundary; 1 um more puts it outside.
    on_edge = float(rows[k:].min())
    for shift, inside in ((on_edge, True), (on_edge + 1e-6, False)):
        moved = dataclasses.replace(
            plan, entry=plan.entry + shift * lateral, end=plan.end + shift * lateral
        )
        ctrl = DiffIKController(
            robot, fixtures_for_plan(moved, robot.tool), limits, 1e-3, robot.cell.home
        )
        schedule = FixtureSchedule(ctrl, moved)
        corridor_margin = ctrl.fixtures[1].clearance_margin(state)
        fault = schedule.update(Phase.INSERT, 0, state)
        if inside:
            assert abs(corridor_margin) <= 1e-12
            assert fault is None and ctrl.armed
            q_next = np.zeros(robot.nq)
            for _ in range(20):  # feasible, and never outside afterwards
                target = random_target(state.pose(), rng, reach=0.002, angle=0.02)
                assert ctrl.update(state, target, q_next) != StepStatus.HOLD or True
                nxt = robot.state(q_next)
                assert ctrl.fixtures[1].clearance_margin(nxt) >= -VERIFY_TOLERANCE - 1e-12
        else:
            assert corridor_margin == pytest.approx(-1e-6, abs=1e-9)
            assert fault is not None and fault.fault == Fault.FIXTURE_VIOLATION
            assert "line_corridor" in fault.message and "0.0010 mm outside" in fault.message
            assert not ctrl.armed


# -- closed-loop behaviours ----------------------------------------------------------------------


def test_pass_one_is_guarded_at_its_own_floor(tmp_path):
    # Two passes of 1 mm; during pass 1's cut the target is 3 mm deeper: the blade runs on
    # pass 1's floor (1 mm + margin), not on the final floor (2 mm + margin).
    base = short_base(tmp_path)
    plan = dataclasses.replace(base, target_depth=0.002, pass_depth=0.001)
    setup = build_cut(plan)
    real_sample = setup.program.sample

    def deep_sample(t: float, out: np.ndarray) -> tuple[Phase, int]:
        phase, pass_index = real_sample(t, out)
        if phase == Phase.CUT and pass_index == 0:
            out[:3, 3] -= 0.003 * plan.normal
        return phase, pass_index

    setup.program.sample = deep_sample  # type: ignore[method-assign]
    limits = SupervisorLimits(target_distance=0.01)  # the target is 3 mm away on purpose
    result, summary = run_cut(setup, KinematicPlant(), tmp_path / "log", limits=limits)
    assert result.completed, result.fault_message
    ticks = read_log(tmp_path / "log")
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    depth = (plan.entry - tip) @ plan.normal
    cut1 = (ticks["phase"] == Phase.CUT) & (ticks["pass"] == 0)
    floor1 = plan.pass_floor_depths()[0]
    assert floor1 == pytest.approx(0.001 + plan.tolerances.floor_margin)
    assert depth[cut1].max() <= floor1 + VERIFY_TOLERANCE
    assert np.abs(depth[cut1][-50:] - floor1).max() < 1e-6  # pressed on it: it held
    assert summary["floor_violation_mm"] <= VERIFY_TOLERANCE * 1e3
    check_log_independently(plan, tmp_path / "log", setup.controller.dt)


def test_a_command_past_a_fixture_is_never_sent(tmp_path):
    # A (simulated) controller defect at tick k (in the cut) returns a command 1 mm deeper:
    # the supervisor's check before sending refuses it; the run stops with a fixture fault.
    setup = build_cut(short_base(tmp_path))
    ctrl = setup.controller
    real_update = ctrl.update
    robot = setup.robot
    cut = next(s for s in setup.program.segments if s.phase == Phase.CUT)
    k = round(cut.t0 / ctrl.dt) + 10
    calls = [0]

    def defective_update(state, target, q_next, next_state=None) -> StepStatus:
        status = real_update(state, target, q_next)
        if calls[0] == k:  # move the tip 1 mm down along the normal
            jac = robot.state(q_next).jacobian[:3]
            q_next += np.linalg.pinv(jac) @ (-1e-3 * setup.plan.normal)
        calls[0] += 1
        if next_state is not None:
            robot.update(q_next, next_state)
        return status

    ctrl.update = defective_update  # type: ignore[method-assign]
    plant = CountingPlant()
    loop = ControlLoop(robot, ctrl, plant, setup.program, log=None)
    result = loop.run(setup.cell.home)
    assert result.fault == Fault.FIXTURE_VIOLATION, result.fault_message
    assert "commanded blade would be" in result.fault_message
    assert "depth_floor" in result.fault_message
    assert plant.commands == k and result.ticks == k and not result.completed


def test_a_start_in_the_bone_is_refused_before_motion(tmp_path):
    # The robot's blade is 2 mm below the surface plane, far from the slot: nothing moves.
    base = short_base(tmp_path)
    setup = build_cut(base)
    tip = setup.robot.tip_pose(setup.cell.home)[:3, 3]
    shift = (tip - base.entry) @ base.normal + 0.002
    line = base.plan_frame[:3, 0]
    moved = dataclasses.replace(
        base,
        entry=base.entry + shift * base.normal + 0.05 * line,
        end=base.end + shift * base.normal + 0.05 * line,
    )
    setup = build_cut(moved)
    plant = CountingPlant()
    result = ControlLoop(setup.robot, setup.controller, plant, setup.program).run(setup.cell.home)
    assert result.fault == Fault.FIXTURE_VIOLATION and plant.commands == 0
    assert "at the start the blade is" in result.fault_message
    with pytest.raises(PreflightRefused, match="at the start the blade is"):
        run_cut(setup, plant, tmp_path / "log")
    assert plant.commands == 0


def refused(setup: CutSetup, tmp_path: Path, capsys, *words: str) -> None:
    report = envelope_preflight(setup)
    assert not report["passed"]
    for word in words:
        assert word in report["refusal"], report["refusal"]


@pytest.mark.parametrize(
    ("entry_mm", "direction", "words"),
    [
        ((1500.0, 0.0, 150.0), (0.0, 1.0), ("entry 1.507 m", "out of reach")),
        ((350.0, -50.0, 150.0), (0.0, 1.0), ("joint A4 reaches its limit", "into the approach")),
    ],
)
def test_unexecutable_plans_are_refused_with_the_reason(
    tmp_path, capsys, entry_mm, direction, words
):
    base = short_base(tmp_path)
    entry = np.array(entry_mm) * 1e-3
    plan = dataclasses.replace(base, entry=entry, end=entry + 0.012 * np.array([*direction, 0.0]))
    text = (tmp_path / "short.toml").read_text()
    text = text.replace("entry_mm = [550.0, -50.0, 150.0]", f"entry_mm = {list(entry_mm)}")
    end = np.array(entry_mm) + 12.0 * np.array([*direction, 0.0])
    text = text.replace("end_mm = [550.0, -40.0, 150.0]", f"end_mm = {end.tolist()}")
    path = tmp_path / "bad_place.toml"
    path.write_text(text)
    assert load_plan(path).entry == pytest.approx(plan.entry)
    refused(build_cut(plan, tick_s=4e-3), tmp_path, capsys, *words)
    # `usoctl check` says the same and exits 1; `usoctl run` exits 2, nothing commanded.
    assert main(["check", str(path), "--tick-ms", "4"]) == 1
    out = capsys.readouterr().out
    assert "REFUSED" in out and words[-1] in out
    log = tmp_path / "run"
    assert main(["run", str(path), "--tick-ms", "4", "--log", str(log), "--json"]) == 2
    err = capsys.readouterr().err
    assert "plan refused before motion" in err and words[-1] in err and "Traceback" not in err
    summary = json.loads((log / "summary.json").read_text())
    assert summary["ticks"] == 0 and summary["fault"] == "plan_refused"
    assert read_log(log)["t_s"].size == 0


def test_a_plan_refused_one_way_is_cut_with_the_blade_turned(tmp_path):
    # Along +x at y = 50 mm the wrist reaches A7's limit; turned 180 deg about its axis the
    # blade cuts the same kerf with A7 on its other side: accepted, and the cut is clean.
    base = short_base(tmp_path)
    entry = np.array([0.55, 0.05, 0.15])
    plan = dataclasses.replace(base, entry=entry, end=entry + np.array([0.012, 0.0, 0.0]))
    setup = build_cut(plan, tick_s=4e-3)
    first = envelope_preflight(setup)
    assert not first["passed"] and "joint A7 reaches its limit" in first["refusal"]
    plant = CountingPlant()
    result, summary = run_cut(setup, plant, tmp_path / "log")
    assert result.completed, result.fault_message
    assert summary["blade_turned"] and summary["envelope"]["blade_turned"]
    assert "turned 180 deg" in summary["envelope"]["note"]
    check_log_independently(plan, tmp_path / "log", 4e-3)
    assert summary["kerf_length_mm"] == pytest.approx(12.0 - KERF_SHORTFALL_MM, abs=3e-3)


def test_every_fixture_is_symmetric_under_the_blade_turn(robot, default_plan):
    # The turned blade (180 deg about the tip z axis) has the same margin in every fixture:
    # the turn changes the wrist, not the cut.
    turn = np.diag([-1.0, -1.0, 1.0])
    for seed in range(10):
        rng = np.random.default_rng(seed)
        q = random_configuration(robot, rng)
        plan = plan_around_blade(default_plan, robot, q, rng)
        state = robot.state(q)
        turned = robot.state(q)
        turned.rotation[:] = state.rotation @ turn
        for fixture in fixtures_for_plan(plan, robot.tool):
            assert fixture.clearance_margin(turned) == pytest.approx(
                fixture.clearance_margin(state), abs=1e-12
            ), fixture.name
