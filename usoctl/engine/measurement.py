"""What a caller's robot and tracker report each tick, for the stepped controller.

A lab that runs its own loop (:class:`~usoctl.runtime.stepper.CutController`) passes one
:class:`Measurement` per tick: the joint positions and the time, and, when its robot and
tracker have them, the external joint torques, the springs' own torque (an elastic-joint
robot's torque sensors minus its gravity model), the link's quality and the tracked tip
samples. The engine (:mod:`.tick`) applies every check ``usoctl run`` applies to the same
inputs: the blade force limit and torques that stop coming, a lost or degraded link, the
deflection compensation with the tracker in the loop.

:class:`MeasurementInputs` holds one tick's measurement in preallocated buffers and presents it
to the engine as a driver would (:class:`~.tick.TorqueSource`,
:class:`~usoctl.drivers.base.LinkStatus`); :class:`MeasuredTracker` is the
:class:`~usoctl.drivers.tracker.TrackerSource` of a tracker compensation whose samples come in
the measurements.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from ..config import shown
from ..drivers.base import LinkStatus
from ..safety.supervisor import Fault, FaultReport

#: FRI's connection quality scale (:class:`~usoctl.drivers.fri.messages.Quality`) by name, and
#: ``"ok"`` for a link without a quality scale of its own. ``"lost"`` is not on it: a lost link
#: ends the run (as the command line's FRI driver does when the robot falls silent).
LINK_QUALITY = {"POOR": 0, "FAIR": 1, "GOOD": 2, "EXCELLENT": 3, "ok": 3}
#: Tracked samples one measurement may carry.
MAX_TRACKED_SAMPLES = 64
#: [m] Per-axis noise assumed for a tracker whose samples come in the measurements (an NDI
#: Polaris Vega class tracker: about 0.12 mm RMS volumetric).
DEFAULT_TRACKER_NOISE = 0.12e-3


@dataclasses.dataclass
class Measurement:
    """One tick of what the robot and the tracker report.

    Attributes:
        q: (n,) measured joint positions [rad] (A1 to A7).
        t: The measurement's time on the caller's clock [s].
        tau_ext: (n,) external joint torques [N m] (the robot's estimate, as FRI reports
            them), or ``None`` when the robot does not report them. Once reported, leaving them
            out for more than the cell's ``torque_missing_ticks`` ticks is a fault.
        tau_springs: (n,) the springs' own torque [N m] (joint torque sensors minus the robot's
            gravity model), or ``None``; used by the deflection compensation when given.
        link: The link to the robot: ``None`` (no link to judge), ``"ok"``, ``"lost"`` (the run
            ends, holding), an FRI quality name (``"POOR"``, ``"FAIR"``, ``"GOOD"``,
            ``"EXCELLENT"``) or a :class:`~usoctl.drivers.base.LinkStatus`.
        tracked_tip: (3,) or (k, 3) tracked tip positions [m], robot base frame (NaN: a
            dropout), the samples delivered since the last measurement, oldest first; or
            ``None``.
        tracked_t: The instants the tracked samples were taken on the caller's clock [s]: a
            number, or (k,) (required with ``tracked_tip``).
    """

    q: npt.ArrayLike
    t: float
    tau_ext: npt.ArrayLike | None = None
    tau_springs: npt.ArrayLike | None = None
    link: str | LinkStatus | None = None
    tracked_tip: npt.ArrayLike | None = None
    tracked_t: float | npt.ArrayLike | None = None


class MeasuredTracker:
    """A :class:`~usoctl.drivers.tracker.TrackerSource` fed with the tracked samples of each
    :class:`Measurement` (a tracker compensation of a caller's own loop).

    Args:
        noise: Per-axis noise of a sample, RMS [m].
    """

    def __init__(self, noise: float = DEFAULT_TRACKER_NOISE):
        if not (math.isfinite(noise) and noise > 0.0):
            raise ValueError(f"tracker noise {noise!r} m: allowed a finite value > 0")
        self.noise = float(noise)
        self._tips = np.zeros((MAX_TRACKED_SAMPLES, 3))
        self._ages = np.zeros(MAX_TRACKED_SAMPLES)
        self._count = 0
        self._next = 0

    def feed(self, now: float, tips: np.ndarray, taken: np.ndarray) -> None:
        """This tick's samples (k, 3) [m] taken at ``taken`` (k,) [s], at time ``now`` [s]."""
        k = tips.shape[0]
        self._tips[:k] = tips
        np.subtract(now, taken, out=self._ages[:k])
        self._count, self._next = k, 0

    def poll(self, out: np.ndarray) -> float:
        """The next sample of this tick, its age [s]; NaN when none is left."""
        i = self._next
        if i >= self._count:
            return math.nan
        self._next = i + 1
        out[:] = self._tips[i]
        return float(self._ages[i])

    def reset(self) -> None:
        """No samples pending (a new run)."""
        self._count = self._next = 0


class MeasurementInputs:
    """One tick's :class:`Measurement` in preallocated buffers, as the engine reads it.

    Args:
        nq: Number of joints.
        tracker: The compensation's tracker: a :class:`MeasuredTracker` is fed with the
            measurements' tracked samples (any other, or ``None``: they are ignored).
    """

    def __init__(self, nq: int, tracker: Any = None):
        self.nq = nq
        self.q = np.zeros(nq)
        self.t = 0.0
        self.link: LinkStatus | None = None
        self._own_link = LinkStatus()
        self._tau_ext = np.zeros(nq)
        self._tau_springs = np.zeros(nq)
        self._has_ext = self._has_springs = False
        self._tracker = tracker if isinstance(tracker, MeasuredTracker) else None

    def load(self, measurement: Measurement | npt.ArrayLike, t: float | None) -> FaultReport | None:
        """Take this tick's measurement (or joints ``measurement`` and time ``t``); a fault
        for a measurement that cannot be supervised (``None``: loaded)."""
        if not isinstance(measurement, Measurement):
            self.q = np.asarray(measurement, dtype=float)
            self.t = float(t) if t is not None else math.nan
            self._has_ext = self._has_springs = False
            self.link = None
            return None if t is not None else _bad("no time t given with the joint positions")
        m = measurement
        self.q = np.asarray(m.q, dtype=float)
        self.t = float(m.t)
        fault = self._torques("tau_ext", m.tau_ext, self._tau_ext)
        if fault is not None:
            return fault
        self._has_ext = m.tau_ext is not None
        fault = self._torques("tau_springs", m.tau_springs, self._tau_springs)
        if fault is not None:
            return fault
        self._has_springs = m.tau_springs is not None
        return self._link(m.link) or self._tracked(m)

    def _torques(
        self, name: str, given: npt.ArrayLike | None, out: np.ndarray
    ) -> FaultReport | None:
        """Copy given torques into ``out``; a fault when they are not ``nq`` finite values."""
        if given is None:
            return None
        arr = np.asarray(given, dtype=float)
        if arr.shape != out.shape or not np.all(np.isfinite(arr)):
            return _bad(f"Measurement.{name} {shown(given)}: allowed {self.nq} finite values [N m]")
        out[:] = arr
        return None

    def _link(self, link: str | LinkStatus | None) -> FaultReport | None:
        if link is None or isinstance(link, LinkStatus):
            self.link = link
            return None
        if link == "lost":
            return FaultReport(
                Fault.DRIVER, "the robot link is lost (Measurement.link = 'lost'): holding"
            )
        quality = LINK_QUALITY.get(link) if isinstance(link, str) else None
        if quality is None:
            allowed = ", ".join(repr(w) for w in (*LINK_QUALITY, "lost"))
            return _bad(f"Measurement.link {shown(link)}: allowed None, {allowed} or a LinkStatus")
        own = self._own_link
        own.quality, own.commanding = quality, True
        self.link = own
        return None

    def _tracked(self, m: Measurement) -> FaultReport | None:
        if m.tracked_tip is None:
            if self._tracker is not None:
                self._tracker.reset()
            return None
        tips = np.asarray(m.tracked_tip, dtype=float).reshape(-1, 3)
        taken = np.broadcast_to(np.asarray(m.tracked_t, dtype=float), tips.shape[:1])
        k = tips.shape[0]
        if m.tracked_t is None or k > MAX_TRACKED_SAMPLES or not np.all(np.isfinite(taken)):
            return _bad(
                f"Measurement.tracked_t {shown(m.tracked_t)} for {k} tracked samples: allowed "
                f"finite instants [s], one per sample, at most {MAX_TRACKED_SAMPLES}"
            )
        if self._tracker is not None:
            self._tracker.feed(self.t, tips, taken)  # it copies them
        return None

    # -- the engine's torque source ------------------------------------------------------------

    def external_torque(self, out: np.ndarray) -> bool:
        """The measurement's external joint torques [N m] into ``out``, if it has them."""
        if self._has_ext:
            out[:] = self._tau_ext
        return self._has_ext

    def deflecting_torque(self, out: np.ndarray) -> bool:
        """The measurement's springs' own torque [N m] into ``out``, if it has it."""
        if self._has_springs:
            out[:] = self._tau_springs
        return self._has_springs


def _bad(message: str) -> FaultReport:
    return FaultReport(Fault.BAD_MEASUREMENT, message)
