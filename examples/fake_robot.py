"""A lab's own robot interface: a :class:`usoctl.RobotDriver` run by the built-in loop.

The fake robot follows each joint command with a first-order lag (a position servo with a
time constant); a real one would send the command over its socket or fieldbus in
``command`` and read the joints back in ``measured``. Run: ``python examples/fake_robot.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import usoctl


class LaggingRobot(usoctl.RobotDriver):
    """A robot whose joints move toward the command with time constant ``tau_s`` [s]."""

    name = "lagging-fake"

    def __init__(self, tau_s: float = 0.002):
        self.tau_s = tau_s
        self.q: np.ndarray = np.zeros(0)

    def start(self, q0: np.ndarray) -> np.ndarray:
        """Connect; the robot stands at ``q0`` (n,) [rad]."""
        self.q = np.array(q0, dtype=float)
        return np.array(self.q)

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        """Move for ``dt`` [s] toward ``q_cmd`` (n,) [rad]: q += (1 - e^(-dt / tau)) (q_cmd - q)."""
        self.q += (1.0 - np.exp(-dt / self.tau_s)) * (q_cmd - self.q)

    def measured(self, out: np.ndarray) -> np.ndarray:
        """The joints (n,) [rad], into ``out``."""
        out[:] = self.q
        return out

    def stop(self) -> None:
        """Hold where it is (a real robot: stop the motion, close the connection)."""


def main() -> int:
    cut = usoctl.Cut.from_plan(Path(__file__).with_name("short_cut.toml"), tick_s=0.004)
    outcome = cut.run(LaggingRobot())
    s = outcome.summary
    print(
        f"{'completed' if outcome.completed else 'stopped: ' + str(s['fault_message'])}; "
        f"RMSE {s['rmse_mm']:.4f} mm, depth {s['depth_mm']:.3f} mm, {s['ticks']} ticks"
    )
    return 0 if outcome.completed else 1


if __name__ == "__main__":
    sys.exit(main())
