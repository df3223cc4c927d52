"""Running a built cut: real-time scheduling, the timing preflight, the loop, log and summary."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from ..drivers.base import RobotDriver
from ..engine.loop import ControlLoop, RunResult
from ..engine.operator import OperatorControls, RunRequests
from ..engine.step import Step
from ..errors import PreflightRefused
from ..model.cell import TimingSpec
from ..motion import Phase
from ..realtime import request_realtime
from ..records.runlog import TickLogWriter, tick_columns
from ..records.summary import summarize
from ..safety.supervisor import Fault, SupervisorLimits
from .cut import CutSetup, make_generator
from .envelope import plan_envelope
from .preflight import timing_preflight


def run_cut(
    setup: CutSetup,
    driver: RobotDriver,
    log_folder: Path,
    realtime: bool = False,
    progress: Callable[[float, float, Phase], None] | None = None,
    limits: SupervisorLimits | None = None,
    loop_hook: Callable[[int], None] | None = None,
    timing: TimingSpec | None = None,
    operator: bool = False,
    on_tick: Callable[[Step], None] | None = None,
    tap=None,
    compensator=None,
    requests: RunRequests | None = None,
) -> tuple[RunResult, dict]:
    """Run the cut, write the log and summary, return the result and the summary dict.

    In order: rehearse the whole program on the kinematic model
    (:func:`~usoctl.runtime.envelope.plan_envelope`; with the blade turned 180 deg when only
    that way is accepted), ask for real-time scheduling (the
    cell's ``[timing]``, or ``timing``), run the timing preflight on a networked robot, run the
    loop, write ``summary.json``. A robot that cannot be reached during the timing preflight
    ends the run as a failed start does (fault ``driver_error``, nothing commanded).

    ``tap`` (optional) receives every tick row after the log does (:attr:`ControlLoop.tap`).

    With ``operator`` the operator's signals (and keys, in a terminal) pause, resume and abort
    the run (:mod:`usoctl.engine.operator`); an abort retracts out of the kerf, then holds.
    ``on_tick`` is called with every sent tick's :class:`~usoctl.engine.step.Step`
    (:attr:`~usoctl.engine.loop.ControlLoop.on_tick`). ``compensator`` (optional) estimates
    the true blade's deflection (:attr:`~usoctl.engine.loop.ControlLoop.compensator`, e.g.
    :class:`~usoctl.estimation.tracker_fusion.TrackedDeflection`); its ``report()`` goes into the
    summary's ``"compensation"``. ``requests`` (optional) takes pause, resume and abort from
    the caller's code while the loop runs (:class:`~usoctl.engine.operator.RunRequests`).

    Raises:
        PreflightRefused: the rehearsal found a tick that would fail (``"fault":
            "plan_refused"``, the report under ``"envelope"``), or the PC cannot answer the
            robot in time (``"timing_preflight"``, the figures under ``"preflight"``); nothing
            was commanded. The summary is written first.
    """
    timing = timing if timing is not None else setup.cell.timing
    log = _log_writer(setup, driver, log_folder)
    envelope = plan_envelope(setup, limits)
    refused: PreflightRefused | None = None
    if not envelope["passed"]:
        refused = PreflightRefused(f"plan refused before motion: {envelope['refusal']}", envelope)
    grant = request_realtime(timing.rt_priority, timing.cpus)
    preflight = None
    try:
        if refused is not None:
            driver.stop()
            result = RunResult(fault=Fault.PLAN_REFUSED, fault_message=str(refused))
        else:
            try:
                driver.warm()  # nothing compiles inside the run (tick 0 is an ordinary tick)
                preflight = timing_preflight(setup, driver, timing)
            except PreflightRefused as e:
                refused = e
                driver.stop()
                result = RunResult(fault=Fault.TIMING_PREFLIGHT, fault_message=str(e))
            except Exception as e:  # the robot is silent or unreachable: as a failed start
                driver.stop()
                result = RunResult(fault=Fault.DRIVER, fault_message=f"{type(e).__name__}: {e}")
            else:
                result = _run_loop(
                    setup, driver, log, limits, realtime, progress, loop_hook, on_tick, tap,
                    compensator, operator, requests,
                )  # fmt: skip
    finally:
        log.close()
        grant.restore()
    summary = _summary(setup, driver, result, log_folder, envelope, compensator)
    _write_summary(summary, log_folder, grant.notes, preflight, refused, result)
    if refused is not None:
        raise refused
    return result, summary


def _write_summary(
    summary: dict,
    log_folder: Path,
    realtime_notes: list[str],
    preflight: dict | None,
    refused: PreflightRefused | None,
    result: RunResult,
) -> None:
    """Write ``summary.json`` with the notes of the real-time request and the timing preflight's
    figures (those of a refusal by it when it refused)."""
    summary["realtime"] = realtime_notes
    if preflight is not None:
        summary["preflight"] = preflight
    elif refused is not None and result.fault == Fault.TIMING_PREFLIGHT:
        summary["preflight"] = refused.report
    (log_folder / "summary.json").write_text(json.dumps(summary, indent=1))


def _log_writer(setup: CutSetup, driver: RobotDriver, log_folder: Path) -> TickLogWriter:
    """The run's tick log (its columns; the plan, the tick and the robot in its header)."""
    ctrl = setup.controller
    columns = tick_columns(setup.robot.nq, ctrl.fixture_names)
    meta = {"plan": setup.plan.summary_dict(), "tick_s": ctrl.dt, "robot": driver.name}
    return TickLogWriter(log_folder, columns, meta=meta)


def _run_loop(
    setup: CutSetup,
    driver: RobotDriver,
    log: TickLogWriter,
    limits: SupervisorLimits | None,
    realtime: bool,
    progress: Callable[[float, float, Phase], None] | None,
    loop_hook: Callable[[int], None] | None,
    on_tick: Callable[[Step], None] | None,
    tap,
    compensator,
    operator: bool,
    requests: RunRequests | None = None,
) -> RunResult:
    """The loop of :func:`run_cut` (its arguments), with the operator's controls installed
    when ``operator`` and the caller's ``requests`` attached while it runs."""
    loop = ControlLoop(
        setup.robot,
        setup.controller,
        driver,
        setup.program,
        log,
        limits if limits is not None else SupervisorLimits.from_cell(setup.cell),
        realtime=realtime,
        progress=progress,
        generator=make_generator(setup.cell, driver),
    )
    loop.before_tick = loop_hook
    loop.on_tick = on_tick
    loop.tap = tap
    loop.compensator = compensator
    if requests is not None:
        requests.attach(loop.procedure)
    try:
        if not operator:
            return loop.run(setup.cell.home)
        with OperatorControls(loop.procedure).installed():
            return loop.run(setup.cell.home)
    finally:
        if requests is not None:
            requests.detach()


def _summary(
    setup: CutSetup,
    driver: RobotDriver,
    result: RunResult,
    log_folder: Path,
    envelope: dict,
    compensator,
) -> dict:
    """The run's summary: the metrics and faults (:func:`~usoctl.records.summary.summarize`),
    the envelope, the controller's tick, the compensation's report, the robot's timing and
    events."""
    ctrl = setup.controller
    summary = summarize(setup.plan, setup.program, ctrl.dt, result, log_folder, setup.robot)
    summary["envelope"] = envelope
    summary["blade_turned"] = setup.program.blade_turned
    summary["controller"] = {
        "backend": ctrl.backend.name,
        "tick": ctrl.tick_path,
        "note": ctrl.tick_note,
        "solver": ctrl.qp_solver,
    }
    summary["compensation"] = compensator.report() if compensator is not None else None
    timing_figures = driver.timing()
    if timing_figures is not None:
        summary["fri"] = {**timing_figures, "events": driver.event_texts()}
    return summary
