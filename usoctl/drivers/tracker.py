"""The optical tracker as a measurement source for the control loop.

An optical tracker (NDI Polaris Vega class) measures the tool's tip in the robot's base frame
(through the tracker-to-base registration) at a few tens of hertz, some milliseconds late, and
sometimes not at all (a marker occluded). The controller reads it once per tick, without
waiting, through :class:`TrackerSource`:

- every sample carries its **age** (the loop's now minus the instant it was taken [s]), so the
  reader can line it up with what it predicted then (the tracker's latency, not assumed: a real
  source computes the age from its time stamps on a clock synchronised with the PC's);
- a lost sample is delivered as NaN positions (a dropout), not skipped, so dropouts can be
  counted;
- :attr:`TrackerSource.noise` states the per-axis noise the source is specified for (the
  reader weighs the samples by it).

The bench cell's tracker model implements it in simulation
(:class:`usoctl.sim.tracker.OnlineTracker`); a live tracker (e.g. over OpenIGTLink) can plug in
later with the same two members.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class TrackerSource(Protocol):
    """Non-blocking source of tracked tip positions.

    Attributes:
        noise: Per-axis noise of a sample, RMS [m] (the tracker's specification).
    """

    noise: float

    def poll(self, out: np.ndarray) -> float:
        """The oldest sample not yet read, if one has been delivered.

        Args:
            out: (3,) written with the tracked tip position [m], base frame (NaN: a dropout).

        Returns:
            The sample's age [s] (now minus the instant it was taken, >= 0), or NaN when no
            new sample has been delivered (``out`` untouched).
        """
        ...
