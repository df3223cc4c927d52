"""One control tick as a caller sees it: the command, a status and the fixture margins.

:meth:`usoctl.runtime.stepper.CutController.update` returns a :class:`Step` (a caller's own
loop); :meth:`usoctl.runtime.facade.Cut.run` hands the same type to its ``on_tick`` callback
(the built-in loop). A fault is a status (:attr:`TickStatus.FAULT`), never an exception.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from ..motion import Phase
from ..safety.supervisor import Fault
from .procedure import ProcedureState


class TickStatus(enum.IntEnum):
    """What a tick did (the first three are the controller's own step statuses).

    Send :attr:`Step.command` in every status: on an end (:attr:`ended`) it is the command
    to hold (the last verified one), and the run is over.
    """

    #: A new verified command.
    OK = 0
    #: A new verified command, shortened so that the nonlinear fixtures hold.
    SHORTENED = 1
    #: The fixtures held the blade: the command is the previous one.
    HOLD = 2
    #: The program ended without fault: hold the command (the run completed).
    DONE = 3
    #: The supervisor stopped the run (:attr:`Step.fault`, :attr:`Step.message`): hold the
    #: command; nothing more moves.
    FAULT = 4
    #: Refused before the first command (the envelope rehearsal or the start checks): the
    #: command is the measured start; nothing was commanded.
    REFUSED = 5

    @property
    def ended(self) -> bool:
        """Whether the run is over (done, faulted or refused)."""
        return self >= TickStatus.DONE


@dataclasses.dataclass(eq=False)
class Step:
    """One tick: the command to send, its status, the fixture margins and where the cut is.

    The controller fills one preallocated :class:`Step` in place every tick (no allocation
    in the tick): read it before the next tick, or keep a :meth:`copy`.

    Attributes:
        tick: Index of the tick (0 for the first command).
        t: Program time of the command [s]: ``(tick + 1) * dt``.
        status: :class:`TickStatus`.
        command: (n,) the joint position command to send [rad].
        margins: (fixtures,) smallest margin of each fixture at the command [m, or sin of an
            angle for the orientation fixture], in the order of :attr:`fixture_names`; NaN
            for a fixture not armed yet; >= 0 inside.
        fixture_names: Names of the fixtures.
        phase: :class:`~usoctl.motion.Phase` of the tick's target (approach, insert, ...).
        pass_index: The pass (0-based; -1 during the approach).
        procedure: :class:`~.procedure.ProcedureState` (running, paused, ...).
        generator_on: Whether the ultrasonic generator is to be on with this command (only
            while inserting or cutting, with the procedure running).
        target: (3,) tip target position of the tick, robot base frame [m].
        tip: (3,) commanded tip position, robot base frame [m].
        fault: The fault that stopped the run (``None`` if none).
        message: What happened, in words (``""`` while running).
        deflection: (3,) the deflection compensation's shift of this command's tip target,
            robot base frame [m] (zero without compensation).
    """

    tick: int
    t: float
    status: TickStatus
    command: np.ndarray
    margins: np.ndarray
    fixture_names: tuple[str, ...]
    phase: Phase = Phase.APPROACH
    pass_index: int = -1
    procedure: ProcedureState = ProcedureState.RUNNING
    generator_on: bool = False
    target: np.ndarray = dataclasses.field(default_factory=lambda: np.full(3, np.nan))
    tip: np.ndarray = dataclasses.field(default_factory=lambda: np.full(3, np.nan))
    fault: Fault | None = None
    message: str = ""
    deflection: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    @classmethod
    def empty(cls, nq: int, fixture_names: tuple[str, ...] | list[str]) -> Step:
        """A step before the first tick: no command yet (NaN), no margins."""
        names = tuple(fixture_names)
        return cls(
            tick=-1,
            t=0.0,
            status=TickStatus.OK,
            command=np.full(nq, np.nan),
            margins=np.full(len(names), np.nan),
            fixture_names=names,
        )

    @property
    def ended(self) -> bool:
        """Whether the run is over (:attr:`TickStatus.ended`)."""
        return self.status.ended

    @property
    def compensation_active(self) -> bool:
        """Whether the deflection compensation shifted this command (:attr:`deflection`)."""
        return bool(np.any(self.deflection != 0.0))

    def margin(self, name: str) -> float:
        """The margin of the fixture ``name`` [m or sin].

        Raises:
            KeyError: no fixture of that name (the message lists them).
        """
        try:
            return float(self.margins[self.fixture_names.index(name)])
        except ValueError:
            raise KeyError(
                f"no fixture {name!r}; allowed: {', '.join(self.fixture_names)}"
            ) from None

    def copy(self) -> Step:
        """An independent copy (the controller overwrites its own step every tick)."""
        return dataclasses.replace(
            self,
            command=self.command.copy(),
            margins=self.margins.copy(),
            target=self.target.copy(),
            tip=self.tip.copy(),
            deflection=self.deflection.copy(),
        )
