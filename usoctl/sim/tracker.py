"""The optical tracker of the bench (Polaris Vega class; issue 6 parameters).

The tracker samples the *true* blade tip at ``rate`` (seeded phase), adds a fixed bias (norm
``bias``, seeded direction), per-axis Gaussian noise (RMS ``noise``), the calibration error
(a tip offset of norm ``tip_offset`` in the tip frame and a base-registration error: a
rotation by ``base_rotation`` about a seeded axis through the line start plus a translation of
norm ``base_translation``), drops a fraction ``dropout`` of the samples (NaN rows) and
delivers every sample ``latency`` seconds after it was taken.
"""

from __future__ import annotations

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
        if rotation is not None and np.any(self.tip_offset):
            R = np.asarray(rotation, dtype=float)
            # Nearest true orientation of each sample (orientation changes slowly).
            idx = np.clip(np.searchsorted(t, ts), 0, t.size - 1)
            out += R[idx] @ self.tip_offset
        out = (out - self.center) @ self.reg_rotation.T + self.center + self.reg_translation
        out += self.bias
        out += self.rng.normal(scale=self.spec.noise, size=out.shape)
        if self.spec.dropout > 0.0:
            out[self.rng.uniform(size=ts.size) < self.spec.dropout] = np.nan
        return ts + self.spec.latency, ts, out

    def latest(
        self, t_now: float, t: np.ndarray, position: np.ndarray
    ) -> tuple[float, np.ndarray] | None:
        """The newest sample delivered by ``t_now`` (online use): ``(t_sampled, p)`` or
        ``None``. Noise-free positions plus bias and registration error (no RNG use, so it
        can be called at any rate)."""
        t_sample = t_now - self.spec.latency
        k = np.floor((t_sample - self.phase) * self.spec.rate)
        ts = self.phase + k / self.spec.rate
        if ts < t[0]:
            return None
        p = np.array([np.interp(ts, t, position[:, i]) for i in range(3)])
        p = (p - self.center) @ self.reg_rotation.T + self.center + self.reg_translation
        return float(ts), p + self.bias
