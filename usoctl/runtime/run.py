"""Running a built cut: real-time scheduling, the timing preflight, the loop, log and summary."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from ..drivers.base import RobotDriver
from ..errors import PreflightRefused
from ..model.cell import TimingSpec
from ..motion import Phase
from ..realtime import request_realtime
from .cut import CutSetup
from .loop import ControlLoop, RunResult
from .preflight import timing_preflight
from .runlog import TickLogWriter, tick_columns
from .summary import summarize
from .supervisor import Fault, SupervisorLimits


def run_cut(
    setup: CutSetup,
    driver: RobotDriver,
    log_folder: Path,
    realtime: bool = False,
    progress: Callable[[float, float, Phase], None] | None = None,
    limits: SupervisorLimits | None = None,
    loop_hook: Callable[[int], None] | None = None,
    timing: TimingSpec | None = None,
) -> tuple[RunResult, dict]:
    """Run the cut, write the log and summary, return the result and the summary dict.

    In order: ask for real-time scheduling (the cell's ``[timing]``, or ``timing``), run the
    timing preflight on a networked robot, run the loop, write ``summary.json``. A robot that
    cannot be reached during the preflight ends the run as a failed start does (fault
    ``driver_error``, nothing commanded).

    Raises:
        PreflightRefused: the PC cannot answer the robot in time; nothing was commanded. The
            summary (``"fault": "timing_preflight"``, the figures under ``"preflight"``) is
            written first.
    """
    timing = timing if timing is not None else setup.cell.timing
    ctrl = setup.controller
    columns = tick_columns(setup.robot.nq, ctrl.fixture_names)
    meta = {"plan": setup.plan.summary_dict(), "tick_s": ctrl.dt, "robot": driver.name}
    log = TickLogWriter(log_folder, columns, meta=meta)
    grant = request_realtime(timing.rt_priority, timing.cpus)
    refused: PreflightRefused | None = None
    preflight = None
    try:
        try:
            preflight = timing_preflight(setup, driver, timing)
        except PreflightRefused as e:
            refused = e
            driver.stop()
            result = RunResult(fault=Fault.TIMING_PREFLIGHT, fault_message=str(e))
        except Exception as e:  # the robot is silent or unreachable: as a failed start
            driver.stop()
            result = RunResult(fault=Fault.DRIVER, fault_message=f"{type(e).__name__}: {e}")
        else:
            loop = ControlLoop(
                setup.robot,
                ctrl,
                driver,
                setup.program,
                log,
                limits,
                realtime=realtime,
                progress=progress,
            )
            loop.before_tick = loop_hook
            result = loop.run(setup.cell.home)
    finally:
        log.close()
        grant.restore()
    summary = summarize(setup.plan, setup.program, ctrl.dt, result, log_folder)
    summary["realtime"] = grant.notes
    if refused is not None or preflight is not None:
        summary["preflight"] = refused.report if refused is not None else preflight
    timing_figures = driver.timing()
    if timing_figures is not None:
        summary["fri"] = {**timing_figures, "events": driver.event_texts()}
    (log_folder / "summary.json").write_text(json.dumps(summary, indent=1))
    if refused is not None:
        raise refused
    return result, summary
