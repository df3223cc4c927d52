"""Cutting-force model of the bench (usoctl.sim.cutting_force)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from usoctl.sim import CuttingForce, resolve_bench_cell


@pytest.fixture(scope="module")
def spec():
    return resolve_bench_cell("default").cutting


FRAME = np.eye(4)  # plan frame = base frame: x along the line, z the outward normal


def _force(model, t, depth_m, v):
    out = np.zeros(3)
    return model.force(t, np.array([0.02, 0.0, -depth_m]), np.asarray(v, dtype=float), out)


def test_zero_outside_the_block_and_at_rest(spec):
    m = CuttingForce(spec, FRAME, seed=1)
    out = np.zeros(3)
    assert not m.force(0.3, np.array([0.02, 0.0, 1e-4]), np.array([3e-3, 0, 0]), out).any()
    assert not m.force(0.3, np.array([0.02, 0.0, 0.0]), np.array([3e-3, 0, 0]), out).any()
    assert not _force(m, 0.3, 4e-3, [0.0, 0.0, 0.0]).any()


def test_opposes_the_motion_and_pushes_out(spec):
    m = CuttingForce(spec, FRAME, seed=2)
    for v in ([3e-3, 0, 0], [-1e-3, 2e-3, 0], [1e-3, 0, -1e-3]):
        v = np.array(v)
        f = _force(m, 0.7, 4e-3, v)
        # f = -F v/|v| + r F z with F > 0: solve for the two coefficients.
        A = np.column_stack([-v / np.linalg.norm(v), spec.normal_ratio * np.array([0, 0, 1.0])])
        coef, *_ = np.linalg.lstsq(A, f, rcond=None)
        assert coef[0] > 0 and coef[0] == pytest.approx(coef[1], rel=1e-9)
        np.testing.assert_allclose(A @ coef, f, atol=1e-12)
        assert f @ v < 0  # it opposes the motion


def test_scales_with_depth_and_speed(spec):
    quiet = dataclasses.replace(spec, noise=0.0)
    m = CuttingForce(quiet, FRAME, seed=3)
    f = _force(m, 0.0, 6e-3, [5e-3, 0, 0])
    # At the reference depth and speed: F = gain along -x, 0.5 F along +z.
    np.testing.assert_allclose(f, [-spec.gain, 0.0, spec.normal_ratio * spec.gain], atol=1e-12)
    f2 = _force(m, 0.0, 3e-3, [5e-3, 0, 0])
    assert f2[0] == pytest.approx(f[0] / 2)
    f3 = _force(m, 0.0, 6e-3, [5e-3 / 4, 0, 0])
    assert f3[0] == pytest.approx(f[0] * 0.5)  # (1/4)^0.5


def test_noise_band_limited_rms_and_seeded(spec):
    a = CuttingForce(spec, FRAME, seed=4)
    b = CuttingForce(spec, FRAME, seed=4)
    c = CuttingForce(spec, FRAME, seed=5)
    t = np.arange(0.0, 200.0, 0.01)
    na = np.array([a.noise(x) for x in t])
    assert np.sqrt(np.mean(na**2)) == pytest.approx(1.0, rel=0.15)
    assert np.array_equal(na[:50], [b.noise(x) for x in t[:50]])
    assert not np.allclose(na[:50], [c.noise(x) for x in t[:50]])
    # Band limit: no power above the bandwidth.
    spectrum = np.abs(np.fft.rfft(na)) ** 2
    freqs = np.fft.rfftfreq(t.size, 0.01)
    assert spectrum[freqs > 1.5 * spec.noise_bandwidth].sum() < 1e-3 * spectrum.sum()
    # Force noise: 20 % RMS around the mean.
    mags = np.array([np.linalg.norm(_force(a, x, 6e-3, [5e-3, 0, 0])) for x in t[::10]])
    rel = mags / mags.mean()
    assert np.std(rel) == pytest.approx(spec.noise, rel=0.25)


def test_stress_patches_and_spikes():
    spec = resolve_bench_cell("stress").cutting
    quiet = dataclasses.replace(spec, noise=0.0)
    m = CuttingForce(quiet, FRAME, seed=6)
    assert spec.gain == pytest.approx(4 * 2.0)
    dens = np.array([m.density(x) for x in np.arange(0.0, 0.1, 1e-3)])
    assert dens.min() >= 0.5 - 1e-12 and dens.max() <= 1.5 + 1e-12 and dens.std() > 0.1
    t = np.arange(0.0, 10.0, 1e-3)
    k = np.array([m.spike(x) for x in t])
    assert set(np.unique(k)) == {1.0, 2.0}
    # 1 Hz, 50 ms each: 5 % of the time.
    assert np.mean(k == 2.0) == pytest.approx(spec.spike_rate * spec.spike_duration, abs=0.005)
