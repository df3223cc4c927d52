"""The public API: a cut stepped from the caller's own loop, with public names only.

The stepped controller must be the run's controller: the same commands as the built-in loop,
tick for tick, and every check of the loop (envelope preflight, start, measurement, blade,
time), with a fault as a status, never an exception.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scenes import short_default_plan

import usoctl
from usoctl import Cut, Fault, Phase, ProcedureState, TickStatus

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SHORT_CUT = EXAMPLES / "short_cut.toml"
TICK_S = 4e-3


@pytest.fixture(scope="module")
def cut() -> Cut:
    built = Cut.from_plan(SHORT_CUT, tick_s=TICK_S)
    assert built.check()["passed"]  # rehearsed once: every controller of the cut reuses it
    return built


def drive(
    controller: usoctl.CutController,
    q0: np.ndarray,
    measure: Callable[[int, np.ndarray], np.ndarray] | None = None,
    max_ticks: int = 10_000,
) -> list[usoctl.Step]:
    """The caller's loop: a robot that goes where commanded (``measure`` may disturb it)."""
    q, steps = np.array(q0, dtype=float), []
    for k in range(max_ticks):
        step = controller.update(measure(k, q) if measure else q, k * controller.dt)
        steps.append(step.copy())
        if step.ended:
            return steps
        q = step.command.copy()
    raise AssertionError("the run did not end")


def test_a_stepped_cut_gives_the_loops_commands_tick_for_tick(cut: Cut, tmp_path: Path) -> None:
    seen: list[tuple[int, float]] = []
    outcome = cut.run(
        "kinematic", log=tmp_path / "run", on_tick=lambda s: seen.append((s.tick, s.t))
    )
    assert outcome.completed and outcome.log == tmp_path / "run"
    # on_tick saw every sent tick, in order.
    assert [k for k, _ in seen] == list(range(outcome.result.ticks))
    assert seen[-1][1] == pytest.approx(outcome.result.ticks * TICK_S)
    logged = usoctl.read_log(tmp_path / "run")
    q_cmd = np.column_stack([logged[f"q_cmd_{j + 1}"] for j in range(cut.joints)])

    controller = cut.new_controller()
    assert controller.preflight() == cut.check()
    steps = drive(controller, cut.home)
    last = steps[-1]
    assert last.status is TickStatus.DONE and last.fault is None
    commands = np.array([s.command for s in steps[:-1]])
    assert commands.shape == q_cmd.shape == (outcome.result.ticks, cut.joints)
    np.testing.assert_array_equal(commands, q_cmd)  # the same controller code, bit for bit
    np.testing.assert_array_equal(last.command, commands[-1])  # done: hold the last one
    # What each step says about itself holds.
    floor = np.array([s.margin("depth_floor") for s in steps[:-1]])
    armed = np.isfinite(floor)
    assert armed.any() and not armed[0]  # armed at the insertion, not during the approach
    assert floor[armed].min() >= -1e-9
    assert all(np.all(s.margins[0] >= -1e-9) for s in steps)  # the keep-out from tick 0
    on = [s.phase for s in steps if s.generator_on]
    assert on and set(on) <= {Phase.INSERT, Phase.CUT}
    np.testing.assert_allclose(steps[10].tip, cut.tip_position(steps[10].command), atol=1e-12)
    assert [s.tick for s in steps[:3]] == [0, 1, 2]
    result = controller.result()
    assert result.completed and result.ticks == outcome.result.ticks
    assert result.min_margins == pytest.approx(outcome.result.min_margins, abs=1e-12)
    # Ended: every further call returns the same step and holds.
    again = controller.update(np.full(cut.joints, np.nan), 99.0)
    assert again.status is TickStatus.DONE
    np.testing.assert_array_equal(again.command, last.command)


def test_an_exception_in_on_tick_ends_the_run_in_the_safe_state(cut: Cut) -> None:
    def boom(step: usoctl.Step) -> None:
        if step.tick == 20:
            raise RuntimeError("the GUI went away")

    outcome = cut.run("kinematic", on_tick=boom)
    assert not outcome.completed and outcome.fault is Fault.DRIVER and outcome.log is None
    assert "on_tick callback: RuntimeError: the GUI went away" in outcome.result.fault_message
    assert outcome.result.ticks == 21


def test_a_measurement_off_its_command_is_a_fault_status_holding_the_last_command(
    cut: Cut,
) -> None:
    def measure(k: int, q: np.ndarray) -> np.ndarray:
        if k == 30:
            q = q.copy()
            q[1] += 0.05  # [rad] far beyond the tracking limit
        return q

    steps = drive(cut.new_controller(), cut.home, measure)
    last = steps[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.TRACKING_ERROR
    assert "joint A2" in last.message
    np.testing.assert_array_equal(last.command, steps[-2].command)  # hold: nothing new
    assert not last.generator_on


def test_a_measured_blade_below_the_floor_is_a_fault_within_the_tracking_limit(cut: Cut) -> None:
    # 0.05 deg on A2 (inside the tracking limit) from 20 ticks into the cut: the measured blade
    # is below the floor; the stepper's measured-blade check stops on that measurement.
    controller = cut.new_controller()
    offset = np.deg2rad(0.05)
    assert offset < usoctl.SupervisorLimits().tracking_error
    cutting: list[int] = []

    def measure(k: int, q: np.ndarray) -> np.ndarray:
        if controller.step.phase == Phase.CUT:
            cutting.append(k)
        if len(cutting) > 20:
            q = q.copy()
            q[1] += offset
        return q

    steps = drive(controller, cut.home, measure)
    last = steps[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.FIXTURE_VIOLATION
    assert "measured blade" in last.message and "depth_floor" in last.message
    assert len(steps) == cutting[20] + 1  # on the first offset measurement
    result = controller.result()
    assert result.measured_floor_violation > 1e-4 and result.floor_violation == 0.0


def test_a_nan_measurement_is_a_bad_measurement(cut: Cut) -> None:
    def measure(k: int, q: np.ndarray) -> np.ndarray:
        return q * np.nan if k == 5 else q

    steps = drive(cut.new_controller(), cut.home, measure)
    assert steps[-1].fault is Fault.BAD_MEASUREMENT and len(steps) == 6


def test_time_must_advance_and_late_ticks_are_counted_then_faults(cut: Cut) -> None:
    controller = cut.new_controller()
    q = cut.home
    for k in range(3):
        q = controller.update(q, k * TICK_S).command.copy()
    step = controller.update(q, 2 * TICK_S)  # the same time again
    assert step.status is TickStatus.FAULT and step.fault is Fault.BAD_MEASUREMENT
    assert "does not advance" in step.message

    late = usoctl.SupervisorLimits(late_ticks=2)
    controller = Cut.from_plan(cut.plan, cut.cell, tick_s=TICK_S, limits=late).controller
    q, t = cut.home, 0.0
    statuses: list[TickStatus] = []
    for _ in range(6):
        step = controller.update(q, t)
        statuses.append(step.status)
        q, t = step.command.copy(), t + 3 * TICK_S  # every tick two periods late
        if step.ended:
            break
    assert step.fault is Fault.LATE_TICKS, statuses
    assert controller.result().deadline_misses == 3  # the fault after late_ticks + 1

    patient = cut.new_controller(realtime=False)
    q, t = cut.home, 0.0
    for _ in range(6):
        step = patient.update(q, t)
        q, t = step.command.copy(), t + 3 * TICK_S
    assert not step.ended and patient.result().deadline_misses == 5


def test_a_start_away_from_home_is_refused_with_nothing_commanded(cut: Cut) -> None:
    away = cut.home.copy()
    away[0] += 0.1
    controller = cut.new_controller()
    step = controller.update(away, 0.0)
    assert step.status is TickStatus.REFUSED and step.fault is Fault.JOINT_LIMIT
    assert "from the planned start pose" in step.message
    np.testing.assert_array_equal(step.command, away)


def test_a_plan_the_robot_cannot_execute_is_refused_before_the_first_command(
    tmp_path: Path,
) -> None:
    far = tmp_path / "far.toml"
    text = SHORT_CUT.read_text()
    far.write_text(
        text.replace(
            "entry_mm = [550.0, -50.0, 150.0]", "entry_mm = [1550.0, -50.0, 150.0]"
        ).replace("end_mm = [550.0, -40.0, 150.0]", "end_mm = [1550.0, -40.0, 150.0]")
    )
    refused = Cut.from_plan(far, tick_s=TICK_S)
    step = refused.controller.update(refused.home, 0.0)
    assert step.status is TickStatus.REFUSED and step.fault is Fault.PLAN_REFUSED
    assert "out of reach" in step.message
    np.testing.assert_array_equal(step.command, refused.home)
    outcome = refused.run("kinematic")  # the built-in loop: an outcome, not an exception
    assert outcome.fault is Fault.PLAN_REFUSED and outcome.result.ticks == 0


def test_every_controller_of_a_cut_runs_the_program_its_rehearsal_accepted(tmp_path: Path) -> None:
    # Along +x at y = 50 mm the wrist reaches A7's limit; the rehearsal accepts the blade
    # turned 180 deg. The rehearsal runs once per cut: a later controller must get the turned
    # program too, not the refused one.
    path = tmp_path / "turned.toml"
    path.write_text(
        SHORT_CUT.read_text()
        .replace("entry_mm = [550.0, -50.0, 150.0]", "entry_mm = [550.0, 50.0, 150.0]")
        .replace("end_mm = [550.0, -40.0, 150.0]", "end_mm = [562.0, 50.0, 150.0]")
    )
    turned = Cut.from_plan(path, tick_s=TICK_S)
    first = turned.new_controller()
    report = first.preflight()
    assert report["passed"] and report["blade_turned"], report
    assert "joint A7 reaches its limit" in report["note"]
    steps = drive(first, turned.home)
    assert steps[-1].status is TickStatus.DONE, steps[-1].message
    # The second controller (no rehearsal of its own) runs the same program: the same
    # commands from the first tick (the approach already turns the wrist the other way).
    second, q = turned.new_controller(), turned.home
    for k in range(100):
        step = second.update(q, k * TICK_S)
        np.testing.assert_array_equal(step.command, steps[k].command)
        q = step.command.copy()
    assert second.report is not None and second.report["blade_turned"]


def test_an_abort_retracts_then_ends_in_a_fault_status(cut: Cut) -> None:
    controller = cut.new_controller()
    aborted_at: dict[str, int] = {}

    def measure(k: int, q: np.ndarray) -> np.ndarray:
        if k == 1:
            with pytest.raises(RuntimeError):
                cut.new_controller().procedure  # noqa: B018 - not started: no procedure
        if k > 1 and not aborted_at and controller.step.phase == Phase.CUT:
            controller.procedure.request_abort("operator")
            aborted_at["k"] = k
        return q

    steps = drive(controller, cut.home, measure)
    assert aborted_at
    states = {s.procedure for s in steps}
    assert ProcedureState.RETRACTING in states
    last = steps[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.OPERATOR_ABORT
    assert last.procedure is ProcedureState.HELD
    # Out of the kerf: the tip ends above the surface, with every fixture held.
    surface_z = cut.plan.entry[2]
    assert last.tip[2] > surface_z
    assert min(s.margin("depth_floor") for s in steps if s.phase == Phase.RETRACT) >= -1e-9


def test_the_public_names_are_importable_and_typed() -> None:
    assert set(usoctl.__all__) <= set(dir(usoctl))
    for name in usoctl.__all__:
        assert getattr(usoctl, name) is not None
    with pytest.raises(AttributeError):
        _ = usoctl.not_a_name  # type: ignore[attr-defined]
    assert (Path(usoctl.__file__).parent / "py.typed").exists()


def test_import_usoctl_loads_no_robot_model() -> None:
    code = "import sys, usoctl; print('pinocchio' in sys.modules, 'mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_a_cut_with_the_tracker_in_the_loop_through_the_public_api(tmp_path: Path) -> None:
    """``Cut.tracked_deflection`` + ``Cut.run(compensator=...)`` on the bench's elastic plant
    with its tracker model as the lab's tracker: the cut completes, the tracker's samples are
    used, and the summary says what the filter did."""

    from usoctl.sim import OnlineTracker, Tracker, resolve_bench_cell
    from usoctl.sim.elastic_plant import ElasticPlant

    bench = resolve_bench_cell("default")
    plan = short_default_plan(0.012, cutting_speed_mm_s=3.0)
    cut = Cut(plan, bench.cell, tick_s=bench.fri.period)
    assert plan.tool is not None
    plant = ElasticPlant(bench, plan.tool, plan.plan_frame, seed=2)
    tracker = OnlineTracker(
        Tracker(bench.tracker, bench.calibration, plan.entry, seed=7),
        lambda: plant.t,
        plant.true_tip,
    )
    fusion = cut.tracked_deflection(tracker, bench.joints.stiffness)
    assert isinstance(fusion, usoctl.TrackedDeflection)
    outcome = cut.run(plant, log=tmp_path / "run", compensator=fusion)
    assert outcome.completed, outcome.result.fault_message
    report = outcome.summary["compensation"]
    assert report["kind"] == "tracker" and report["dynamic"] is True
    assert report["accepted"] > 0.9 * tracker.samples - 5
    assert outcome.result.command_below_floor <= bench.cell.guards.max_compensation + 1e-9


def test_the_deflection_monitor_guards_the_true_blade_without_shifting_the_command(
    tmp_path: Path,
) -> None:
    """``Cut.deflection_monitor``: the cut completes on the bench's elastic plant, the summary
    reports what the monitor saw (the blade pushed off by the cutting force), and the commanded
    blade never goes below the floor (nothing is compensated)."""

    from usoctl.sim import resolve_bench_cell
    from usoctl.sim.elastic_plant import ElasticPlant

    bench = resolve_bench_cell("default")
    plan = short_default_plan(0.012, cutting_speed_mm_s=3.0)
    cut = Cut(plan, bench.cell, tick_s=bench.fri.period)
    assert plan.tool is not None
    plant = ElasticPlant(bench, plan.tool, plan.plan_frame, seed=2)
    monitor = cut.deflection_monitor(bench.joints.stiffness)
    assert isinstance(monitor, usoctl.DeflectionMonitor)
    outcome = cut.run(plant, log=tmp_path / "run", compensator=monitor)
    assert outcome.completed, outcome.result.fault_message
    report = outcome.summary["compensation"]
    assert report["kind"] == "monitor" and report["torque"] == "springs"
    assert report["max_offset_mm"] > 0.03 and report["unavailable_ticks"] == 0
    assert outcome.result.command_below_floor == 0.0
