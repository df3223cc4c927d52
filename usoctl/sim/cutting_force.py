r"""The force of the bone phantom on the blade (issue 6; the formula is an assumption).

In the plan frame (origin at the line start on the surface, x along the line, z the outward
normal), the phantom fills z < 0. With the tip depth :math:`d = \max(0, -z)` and the tip
speed :math:`s = |v|` relative to the (fixed) phantom:

.. math::

    F = g \,\frac{d}{d_0}\,\Big(\frac{s}{s_0}\Big)^{a}\,\rho(x)\,(1 + \sigma n(t))\,k(t),
    \qquad \mathbf f = -F \frac{v}{|v|} + r F\, \hat z

(zero outside the phantom and at rest): it opposes the motion and a normal part :math:`r F`
pushes the blade out. :math:`n(t)` is band-limited noise of unit RMS (a sum of sinusoids with
seeded frequencies in (0, B] and phases), :math:`\rho(x) = 1 + A u_j` piecewise constant on
patches of the line (seeded :math:`u_j \sim U(-1, 1)`; the stress cell's density patches) and
:math:`k(t)` the spike factor (``spike_gain`` for ``spike_duration`` every ``1/spike_rate``
seconds, seeded phase). The factor :math:`(1 + \sigma n)\rho k` is clipped at 0.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry.path import SurfacePath
from .bench_cell import CuttingSpec

#: Number of sinusoids of the band-limited noise.
NOISE_COMPONENTS = 24
#: Number of density patches (repeating along x).
PATCHES = 512


class CuttingForce:
    """Seeded cutting-force model.

    Args:
        spec: Model parameters (SI).
        plan_frame: (4, 4) plan frame in the base frame [m].
        seed: Seed of the noise, the patches and the spike phase.
    """

    def __init__(
        self,
        spec: CuttingSpec,
        plan_frame: np.ndarray,
        seed: int = 0,
        path: SurfacePath | None = None,
    ):
        self.spec = spec
        #: A curved cut's path: depth below the local surface and the local normal there
        #: (``None``: the plan frame's plane).
        self.path = path
        frame = np.asarray(plan_frame, dtype=float)
        self.origin = frame[:3, 3].copy()
        self.R = frame[:3, :3].copy()
        self.normal = self.R[:, 2].copy()
        rng = np.random.default_rng([int(seed), 0xC07])
        self._freq = 2.0 * np.pi * rng.uniform(0.0, spec.noise_bandwidth, NOISE_COMPONENTS)
        self._phase = rng.uniform(0.0, 2.0 * np.pi, NOISE_COMPONENTS)
        self._noise_scale = math.sqrt(2.0 / NOISE_COMPONENTS)
        self._density = 1.0 + spec.density_amplitude * rng.uniform(-1.0, 1.0, PATCHES)
        self._spike_phase = float(rng.uniform(0.0, 1.0))
        self.enabled = True

    @property
    def noise_terms(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The noise's sinusoids: angular frequencies (K,) [rad/s], phases (K,) [rad] and the
        scale of their sum, :math:`n(t) = \\text{scale} \\sum_k \\cos(\\omega_k t + \\phi_k)`."""
        return self._freq, self._phase, self._noise_scale

    @property
    def density_factors(self) -> np.ndarray:
        """Density factor :math:`\\rho` of each patch (PATCHES,)."""
        return self._density

    @property
    def spike_phase(self) -> float:
        """Phase of the spike train, a fraction of its period in [0, 1)."""
        return self._spike_phase

    def noise(self, t: float) -> float:
        """Band-limited noise n(t), unit RMS (deterministic in t for a seed)."""
        return self._noise_scale * float(np.cos(self._freq * t + self._phase).sum())

    def density(self, x: float) -> float:
        """Density factor at x [m] along the line."""
        if self.spec.density_amplitude == 0.0:
            return 1.0
        j = math.floor(x / self.spec.density_patch) % PATCHES
        return float(self._density[j])

    def spike(self, t: float) -> float:
        """Spike factor at time t [s]."""
        s = self.spec
        if s.spike_rate <= 0.0 or s.spike_duration <= 0.0:
            return 1.0
        frac = (t * s.spike_rate + self._spike_phase) % 1.0
        return s.spike_gain if frac < s.spike_duration * s.spike_rate else 1.0

    def magnitude(self, t: float, depth: float, speed: float, x: float) -> float:
        """F [N] (the part opposing the motion) for depth [m] >= 0, speed [m/s], x [m]."""
        s = self.spec
        if depth <= 0.0 or speed <= 0.0 or s.gain == 0.0:
            return 0.0
        f = s.gain * (depth / s.ref_depth) * (speed / s.ref_speed) ** s.speed_exponent
        factor = self.density(x) * self.spike(t)
        if s.noise > 0.0:
            factor *= 1.0 + s.noise * self.noise(t)
        return f * max(factor, 0.0)

    def force(self, t: float, p: np.ndarray, v: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Force on the blade (3,) [N] in the base frame, for tip position p [m] and tip
        velocity v [m/s] (base frame) at time t [s]."""
        out[:] = 0.0
        if not self.enabled:
            return out
        normal = self.normal
        if self.path is not None:  # along the path: arc length, height above the surface
            query = self.path.locate(p[None])
            rel, normal = query.coords[0], query.normal[0]
        else:
            rel = self.R.T @ (p - self.origin)
        depth = -rel[2]
        if depth <= 0.0:
            return out
        speed = math.sqrt(float(v @ v))
        f = self.magnitude(t, depth, speed, float(rel[0]))
        if f == 0.0:
            return out
        out[:] = (-f / speed) * v + (self.spec.normal_ratio * f) * normal
        return out
