"""The robot driver interface the control loop talks to."""

from __future__ import annotations

import abc

import numpy as np


class RobotDriver(abc.ABC):
    """A robot that takes joint position commands and reports measured joint positions.

    The loop calls :meth:`start` once, then per tick :meth:`command` followed by
    :meth:`measured`, and :meth:`stop` at the end (also after a fault).
    """

    #: Name for logs and the summary.
    name: str = "robot"

    @abc.abstractmethod
    def start(self, q0: np.ndarray) -> np.ndarray:
        """Connect and return the measured start configuration (n,) [rad]."""

    @abc.abstractmethod
    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        """Send the joint position command (n,) [rad] for the next ``dt`` [s]."""

    @abc.abstractmethod
    def measured(self, out: np.ndarray) -> np.ndarray:
        """Fill ``out`` (n,) with the latest measured joint positions [rad]."""

    def external_torque(self, out: np.ndarray) -> bool:
        """Fill ``out`` (n,) with the measured external joint torques [Nm], if the robot reports
        them (FRI does); return False when it does not."""
        return False

    def timing(self) -> dict | None:
        """Reply timing and packet counts of a networked robot (``None`` for a plant)."""
        return None

    def event_texts(self) -> list[str]:
        """What happened on the connection (state changes, refusals), oldest first."""
        return []

    def stop(self) -> None:  # noqa: B027 - optional hook
        """Bring the robot to rest and disconnect."""
