"""The kinematic plant: measured = commanded (an ideal position-controlled robot)."""

from __future__ import annotations

import numpy as np

from .base import RobotDriver


class KinematicPlant(RobotDriver):
    """Ideal plant: the joints are exactly where they were commanded."""

    name = "kinematic"

    def __init__(self, nq: int = 7):
        self._q = np.zeros(nq)

    def start(self, q0: np.ndarray) -> np.ndarray:
        self._q[:] = q0
        start: np.ndarray = self._q.copy()
        return start

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        self._q[:] = q_cmd

    def measured(self, out: np.ndarray) -> np.ndarray:
        out[:] = self._q
        return out
