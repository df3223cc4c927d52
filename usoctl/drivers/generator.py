"""The ultrasonic generator: an effector the loop switches on only while the blade cuts.

The loop (:mod:`usoctl.engine.loop`) switches it on during the insertion and the cut of each
pass while the procedure runs, and off before any retract, on a pause, an abort, any fault and
when the run ends (also on an exception). :class:`SimulatedGenerator` records what it was told;
a cell drives a real one through an output of the robot controller (FRI digital IO).

Safe state when the robot's session is lost (FRI: the controller left COMMANDING_ACTIVE or went
silent) with the generator on: no write reaches the controller any more (it takes outputs only
while commanding), so the cell's controller is configured to switch the output off itself when
the session ends (``usoctl sim-robot --session-off-output`` does the same);
:meth:`Generator.session_lost` records the generator as ``"off (session lost)"``.
"""

from __future__ import annotations

import abc
from typing import Protocol


class Generator(abc.ABC):
    """An on/off effector that records its switchings.

    Subclasses apply a switch to the hardware (:meth:`_apply`); the state and the record are
    kept here.

    Attributes:
        name: Short name for logs.
        switchings: ``(t [s], on)`` of every change.
        notes: ``(t [s], text)`` of changes not made by this side (``"off (session lost)"``).
    """

    name = "generator"

    def __init__(self) -> None:
        self._on = False
        self.switchings: list[tuple[float, bool]] = []
        self.notes: list[tuple[float, str]] = []

    @property
    def is_on(self) -> bool:
        """Whether it was last switched on."""
        return self._on

    @abc.abstractmethod
    def _apply(self, on: bool) -> None:
        """Switch the hardware (raise when that fails: the state then stays as it was)."""

    def switch(self, on: bool, t: float) -> None:
        """Switch on or off at tick time ``t`` [s] (called only when the state changes)."""
        self._apply(bool(on))
        self._on = bool(on)
        self.switchings.append((round(t, 9), self._on))

    def off(self, t: float) -> None:
        """Switch off (safe to call when already off)."""
        if self._on:
            self.switch(False, t)

    def session_lost(self, t: float) -> None:
        """The robot's session ended with the generator on: the controller switches its
        output off itself (the cell's configuration); record it off, ``"off (session
        lost)"``, without writing (no write would arrive). Safe to call when already off."""
        if self._on:
            self._on = False
            t = round(t, 9)
            self.switchings.append((t, False))
            self.notes.append((t, "off (session lost)"))


class SimulatedGenerator(Generator):
    """A generator that only records its switchings."""

    name = "simulated"

    def _apply(self, on: bool) -> None:
        pass


class OutputDriver(Protocol):
    """A driver that sets a controller output with its commands (FRI digital IO)."""

    def set_digital_output(self, name: str, value: bool) -> None: ...


class OutputGenerator(Generator):
    """A generator switched by a boolean output of the robot controller (FRI digital IO).

    The value goes out with the next joint command
    (:meth:`usoctl.drivers.fri.FriDriver.set_digital_output`).

    Args:
        driver: The robot driver.
        output: The output's name, ``"IOGroupName.IOName"`` (the cell file's
            ``[generator] fri_output``).
    """

    name = "fri_output"

    def __init__(self, driver: OutputDriver, output: str):
        super().__init__()
        self.driver = driver
        self.output = output

    def _apply(self, on: bool) -> None:
        self.driver.set_digital_output(self.output, on)
