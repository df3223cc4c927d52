"""What a run did: :class:`RunResult`, the loop's account of a run (faults, margins, timing,
the tolerance breaches), read by the summary, the report and the study."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..motion import Phase
from ..safety.supervisor import Fault

__all__ = ["TICK_STAGES", "RunResult"]

#: Stages of a tick's reply latency, in :attr:`RunResult.tick_stages_ns` column order.
TICK_STAGES = ("receive", "measurement", "controller", "command")


@dataclass
class RunResult:
    """What a run did.

    Attributes:
        completed: True when the whole program ran without fault.
        fault: The fault that stopped the run (``None`` if none).
        fault_message: Human-readable detail.
        ticks: Ticks executed.
        tick_ns: (ticks,) reply latency of each tick [ns]: from the measurement's arrival (for
            FRI the datagram, stamped by the driver) to the command sent.
        tick_cpu_ns: (ticks,) CPU time the loop's thread used from the driver's return of the
            measurement to the command sent [ns]; the rest of that span it was not running
            (preempted, or waiting for the GIL).
        tick_stages_ns: (ticks, 4) the latency split into :data:`TICK_STAGES` [ns]: the
            driver reading the measurement (FRI: decoding the message), supervising it (and
            the next blade state), the controller (target and step), checking and sending the
            command.
        deadline_misses: Ticks whose latency exceeded ``dt``.
        shortened, holds: Steps the controller shortened / held to respect the fixtures.
        first_shortened, first_hold: Tick of the first of them (-1: none).
        min_margins: Smallest nonlinear margin of each fixture over the commanded states.
        floor_violation: Deepest excursion of a commanded blade corner below its pass floor
            [m] (0 when never; a run with more than
            :data:`~usoctl.engine.tick.FLOOR_VIOLATION_LIMIT` never completes).
        measured_floor_violation: The same for the measured (estimated true) blade [m].
        command_below_floor: With deflection compensation, the deepest the commanded (not
            shifted) blade went below the floor [m]: at most the cell's
            ``max_compensation_mm`` (0 without compensation).
        joint_headroom: (n,) smallest distance of each commanded joint to its margined limit
            [rad].
        fault_tick, fault_time, fault_phase: Tick, tick time [s] and phase of the fault.
        transitions: ``(tick time [s], state, reason)`` of the procedure's state changes.
        generator_switchings: ``(tick time [s], on)`` of the generator (a simulated one).
        generator_notes: ``(tick time [s], text)`` of the generator beyond its switchings
            (``"off (session lost)"``: the controller switched its output off itself).
        max_blade_force: Largest blade force estimated from the external joint torques [N]
            (0 when the driver reports none).
        tolerance_breaches: The fixtures the measured (or estimated true) blade went past
            within the supervisor's thresholds (:func:`~usoctl.engine.tick.tolerance_breaches`):
            a run with any never reports a plain "completed" (:attr:`outcome`).
    """

    completed: bool = False
    fault: Fault | None = None
    fault_message: str = ""
    ticks: int = 0
    tick_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tick_cpu_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tick_stages_ns: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=np.int64))
    deadline_misses: int = 0
    shortened: int = 0
    holds: int = 0
    min_margins: dict[str, float] = field(default_factory=dict)
    floor_violation: float = 0.0
    measured_floor_violation: float = 0.0
    command_below_floor: float = 0.0
    joint_headroom: np.ndarray = field(default_factory=lambda: np.zeros(0))
    first_shortened: int = -1
    first_hold: int = -1
    fault_tick: int = -1
    fault_time: float = 0.0
    fault_phase: Phase | None = None
    transitions: list[tuple[float, str, str]] = field(default_factory=list)
    generator_switchings: list[tuple[float, bool]] = field(default_factory=list)
    generator_notes: list[tuple[float, str]] = field(default_factory=list)
    max_blade_force: float = 0.0
    tolerance_breaches: list[dict[str, Any]] = field(default_factory=list)

    @property
    def outcome(self) -> str:
        """``"completed"``, ``"completed_out_of_tolerance"`` (the program ended; a blade left
        a tolerance: :attr:`tolerance_breaches`), ``"refused"`` (nothing commanded) or
        ``"fault"``."""
        if self.completed:
            return "completed_out_of_tolerance" if self.tolerance_breaches else "completed"
        if self.fault in (Fault.PLAN_REFUSED, Fault.TIMING_PREFLIGHT) or self.ticks == 0:
            return "refused"
        return "fault"
