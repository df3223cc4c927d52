"""The simulated identification rig: the elastic plant, a test load on the blade tip and the
bench's tracker (implements :class:`usoctl.calibration.compliance_routine.IdentificationRig`).

What a real cell does with a weight, a spring balance or a force-controlled pusher, the
simulation does with :attr:`~usoctl.sim.elastic_plant.ElasticPlant.extra_force`, ramped
smoothly (quintic) so that the lightly damped joints (damping ratio 0.02 in the stress cell)
are barely set ringing. The robot holds joint position commands at the FRI period; moves are
quintic joint interpolations at most :data:`MAX_JOINT_SPEED_DEG_S`. The tip is measured the
way a real cell measures it: the tracker model (:class:`~usoctl.sim.tracker.Tracker`: its
rate, noise, bias, dropouts, calibration error) sampling the true (link-side) tip; the torques
are the plant's external torque estimate. The true stiffness is the one
``ElasticPlant(bench, ..., seed=seed)`` draws, so the rig of seed s is the plant that
``bench/speed_sweep.py``'s trial s cuts with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import IdentificationError
from ..model.kinematics import RobotModel
from .bench_cell import BenchCell
from .elastic_plant import ElasticPlant
from .tracker import Tracker

#: Peak joint speed of the rig's moves [deg/s] (small, slow moves near the cut).
MAX_JOINT_SPEED_DEG_S = 10.0
#: Shortest move [s].
MIN_MOVE_S = 0.5
#: Settling after a move or a load change [s] (about 5 periods of the slowest joint mode).
SETTLE_S = 0.5
#: Duration of a load ramp [s].
RAMP_S = 0.3


def _quintic(s: float) -> float:
    """Smooth step 0 -> 1 on s in [0, 1] with zero velocity and acceleration at both ends."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


@dataclass(frozen=True)
class WindowMeasurement:
    """One averaged window (the routine's ``RigMeasurement``): ``q`` (7,) [rad] motor side,
    ``tau_ext`` (7,) [Nm], ``tip`` (3,) and ``tip_sem`` (3,) [m] tracked, ``tracker_samples``."""

    q: np.ndarray
    tau_ext: np.ndarray
    tip: np.ndarray
    tip_sem: np.ndarray
    tracker_samples: int


class SimulatedRig:
    """The bench cell's elastic plant and tracker as an identification rig.

    Args:
        bench: The bench cell (plant, tracker, calibration error).
        seed: Seed of the true stiffness (as the sweep's trial), the tracker and the plant.
        robot: Kinematics whose tool the plant carries (``None``: the cell's).
        settle: Settling after a move or a load change [s].
        ramp: Load ramp duration [s].
    """

    def __init__(
        self,
        bench: BenchCell,
        seed: int,
        robot: RobotModel | None = None,
        settle: float = SETTLE_S,
        ramp: float = RAMP_S,
    ):
        robot = robot or RobotModel.load(bench.cell)
        self.bench = bench
        self.plant = ElasticPlant(bench, robot.tool, None, seed=seed, record=False)
        home = np.array(bench.cell.home, dtype=float)
        center = robot.state(home).position.copy()
        self.tracker = Tracker(bench.tracker, bench.calibration, center, seed=seed)
        self.period = bench.fri.period
        self.settle = float(settle)
        self.ramp = float(ramp)
        self.q_cmd = home
        self.force = np.zeros(3)
        self.plant.start(home)
        self._tau = np.zeros(self.plant.n)
        self._q = np.zeros(self.plant.n)

    @property
    def true_stiffness(self) -> np.ndarray:
        """(7,) the plant's true joint stiffness [Nm/rad] (simulation only)."""
        return self.plant.k.copy()

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self.plant.t

    def _cycle(self) -> None:
        self.plant.command(self.q_cmd, self.period)

    def hold(self, duration: float) -> None:
        """Hold the command and the load for ``duration`` [s]."""
        for _ in range(max(0, round(duration / self.period))):
            self._cycle()

    def move_to(self, q: np.ndarray) -> None:
        """Quintic joint move to ``q`` (7,) [rad] at most :data:`MAX_JOINT_SPEED_DEG_S`, then
        settle."""
        q = np.asarray(q, dtype=float)
        start = self.q_cmd.copy()
        step = q - start
        # Peak speed of a quintic step: 1.875 x amplitude / duration.
        duration = max(
            MIN_MOVE_S, 1.875 * float(np.max(np.abs(step))) / np.deg2rad(MAX_JOINT_SPEED_DEG_S)
        )
        n = max(1, round(duration / self.period))
        for i in range(1, n + 1):
            self.q_cmd = start + _quintic(i / n) * step
            self._cycle()
        self.q_cmd = q.copy()
        self.hold(self.settle)

    def apply_load(self, force: np.ndarray) -> None:
        """Ramp the tip load (quintic, :attr:`ramp`) to ``force`` (3,) [N], base frame, then
        settle."""
        target = np.asarray(force, dtype=float)
        start = self.force.copy()
        n = max(1, round(self.ramp / self.period))
        for i in range(1, n + 1):
            self.plant.extra_force[:] = start + _quintic(i / n) * (target - start)
            self._cycle()
        self.force = target.copy()
        self.plant.extra_force[:] = target
        self.hold(self.settle)

    def measure(self, window: float) -> WindowMeasurement:
        """Average over ``window`` [s]: torques and joint angles every FRI cycle, the tip at
        the tracker's samples (dropouts excluded).

        Raises:
            IdentificationError: fewer than 2 tracker samples in the window.
        """
        n = max(1, round(window / self.period))
        t = np.empty(n)
        pos = np.empty((n, 3))
        rot = np.empty((n, 3, 3))
        tau = np.zeros(self.plant.n)
        q = np.zeros(self.plant.n)
        for i in range(n):
            self._cycle()
            pose = self.plant.true_tip()
            t[i], pos[i], rot[i] = self.plant.t, pose[:3, 3], pose[:3, :3]
            self.plant.external_torque(self._tau)
            tau += self._tau
            q += self.plant.measured(self._q)
        _, _, tracked = self.tracker.track(t, pos, rot)
        tracked = tracked[np.all(np.isfinite(tracked), axis=1)]
        m = len(tracked)
        if m < 2:
            raise IdentificationError(
                f"{m} tracker samples in a {window:g} s window at {self.bench.tracker.rate:g} Hz; "
                "need at least 2 (a longer window)"
            )
        return WindowMeasurement(
            q=q / n,
            tau_ext=tau / n,
            tip=tracked.mean(axis=0),
            tip_sem=tracked.std(axis=0, ddof=1) / np.sqrt(m),
            tracker_samples=m,
        )
