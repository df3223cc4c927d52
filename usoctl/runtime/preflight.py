"""The timing preflight: before the first command, can this PC answer the robot in time?

Over FRI the controller judges every reply; a PC that answers late loses the session (quality below
GOOD) in the middle of a cut, with the blade in the bone. So before anything is commanded the client
answers the controller for ``preflight_s`` of controller time
(:class:`~usoctl.model.cell.TimingSpec`), each reply sent after one *rehearsed* control tick
(:class:`TickRehearsal`: the loop's own tick, :class:`~usoctl.engine.tick.TickEngine`, with its
checks, on a copy of the controller, following the program from its start on the kinematic model),
and measures its reply latency, receive to send. The cut is refused, nothing commanded, when the p99
of those latencies exceeds ``max_reply_p99_share`` of the period or the controller's quality is
below GOOD at the end.

The garbage collector is collected, frozen and disabled meanwhile, as in the loop, so that the
preflight measures what the run will see.
"""

from __future__ import annotations

import gc
import time

import numpy as np

from ..control.controller import DiffIKController
from ..drivers.base import ReplyTiming, RobotDriver
from ..engine.tick import NoTorques, TickEngine
from ..errors import PreflightRefused
from ..model.cell import TimingSpec
from ..motion import CutProgram
from ..records.summary import latency_figures_us
from ..safety.supervisor import SupervisorLimits
from .cut import CutSetup, cut_fixtures

#: Qualities the controller accepts for commanding.
COMMANDING_QUALITIES = ("GOOD", "EXCELLENT")


class TickRehearsal:
    """The loop's control tick on a copy of the controller, for the timing preflight.

    Shares the robot model, limits and backend of ``setup`` but builds its own fixtures (the
    keep-out's mode, the floor's pass and the obstacle distances' broad phase are state of a
    run) and has its own controller state, program and blade state, so that the real run
    starts from scratch.

    Args:
        setup: The cut about to run.
    """

    def __init__(self, setup: CutSetup):
        ctrl = setup.controller
        self.robot = setup.robot
        self.controller = DiffIKController(
            setup.robot,
            cut_fixtures(setup.plan, setup.robot, ctrl.dt),
            ctrl.limits,
            ctrl.dt,
            setup.cell.home,
            ctrl.gains,
            backend=ctrl.backend,
        )
        self.program = CutProgram(
            setup.plan,
            setup.robot.tip_pose(setup.cell.home),
            setup.robot.tool,
            blade_turned=setup.program.blade_turned,
        )
        self.home = np.asarray(setup.cell.home, dtype=float)
        self.limits = SupervisorLimits.from_cell(setup.cell)
        self.tick_ns: list[int] = []
        self._begin()

    def _begin(self) -> None:
        """A run of the engine from the start (the kinematic model: measured = commanded)."""
        self.engine = TickEngine(self.robot, self.controller, self.program, self.limits)
        fault = self.engine.start(self.home)
        if fault is not None:
            raise RehearsalFailed(fault.message)

    def tick(self) -> None:
        """One tick of the engine (command, commit, the measurement's supervision), from the
        start again at the program's end.

        Raises:
            RehearsalFailed: the tick faulted (its words).
        """
        t0 = time.perf_counter_ns()
        engine = self.engine
        if engine.done:  # start over (a preflight longer than the program)
            self._begin()
            return
        fault = engine.command() or engine.commit()
        fault = fault or engine.supervise(engine.q_cmd, None, NO_TORQUES, None)
        if fault is not None:
            raise RehearsalFailed(fault.message)
        self.tick_ns.append(time.perf_counter_ns() - t0)


class RehearsalFailed(Exception):
    """The rehearsed tick of the timing preflight faulted (internal: becomes a refusal)."""


NO_TORQUES = NoTorques()


def judge(timing: ReplyTiming, spec: TimingSpec, rehearsal_ns: list[int]) -> dict:
    """The preflight's report: the figures, the allowance, and why it failed (if it did).

    Returns:
        JSON-able dict with ``passed`` and, when refused, ``refusal`` (the message).
    """
    period_ms = timing.period_s * 1e3
    allowed_us = spec.max_reply_p99_share * timing.period_s * 1e6
    reply = latency_figures_us(timing.latency_ns)
    report = {
        "period_ms": period_ms,
        "replies": int(timing.latency_ns.size),
        "reply_us": reply,
        "allowed_p99_us": allowed_us,
        "max_reply_p99_share": spec.max_reply_p99_share,
        "rehearsed_tick_us": latency_figures_us(np.asarray(rehearsal_ns)),
        "quality_min": timing.quality_min,
        "quality_last": timing.quality_last,
        "session_state": timing.session_state,
        "notes": list(timing.notes),
        "passed": True,
    }
    refusal = ""
    advice = "use a longer period (--tick-ms), a real-time kernel or fewer background jobs"
    median, p99, worst = reply["median"], reply["p99"], reply["max"]
    if median is None or p99 is None or worst is None or timing.period_s <= 0.0:
        refusal = "the controller sent no message to answer during the timing preflight"
    elif p99 > allowed_us:
        refusal = (
            f"p99 reply {p99 * 1e-3:.2f} ms for a {period_ms:g} ms period: allowed "
            f"{spec.max_reply_p99_share:.0%} ({allowed_us * 1e-3:.2f} ms); median "
            f"{median * 1e-3:.2f} ms, max {worst * 1e-3:.2f} ms over "
            f"{report['replies']} replies; {advice}"
        )
    elif timing.quality_last not in COMMANDING_QUALITIES:
        refusal = (
            f"the controller judged the connection {timing.quality_last} after "
            f"{report['replies']} replies (p99 reply {p99 * 1e-3:.2f} ms for a "
            f"{period_ms:g} ms period); commanding needs GOOD or EXCELLENT; {advice}"
        )
    if refusal:
        report["passed"] = False
        report["refusal"] = refusal
    return report


def timing_preflight(setup: CutSetup, driver: RobotDriver, spec: TimingSpec) -> dict | None:
    """Run the preflight on ``driver``; return its report (``None``: nothing to check).

    Raises:
        PreflightRefused: the PC cannot answer in time, or the rehearsed tick failed; the
            report is attached. Nothing was commanded (the robot holds where it is).
    """
    if spec.preflight_s <= 0.0 or not driver.networked:
        return None
    rehearsal = TickRehearsal(setup)
    cycles = max(1, round(spec.preflight_s / setup.controller.dt))
    failure: list[str] = []

    def work() -> None:
        if failure:
            return
        try:
            rehearsal.tick()
        except RehearsalFailed as e:
            failure.append(str(e))

    gc.collect()
    gc.freeze()
    enabled = gc.isenabled()
    gc.disable()
    try:
        timing = driver.monitor(cycles, work)
    finally:
        if enabled:
            gc.enable()
        gc.unfreeze()
    if timing is None:
        return None
    report = judge(timing, spec, rehearsal.tick_ns)
    if failure:
        report["passed"] = False
        report["refusal"] = f"the rehearsed control tick failed: {failure[0]}"
    if not report["passed"]:
        raise PreflightRefused(f"timing preflight refused the cut: {report['refusal']}", report)
    return report
