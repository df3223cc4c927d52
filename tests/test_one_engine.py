"""One engine for every entry point: a lab's own loop through the public API alone, given the
same measurements, issues the same commands as ``usoctl run``, and gets the same checks.

The command line's runs are the reference (``usoctl run ... --log``: every commanded joint
vector in ``ticks.bin``); the own loop drives the same plant through ``usoctl.Cut`` and
``usoctl.Measurement`` only, handing it every measurement the plant reports (joints, external
torques, the springs' torque, tracked tip samples).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scenes import write_short_constraint_set

import usoctl
from usoctl import Cut, Fault, Measurement, TickStatus
from usoctl.cli import main

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SHORT_CUT = EXAMPLES / "short_cut.toml"


def cli_commands(tmp_path: Path, *argv: str) -> tuple[np.ndarray, dict]:
    """``usoctl run`` with ``argv``: the logged commands (ticks, n) and the summary."""
    folder = tmp_path / "cli"
    main(["run", *argv, "--json", "--log", str(folder)])
    log = usoctl.read_log(folder)
    q_cmd = np.column_stack([log[f"q_cmd_{j + 1}"] for j in range(7)])
    return q_cmd, json.loads((folder / "summary.json").read_text())


def own_loop(controller: usoctl.CutController, driver, tracker=None) -> list[usoctl.Step]:
    """A lab's loop: the robot's every report goes into the measurement, the command out."""
    n, dt = controller.home.size, controller.dt
    q = driver.start(controller.home.copy())
    tau_ext, tau_springs, tip = np.zeros(n), np.zeros(n), np.zeros(3)
    steps: list[usoctl.Step] = []
    k = 0
    measurement = Measurement(q.copy(), 0.0)
    while True:
        step = controller.update(measurement)
        steps.append(step.copy())
        if step.ended:
            driver.stop()
            return steps
        driver.command(step.command, dt)
        driver.measured(q)
        k += 1
        t = k * dt
        samples, taken = [], []
        if tracker is not None:
            while True:
                age = tracker.poll(tip)
                if age != age:
                    break
                samples.append(tip.copy())
                taken.append(t - age)
        measurement = Measurement(
            q.copy(),
            t,
            tau_ext=tau_ext.copy() if driver.external_torque(tau_ext) else None,
            tau_springs=tau_springs.copy() if driver.deflecting_torque(tau_springs) else None,
            tracked_tip=np.array(samples) if samples else None,
            tracked_t=np.array(taken) if samples else None,
        )


def commands_of(steps: list[usoctl.Step]) -> np.ndarray:
    """The commands sent (every step but the one that ended the run)."""
    return np.array([s.command for s in steps if not s.ended])


@pytest.mark.parametrize("robot", ["kinematic", "mujoco"])
def test_an_own_loop_issues_the_cli_commands_bit_for_bit(tmp_path: Path, robot: str) -> None:
    q_cli, summary = cli_commands(tmp_path, str(SHORT_CUT), "--robot", robot, "--tick-ms", "4")
    assert summary["completed"] and summary["controller"]["tick"] == "compiled"
    cut = Cut.from_plan(SHORT_CUT, tick_s=4e-3)  # the command line's default tick
    controller = cut.new_controller(realtime=False)
    steps = own_loop(controller, cut.driver(robot))
    assert steps[-1].status is TickStatus.DONE, steps[-1].message
    q_own = commands_of(steps)
    assert q_own.shape == q_cli.shape
    np.testing.assert_array_equal(q_own, q_cli)


def elastic_cut(tmp_path: Path, compensation: str):
    """The bench's elastic arm: the command line's run and the same cut for an own loop."""
    from usoctl.sim import OnlineTracker, Tracker, resolve_bench_cell
    from usoctl.sim.elastic_plant import ElasticPlant
    from usoctl.testbed.elastic_robot import bench_command_lag, bench_servo_lag

    plan_file = tmp_path / "cut.toml"
    write_short_constraint_set(plan_file, 12.0, 4.0, cutting_mm_s=3.0, fast=False)
    argv = (str(plan_file), "--robot", "elastic", "--compensation", compensation)
    q_cli, summary = cli_commands(tmp_path, *argv, "--seed", "3")
    bench = resolve_bench_cell("default")
    cut = Cut.from_plan(plan_file, bench.cell, tick_s=bench.fri.period)
    plan, tool = cut.plan, cut.plan.tool
    assert tool is not None
    plant = ElasticPlant(bench, tool, plan.plan_frame, path=plan.path, seed=3)
    k = bench.compensation_stiffness
    # The lab's servo lag term: its robot's servo gains (the bench cell's, as the command line).
    lag = bench_servo_lag(bench, bench.fri.period)
    tracker = None
    if compensation == "torque":
        compensator = cut.torque_compensation(
            k,
            filter_time=bench.compensation.filter_time,
            servo_lag=lag,
            release_filter=bench.compensation.release_time,
            command_lag=bench_command_lag(bench),
        )
    else:
        # The lab's tracker, read by its own loop (the command line's: the same seed).
        model = Tracker(bench.tracker, bench.calibration, plan.entry, seed=3 + 1000)
        tracker = OnlineTracker(model, lambda: plant.t, plant.true_tip)
        compensator = cut.tracked_deflection(None, k, tracker_noise=tracker.noise, servo_lag=lag)
    controller = cut.new_controller(realtime=False, compensator=compensator)
    return q_cli, summary, controller, plant, tracker


@pytest.mark.slow
@pytest.mark.parametrize("compensation", ["torque", "tracker"])
def test_an_own_loop_on_the_elastic_bench_issues_the_cli_commands(
    tmp_path: Path, compensation: str
) -> None:
    q_cli, summary, controller, plant, tracker = elastic_cut(tmp_path, compensation)
    assert summary["completed"], summary["fault_message"]
    steps = own_loop(controller, plant, tracker)
    assert steps[-1].status is TickStatus.DONE, steps[-1].message
    q_own = commands_of(steps)
    assert q_own.shape == q_cli.shape
    np.testing.assert_allclose(q_own, q_cli, rtol=0.0, atol=1e-12)
    # The step says that the command is compensated, and by how much.
    assert controller.compensation == compensation
    shifted = [s for s in steps if s.compensation_active]
    assert shifted and max(np.linalg.norm(s.deflection) for s in shifted) > 1e-6
    report = controller.compensation_report()
    assert report is not None and report["kind"] == compensation
    if compensation == "tracker":
        assert report["accepted"] > 0


@pytest.fixture(scope="module")
def cut() -> Cut:
    built = Cut.from_plan(SHORT_CUT, tick_s=4e-3)
    assert built.check()["passed"]
    return built


def drive(controller, measure, max_ticks: int = 5000) -> list[usoctl.Step]:
    """A robot that goes where commanded; ``measure(k, q)`` makes each tick's measurement."""
    q, steps = controller.home.copy(), []
    for k in range(max_ticks):
        step = controller.update(measure(k, q))
        steps.append(step.copy())
        if step.ended:
            return steps
        q = step.command.copy()
    raise AssertionError("the run did not end")


def test_torques_far_above_the_force_limit_retract_then_fault_naming_the_force(cut: Cut) -> None:
    controller = cut.new_controller(realtime=False)
    push = np.full(7, 60.0)  # tens of newtons at the blade through any tip Jacobian

    def measure(k: int, q: np.ndarray) -> Measurement:
        return Measurement(q, k * controller.dt, tau_ext=push if k >= 200 else np.zeros(7))

    steps = drive(controller, measure)
    last = steps[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.FORCE_LIMIT, last.message
    assert "estimated blade force" in last.message and " N " in last.message
    result = controller.result()
    assert result.fault_tick >= 200 and result.max_blade_force > 20.0
    # It retracted first (a retract fault): the procedure aborted, then held.
    assert any(state == "aborting" for _, state, _ in result.transitions), result.transitions


def test_without_torques_the_same_run_completes(cut: Cut) -> None:
    controller = cut.new_controller(realtime=False)
    steps = drive(controller, lambda k, q: Measurement(q, k * controller.dt, tau_ext=np.zeros(7)))
    assert steps[-1].status is TickStatus.DONE, steps[-1].message
    assert controller.result().max_blade_force == 0.0


def test_torques_that_stop_coming_are_a_bad_measurement(cut: Cut) -> None:
    controller = cut.new_controller(realtime=False)
    limit = cut.limits.torque_missing_ticks if cut.limits else 10

    def measure(k: int, q: np.ndarray) -> Measurement:
        return Measurement(q, k * controller.dt, tau_ext=np.zeros(7) if k < 100 else None)

    steps = drive(controller, measure)
    last = steps[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.BAD_MEASUREMENT
    assert "stopped reporting external joint torques" in last.message
    # The 11th measurement without them (k = 110) is of tick 109's command.
    assert last.tick == 100 + limit - 1


@pytest.mark.parametrize(
    ("link", "fault", "words"),
    [
        ("lost", Fault.DRIVER, "link is lost"),
        ("POOR", Fault.QUALITY_POOR, "quality POOR"),
    ],
)
def test_a_lost_or_poor_link_holds_at_once(cut: Cut, link: str, fault: Fault, words: str) -> None:
    controller = cut.new_controller(realtime=False)

    def measure(k: int, q: np.ndarray) -> Measurement:
        return Measurement(q, k * controller.dt, link=link if k >= 50 else "ok")

    steps = drive(controller, measure)
    last = steps[-1]
    assert last.status is TickStatus.FAULT and last.fault is fault and words in last.message
    assert last.tick == 50 - 1  # the measurement of tick 49's command: nothing more sent
    np.testing.assert_array_equal(last.command, steps[-2].command)


def test_a_fair_link_retracts_then_ends_in_its_fault(cut: Cut) -> None:
    controller = cut.new_controller(realtime=False)
    steps = drive(
        controller,
        lambda k, q: Measurement(q, k * controller.dt, link="FAIR" if k >= 300 else "GOOD"),
    )
    last = steps[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.QUALITY_FAIR
    assert last.tick > 300  # it went on commanding: out of the kerf first


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("tau_ext", np.full(6, 1.0), "Measurement.tau_ext"),
        ("tau_springs", np.array([np.nan] * 7), "Measurement.tau_springs"),
        ("link", "bad", "Measurement.link 'bad'"),
        ("tracked_tip", np.zeros(3), "Measurement.tracked_t None"),
    ],
)
def test_a_measurement_that_cannot_be_supervised_holds(
    cut: Cut, field: str, value: object, words: str
) -> None:
    controller = cut.new_controller(realtime=False)

    def measure(k: int, q: np.ndarray) -> Measurement:
        m = Measurement(q, k * controller.dt)
        if k == 20:
            setattr(m, field, value)
        return m

    last = drive(controller, measure)[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.BAD_MEASUREMENT
    assert words in last.message and last.tick == 19


def test_a_compensation_needs_the_stiffness_and_a_known_name() -> None:
    with pytest.raises(usoctl.ConfigError, match="needs the joint stiffness"):
        Cut.from_plan(SHORT_CUT, compensation="torque")
    with pytest.raises(usoctl.ConfigError, match="allowed: off, monitor, torque, tracker"):
        Cut.from_plan(SHORT_CUT, compensation="magic", stiffness=np.ones(7))
    with pytest.raises(usoctl.ConfigError, match="allowed 7 finite values > 0"):
        Cut.from_plan(SHORT_CUT, compensation="torque", stiffness=np.ones(6))
    tracked = Cut.from_plan(SHORT_CUT, compensation="tracker", stiffness=np.full(7, 1e4))
    with pytest.raises(usoctl.ConfigError, match="needs the tracker"):
        tracked.run("kinematic")


def lateral_push(cut: Cut, controller, push_m: float):
    """A measurement whose blade is ``push_m`` across the cut plane during the cut (joints
    moved by the tip Jacobian's pseudo-inverse, from finite differences of the public tip)."""
    lateral = cut.plan.plan_frame[:3, 1]

    def measure(k: int, q: np.ndarray) -> Measurement:
        step = controller.step
        if step.tick < 0 or step.phase is not usoctl.Phase.CUT:
            return Measurement(q, k * controller.dt)
        h = 1e-7
        J = np.column_stack(
            [
                (cut.tip_position(q + h * e) - cut.tip_position(q - h * e)) / (2 * h)
                for e in np.eye(7)
            ]
        )
        return Measurement(q + np.linalg.pinv(J) @ (push_m * lateral), k * controller.dt)

    return measure


def test_a_measured_blade_out_of_the_corridor_within_the_allowance_is_a_breach(cut: Cut) -> None:
    controller = cut.new_controller(realtime=False)
    steps = drive(controller, lateral_push(cut, controller, 0.09e-3))
    assert steps[-1].status is TickStatus.DONE, steps[-1].message
    result = controller.result()
    assert result.completed and result.outcome == "completed_out_of_tolerance"
    concerns = {b["concern"]: b for b in result.tolerance_breaches}
    assert "lateral" in concerns and concerns["lateral"]["blade"] == "measured"
    # 0.09 mm across a 0.05 mm corridor: the cutting edge 0.04 mm past it (to the push's
    # linearisation); the commanded blade never left it.
    assert concerns["lateral"]["excess"] == pytest.approx(0.04e-3, abs=2e-6)
    assert steps[concerns["lateral"]["tick"]].phase is usoctl.Phase.CUT
    assert result.floor_violation == 0.0


def test_within_the_corridor_no_breach_and_beyond_the_allowance_a_fault(cut: Cut) -> None:
    inside = cut.new_controller(realtime=False)
    drive(inside, lateral_push(cut, inside, 0.03e-3))
    assert inside.result().outcome == "completed" and inside.result().tolerance_breaches == []
    beyond = cut.new_controller(realtime=False)
    last = drive(beyond, lateral_push(cut, beyond, 0.5e-3))[-1]
    assert last.status is TickStatus.FAULT and last.fault is Fault.FIXTURE_VIOLATION
    assert beyond.result().outcome == "fault"


@pytest.mark.slow
def test_the_elastic_run_without_compensation_lists_its_breaches_and_exits_3(
    tmp_path: Path, capsys
) -> None:
    # usoctl run --robot elastic --compensation off on a short line: completed, with the true
    # blade past the 0.05 mm corridor in the retract (the servos' lag, which only the
    # compensating modes take out; the bench plant's own figures): not "completed". The plan
    # inserts at 5 mm/s, so its blade leaves the bone at 5 mm/s too (at the default 1 mm/s the
    # lag stays inside the corridor: 0.024 mm).
    plan_file = tmp_path / "cut.toml"
    write_short_constraint_set(plan_file, 12.0, 4.0, cutting_mm_s=3.0, fast=False)
    text = plan_file.read_text()
    assert "insertion_mm_s = 1.0" in text
    plan_file.write_text(text.replace("insertion_mm_s = 1.0", "insertion_mm_s = 5.0"))
    argv = ["run", str(plan_file), "--robot", "elastic", "--compensation", "off"]
    code = main([*argv, "--log", str(tmp_path / "run")])
    table = capsys.readouterr().out
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["completed"] and summary["true_blade"]["max_lateral_mm"] > 0.05
    assert summary["outcome"] == "completed_out_of_tolerance" and code == 3
    true = [b for b in summary["tolerance_breaches"] if b["blade"] == "true"]
    assert true and true[0]["concern"] == "lateral" and true[0]["limit"] == pytest.approx(0.05)
    assert "completed OUT OF TOLERANCE" in table and "breach: lateral" in table


@pytest.mark.slow
def test_the_elastic_tracker_run_keeps_the_true_blade_in_the_corridor(tmp_path: Path) -> None:
    # The same cut with the tracker in the loop (and the default cell's servo lag term): the
    # true blade within the 0.05 mm corridor, no lateral breach of either blade.
    plan_file = tmp_path / "cut.toml"
    write_short_constraint_set(plan_file, 12.0, 4.0, cutting_mm_s=3.0, fast=False)
    argv = ["run", str(plan_file), "--robot", "elastic", "--compensation", "tracker"]
    main([*argv, "--log", str(tmp_path / "run"), "--quiet"])
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["completed"], summary["fault_message"]
    assert summary["true_blade"]["max_lateral_mm"] <= 0.05
    assert not [b for b in summary["tolerance_breaches"] if b["concern"] == "lateral"]


def test_the_elastic_plant_is_warmed_before_the_first_command(tmp_path: Path) -> None:
    # In a fresh process: warm() loads the plant's compiled step (numba's cache or a compile)
    # with nothing moved, so that the run's first command does not (usoctl run calls it
    # before the timing preflight and the loop).
    import subprocess
    import sys

    code = """
import numpy as np
from usoctl.plan import load_plan
from usoctl.sim import resolve_bench_cell
from usoctl.sim import plant_kernel
from usoctl.sim.elastic_plant import ElasticPlant
bench = resolve_bench_cell("default")
plan = load_plan(None)
plant = ElasticPlant(bench, plan.tool, plan.plan_frame, seed=0)
assert not plant_kernel.substeps.signatures
x, t = plant._x.copy(), plant.t
plant.warm()
assert plant_kernel.substeps.signatures, "not loaded"
assert plant.t == t and np.array_equal(plant._x, x), "warm() moved the plant"
print("ok")
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_a_run_is_paused_resumed_and_aborted_from_the_callers_code(
    cut: Cut, tmp_path: Path
) -> None:
    # usoctl.RunRequests: the operator's state machine for a lab's own code (any thread; here
    # the tick callback, so that the ticks are known), without signals.
    requests = usoctl.RunRequests()
    assert not requests.running and not requests.pause()  # no run: not delivered
    seen: list[tuple[int, usoctl.ProcedureState]] = []

    def on_tick(step: usoctl.Step) -> None:
        seen.append((step.tick, step.procedure))
        if step.tick == 100:
            assert requests.pause()
        elif step.tick == 400:
            assert requests.resume()
        elif step.tick == 700:
            assert requests.abort("stopped by the test")

    outcome = cut.run("kinematic", log=tmp_path / "run", on_tick=on_tick, requests=requests)
    assert not requests.running
    assert outcome.fault is Fault.OPERATOR_ABORT and outcome.result.outcome == "fault"
    assert "stopped by the test" in outcome.result.fault_message
    states = [s for _, s in seen]
    P = usoctl.ProcedureState
    assert P.PAUSED in states and P.RESUMING in states and P.RETRACTING in states
    paused = [k for k, s in seen if s is P.PAUSED]
    assert 100 < paused[0] < 400 <= paused[-1] + 1
    log = usoctl.read_log(tmp_path / "run")
    tip = np.column_stack([log[f"tip_cmd_{a}_m"] for a in "xyz"])
    i, j = paused[0], paused[-1]
    assert np.abs(tip[i:j] - tip[i]).max() < 1e-9  # at rest while paused
