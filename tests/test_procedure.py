"""The procedure's states: pause / resume / abort, fault reactions, the ultrasonic generator."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scenes import check_log_independently, write_short_constraint_set

from usoctl.control.controller import StepStatus
from usoctl.drivers import KinematicPlant
from usoctl.engine.loop import ControlLoop, RunResult
from usoctl.engine.procedure import ProcedureState
from usoctl.motion import Phase
from usoctl.plan import Plan, load_plan
from usoctl.records.runlog import TickLogWriter, read_log, tick_columns
from usoctl.records.summary import blade_edge_metrics, trial_metrics
from usoctl.runtime.cut import CutSetup, build_cut
from usoctl.safety.supervisor import Fault, SupervisorLimits
from usoctl.sim.fri_process import child_env


def short_plan(tmp_path: Path) -> Plan:
    path = tmp_path / "short.toml"
    write_short_constraint_set(path, length_mm=12.0)
    return load_plan(path)


def run_loop(
    setup: CutSetup,
    folder: Path,
    hook=None,
    limits: SupervisorLimits | None = None,
) -> tuple[ControlLoop, RunResult, dict[str, np.ndarray]]:
    """The control loop with a log; ``hook(k, loop)`` before every tick."""
    ctrl = setup.controller
    log = TickLogWriter(folder, tick_columns(setup.robot.nq, ctrl.fixture_names))
    loop = ControlLoop(setup.robot, ctrl, KinematicPlant(), setup.program, log, limits)
    if hook is not None:
        loop.before_tick = lambda k: hook(k, loop)
    try:
        result = loop.run(setup.cell.home)
    finally:
        log.close()
    return loop, result, read_log(folder)


def first_tick_of(setup: CutSetup, phase: Phase) -> int:
    seg = next(s for s in setup.program.segments if s.phase == phase)
    return round(seg.t0 / setup.controller.dt)


def assert_generator_only_while_cutting(ticks: dict[str, np.ndarray]) -> None:
    on = ticks["generator"] == 1.0
    cutting = np.isin(ticks["phase"], [Phase.INSERT, Phase.CUT])
    moving_on = np.isin(ticks["state"], [ProcedureState.RUNNING, ProcedureState.RESUMING])
    assert np.all(cutting[on] & moving_on[on])
    assert np.array_equal(on, cutting & moving_on)


def test_the_generator_is_on_only_during_insertion_and_cut(tmp_path):
    setup = build_cut(short_plan(tmp_path))
    loop, result, ticks = run_loop(setup, tmp_path / "log")
    assert result.completed
    assert_generator_only_while_cutting(ticks)
    assert ticks["generator"].any() and ticks["generator"][-1] == 0.0
    assert [on for _, on in result.generator_switchings] == [True, False]
    assert not loop.generator.is_on


def test_pause_and_resume_mid_cut_cut_the_same_kerf(tmp_path):
    plan = short_plan(tmp_path)
    plain = build_cut(plan)
    _, result, _ = run_loop(plain, tmp_path / "plain")
    assert result.completed
    reference = trial_metrics(plan, tmp_path / "plain")[3]
    ref_edge = blade_edge_metrics(plan, plain.robot, tmp_path / "plain")

    setup = build_cut(plan)
    pause_at = first_tick_of(setup, Phase.CUT) + 300
    resume_at = pause_at + 700

    def operator(k: int, loop: ControlLoop) -> None:
        if k == pause_at:
            loop.procedure.request_pause()
        elif k == resume_at:
            loop.procedure.request_resume()

    _, result, ticks = run_loop(setup, tmp_path / "paused", operator)
    assert result.completed, result.fault_message
    states = [s for _, s, _ in result.transitions]
    assert states == ["pausing", "paused", "resuming", "running", "done"]
    paused = ticks["state"] == ProcedureState.PAUSED
    assert paused.sum() > 300  # at rest on the path for a while
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    assert np.abs(np.diff(tip[paused], axis=0)).max() < 1e-9  # standing still
    metrics = trial_metrics(plan, tmp_path / "paused")[3]
    edge = blade_edge_metrics(plan, setup.robot, tmp_path / "paused")
    assert metrics.rmse_mm == pytest.approx(reference.rmse_mm, abs=0.01)
    assert metrics.depth_mm == pytest.approx(reference.depth_mm, abs=0.01)
    assert metrics.length_mm == pytest.approx(reference.length_mm, abs=0.01)
    assert edge["kerf_length_mm"] == pytest.approx(ref_edge["kerf_length_mm"], abs=0.01)
    assert_generator_only_while_cutting(ticks)
    # No jump: the commanded tip's speed never exceeds the cutting speed in the cut.
    speed = np.linalg.norm(np.diff(tip, axis=0), axis=1) / setup.controller.dt
    cut = (ticks["phase"][1:] == Phase.CUT) & (ticks["phase"][:-1] == Phase.CUT)
    assert speed[cut].max() <= plan.speeds.cutting * (1 + 1e-6)
    check_log_independently(plan, tmp_path / "paused", setup.controller.dt)


def test_abort_mid_cut_retracts_along_the_normal_and_holds(tmp_path):
    plan = short_plan(tmp_path)
    setup = build_cut(plan)
    abort_at = first_tick_of(setup, Phase.CUT) + 200

    def operator(k: int, loop: ControlLoop) -> None:
        if k == abort_at:
            loop.procedure.request_abort("test abort")

    loop, result, ticks = run_loop(setup, tmp_path / "log", operator)
    assert not result.completed and result.fault == Fault.OPERATOR_ABORT
    assert "test abort" in result.fault_message
    assert [s for _, s, _ in result.transitions] == ["aborting", "retracting", "held"]
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    rel = (tip - plan.entry) @ plan.plan_frame[:3, :3]
    # Out of the bone, at the approach height; the way out was straight up the kerf.
    assert rel[-1, 2] == pytest.approx(plan.approach_height, abs=1e-6)
    retract = ticks["state"] == ProcedureState.RETRACTING
    assert retract.sum() > 100
    assert np.ptp(rel[retract, 0]) < 1e-6 and np.ptp(rel[retract, 1]) < 1e-6
    assert ticks["generator"][ticks["state"] != ProcedureState.RUNNING].max() == 0.0
    assert not loop.generator.is_on
    assert_generator_only_while_cutting(ticks)
    check_log_independently(plan, tmp_path / "log", setup.controller.dt)


def test_a_stall_retracts_out_of_the_kerf(tmp_path):
    # The fixtures hold the blade (forced) for stall_ticks + 1 ticks in the cut: the supervisor
    # reacts with a retract; the controller works again, so the retract completes.
    plan = short_plan(tmp_path)
    setup = build_cut(plan)
    ctrl = setup.controller
    real_update = ctrl.update
    start = first_tick_of(setup, Phase.CUT) + 100
    stall_ticks = 20
    calls = [0]

    def holding_update(state, target, q_next, next_state=None) -> StepStatus:
        i = calls[0]
        calls[0] += 1
        if start <= i <= start + stall_ticks:
            q_next[:] = state.q
            if next_state is not None:
                setup.robot.update(q_next, next_state)
            return StepStatus.HOLD
        return real_update(state, target, q_next, next_state)

    ctrl.update = holding_update  # type: ignore[method-assign]
    limits = SupervisorLimits(stall_ticks=stall_ticks)
    _, result, ticks = run_loop(setup, tmp_path / "log", limits=limits)
    assert result.fault == Fault.STALLED and not result.completed
    assert result.fault_tick == start + stall_ticks  # when it was detected
    assert [s for _, s, _ in result.transitions] == ["aborting", "retracting", "held"]
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    height = (tip[-1] - plan.entry) @ plan.normal
    assert height == pytest.approx(plan.approach_height, abs=1e-6)
    check_log_independently(plan, tmp_path / "log", setup.controller.dt)


def test_an_emergency_hold_stops_at_once(tmp_path):
    setup = build_cut(short_plan(tmp_path))
    at = first_tick_of(setup, Phase.CUT) + 50

    def operator(k: int, loop: ControlLoop) -> None:
        if k == at:
            loop.procedure.request_hold("emergency")

    _, result, ticks = run_loop(setup, tmp_path / "log", operator)
    assert result.fault == Fault.OPERATOR_ABORT and "emergency" in result.fault_message
    assert result.ticks == at and ticks["t_s"].size == at  # nothing commanded at the hold


CHILD = """
import sys
from pathlib import Path
from usoctl.cli import main
sys.exit(main(["run", sys.argv[1], "--log", sys.argv[2], "--quiet", "--realtime"]))
"""


@pytest.mark.slow  # a real-time subprocess run: ~7 s
@pytest.mark.skipif(not hasattr(signal, "SIGTERM"), reason="needs SIGTERM")
def test_sigterm_mid_cut_retracts_and_exits_1(tmp_path):
    path = tmp_path / "short.toml"
    write_short_constraint_set(path, length_mm=12.0, cutting_mm_s=1.0)
    log = tmp_path / "log"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
    )
    try:
        # Wait until the cut has started (the log has rows of the cut), then SIGTERM.
        plan = load_plan(path)
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            time.sleep(0.2)
            if (log / "ticks.bin").exists() and (log / "ticks.json").exists():
                rows = read_log(log)
                if rows["t_s"].size and (rows["phase"] == Phase.CUT).any():
                    break
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    assert "Traceback" not in err
    summary = json.loads((log / "summary.json").read_text())
    assert summary["fault"] == "operator_abort" and "SIGTERM" in summary["fault_message"]
    assert [p["state"] for p in summary["procedure"]] == ["aborting", "retracting", "held"]
    assert summary["generator"][-1]["on"] is False
    ticks = read_log(log)
    assert ticks["t_s"].size == summary["ticks"]  # the log is complete
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    assert (tip[-1] - plan.entry) @ plan.normal == pytest.approx(plan.approach_height, abs=1e-6)
    check_log_independently(plan, log, 1e-3)


class OutputRecorder(KinematicPlant):
    """A kinematic plant with a controller output (as FRI's), recording what was set."""

    def __init__(self) -> None:
        super().__init__(7)
        self.outputs: list[tuple[int, bool]] = []
        self.commands = 0

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        self.commands += 1
        super().command(q_cmd, dt)

    def set_digital_output(self, name: str, value: bool) -> None:
        assert name == "Ultrasound.Enable"
        self.outputs.append((self.commands, value))


def test_the_cell_can_switch_the_generator_through_a_controller_output(tmp_path):
    import dataclasses

    from usoctl.drivers.generator import OutputGenerator
    from usoctl.runtime.cut import make_generator
    from usoctl.runtime.run import run_cut

    setup = build_cut(short_plan(tmp_path))
    setup.cell = dataclasses.replace(setup.cell, generator_output="Ultrasound.Enable")
    plant = OutputRecorder()
    assert isinstance(make_generator(setup.cell, plant), OutputGenerator)
    assert not isinstance(make_generator(setup.cell, KinematicPlant()), OutputGenerator)
    result, summary = run_cut(setup, plant, tmp_path / "log")
    assert result.completed
    ticks = read_log(tmp_path / "log")
    insert = int(np.flatnonzero(ticks["phase"] == Phase.INSERT)[0])
    retract = int(np.flatnonzero(ticks["phase"] == Phase.RETRACT)[0])
    # Set with the first insertion command, cleared with the first retract command.
    assert plant.outputs == [(insert, True), (retract, False)]
    assert [g["on"] for g in summary["generator"]] == [True, False]


def test_a_failing_generator_output_stops_the_run(tmp_path):
    setup = build_cut(short_plan(tmp_path))

    class Broken(OutputRecorder):
        def set_digital_output(self, name: str, value: bool) -> None:
            raise OSError("output lost")

    from usoctl.drivers.generator import OutputGenerator

    plant = Broken()
    loop = ControlLoop(
        setup.robot,
        setup.controller,
        plant,
        setup.program,
        generator=OutputGenerator(plant, "Ultrasound.Enable"),
    )
    result = loop.run(setup.cell.home)
    assert result.fault == Fault.DRIVER and "output lost" in result.fault_message
    assert not result.completed


def test_the_generator_switches_a_digital_output_over_fri(tmp_path):
    # Over loopback FRI against sim-robot: the cell names the controller's output; it is set
    # with the first insertion command and cleared with the first retract command.
    import dataclasses

    from scenes import assert_nothing_unsafe_commanded, cut_over_fri

    from usoctl.model.cell import load_cell

    cell = dataclasses.replace(load_cell(), generator_output="USGenerator.On")
    options = ["--digital-output", "USGenerator.On"]
    setup, result, summary, driver, stats = cut_over_fri(
        tmp_path, short_plan(tmp_path), sim_options=options, cell=cell
    )
    assert result.completed, result.fault_message
    assert [g["on"] for g in summary["generator"]] == [True, False]
    events = [e for e in summary["fri"]["events"] if "digital output" in e]
    assert events == [
        "digital output USGenerator.On = True",
        "digital output USGenerator.On = False",
    ]
    assert driver.digital_outputs() == {"USGenerator.On": False}
    assert_nothing_unsafe_commanded(setup, stats)


@pytest.mark.slow  # a real-time subprocess run: ~8 s
@pytest.mark.skipif(sys.platform == "win32", reason="needs a pseudo-terminal")
def test_keys_in_a_terminal_pause_resume_and_abort(tmp_path):
    import os
    import pty

    path = tmp_path / "short.toml"
    write_short_constraint_set(path, length_mm=12.0, cutting_mm_s=1.0)
    log = tmp_path / "log"
    main_fd, child_fd = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), str(log)],
        stdin=child_fd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
    )
    os.close(child_fd)
    try:

        def wait_for(predicate, timeout=120.0):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                time.sleep(0.1)
                if (log / "ticks.bin").exists() and (log / "ticks.json").exists():
                    rows = read_log(log)
                    if rows["t_s"].size and predicate(rows):
                        return
            raise AssertionError("the run did not get there in time")

        wait_for(lambda rows: (rows["phase"] == Phase.CUT).any())
        os.write(main_fd, b"p")
        wait_for(lambda rows: (rows["state"] == ProcedureState.PAUSED).any())
        os.write(main_fd, b"p")
        wait_for(lambda rows: rows["state"][-1] == ProcedureState.RUNNING)
        os.write(main_fd, b"a")
        _, err = proc.communicate(timeout=60)
    finally:
        os.close(main_fd)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    summary = json.loads((log / "summary.json").read_text())
    states = [p["state"] for p in summary["procedure"]]
    assert states == [
        "pausing",
        "paused",
        "resuming",
        "running",
        "aborting",
        "retracting",
        "held",
    ], states
    assert summary["fault"] == "operator_abort" and "key 'a'" in summary["fault_message"]
