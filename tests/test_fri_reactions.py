"""Reactions to the robot controller's view of the session and to the blade force.

One test per row of the README's fault table that these faults added: the connection quality
FAIR (retract) and POOR (hold), a safety stop (hold), controller messages lost or unanswered
(hold), the blade force estimated from the external joint torques (retract). Each injects the
fault mid-cut, through a fake driver (a kinematic plant with a link status and external
torques) or the simulated controller over loopback FRI, and asserts the reaction, the final
procedure state, the generator off (and never on outside insertion and cut), no commanded
blade point below its floor (or in the bone outside the kerf) at any logged tick, no measured
one below the floor, and the fault in the summary (the run's log entry).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from scenes import (
    assert_nothing_unsafe_commanded,
    check_log_independently,
    cut_over_fri,
    write_cell,
    write_short_constraint_set,
)

from usoctl.cli.replay import replay
from usoctl.drivers import KinematicPlant
from usoctl.drivers.base import LinkStatus
from usoctl.drivers.fri import Quality, SafetyState
from usoctl.engine.loop import ControlLoop, RunResult
from usoctl.engine.procedure import ProcedureState
from usoctl.errors import ConfigError
from usoctl.model.cell import GuardSpec, load_cell
from usoctl.model.kinematics import RobotModel
from usoctl.motion import Phase
from usoctl.plan import Plan, load_plan
from usoctl.records.runlog import TickLogWriter, read_log, tick_columns
from usoctl.records.summary import summarize
from usoctl.runtime.cut import CutSetup, build_cut
from usoctl.safety.supervisor import (
    REACTIONS,
    Fault,
    FaultReport,
    Reaction,
    Supervisor,
    SupervisorLimits,
)

#: Control tick of every cut here [s].
TICK_S = 5e-3


@pytest.fixture(scope="module")
def plan(tmp_path_factory) -> Plan:
    path = tmp_path_factory.mktemp("plan") / "short.toml"
    write_short_constraint_set(path, length_mm=12.0)
    return load_plan(path)


def short_setup(plan: Plan) -> CutSetup:
    """The cut at the FRI tick of the loopback tests (5 ms: few ticks, a quick test)."""
    return build_cut(plan, tick_s=TICK_S)


class LinkPlant(KinematicPlant):
    """A kinematic plant with a networked robot's link status and external joint torques.

    Args:
        robot: Kinematics (for the torques of a tip force).

    Attributes:
        link: What the "controller" reports (tests change it from a loop hook).
        tip_force: (3,) force on the blade tip [N] whose joint torques :math:`J^T f` are
            reported (``None``: no torques reported).
        commands: Every command received.
    """

    def __init__(self, robot: RobotModel):
        super().__init__(robot.nq)
        self.robot = robot
        self.link = LinkStatus()
        self.link.quality = Quality.EXCELLENT
        self.link.commanding = True
        self.tip_force: np.ndarray | None = None
        self.commands: list[np.ndarray] = []
        self._state = robot.new_state()

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        super().command(q_cmd, dt)
        self.commands.append(q_cmd.copy())

    def external_torque(self, out: np.ndarray) -> bool:
        if self.tip_force is None:
            return False
        self.robot.update(self._q, self._state)
        out[:] = self._state.jacobian[:3].T @ self.tip_force
        return True


def first_tick_of(setup: CutSetup, phase: Phase) -> int:
    seg = next(s for s in setup.program.segments if s.phase == phase)
    return round(seg.t0 / setup.controller.dt)


def run(setup: CutSetup, plant, folder: Path, hook, limits=None):
    """The cut's loop with a tick log and ``hook(k)`` before every tick (the plan is a short
    one the envelope preflight accepts: not rehearsed again here); its summary and tick log."""
    ctrl = setup.controller
    log = TickLogWriter(folder, tick_columns(setup.robot.nq, ctrl.fixture_names))
    limits = limits or SupervisorLimits.from_cell(setup.cell)
    loop = ControlLoop(setup.robot, ctrl, plant, setup.program, log, limits)
    loop.before_tick = hook
    try:
        result = loop.run(setup.cell.home)
    finally:
        log.close()
    summary = summarize(setup.plan, setup.program, ctrl.dt, result, folder, setup.robot)
    return result, summary, read_log(folder)


def assert_reaction(
    setup: CutSetup,
    folder: Path,
    result: RunResult,
    summary: dict,
    ticks: dict,
    fault: Fault,
    reaction: Reaction,
) -> None:
    """The fault's defined end: its reaction, final state, generator off, nothing below the
    floor at any logged tick, the fault in the summary."""
    plan = setup.plan
    assert REACTIONS[fault] is reaction
    assert not result.completed and result.fault == fault, result.fault_message
    assert summary["completed"] is False
    assert summary["fault"] == fault.value
    assert summary["fault_message"] == result.fault_message
    states = [s for _, s, _ in result.transitions]
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    height = (tip - plan.entry) @ plan.normal
    assert result.fault_phase in (Phase.INSERT, Phase.CUT)  # injected with the blade in bone
    if reaction is Reaction.RETRACT:
        assert states == ["aborting", "retracting", "held"]
        assert summary["procedure"][0]["reason"] == fault.value
        assert ticks["state"][-1] == ProcedureState.RETRACTING
        # Out of the kerf at the approach height, straight up along the normal.
        assert height[-1] == pytest.approx(plan.approach_height, abs=1e-6)
        rel = (tip - plan.entry) @ plan.plan_frame[:3, :3]
        out = ticks["state"] == ProcedureState.RETRACTING
        assert out.sum() > 20
        assert np.ptp(rel[out, 0]) < 1e-6 and np.ptp(rel[out, 1]) < 1e-6
    else:
        assert "retracting" not in states and "done" not in states
        assert height[-1] < 0.0  # held where it was: in the kerf
    # The generator: on only while inserting and cutting in a running procedure, off at the end.
    on = ticks["generator"] == 1.0
    cutting = np.isin(ticks["phase"], [Phase.INSERT, Phase.CUT])
    running = np.isin(ticks["state"], [ProcedureState.RUNNING, ProcedureState.RESUMING])
    assert on.any() and np.all(cutting[on] & running[on])
    assert summary["generator"][-1]["on"] is False
    if reaction is Reaction.RETRACT:
        assert not on[-1]  # off from the retract's first command on
    # No blade point below its floor (commanded: an independent model; measured: the log).
    check_log_independently(plan, folder, setup.controller.dt)
    margin = ticks["floor_margin_meas_m"]
    assert np.nanmin(margin) >= -1e-9
    assert summary["floor_violation_mm"] == 0.0
    assert summary["measured_floor_violation_mm"] == 0.0


def injected_at(setup: CutSetup, after_cut_start_s: float = 0.3) -> int:
    """A tick in the cut (the blade in the bone, the generator on)."""
    return first_tick_of(setup, Phase.CUT) + round(after_cut_start_s / TICK_S)


def test_quality_fair_retracts_while_the_controller_still_takes_commands(tmp_path, plan):
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    at = injected_at(setup)

    def hook(k):
        if k == at:
            plant.link.quality = Quality.FAIR  # and it stays FAIR

    result, summary, ticks = run(setup, plant, tmp_path / "log", hook)
    assert_reaction(
        setup, tmp_path / "log", result, summary, ticks, Fault.QUALITY_FAIR, Reaction.RETRACT
    )
    assert result.fault_tick == at  # seen with the measurement after tick at's command
    assert "quality FAIR" in result.fault_message


def test_quality_poor_holds_at_once(tmp_path, plan):
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    at = injected_at(setup)

    def hook(k):
        if k == at:
            plant.link.quality = Quality.POOR

    result, summary, ticks = run(setup, plant, tmp_path / "log", hook)
    assert_reaction(
        setup, tmp_path / "log", result, summary, ticks, Fault.QUALITY_POOR, Reaction.HOLD
    )
    # Detected before the next command left: nothing after tick at's was sent.
    assert result.ticks == at + 1 and len(plant.commands) == at + 1
    assert ticks["t_s"].size == at + 1


def test_poor_quality_during_a_fair_retract_holds(tmp_path, plan):
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    at = injected_at(setup)

    def hook(k):
        if k == at:
            plant.link.quality = Quality.FAIR
        elif k == at + 40:
            plant.link.quality = Quality.POOR

    result, summary, ticks = run(setup, plant, tmp_path / "log", hook)
    assert result.fault == Fault.QUALITY_POOR
    assert [s for _, s, _ in result.transitions] == ["aborting"]
    assert result.ticks == at + 41
    assert summary["generator"][-1]["on"] is False and ticks["generator"][-1] == 0.0
    check_log_independently(plan, tmp_path / "log", setup.controller.dt)


def test_safety_stop_holds_at_once(tmp_path, plan):
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    at = injected_at(setup)

    def hook(k):
        if k == at:
            plant.link.safety_state = SafetyState.STOP1

    result, summary, ticks = run(setup, plant, tmp_path / "log", hook)
    assert_reaction(
        setup, tmp_path / "log", result, summary, ticks, Fault.SAFETY_STOP, Reaction.HOLD
    )
    assert result.ticks == at + 1 and len(plant.commands) == at + 1
    assert "safety state STOP1" in result.fault_message


def test_messages_lost_beyond_the_count_hold(tmp_path, plan):
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    limits = SupervisorLimits.from_cell(setup.cell)
    window = round(limits.lost_window / setup.controller.dt)
    at = injected_at(setup)

    def hook(k):
        # Before: one message lost every window / limit ticks (never more than the limit in a
        # window); at: a burst of limit + 1 within the window, half lost, half unanswered.
        if k < at and k % (window // limits.lost_messages + 1) == 0:
            plant.link.lost += 1
        elif at <= k < at + 2:
            plant.link.lost += (limits.lost_messages + 1) // 2
            plant.link.missed += (limits.lost_messages + 2) // 2 - (k - at)

    result, summary, ticks = run(setup, plant, tmp_path / "log", hook)
    assert plant.link.lost > limits.lost_messages  # the spread losses were tolerated
    assert_reaction(
        setup, tmp_path / "log", result, summary, ticks, Fault.MESSAGES_LOST, Reaction.HOLD
    )
    assert result.ticks <= at + 2
    assert f"within {limits.lost_window * 1e3:g} ms" in result.fault_message


def test_blade_force_above_the_limit_retracts(tmp_path, plan):
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    limits = SupervisorLimits.from_cell(setup.cell)
    at = injected_at(setup)
    # A force against the cutting direction and pushing out, above the limit, for a while.
    along = plan.plan_frame[:3, 0]
    push = 1.5 * limits.blade_force * (-0.8 * along + 0.6 * plan.normal)

    def hook(k):
        plant.tip_force = np.zeros(3)
        if at <= k < at + 30:
            plant.tip_force = push

    result, summary, ticks = run(setup, plant, tmp_path / "log", hook)
    assert_reaction(
        setup, tmp_path / "log", result, summary, ticks, Fault.FORCE_LIMIT, Reaction.RETRACT
    )
    assert result.fault_tick == at + limits.blade_force_ticks  # after the allowed ticks
    assert summary["max_blade_force_n"] == pytest.approx(1.5 * limits.blade_force, rel=1e-3)
    assert f"allowed {limits.blade_force:g} N" in result.fault_message


def test_losses_and_force_spikes_within_the_thresholds_complete(tmp_path, plan):
    # At most lost_messages lost in any window, and force spikes of blade_force_ticks ticks
    # at twice the limit, all through the cut: tolerated.
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    limits = SupervisorLimits.from_cell(setup.cell)
    window = round(limits.lost_window / setup.controller.dt)
    spike = 2.0 * limits.blade_force * plan.normal
    every = 2 * limits.blade_force_ticks + 1

    def hook(k):
        if k % (window // limits.lost_messages + 1) == 0:
            plant.link.lost += 1
        plant.tip_force = spike if k % every < limits.blade_force_ticks else np.zeros(3)

    result, summary, _ = run(setup, plant, tmp_path / "log", hook)
    assert result.completed, result.fault_message
    assert plant.link.lost > 3 * limits.lost_messages
    assert summary["max_blade_force_n"] == pytest.approx(2.0 * limits.blade_force, rel=1e-3)


def test_the_force_estimate_inverts_the_jacobian_transpose():
    setup = build_cut(load_plan())
    robot = setup.robot
    sup = Supervisor(robot, setup.controller.limits, [], setup.controller.dt)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = setup.cell.home + rng.uniform(-0.5, 0.5, robot.nq)
        state = robot.state(q)
        f = rng.normal(size=3) * 5.0
        assert sup.check_force(state, state.jacobian[:3].T @ f) is None
        assert sup.blade_force == pytest.approx(float(np.linalg.norm(f)), rel=1e-6)


def write_supervisor(path: Path, **keys) -> None:
    """A copy of the shipped cell file with these ``[supervisor]`` keys (replaced or added)."""
    write_cell(path)
    text = path.read_text()
    for key, value in keys.items():
        text = re.sub(rf"^{key} = .*\n", "", text, flags=re.M)
        text = text.replace("[supervisor]\n", f"[supervisor]\n{key} = {value}\n", 1)
    path.write_text(text)


def test_the_cell_file_sets_and_checks_the_new_thresholds(tmp_path):
    path = tmp_path / "cell.toml"
    write_supervisor(
        path, lost_messages=4, lost_window_ms=50.0, blade_force_n=12.5, blade_force_ticks=7
    )
    limits = SupervisorLimits.from_cell(load_cell(path))
    assert (limits.lost_messages, limits.lost_window) == (4, 0.05)
    assert (limits.blade_force, limits.blade_force_ticks) == (12.5, 7)
    shipped = SupervisorLimits.from_cell(load_cell())
    d = GuardSpec()
    assert (shipped.lost_messages, shipped.lost_window) == (d.lost_messages, d.lost_window)
    assert (shipped.blade_force, shipped.blade_force_ticks) == (d.blade_force, d.blade_force_ticks)
    for key, value, words in (
        ("blade_force_n", 0.0, "blade_force_n"),
        ("blade_force_n", 1000.0, "blade_force_n"),
        ("lost_messages", 2.5, "must be an integer"),
        ("lost_window_ms", -1.0, "lost_window_ms"),
        ("blade_force_ticks", 0, "blade_force_ticks"),
    ):
        write_supervisor(path, **{key: value})
        with pytest.raises(ConfigError, match=words):
            load_cell(path)


# -- over loopback FRI, against the simulated controller ------------------------------------


def fri_cut(tmp_path, plan, options, cell=None):
    """A cut over FRI with the generator on the controller's output ``USGenerator.On``, which
    the controller switches off itself when the session ends."""
    cell = dataclasses.replace(cell or load_cell(), generator_output="USGenerator.On")
    options = [
        "--digital-output",
        "USGenerator.On",
        "--session-off-output",
        "USGenerator.On",
        *options,
    ]
    setup, result, summary, driver, stats = cut_over_fri(
        tmp_path, plan, sim_options=options, cell=cell
    )
    assert_nothing_unsafe_commanded(setup, stats)
    return setup, result, summary, driver, stats


def cut_time_s(plan, after_s: float) -> float:
    """Controller time [s] ``after_s`` into the cut (its session needs about 0.4 s first)."""
    setup = short_setup(plan)
    seg = next(s for s in setup.program.segments if s.phase == Phase.CUT)
    return seg.t0 + after_s + 0.4


@pytest.mark.slow  # over loopback FRI: a subprocess controller, ~2-3 s
def test_quality_fair_over_fri_retracts_out_of_the_kerf(tmp_path, plan):
    # The controller reports FAIR mid-cut and (a lenient grace) keeps taking commands.
    at = cut_time_s(plan, 0.3)
    options = ["--degrade-at", at, "--degrade-quality", "FAIR", "--quality-grace", 100000]
    setup, result, summary, _driver, stats = fri_cut(tmp_path, plan, options)
    ticks = read_log(tmp_path / "run")
    assert_reaction(
        setup, tmp_path / "run", result, summary, ticks, Fault.QUALITY_FAIR, Reaction.RETRACT
    )
    # The generator's output went off with the first retract command; the controller saw it.
    assert [g["on"] for g in summary["generator"]] == [True, False]
    assert summary["generator_notes"] == []
    assert stats["io_final"] == {"USGenerator.On": 0}
    assert [c[2] for c in stats["io_changes"]] == [1, 0]


@pytest.mark.slow  # over loopback FRI: a subprocess controller, ~2-3 s
def test_quality_fair_over_fri_with_the_default_grace_holds_when_the_session_ends(tmp_path, plan):
    # With the simulator's default grace the controller ends the session a few messages after
    # FAIR: the retract it started is cut short, the client holds (a driver fault).
    at = cut_time_s(plan, 0.3)
    options = ["--degrade-at", at, "--degrade-quality", "FAIR"]
    setup, result, summary, _driver, stats = fri_cut(tmp_path, plan, options)
    assert result.fault == Fault.DRIVER and not result.completed
    assert "left COMMANDING_ACTIVE" in result.fault_message
    assert summary["procedure"][0]["reason"] == Fault.QUALITY_FAIR.value
    assert summary["generator"][-1]["on"] is False
    assert stats["io_final"] == {"USGenerator.On": 0}
    check_log_independently(plan, tmp_path / "run", setup.controller.dt)


@pytest.mark.slow  # over loopback FRI: a subprocess controller, ~2-3 s
def test_a_session_lost_mid_cut_switches_the_generator_off_on_the_controller(tmp_path, plan):
    # The controller ends the session while the generator is on: no write can reach it; the
    # controller switches the output off itself; the client records "off (session lost)".
    at = cut_time_s(plan, 0.3)
    setup, result, summary, _driver, stats = fri_cut(tmp_path, plan, ["--fallback-at", at])
    assert result.fault == Fault.DRIVER and result.fault_phase == Phase.CUT
    assert "left COMMANDING_ACTIVE" in result.fault_message
    assert [g["on"] for g in summary["generator"]] == [True, False]
    assert [n["note"] for n in summary["generator_notes"]] == ["off (session lost)"]
    assert stats["io_final"] == {"USGenerator.On": 0}
    assert stats["io_changes"][-1][2:] == [0, "session ended"]
    ticks = read_log(tmp_path / "run")
    assert ticks["generator"][-1] == 1.0  # the last command went out with it on
    _, report = replay(tmp_path / "run")
    generator = [e["value"] for e in report["timeline"]["events"] if e["kind"] == "generator"]
    assert generator == ["on", "off (session lost)"]
    check_log_independently(plan, tmp_path / "run", setup.controller.dt)


@pytest.mark.slow  # over loopback FRI: a subprocess controller, ~2-3 s
def test_a_safety_stop_over_fri_holds_and_the_generator_goes_off(tmp_path, plan):
    at = cut_time_s(plan, 0.3)
    setup, result, summary, _driver, stats = fri_cut(tmp_path, plan, ["--safety-stop-at", at])
    ticks = read_log(tmp_path / "run")
    assert_reaction(
        setup, tmp_path / "run", result, summary, ticks, Fault.SAFETY_STOP, Reaction.HOLD
    )
    # The off went out with the hold replies (a controller takes outputs during a safety stop).
    assert stats["io_final"] == {"USGenerator.On": 0}
    assert stats["final_safety"] == "STOP1"


def test_a_fault_found_after_the_command_left_still_logs_that_tick(tmp_path, plan):
    # A retract (FAIR), then the tip is reported off its target while aborting (checked after
    # the command left): the run holds, and the tick whose command was sent is in the log.
    setup = short_setup(plan)
    plant = LinkPlant(setup.robot)
    ctrl = setup.controller
    log = TickLogWriter(tmp_path, tick_columns(setup.robot.nq, ctrl.fixture_names))
    loop = ControlLoop(setup.robot, ctrl, plant, setup.program, log)
    at = injected_at(setup)
    real_check = loop.supervisor.check_target
    ticks_seen = [0]

    def check_target(*args, **kw):
        ticks_seen[0] += 1
        if ticks_seen[0] == at + 10:
            return FaultReport(Fault.TARGET_NOT_FOLLOWED, "injected")
        return real_check(*args, **kw)

    loop.supervisor.check_target = check_target  # type: ignore[method-assign]
    loop.before_tick = lambda k: setattr(plant.link, "quality", Quality.FAIR) if k == at else None
    try:
        result = loop.run(setup.cell.home)
    finally:
        log.close()
    assert result.fault == Fault.TARGET_NOT_FOLLOWED
    assert [s for _, s, _ in result.transitions] == ["aborting"]
    rows = read_log(tmp_path)
    assert result.ticks == at + 10 == len(plant.commands)
    assert rows["t_s"].size == result.ticks  # the last one too, with no measurement
    assert np.isnan(rows["q_meas_1"][-1]) and not np.isnan(rows["q_cmd_1"][-1])


@pytest.mark.slow  # over loopback FRI: a subprocess controller, ~1.5 s
def test_the_fri_driver_itself_refuses_to_command_in_a_safety_stop(tmp_path):
    # Defence in depth behind the supervisor: a command answering a message that reported a
    # safety stop is not sent (the hold position is).
    from usoctl.drivers.fri import DriverFault, FriDriver
    from usoctl.sim.fri_process import SimRobotProcess

    setup = build_cut(load_plan(), tick_s=TICK_S)
    driver = FriDriver(setup.controller.limits, host="127.0.0.1", port=0)
    options = ["--send-period-ms", 5, "--clock", "virtual", "--safety-stop-at", 0.6]
    sim = SimRobotProcess(driver.port, options, stats_path=tmp_path / "sim.json")
    out = np.zeros(7)
    try:
        q = driver.start(setup.cell.home)
        assert driver.link.commanding and driver.link.safety_state == SafetyState.NORMAL
        for _ in range(400):
            driver.command(q, TICK_S)
            driver.measured(out)
            if driver.link.safety_state != SafetyState.NORMAL:
                break
        assert driver.link.safety_state == SafetyState.STOP1
        with pytest.raises(DriverFault, match="safety state STOP1"):
            driver.command(q, TICK_S)
        assert driver.timing()["refused"] == 1
    finally:
        driver.stop()
        sim.close()
    assert sim.stats()["violations"] == []
