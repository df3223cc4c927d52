"""Pivot calibration (paper section 3.2): the tip offset in the marker frame.

While the tip rests in a fixed divot, every tracked marker pose :math:`(R_i, t_i)` satisfies
:math:`R_i\\,{}^{Tool}p_{tip} + t_i = {}^{OT}p_{divot}` (paper eq. 2).

1. **Algebraic one-step** (Yaniv 2015): stack :math:`[R_i, -I]\\,[p_{tip}; p_{divot}] = -t_i`
   and solve by linear least squares.
2. **Weighted refinement** (default): with body-frame marker noise (per-axis
   :math:`\\sigma_v` [mm], :math:`\\sigma_\\omega` [rad]) the residual of row i has covariance
   :math:`\\Sigma_i = R_i(\\sigma_v^2 I + \\sigma_\\omega^2 [p]_\\times [p]_\\times^T) R_i^T`;
   generalised least squares with these weights (and Huber IRLS weights) is iterated from the
   algebraic solution. Rows whose whitened residual exceeds
   :math:`s\\sqrt{\\chi^2_3(1-10^{-4})}` are flagged and dropped.
3. **Sphere-fit cross-check**: the marker origins lie on a sphere about the divot,
   :math:`|t_i|^2 = 2 c \\cdot t_i + (r^2 - |c|^2)` (linear least squares); the centre and radius
   are reported next to the pivot and :math:`|p_{tip}|`.

Refused (:class:`~usoctl.errors.DataError`): fewer than :data:`MIN_POSES` poses, an
orientation spread (largest rotation between any two poses) below :data:`MIN_SPREAD_DEG`, or a
condition number of the stacked system above :data:`COND_MAX` (rotation about one axis only).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from ..errors import DataError
from ..transforms import rotation_exp, skew
from .handeye import check_noise, project_so3

MIN_POSES = 10
MIN_SPREAD_DEG = 15.0
COND_MAX = 1e3
OUTLIER_P = 1e-4
HUBER_SCALE = 2.5
MAX_PAIRS_POSES = 2000


@dataclass(frozen=True)
class PivotResult:
    """Result of :func:`solve_pivot`.

    Attributes:
        tip_in_marker_mm: (3,) tip in the marker frame [mm].
        pivot_in_tracker_mm: (3,) divot in the tracker frame [mm].
        rmse_mm: RMS of ``residual_mm`` over the rows used [mm].
        residual_mm: (N,) distance of each row's tip from the divot [mm].
        spread_deg: Largest rotation between two poses [deg].
        cond: Condition number of the stacked linear system.
        outlier_rows: 0-based indices of flagged rows.
        n_used: Rows used.
        sphere_center_mm: (3,) sphere-fit centre (cross-check) [mm].
        sphere_radius_mm: Sphere-fit radius, to compare with ``|tip_in_marker_mm|`` [mm].
        algebraic_tip_mm: (3,) the plain one-step solution [mm].
    """

    tip_in_marker_mm: np.ndarray
    pivot_in_tracker_mm: np.ndarray
    rmse_mm: float
    residual_mm: np.ndarray
    spread_deg: float
    cond: float
    outlier_rows: list[int]
    n_used: int
    sphere_center_mm: np.ndarray
    sphere_radius_mm: float
    algebraic_tip_mm: np.ndarray


def max_spread_deg(R: np.ndarray) -> float:
    """Largest rotation angle between any two of (N, 3, 3) rotations [deg]."""
    if len(R) > MAX_PAIRS_POSES:
        R = R[:: int(np.ceil(len(R) / MAX_PAIRS_POSES))]
    F = R.reshape(len(R), 9)
    tr = F @ F.T  # trace(R_i^T R_j)
    c = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    return float(np.rad2deg(np.arccos(c.min())))


def _system(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(T)
    C = np.zeros((3 * n, 6))
    C[:, :3] = T[:, :3, :3].reshape(3 * n, 3)
    C[:, 3:] = np.tile(-np.eye(3), (n, 1))
    return C, -T[:, :3, 3].reshape(3 * n)


def algebraic_pivot(marker_in_tracker: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Yaniv's algebraic one-step solve: ``(tip_in_marker, pivot_in_tracker, cond)`` [mm]."""
    C, d = _system(np.asarray(marker_in_tracker, dtype=float))
    x, *_ = np.linalg.lstsq(C, d, rcond=None)
    s = np.linalg.svd(C, compute_uv=False)
    return x[:3], x[3:], float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def sphere_fit(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic sphere fit: ``(centre [mm], radius [mm])``."""
    P = np.asarray(points, dtype=float)
    G = np.hstack([2 * P, np.ones((len(P), 1))])
    y = np.sum(P**2, axis=1)
    sol, *_ = np.linalg.lstsq(G, y, rcond=None)
    c = sol[:3]
    return c, float(np.sqrt(max(sol[3] + c @ c, 0.0)))


def _whitened(T, tip, pivot, trans_mm, rot_rad):
    e = np.einsum("nij,j->ni", T[:, :3, :3], tip) + T[:, :3, 3] - pivot
    S_body = trans_mm**2 * np.eye(3) + rot_rad**2 * (skew(tip) @ skew(tip).T)
    L_inv = np.linalg.inv(np.linalg.cholesky(S_body))
    # Sigma_i = R_i S R_i^T: whiten by L^-1 R_i^T.
    body = np.einsum("nji,nj->ni", T[:, :3, :3], e)
    return body @ L_inv.T, L_inv


def _gls(T, x0, trans_mm, rot_rad, iters=5):
    tip, pivot = x0[:3], x0[3:]
    for _ in range(iters):
        r, L_inv = _whitened(T, tip, pivot, trans_mm, rot_rad)
        d = np.linalg.norm(r, axis=1)
        w_huber = np.where(d <= HUBER_SCALE, 1.0, HUBER_SCALE / np.maximum(d, 1e-300))
        H = np.zeros((6, 6))
        g = np.zeros(6)
        W = L_inv.T @ L_inv
        for i in range(len(T)):
            R = T[i, :3, :3]
            Ci = np.hstack([R, -np.eye(3)])
            Wi = w_huber[i] * (R @ W @ R.T)
            H += Ci.T @ Wi @ Ci
            g += Ci.T @ Wi @ (-T[i, :3, 3])
        x = np.linalg.solve(H, g)
        if np.linalg.norm(x - np.hstack([tip, pivot])) < 1e-12:
            tip, pivot = x[:3], x[3:]
            break
        tip, pivot = x[:3], x[3:]
    return tip, pivot


def solve_pivot(
    marker_in_tracker: np.ndarray,
    *,
    noise_trans_mm: float = 0.07,
    noise_rot_deg: float = 0.06,
    weighted: bool = True,
    reject_outliers: bool = True,
    labels: Sequence[str] | None = None,
) -> PivotResult:
    """Pivot calibration from (N, 4, 4) marker-in-tracker poses [mm].

    Args:
        marker_in_tracker: (N, 4, 4) poses [mm].
        noise_trans_mm: Per-axis marker position noise [mm] (weights only).
        noise_rot_deg: Per-axis marker orientation noise [deg] (weights only).
        weighted: Refine the algebraic solve by weighted robust least squares.
        reject_outliers: Drop flagged rows and solve again.
        labels: Row labels for messages.

    Raises:
        DataError: too few poses, too little spread, an ill-conditioned system, or a noise
            out of range (:func:`~usoctl.calibration.handeye.check_noise`).
    """
    check_noise("noise_trans_mm", noise_trans_mm)
    check_noise("noise_rot_deg", noise_rot_deg)
    T = np.asarray(marker_in_tracker, dtype=float)
    n = len(T)
    if n < MIN_POSES:
        raise DataError(f"pivot calibration needs at least {MIN_POSES} poses, got {n}")
    spread = max_spread_deg(T[:, :3, :3])
    if spread < MIN_SPREAD_DEG:
        raise DataError(
            f"pivot orientation spread is {spread:.3g} deg (largest rotation between two poses); "
            f"needs >= {MIN_SPREAD_DEG} deg: tilt the tool further about the divot"
        )
    tip0, piv0, cond = algebraic_pivot(T)
    if not cond <= COND_MAX:
        raise DataError(
            f"pivot system is ill-conditioned (condition number {cond:.3g} > {COND_MAX:g}): "
            "rotations about one axis only; tilt the tool about two different axes"
        )
    rot_rad = np.deg2rad(noise_rot_deg)
    trans = max(noise_trans_mm, 1e-6)
    used = np.arange(n)
    tip, piv = tip0, piv0
    outliers: list[int] = []
    for attempt in range(2):
        if weighted:
            tip, piv = _gls(T[used], np.hstack([tip0, piv0]), trans, rot_rad)
        else:
            tip, piv, _ = algebraic_pivot(T[used])
        if attempt == 1 or not reject_outliers:
            break
        r, _ = _whitened(T, tip, piv, trans, rot_rad)
        d = np.linalg.norm(r, axis=1)
        s = max(1.0, float(np.median(d)) / np.sqrt(chi2.ppf(0.5, 3)))
        bad = np.flatnonzero(d > s * np.sqrt(chi2.ppf(1 - OUTLIER_P, 3)))
        if bad.size == 0 or n - bad.size < MIN_POSES:
            break
        outliers = [int(i) for i in bad]
        used = np.setdiff1d(np.arange(n), bad)
        tip0, piv0, _ = algebraic_pivot(T[used])
    e = np.einsum("nij,j->ni", T[:, :3, :3], tip) + T[:, :3, 3] - piv
    res = np.linalg.norm(e, axis=1)
    center, radius = sphere_fit(T[used, :3, 3])
    return PivotResult(
        tip_in_marker_mm=tip,
        pivot_in_tracker_mm=piv,
        rmse_mm=float(np.sqrt(np.mean(res[used] ** 2))),
        residual_mm=res,
        spread_deg=spread,
        cond=cond,
        outlier_rows=outliers,
        n_used=len(used),
        sphere_center_mm=center,
        sphere_radius_mm=radius,
        algebraic_tip_mm=algebraic_pivot(T[used])[0],
    )


def simulate_pivot(
    n: int,
    rng: np.random.Generator,
    *,
    tip_mm: np.ndarray | None = None,
    cone_deg: float = 30.0,
    noise_trans_mm: float = 0.0,
    noise_rot_deg: float = 0.0,
) -> dict[str, np.ndarray]:
    """Synthetic pivoting: orientations with rotation vectors uniform in ``+-cone_deg`` per axis
    about a nominal, tip fixed at a divot ~1.5 m from the tracker; body-frame marker noise.
    """
    from .handeye import perturb_body

    tip = np.array([5.0, -3.0, 180.0]) if tip_mm is None else np.asarray(tip_mm, float)
    divot = np.array([100.0, -50.0, -1500.0])
    R0 = project_so3(np.diag([1.0, -1.0, -1.0]))
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        R = R0 @ rotation_exp(np.deg2rad(rng.uniform(-cone_deg, cone_deg, 3)))
        T[i, :3, :3] = R
        T[i, :3, 3] = divot - R @ tip
    return {
        "marker_in_tracker": perturb_body(T, noise_trans_mm, noise_rot_deg, rng),
        "tip_in_marker_mm": tip,
        "pivot_in_tracker_mm": divot,
    }
