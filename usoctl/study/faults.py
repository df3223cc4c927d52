"""Faults injected into a study case, around any robot driver (the public
:class:`usoctl.RobotDriver` interface) and through :meth:`usoctl.Cut.run`'s ``on_tick``.

Every fault is seeded by the case (its ticks are drawn up front from the case's plant seed), so
a case's faults are the same on every run of it:

- ``packet_loss``: a measurement is lost; the driver reports the robot's last one again;
- ``command_loss``: a command is lost; the robot keeps its previous one for that tick;
- ``command_delay``: every command takes effect ``delay_ticks`` ticks after it was sent;
- ``connection_lost``: from a tick on the robot no longer answers (the driver raises);
- ``late_ticks``: some ticks are computed late (a sleep in the tick's callback; without wall
  clock pacing they are counted, not faults);
- ``stiff_spot``: set on the bench cell's cutting force (:mod:`usoctl.study.runner`).
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..api import DriverFault, RobotDriver, Step
from .cases import Case


class FaultyDriver(RobotDriver):
    """A robot driver with a case's driver faults injected.

    Args:
        inner: The robot (a plant).
        case: The case (its fault and parameters).
        ticks: The number of ticks the faults are drawn over (the program's length).
    """

    def __init__(self, inner: RobotDriver, case: Case, ticks: int):
        self.inner = inner
        self.name = inner.name
        self.networked = inner.networked
        self.link = inner.link
        self.injection = case.injection
        rng = np.random.default_rng([case.plant_seed, 0xFA])
        ticks = max(int(ticks), 1)
        lost = rng.uniform(size=ticks + 1) < case.loss_fraction
        self._lost = lost if case.injection in ("packet_loss", "command_loss") else lost & False
        self._lost_from = int(case.lost_at * ticks) if case.injection == "connection_lost" else -1
        delay = case.delay_ticks if case.injection == "command_delay" else 0
        self._queue: collections.deque[np.ndarray] = collections.deque(maxlen=delay + 1)
        self._last_cmd: np.ndarray | None = None
        self._last_meas: np.ndarray | None = None
        self._k = 0
        #: Ticks whose measurement or command was lost, and the tick the connection was lost.
        self.injected = 0

    def start(self, q0: np.ndarray) -> np.ndarray:
        q = self.inner.start(q0)
        self._last_cmd = np.array(q, dtype=float)
        self._last_meas = self._last_cmd.copy()
        self._queue.clear()
        return q

    def _is_lost(self) -> bool:
        return bool(self._lost[min(self._k, self._lost.size - 1)])

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        if self.injection == "command_loss" and self._is_lost() and self._last_cmd is not None:
            self.injected += 1
            self.inner.command(self._last_cmd, dt)
            return
        if self.injection == "command_delay":
            self._queue.append(np.array(q_cmd, dtype=float))
            sent = self._queue[0] if len(self._queue) == self._queue.maxlen else self._last_cmd
            assert sent is not None
            self.inner.command(sent, dt)
            self._last_cmd = sent
            return
        self.inner.command(q_cmd, dt)
        self._last_cmd = np.array(q_cmd, dtype=float)

    def measured(self, out: np.ndarray) -> np.ndarray:
        k = self._k
        self._k += 1
        if 0 <= self._lost_from <= k:
            self.injected += int(self._lost_from == k)
            raise DriverFault(f"connection lost (injected at tick {self._lost_from})")
        if self.injection == "packet_loss" and self._is_lost() and self._last_meas is not None:
            self.injected += 1
            out[:] = self._last_meas
            return out
        self.inner.measured(out)
        self._last_meas = out.copy()
        return out

    def external_torque(self, out: np.ndarray) -> bool:
        return self.inner.external_torque(out)

    def deflecting_torque(self, out: np.ndarray) -> bool:
        return self.inner.deflecting_torque(out)

    def timing(self) -> dict[str, Any] | None:
        return self.inner.timing()

    def event_texts(self) -> list[str]:
        return self.inner.event_texts()

    def stop(self) -> None:
        self.inner.stop()


def late_tick_hook(case: Case, ticks: int) -> tuple[Callable[[Step], None] | None, list[int]]:
    """The ``on_tick`` callback that makes ``late_count`` ticks ``late_ms`` late (a sleep),
    and the ticks it delays; ``(None, [])`` unless the case's fault is ``late_ticks``."""
    if case.injection != "late_ticks":
        return None, []
    rng = np.random.default_rng([case.plant_seed, 0x1A7E])
    chosen = sorted({int(k) for k in rng.integers(0, max(int(ticks), 1), size=case.late_count)})
    late = set(chosen)
    pause = case.late_ms * 1e-3

    def on_tick(step: Step) -> None:
        if step.tick in late:
            time.sleep(pause)

    return on_tick, chosen
