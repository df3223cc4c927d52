"""The robot driver interface the control loop talks to."""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ReplyTiming:
    """What a networked robot's controller saw of our replies while we only monitored.

    Attributes:
        period_s: The controller's cycle (send period x receive multiplier) [s].
        latency_ns: (replies,) reply latency of each answered message, receive to send [ns].
        quality_min: Lowest connection quality the controller reported after it first
            reported GOOD or better (the lowest seen, if it never did).
        quality_last: The quality of the last message.
        session_state: The controller's session state at the end.
        notes: What else happened (real-time scheduling granted or refused, ...).
    """

    period_s: float
    latency_ns: np.ndarray
    quality_min: str
    quality_last: str
    session_state: str
    notes: tuple[str, ...] = ()


class LinkStatus:
    """What a networked robot's controller reported with its newest message: the driver
    updates it in place on every measurement, the supervisor reads it before the next command.

    The scale is FRI's (:mod:`usoctl.drivers.fri.messages`): ``quality`` 0 POOR, 1 FAIR, 2 GOOD,
    3 EXCELLENT; ``safety_state`` 0 NORMAL, 1 STOP0, 2 STOP1, 3 STOP2.

    Attributes:
        quality: Connection quality the controller reported.
        safety_state: Safety state the controller reported.
        lost: Controller messages that never arrived (gaps in its sequence counter) since the
            driver started.
        missed: Messages received but not answered (superseded by a newer one) since then.
        commanding: Whether the session takes commands (FRI: COMMANDING_ACTIVE).
    """

    __slots__ = ("commanding", "lost", "missed", "quality", "safety_state")

    def __init__(self) -> None:
        self.quality = 0
        self.safety_state = 0
        self.lost = 0
        self.missed = 0
        self.commanding = False


class RobotDriver(abc.ABC):
    """The interface of a robot to usoctl: joint position commands in, measured joints out.

    Subclass it for a lab's own robot interface (a socket, a fieldbus, a middleware, a
    simulator) and hand an instance to :meth:`usoctl.Cut.run`; the shipped drivers are the
    kinematic plant, the MuJoCo plant and the KUKA FRI client. Implement :meth:`start`,
    :meth:`command` and :meth:`measured`; the rest is optional.

    The loop calls, from one thread:

    1. :meth:`warm` (optional), then :meth:`start` once, with the cell's home; it returns the
       measured start (the run is refused, nothing commanded, unless the robot is there);
    2. every tick: :meth:`command` with the next verified command, then :meth:`measured`
       (which may block until the robot's next cycle: that wait paces the loop);
    3. :meth:`stop` at every end: completed, faulted, refused, or after an exception.

    Joint vectors are (n,) float arrays [rad] in the robot's joint order (A1 to A7). An
    exception from :meth:`start`, :meth:`command` or :meth:`measured` is a driver fault: the
    run ends at once, nothing more is sent, and the robot keeps the last command, so a robot
    interface must hold its last command when no new one comes (the FRI controller does).
    A networked robot may first be :meth:`monitor`\\ ed, with nothing commanded, to judge the
    PC's timing.
    """

    #: Name for logs and the summary.
    name: str = "robot"
    #: Whether a robot controller judges the timing of our replies (FRI): only then does the
    #: run start with the timing preflight (:meth:`monitor`).
    networked: bool = False
    #: ``time.perf_counter_ns()`` when the last measurement arrived, if the driver stamps it
    #: (FRI: the datagram's receipt, before decoding); 0 when it does not.
    last_receive_ns: int = 0
    #: The controller's view of the session (networked robots; ``None``: a plant, no link).
    link: LinkStatus | None = None

    @abc.abstractmethod
    def start(self, q0: np.ndarray) -> np.ndarray:
        """Connect and return the measured start configuration (n,) [rad]."""

    @abc.abstractmethod
    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        """Send the joint position command (n,) [rad] for the next ``dt`` [s]."""

    @abc.abstractmethod
    def measured(self, out: np.ndarray) -> np.ndarray:
        """Fill ``out`` (n,) with the latest measured joint positions [rad]."""

    def warm(self) -> None:  # noqa: B027 - optional hook
        """Load or compile whatever the driver runs lazily (a simulated plant's compiled step),
        before the run's first command, so that no tick pays for it; nothing moves. Called
        once before :meth:`start`."""

    def monitor(self, cycles: int, work: Callable[[], None]) -> ReplyTiming | None:
        """Answer ``cycles`` controller messages without moving the robot, calling ``work()``
        before each answer; return the reply timing. ``None``: a plant with no timing."""
        return None

    def external_torque(self, out: np.ndarray) -> bool:
        """Fill ``out`` (n,) with the measured external joint torques [Nm], if the robot reports
        them (FRI does); return False when it does not."""
        return False

    def deflecting_torque(self, out: np.ndarray) -> bool:
        """Fill ``out`` (n,) with the torque that deflects the elastic joints beyond the
        gravity sag the robot compensates [Nm]: the joint torque sensors' reading minus the
        robot's own gravity model (joint deflection = -this / stiffness, with the signs of
        :meth:`external_torque`); return False when the robot does not report it. Unlike the
        external torque (the tip force through the rigid model), it includes the inertial
        torques, so the deflection it gives is the one the springs have now."""
        return False

    def timing(self) -> dict[str, Any] | None:
        """Reply timing and packet counts of a networked robot (``None`` for a plant)."""
        return None

    def event_texts(self) -> list[str]:
        """What happened on the connection (state changes, refusals), oldest first."""
        return []

    def stop(self) -> None:  # noqa: B027 - optional hook
        """Bring the robot to rest and disconnect."""
