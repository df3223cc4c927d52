r"""The procedure's states: the program's target tick by tick, under pause, resume and abort.

States (:class:`ProcedureState`, logged with every tick):

- ``RUNNING``: the cut program runs at its own time (its phases: approach, insert, cut,
  retract, return);
- ``PAUSING`` / ``RESUMING``: the program's time runs slower / faster, its rate :math:`s`
  moving between 1 and 0 along a quintic smoothstep over :math:`T`, so that the target slows
  to rest *along its own path* (no jump, fixtures armed) and starts again from there;
- ``PAUSED``: the target stands still on the path;
- ``ABORTING``: as ``PAUSING``, then
- ``RETRACTING``: a straight rest-to-rest ruckig retract along the outward surface normal to the
  approach height (:func:`usoctl.motion.retract_segment`): out of the kerf the way the blade came
  in, never sideways through bone;
- ``HELD``: at rest after the retract, or at once (an emergency hold): nothing more moves;
- ``DONE``: the program ended.

With the program time :math:`\tau` advancing by :math:`s\,dt` per tick the target's speed is
:math:`s\,v(\tau)` and its acceleration :math:`s^2 a(\tau) + \dot s\, v(\tau)`; :math:`T =
\max(T_{min}, 1.875\,v / a_{max})` (1.875 the smoothstep's peak slope) keeps the added term
within the plan's acceleration limit.

Requests (:meth:`Procedure.request_pause`, ...) only set a flag, so that a signal handler or a
terminal thread may make them; they take effect at the next tick.
"""

from __future__ import annotations

import enum

import numpy as np

from ..motion import CutProgram, Phase, Retract, retract_segment

#: [s] Shortest slow-down or speed-up of a pause, resume or abort.
MIN_RAMP_S = 0.2


class ProcedureState(enum.IntEnum):
    """Where the procedure is (logged with every tick)."""

    RUNNING = 0
    PAUSING = 1
    PAUSED = 2
    RESUMING = 3
    ABORTING = 4
    RETRACTING = 5
    HELD = 6
    DONE = 7


def _smoothstep(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


class Procedure:
    """The target of every tick: the cut program, paused, resumed or aborted on request.

    Args:
        program: The cut program.
        dt: Control period [s].

    Attributes:
        state: The current :class:`ProcedureState`.
        tau: Program time [s] (stands still while paused).
        rate: The program's time rate :math:`s` in [0, 1].
        transitions: ``(tick time [s], state name, reason)`` of every change.
        abort_reason: Why the procedure was aborted (``""`` if it was not).
    """

    def __init__(self, program: CutProgram, dt: float):
        self.program = program
        self.dt = float(dt)
        self.state = ProcedureState.RUNNING
        self.tau = 0.0
        self.rate = 1.0
        self.transitions: list[tuple[float, str, str]] = []
        self.abort_reason = ""
        self._ramp: tuple[float, float, float, float] | None = None  # from, to, t0, T
        self._retract: Retract | None = None
        self._retract_t = 0.0
        self._t = 0.0
        self._pause = False
        self._resume = False
        self._abort = ""
        self._hold = ""
        self._retract_phase = Phase.RETRACT

    # -- requests (from a signal handler, a terminal thread or the loop) ------------------------

    def request_pause(self) -> None:
        """Slow the target to rest on its path (from RUNNING or RESUMING)."""
        self._pause = True

    def request_resume(self) -> None:
        """Go on from where the pause stopped (from PAUSED or PAUSING)."""
        self._resume = True

    def request_abort(self, reason: str) -> None:
        """Slow to rest, retract along the normal to the approach height, then hold."""
        if not self._abort:
            self._abort = reason or "abort"

    def request_hold(self, reason: str) -> None:
        """Stop at once: no further motion (the loop ends the run)."""
        if not self._hold:
            self._hold = reason or "hold"

    @property
    def moving_on(self) -> bool:
        """Whether the program goes on (not paused, aborting, held or done)."""
        return self.state in (ProcedureState.RUNNING, ProcedureState.RESUMING)

    @property
    def finished(self) -> bool:
        """Whether the loop should end: held (after an abort or an emergency) or done."""
        return self.state in (ProcedureState.HELD, ProcedureState.DONE)

    # -- one tick ----------------------------------------------------------------------------

    def _enter(self, state: ProcedureState, reason: str) -> None:
        self.state = state
        self.transitions.append((round(self._t, 9), state.name.lower(), reason))

    def _start_ramp(self, to: float) -> None:
        sp = self.program.plan.speeds
        speed = self.program.speed_at(self.tau)
        duration = max(MIN_RAMP_S, 1.875 * speed / sp.max_acceleration)
        self._ramp = (self.rate, to, self._t, duration)

    def _apply_requests(self) -> None:
        S = ProcedureState
        if self._hold and self.state != S.HELD:
            self._enter(S.HELD, self._hold)
            return
        if self._abort and self.state not in (S.ABORTING, S.RETRACTING, S.HELD, S.DONE):
            self.abort_reason = self._abort
            self._enter(S.ABORTING, self._abort)
            self._start_ramp(0.0)
            return
        if self._pause:
            self._pause = False
            if self.state in (S.RUNNING, S.RESUMING):
                self._enter(S.PAUSING, "operator")
                self._start_ramp(0.0)
        if self._resume:
            self._resume = False
            if self.state in (S.PAUSED, S.PAUSING):
                self._enter(S.RESUMING, "operator")
                self._start_ramp(1.0)

    def sample(self, out: np.ndarray) -> tuple[Phase, int]:
        """Advance one tick; fill the 4x4 ``out`` with its target pose.

        Returns:
            (phase, pass index) of the target (:attr:`Phase.DONE` at the program's end).
        """
        S = ProcedureState
        self._t += self.dt
        self._apply_requests()
        if self.state == S.RETRACTING and self._retract is not None:
            self._retract_t += self.dt
            self._retract.pose_at(self._retract_t, out)
            if self._retract_t >= self._retract.duration:
                self._enter(S.HELD, "retracted")
            return self._retract_phase, self._retract.pass_index
        if self.state == S.HELD:
            phase, pass_index = self.program.sample(self.tau, out)
            if self._retract is not None:
                self._retract.pose_at(self._retract.duration, out)
                return self._retract_phase, self._retract.pass_index
            return phase, pass_index
        if self._ramp is not None:
            start, end, t0, duration = self._ramp
            u = (self._t - t0) / duration
            self.rate = start + (end - start) * _smoothstep(u)
            if u >= 1.0:
                self.rate = end
                self._ramp = None
                if self.state == S.PAUSING:
                    self._enter(S.PAUSED, "at rest")
                elif self.state == S.RESUMING:
                    self._enter(S.RUNNING, "resumed")
        self.tau += self.rate * self.dt
        phase, pass_index = self.program.sample(self.tau, out)
        if self.state == S.ABORTING and self._ramp is None:
            # A retract from the approach (the procedure's fixtures not armed yet) keeps
            # the approach's phase, so that it does not arm them.
            self._retract_phase = Phase.APPROACH if phase == Phase.APPROACH else Phase.RETRACT
            self._retract = retract_segment(self.program.plan, out, pass_index)
            if self._retract is None:
                self._enter(S.HELD, "at rest above the approach height")
            else:
                self._retract_t = 0.0
                self._enter(S.RETRACTING, self.abort_reason)
        elif phase == Phase.DONE and self.state == S.RUNNING:
            self._enter(S.DONE, "program end")
        return phase, pass_index
