"""The optical tracker of the bench (Polaris Vega class; issue 6 parameters).

The tracker samples the *true* blade tip at ``rate`` (seeded phase), adds a fixed bias (norm
``bias``, seeded direction), per-axis Gaussian noise (RMS ``noise``), the calibration error
(a tip offset of norm ``tip_offset`` in the tip frame and a base-registration error: a
rotation by ``base_rotation`` about a seeded axis through the line start plus a translation of
norm ``base_translation``), drops a fraction ``dropout`` of the samples (NaN rows) and
delivers every sample ``latency`` seconds after it was taken.

:meth:`Tracker.track` measures a whole recorded trajectory after the fact (the bench's
metrics); :class:`OnlineTracker` is the same model as a
:class:`~usoctl.drivers.tracker.TrackerSource` read by the control loop while the plant moves
(tracker in the loop).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .bench_cell import CalibrationSpec, TrackerSpec


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


class Tracker:
    """Seeded tracker model.

    Args:
        spec: Rate, latency, noise, bias, dropouts (SI).
        calibration: Calibration error (``None``: none).
        center: (3,) centre of the registration rotation [m] (the line start).
        seed: Seed of the phase, bias, calibration directions, noise and dropouts.
    """

    def __init__(
        self,
        spec: TrackerSpec,
        calibration: CalibrationSpec | None = None,
        center: np.ndarray | None = None,
        seed: int = 0,
    ):
        self.spec = spec
        rng = np.random.default_rng([int(seed), 0x7AC])
        self.rng = rng
        self.phase = float(rng.uniform(0.0, 1.0 / spec.rate))
        self.bias = spec.bias * _unit(rng)
        cal = calibration or CalibrationSpec(0.0, 0.0, 0.0)
        self.tip_offset = cal.tip_offset * _unit(rng)  # in the tip frame
        self.reg_rotation = _axis_angle(_unit(rng), cal.base_rotation)
        self.reg_translation = cal.base_translation * _unit(rng)
        self.center = np.zeros(3) if center is None else np.asarray(center, dtype=float)

    def sample_times(self, t0: float, t1: float) -> np.ndarray:
        """Sample instants in [t0, t1] [s]."""
        first = t0 + self.phase
        n = int(np.floor((t1 - first) * self.spec.rate)) + 1
        return first + np.arange(max(n, 0)) / self.spec.rate

    def track(
        self, t: np.ndarray, position: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track a true tip trajectory.

        Args:
            t: (N,) increasing times of the true trajectory [s].
            position: (N, 3) true tip positions [m] (base frame).
            rotation: (N, 3, 3) true tip orientations (for the tip-offset error); ``None``:
                no tip-offset error.

        Returns:
            ``(t_delivered, t_sampled, p)``: (M,) delivery times (sample time + latency),
            (M,) sample times [s], (M, 3) tracked positions [m] with NaN rows for dropouts.
        """
        t = np.asarray(t, dtype=float)
        P = np.asarray(position, dtype=float)
        ts = self.sample_times(float(t[0]), float(t[-1]))
        out = np.column_stack([np.interp(ts, t, P[:, i]) for i in range(3)])
        R = None
        if rotation is not None and np.any(self.tip_offset):
            # Nearest true orientation of each sample (orientation changes slowly).
            idx = np.clip(np.searchsorted(t, ts), 0, t.size - 1)
            R = np.asarray(rotation, dtype=float)[idx]
        return ts + self.spec.latency, ts, self.measure(out, R)

    def measure(self, true_tip: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
        """The tracker's errors applied to true tip positions.

        Args:
            true_tip: (M, 3) true tip positions at the sample instants [m] (base frame).
            rotation: (M, 3, 3) true tip orientations (the tip-offset error); ``None``: none.

        Returns:
            (M, 3) tracked positions [m]: tip offset, registration error, bias, noise (drawn
            from this tracker's generator), NaN rows for dropouts.
        """
        out = np.array(true_tip, dtype=float)
        if rotation is not None and np.any(self.tip_offset):
            out += rotation @ self.tip_offset
        out = (out - self.center) @ self.reg_rotation.T + self.center + self.reg_translation
        out += self.bias
        out += self.rng.normal(scale=self.spec.noise, size=out.shape)
        if self.spec.dropout > 0.0:
            out[self.rng.uniform(size=out.shape[0]) < self.spec.dropout] = np.nan
        return out


class OnlineTracker:
    """The tracker model read online: a :class:`~usoctl.drivers.tracker.TrackerSource`.

    Every :meth:`poll` first records the plant's true tip at the plant's time, then delivers
    the samples whose instant (the tracker's phase and rate) is at least ``latency`` old, oldest
    first, with :meth:`Tracker.measure`'s errors. A sample's true tip is interpolated linearly
    between the two recorded instants around it (the bench records once per control tick).

    Args:
        tracker: The tracker model (its errors and generator).
        clock: The plant's time [s] (e.g. ``lambda: plant.t``).
        true_tip: Writes the plant's true tip pose (4, 4) [m] into its argument (e.g.
            ``plant.true_tip``).
        history: Instants kept for the interpolation (must cover the latency plus a sample
            period at the tick rate).
    """

    def __init__(
        self,
        tracker: Tracker,
        clock: Callable[[], float],
        true_tip: Callable[[np.ndarray], np.ndarray],
        history: int = 1024,
    ):
        self.tracker = tracker
        self.noise = float(tracker.spec.noise)
        self._clock = clock
        self._true_tip = true_tip
        self._pose = np.eye(4)
        self._t = np.full(history, -np.inf)
        self._p = np.zeros((history, 3))
        self._R = np.zeros((history, 3, 3))
        self._n = 0  # instants recorded so far
        self._next = -np.inf  # instant of the next sample to take
        self._pending: list[tuple[float, np.ndarray]] = []
        #: Samples taken (delivered or pending) and dropouts among them.
        self.samples = 0
        self.dropouts = 0

    def poll(self, out: np.ndarray) -> float:
        now = float(self._clock())
        self._record(now)
        spec = self.tracker.spec
        if self._next == -np.inf:
            self._next = now + self.tracker.phase
        due = now - spec.latency
        while self._next <= due + 1e-12:
            self._take(self._next)
            self._next += 1.0 / spec.rate
        if not self._pending:
            return np.nan
        ts, p = self._pending.pop(0)
        out[:] = p
        return now - ts

    def _record(self, now: float) -> None:
        i = self._n % self._t.size
        if self._n and now <= self._t[(self._n - 1) % self._t.size]:
            i = (self._n - 1) % self._t.size  # same instant again: overwrite
        else:
            self._n += 1
        self._true_tip(self._pose)
        self._t[i] = now
        self._p[i] = self._pose[:3, 3]
        self._R[i] = self._pose[:3, :3]

    def _take(self, ts: float) -> None:
        size, n = self._t.size, self._n
        # Newest recorded instant at or before ts (the loop polls every tick: a few back).
        j = n - 1
        while j > max(n - size, 0) and self._t[j % size] > ts:
            j -= 1
        a = j % size
        b = (j + 1) % size if j + 1 < n else a
        ta, tb = self._t[a], self._t[b]
        w = 0.0 if tb <= ta else min(max((ts - ta) / (tb - ta), 0.0), 1.0)
        p = (1.0 - w) * self._p[a] + w * self._p[b]
        R = self._R[a] if w < 0.5 else self._R[b]
        sample = self.tracker.measure(p[None], R[None])[0]
        self.samples += 1
        self.dropouts += int(not np.isfinite(sample).all())
        self._pending.append((ts, sample))
