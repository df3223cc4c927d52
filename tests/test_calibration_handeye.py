"""Robot-world hand-eye calibration: recovery, refinement, refusals, outliers."""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.calibration import handeye as he
from usoctl.errors import DataError

NOISE = he.Noise(0.07, 0.06, 0.07, 0.06)  # ~0.12 mm RMS 3D, ~0.1 deg, on both sensors


def _cell(n, seed, noise=0.0, rot=0.0):
    return he.simulate_hand_eye(
        n, np.random.default_rng(seed), noise_trans_mm=noise, noise_rot_deg=rot
    )


def _solve(d, **kw):
    return he.solve_hand_eye(d["flange_in_base"], d["marker_in_tracker"], **kw)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_free_recovers_both_transforms(seed):
    d = _cell(12, seed)
    r = _solve(d)
    assert np.max(np.abs(r.marker_in_flange - d["marker_in_flange"])) < 1e-9
    assert np.max(np.abs(r.tracker_in_base - d["tracker_in_base"])) < 1e-9
    Xc, Tc = r.closed_form
    assert np.max(np.abs(Xc - d["marker_in_flange"])) < 1e-9
    assert np.max(np.abs(Tc - d["tracker_in_base"])) < 1e-9
    assert r.rms_trans_mm < 1e-9 and r.outlier_rows == []


def test_noisy_accuracy_and_refinement_not_worse():
    errs, errs_cf = [], []
    for seed in range(12):
        d = _cell(30, 100 + seed, 0.07, 0.06)
        r = _solve(d, noise=NOISE)
        assert r.cost_final <= r.cost_start
        errs.append(
            [
                *he.pose_error(r.marker_in_flange, d["marker_in_flange"]),
                *he.pose_error(r.tracker_in_base, d["tracker_in_base"]),
            ]
        )
        errs_cf.append(
            [
                *he.pose_error(r.closed_form[0], d["marker_in_flange"]),
                *he.pose_error(r.closed_form[1], d["tracker_in_base"]),
            ]
        )
    med, med_cf = np.median(errs, axis=0), np.median(errs_cf, axis=0)
    # marker_in_flange: rot [deg], trans [mm]; tracker_in_base: rot [deg], trans [mm]
    assert med[0] < 0.05 and med[1] < 0.3 and med[2] < 0.03 and med[3] < 1.5, med
    assert np.all(med <= med_cf), (med, med_cf)


def test_refinement_keeps_an_exact_start():
    d = _cell(10, 7)
    r = _solve(d)
    assert r.cost_final <= r.cost_start


def test_row_order_invariance():
    d = _cell(20, 3, 0.07, 0.06)
    perm = np.random.default_rng(0).permutation(20)
    r1 = _solve(d, noise=NOISE)
    r2 = he.solve_hand_eye(d["flange_in_base"][perm], d["marker_in_tracker"][perm], noise=NOISE)
    assert np.allclose(r1.marker_in_flange, r2.marker_in_flange, atol=1e-6)
    assert np.allclose(r1.tracker_in_base, r2.tracker_in_base, atol=1e-5)
    assert np.allclose(r1.residual_trans_mm[perm], r2.residual_trans_mm, atol=1e-4)


def test_outlier_row_flagged_and_dropped():
    d = _cell(20, 4, 0.07, 0.06)
    M = d["marker_in_tracker"].copy()
    M[6, :3, 3] += [3.0, -2.0, 1.0]  # a bad tracker frame
    r = he.solve_hand_eye(d["flange_in_base"], M, noise=NOISE)
    assert r.outlier_rows == [6]
    assert r.n_used == 19
    assert he.pose_error(r.tracker_in_base, d["tracker_in_base"])[1] < 3.0


def test_too_few_poses():
    d = _cell(2 + 1, 5)
    with pytest.raises(DataError, match="at least 3 poses"):
        he.solve_hand_eye(d["flange_in_base"][:2], d["marker_in_tracker"][:2])


def test_duplicated_pose_names_rows():
    d = _cell(8, 6)
    A, M = d["flange_in_base"].copy(), d["marker_in_tracker"].copy()
    A[5], M[5] = A[2], M[2]
    with pytest.raises(DataError, match=r"duplicated flange poses: row 6 repeats row 3"):
        he.solve_hand_eye(A, M)


def test_rotation_about_one_axis_refused():
    rng = np.random.default_rng(8)
    X = he.random_pose(rng, 100.0)
    Y = he.inverse(he.random_pose(rng, 2000.0))
    A = np.tile(np.eye(4), (10, 1, 1))
    for i in range(10):
        A[i, :3, :3] = he.rotation_exp(np.array([0.0, 0.0, 0.1 * i]))
        A[i, :3, 3] = rng.uniform(-150, 150, 3)
    M = Y @ A @ X
    with pytest.raises(DataError, match="fewer than two distinct axes"):
        he.solve_hand_eye(A, M)


def test_ill_conditioned_refused(monkeypatch):
    monkeypatch.setattr(he, "COND_MAX", 1.0)
    d = _cell(10, 9)
    with pytest.raises(DataError, match="ill-conditioned"):
        _solve(d)


def test_expected_error_matches_the_spread_of_the_solutions():
    # The propagated noise (Cramer-Rao bound) against the RMS error of the solver over seeds
    # of one set of poses: the solver attains the bound, so both agree within sampling error.
    sigma = 0.1
    noise = he.Noise(sigma, sigma, sigma, sigma)
    d0 = _cell(20, 11)
    ee = he.expected_error(
        d0["flange_in_base"], d0["marker_in_flange"], d0["tracker_in_base"], noise
    )
    Y = he.inverse(d0["tracker_in_base"])
    A, X = d0["flange_in_base"], d0["marker_in_flange"]
    ex, et = [], []
    for seed in range(40):
        rng = np.random.default_rng(1000 + seed)
        An = he.perturb_body(A, sigma, sigma, rng)
        Mn = he.perturb_body(Y @ A @ X, sigma, sigma, rng)
        r = he.solve_hand_eye(An, Mn, noise=noise, reject_outliers=False)
        ex.append(he.pose_error(r.marker_in_flange, X)[1])
        et.append(he.pose_error(r.tracker_in_base, d0["tracker_in_base"])[1])
    rms_x, rms_t = np.sqrt(np.mean(np.square(ex))), np.sqrt(np.mean(np.square(et)))
    assert 0.75 < rms_x / ee.marker_in_flange_trans_mm < 1.33, (rms_x, ee)
    assert 0.75 < rms_t / ee.tracker_in_base_trans_mm < 1.33, (rms_t, ee)
    # More poses, less expected error; too few poses to determine the rotation are refused.
    more = _cell(60, 11)
    ee_more = he.expected_error(
        more["flange_in_base"], more["marker_in_flange"], more["tracker_in_base"], noise
    )
    assert ee_more.marker_in_flange_trans_mm < ee.marker_in_flange_trans_mm
    with pytest.raises(DataError, match="do not determine"):
        he.expected_error(A[:1], X, d0["tracker_in_base"], noise)
