"""Pivot and tip calibration."""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.calibration import handeye as he
from usoctl.calibration import pivot, tip
from usoctl.errors import DataError


def test_pivot_noise_free():
    d = pivot.simulate_pivot(20, np.random.default_rng(0))
    r = pivot.solve_pivot(d["marker_in_tracker"])
    assert np.max(np.abs(r.tip_in_marker_mm - d["tip_in_marker_mm"])) < 1e-9
    assert np.max(np.abs(r.pivot_in_tracker_mm - d["pivot_in_tracker_mm"])) < 1e-9
    assert r.rmse_mm < 1e-9
    assert np.allclose(r.sphere_center_mm, d["pivot_in_tracker_mm"], atol=1e-6)
    assert r.sphere_radius_mm == pytest.approx(np.linalg.norm(d["tip_in_marker_mm"]), abs=1e-6)


def test_pivot_noisy_not_worse_than_algebraic():
    rng = np.random.default_rng(1)
    ours, alg = [], []
    for _ in range(30):
        d = pivot.simulate_pivot(40, rng, noise_trans_mm=0.07, noise_rot_deg=0.06)
        r = pivot.solve_pivot(d["marker_in_tracker"])
        ours.append(np.linalg.norm(r.tip_in_marker_mm - d["tip_in_marker_mm"]))
        alg.append(np.linalg.norm(r.algebraic_tip_mm - d["tip_in_marker_mm"]))
    assert np.median(ours) < 0.2
    assert np.median(ours) <= np.median(alg)


def test_pivot_outlier_flagged():
    d = pivot.simulate_pivot(30, np.random.default_rng(2), noise_trans_mm=0.07, noise_rot_deg=0.06)
    T = d["marker_in_tracker"].copy()
    T[11, :3, 3] += [4.0, 0.0, 0.0]
    r = pivot.solve_pivot(T)
    assert r.outlier_rows == [11] and r.n_used == 29


def test_pivot_refusals():
    d = pivot.simulate_pivot(20, np.random.default_rng(3))
    with pytest.raises(DataError, match="at least 10 poses, got 9"):
        pivot.solve_pivot(d["marker_in_tracker"][:9])
    small = pivot.simulate_pivot(20, np.random.default_rng(3), cone_deg=4.0)
    with pytest.raises(DataError, match=r"spread is .* needs >= 15"):
        pivot.solve_pivot(small["marker_in_tracker"])
    # Spinning about the tip axis only: wide spread, but one axis.
    T = np.tile(np.eye(4), (12, 1, 1))
    tip_mm = np.array([0.0, 0.0, 150.0])
    for i in range(12):
        T[i, :3, :3] = he.rotation_exp(np.array([0.0, 0.0, 0.2 * i]))
        T[i, :3, 3] = -T[i, :3, :3] @ tip_mm
    with pytest.raises(DataError, match="one axis only"):
        pivot.solve_pivot(T)


def _tip_data(n, seed, noise=0.0):
    rng = np.random.default_rng(seed)
    d = he.simulate_hand_eye(n, rng)
    A, T = d["flange_in_base"], d["tracker_in_base"]
    tip_fl = np.array([1.0, -2.0, 180.0])
    p_base = np.einsum("nij,j->ni", A[:, :3, :3], tip_fl) + A[:, :3, 3]
    Ti = he.inverse(T)
    p = p_base @ Ti[:3, :3].T + Ti[:3, 3] + noise * rng.standard_normal((n, 3))
    return A, p, T, tip_fl


def test_tip_noise_free_and_noisy():
    A, p, T, truth = _tip_data(8, 0)
    r = tip.solve_tip(A, p, T)
    assert np.max(np.abs(r.tip_in_flange_mm - truth)) < 1e-9
    A, p, T, truth = _tip_data(20, 1, noise=0.07)
    r = tip.solve_tip(A, p, T)
    assert np.linalg.norm(r.tip_in_flange_mm - truth) < 0.1
    assert 0.05 < r.rmse_mm < 0.25


def test_tip_outlier_and_refusals():
    A, p, T, truth = _tip_data(12, 2, noise=0.07)
    p[4] += [0.0, 3.0, 0.0]
    r = tip.solve_tip(A, p, T)
    assert r.outlier_rows == [4]
    assert np.linalg.norm(r.tip_in_flange_mm - truth) < 0.15
    with pytest.raises(DataError, match="at least 3 rows"):
        tip.solve_tip(A[:2], p[:2], T)
    A_same = np.repeat(A[:1], 5, axis=0)
    with pytest.raises(DataError, match="spread"):
        tip.solve_tip(A_same, p[:5], T)
