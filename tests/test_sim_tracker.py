"""Optical tracker model of the bench (usoctl.sim.tracker)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from usoctl.sim import Tracker, resolve_bench_cell


def _line(T=20.0):
    t = np.arange(0.0, T, 1e-3)
    p = np.column_stack([0.5 + 0.003 * t, np.zeros_like(t), 0.15 + np.zeros_like(t)])
    return t, p


def test_rate_latency_noise_and_bias():
    spec = resolve_bench_cell("default").tracker
    tr = Tracker(spec, None, seed=1)
    t, p = _line()
    t_del, ts, out = tr.track(t, p)
    assert np.allclose(np.diff(ts), 1.0 / spec.rate)
    assert np.allclose(t_del - ts, spec.latency)
    truth = np.column_stack([np.interp(ts, t, p[:, i]) for i in range(3)])
    err = out - truth
    assert np.linalg.norm(tr.bias) == pytest.approx(spec.bias)
    np.testing.assert_allclose(err.mean(axis=0), tr.bias, atol=4 * spec.noise / np.sqrt(len(ts)))
    rms = (err - tr.bias).std(axis=0)
    np.testing.assert_allclose(rms, spec.noise, rtol=0.1)
    assert not np.isnan(out).any()  # no dropouts by default


def test_dropouts_and_seeding():
    spec = resolve_bench_cell("stress").tracker
    t, p = _line(60.0)
    a = Tracker(spec, None, seed=3).track(t, p)[2]
    b = Tracker(spec, None, seed=3).track(t, p)[2]
    np.testing.assert_array_equal(a, b)
    dropped = np.isnan(a).all(axis=1)
    assert np.isnan(a).any(axis=1).sum() == dropped.sum()  # whole rows
    assert dropped.mean() == pytest.approx(spec.dropout, abs=0.012)


def test_calibration_error_and_online_latency():
    cell = resolve_bench_cell("default")
    spec = dataclasses.replace(cell.tracker, noise=0.0, bias=0.0)
    tr = Tracker(spec, cell.calibration, center=np.array([0.5, 0.0, 0.15]), seed=2)
    t, p = _line()
    R = np.repeat(np.eye(3)[None], t.size, axis=0)
    _, ts, out = tr.track(t, p, R)
    truth = np.column_stack([np.interp(ts, t, p[:, i]) for i in range(3)])
    err = np.linalg.norm(out - truth, axis=1)
    # Tip offset 0.1 mm + registration 0.1 mm / 0.05 deg over <= 60 mm: at most ~0.25 mm.
    assert 0.0 < err.min() and err.max() < 0.1e-3 + 0.1e-3 + np.deg2rad(0.05) * 0.07
    # Online: the newest sample is at least the latency old.
    got = tr.latest(10.0, t, p)
    assert got is not None
    assert 10.0 - spec.latency - 1.0 / spec.rate <= got[0] <= 10.0 - spec.latency
