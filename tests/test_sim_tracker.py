"""Optical tracker model of the bench (usoctl.sim.tracker)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from usoctl.sim import OnlineTracker, Tracker, resolve_bench_cell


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


def test_online_samples_are_the_latency_old_at_the_tracker_rate_with_its_errors():
    """:class:`OnlineTracker` polled every 5 ms tick: each sample delivered once, oldest first,
    at least the latency old (at most a sample period and a tick more), at the tracker's rate,
    its position the true tip at its instant plus the same errors as the after-the-fact
    tracker's (noise and dropouts off here: exactly them)."""
    cell = resolve_bench_cell("default")
    spec = dataclasses.replace(cell.tracker, noise=0.0, dropout=0.0)
    tick = 5e-3
    clock = [0.0]

    def true_tip(out):
        out[:] = np.eye(4)
        out[:3, 3] = (0.5 + 0.003 * clock[0], 0.0, 0.15)
        return out

    center = np.array([0.5, 0.0, 0.15])
    online = OnlineTracker(
        Tracker(spec, cell.calibration, center, seed=2), lambda: clock[0], true_tip
    )
    reference = Tracker(spec, cell.calibration, center, seed=2)
    out = np.zeros(3)
    instants = []
    for k in range(2000):
        clock[0] = k * tick
        age = online.poll(out)
        if np.isnan(age):
            continue
        assert spec.latency - 1e-9 <= age <= spec.latency + 1.0 / spec.rate + tick + 1e-9
        ts = clock[0] - age
        instants.append(ts)
        truth = np.array([[0.5 + 0.003 * ts, 0.0, 0.15]])
        expected = reference.measure(truth, np.eye(3)[None])[0]
        np.testing.assert_allclose(out, expected, atol=1e-12)
    assert len(instants) > 0.9 * 2000 * tick * spec.rate
    np.testing.assert_allclose(np.diff(instants), 1.0 / spec.rate, atol=1e-9)
    assert online.samples >= len(instants) and online.dropouts == 0
