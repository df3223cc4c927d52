"""Robot-world hand-eye calibration (paper section 3.1, the loop ``AX = YB``).

At pose ``i`` the robot reports ``A_i = flange_in_base_i`` and the tracker ``M_i =
marker_in_tracker_i``. The kinematic loop (paper eq. 1) is

.. math:: M_i = Y \\, A_i \\, X, \\qquad Y = {}^{OT}T_S = \\text{base\\_in\\_tracker},\\quad
          X = {}^{EE}T_{Tool} = \\text{marker\\_in\\_flange}.

1. **Closed form** (Shah 2013, Kronecker product): write the loop as
   :math:`M_i \\bar X = Y A_i` with :math:`\\bar X = X^{-1}`. The rotations satisfy
   :math:`(I_3 \\otimes R_{M_i})\\,\\mathrm{vec} R_{\\bar X} - (R_{A_i}^T \\otimes I_3)\\,
   \\mathrm{vec} R_Y = 0`; the stacked 9N x 18 matrix ``K`` has the solution as its right
   singular vector of the smallest singular value, scaled by
   :math:`\\alpha = \\mathrm{sign}(\\det V_X)/|\\det V_X|^{1/3}` and projected on SO(3).
   Translations then solve the linear least squares
   :math:`[R_{M_i}, -I]\\,[t_{\\bar X}; t_Y] = R_Y t_{A_i} - t_{M_i}`.
2. **Refinement** (maximum likelihood on SE(3), robust): with body-frame measurement noise
   :math:`M = M^\\ast \\mathrm{Exp}(\\xi_M)`, :math:`A = A^\\ast \\mathrm{Exp}(\\xi_A)`, the loop
   error :math:`E_i = (Y A_i X)^{-1} M_i` has, to first order,
   :math:`\\xi_{E} = \\xi_M - \\mathrm{Ad}_{X^{-1}} \\xi_A`, covariance
   :math:`\\Sigma = \\Sigma_M + \\mathrm{Ad}_{X^{-1}} \\Sigma_A \\mathrm{Ad}_{X^{-1}}^T`
   (the same for every pose). We minimise :math:`\\sum_i \\rho(\\|L^{-1}
   [\\log R_{E_i}; t_{E_i}]\\|^2)` over local SE(3) increments of X and Y (scipy
   ``least_squares``, Huber loss, :math:`\\Sigma = L L^T`) and keep the closed form if the
   refinement does not lower that cost.
3. **Outliers**: whitened residual norms :math:`d_i` are compared with
   :math:`s \\sqrt{\\chi^2_6(1 - 10^{-4})}`, :math:`s = \\max(1, \\mathrm{median}(d) /
   \\sqrt{\\chi^2_6(0.5)})`; flagged rows are dropped and the fit is redone.

Degenerate data is refused (:class:`~usoctl.errors.DataError`): fewer than
:data:`MIN_POSES` poses, duplicated poses (within :data:`DUP_TRANS_MM` and
:data:`DUP_ROT_DEG`), rotations about fewer than two distinct axes (RMS spread about the
second principal axis below :data:`MIN_SECOND_AXIS_DEG`), or a condition number of the
rotation (:math:`s_1/s_{17}` of ``K``) or translation system beyond :data:`COND_MAX`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from ..errors import DataError
from ..transforms import inverse, quat_to_rot, rotation_exp, rotation_log, skew

MIN_POSES = 3
DUP_TRANS_MM = 0.01
DUP_ROT_DEG = 0.01
MIN_SECOND_AXIS_DEG = 2.0
COND_MAX = 1e3
OUTLIER_P = 1e-4
HUBER_SCALE = 2.5
MAX_NOISE_MM = 100.0
"""[mm] Largest per-axis position noise accepted (trackers and robots: below 1 mm)."""
MAX_NOISE_DEG = 45.0
"""[deg] Largest per-axis orientation noise accepted (trackers and robots: below 1 deg)."""


def check_noise(name: str, value: float) -> float:
    """``value`` if it is a per-axis noise in [0, :data:`MAX_NOISE_MM`] (``name`` ends in
    ``_mm``) or [0, :data:`MAX_NOISE_DEG`] (``_deg``).

    Raises:
        DataError: naming the noise, its value and what is allowed.
    """
    unit, limit = ("mm", MAX_NOISE_MM) if name.endswith("_mm") else ("deg", MAX_NOISE_DEG)
    if not (np.isfinite(value) and 0 <= value <= limit):
        raise DataError(f"noise {name} = {value!r} not allowed; allowed: 0 to {limit:g} {unit}")
    return value


@dataclass(frozen=True)
class Noise:
    """Per-axis standard deviation of body-frame measurement noise.

    Attributes:
        tracker_trans_mm: Marker position noise per axis [mm] (Polaris Vega: 0.12 mm RMS 3D).
        tracker_rot_deg: Marker orientation noise per axis [deg].
        robot_trans_mm: Flange position noise per axis [mm].
        robot_rot_deg: Flange orientation noise per axis [deg].
    """

    tracker_trans_mm: float = 0.07
    tracker_rot_deg: float = 0.06
    robot_trans_mm: float = 0.05
    robot_rot_deg: float = 0.03

    def __post_init__(self) -> None:
        for name in ("tracker_trans_mm", "tracker_rot_deg", "robot_trans_mm", "robot_rot_deg"):
            check_noise(name, getattr(self, name))
        if self.tracker_trans_mm + self.robot_trans_mm <= 0:
            raise DataError("noise: the translation noise of tracker and robot cannot both be 0")
        if self.tracker_rot_deg + self.robot_rot_deg <= 0:
            raise DataError("noise: the rotation noise of tracker and robot cannot both be 0")


@dataclass(frozen=True)
class HandEyeResult:
    """Result of :func:`solve_hand_eye`.

    Attributes:
        marker_in_flange: (4, 4) X [mm].
        tracker_in_base: (4, 4) inverse of Y [mm].
        residual_rot_deg: (N,) loop rotation error of each input pose [deg].
        residual_trans_mm: (N,) loop translation error (marker position) of each pose [mm].
        rms_rot_deg: RMS of ``residual_rot_deg`` over the poses used [deg].
        rms_trans_mm: RMS of ``residual_trans_mm`` over the poses used [mm].
        n_poses: Number of input poses.
        n_used: Number of poses used (outliers dropped).
        outlier_rows: 0-based indices of the rows flagged as outliers.
        cond_rot: Condition number of the closed-form rotation system.
        cond_trans: Condition number of the closed-form translation system.
        closed_form: ``(marker_in_flange, tracker_in_base)`` of the closed-form start [mm].
        cost_start: Robust cost at the closed-form start (poses used).
        cost_final: Robust cost at the result (``<= cost_start``).
        refined: Whether the refinement was kept.
    """

    marker_in_flange: np.ndarray
    tracker_in_base: np.ndarray
    residual_rot_deg: np.ndarray
    residual_trans_mm: np.ndarray
    rms_rot_deg: float
    rms_trans_mm: float
    n_poses: int
    n_used: int
    outlier_rows: list[int]
    cond_rot: float
    cond_trans: float
    closed_form: tuple[np.ndarray, np.ndarray]
    cost_start: float
    cost_final: float
    refined: bool
    notes: list[str] = field(default_factory=list)


# --- SO(3)/SE(3) batch helpers -----------------------------------------------------------


def log_rotations(R: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors [rad] of (N, 3, 3) rotations; accurate near 0 (atan2 form)."""
    R = np.asarray(R, dtype=float)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = 0.5 * np.linalg.norm(w, axis=1)
    c = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    angle = np.arctan2(s, c)
    factor = np.where(s > 1e-12, angle / np.maximum(2.0 * s, 1e-300), 0.5)
    out = factor[:, None] * w
    near_pi = np.flatnonzero(angle > np.pi - 1e-3)
    for i in near_pi:
        out[i] = rotation_log(R[i])
    return out


def project_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) of a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """(N,) rotation angles [deg] of (N, 3, 3) rotations."""
    return np.rad2deg(np.linalg.norm(log_rotations(R), axis=1))


def inverse_batch(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) inverses of rigid transforms."""
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.tile(np.eye(4), (len(T), 1, 1))
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of a pose for twists ordered ``(omega, v)``: ``[[R, 0], [t^ R, R]]``."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(t) @ R
    return Ad


def _label(labels: Sequence[str] | None, i: int) -> str:
    return labels[i] if labels is not None else f"row {i + 1}"


# --- checks --------------------------------------------------------------------------------


def find_duplicates(T: np.ndarray, trans_mm: float, rot_deg: float) -> tuple[int, int] | None:
    """First pair ``(i, j)``, ``i < j``, of poses equal within ``trans_mm`` and ``rot_deg``."""
    p = T[:, :3, 3]
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    ii, jj = np.nonzero(np.triu(d <= trans_mm, k=1))
    for i, j in zip(ii, jj, strict=True):
        R = T[i, :3, :3].T @ T[j, :3, :3]
        if rotation_angle_deg(R[None])[0] <= rot_deg:
            return int(i), int(j)
    return None


def second_axis_spread_deg(R: np.ndarray) -> float:
    """RMS rotation about the second principal axis of the orientation scatter [deg].

    With :math:`\\bar R` the chordal mean of the rotations and
    :math:`\\omega_i = \\log(\\bar R^T R_i)`, this is :math:`\\sqrt{\\lambda_2}` of
    :math:`\\frac1N \\sum_i \\omega_i \\omega_i^T`; it is 0 when every rotation is about one
    axis.
    """
    Rm = project_so3(R.sum(axis=0))
    w = log_rotations(np.einsum("ji,njk->nik", Rm, R))
    lam = np.sort(np.linalg.eigvalsh(w.T @ w / len(w)))[::-1]
    return float(np.rad2deg(np.sqrt(max(lam[1], 0.0))))


def check_hand_eye_data(
    flange_in_base: np.ndarray,
    marker_in_tracker: np.ndarray,
    labels: Sequence[str] | None = None,
) -> None:
    """Refuse data that cannot determine both unknowns (see the module doc).

    Raises:
        DataError: naming the reason and the rows.
    """
    A, M = np.asarray(flange_in_base, float), np.asarray(marker_in_tracker, float)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or M.shape != A.shape:
        raise DataError(f"expected two (N, 4, 4) pose arrays, got {A.shape} and {M.shape}")
    n = len(A)
    if n < MIN_POSES:
        raise DataError(f"hand-eye needs at least {MIN_POSES} poses, got {n}")
    for name, T in (("flange", A), ("marker", M)):
        dup = find_duplicates(T, DUP_TRANS_MM, DUP_ROT_DEG)
        if dup is not None:
            i, j = dup
            raise DataError(
                f"duplicated {name} poses: {_label(labels, j)} repeats {_label(labels, i)} "
                f"(within {DUP_TRANS_MM} mm and {DUP_ROT_DEG} deg); record distinct poses"
            )
    spread = second_axis_spread_deg(A[:, :3, :3])
    if spread < MIN_SECOND_AXIS_DEG:
        raise DataError(
            f"rotations about fewer than two distinct axes: RMS rotation about the second axis "
            f"is {spread:.3g} deg, needs >= {MIN_SECOND_AXIS_DEG} deg; tilt the flange about "
            "at least two different axes"
        )


# --- closed form ---------------------------------------------------------------------------


def shah_closed_form(
    flange_in_base: np.ndarray, marker_in_tracker: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Shah (2013) Kronecker closed form of ``M_i = Y A_i X``.

    Args:
        flange_in_base: (N, 4, 4) A_i [mm].
        marker_in_tracker: (N, 4, 4) M_i [mm].

    Returns:
        ``(marker_in_flange, tracker_in_base, cond_rot, cond_trans)``: X, Y^-1 [mm] and the
        condition numbers :math:`s_1/s_{17}` of ``K`` and :math:`s_1/s_6` of the translation
        system.
    """
    A, M = flange_in_base, marker_in_tracker
    n = len(A)
    I3 = np.eye(3)
    K = np.empty((9 * n, 18))
    for i in range(n):
        K[9 * i : 9 * i + 9, :9] = np.kron(I3, M[i, :3, :3])
        K[9 * i : 9 * i + 9, 9:] = -np.kron(A[i, :3, :3].T, I3)
    _, s, Vt = np.linalg.svd(K, full_matrices=False)
    v = Vt[-1]
    Vx = v[:9].reshape(3, 3, order="F")
    Vy = v[9:].reshape(3, 3, order="F")
    det = np.linalg.det(Vx)
    alpha = np.sign(det) / abs(det) ** (1.0 / 3.0) if det != 0 else 1.0
    Rxb = project_so3(alpha * Vx)
    Ry = project_so3(alpha * Vy)
    cond_rot = float(s[0] / s[16]) if s[16] > 0 else float("inf")
    C = np.zeros((3 * n, 6))
    d = np.empty(3 * n)
    for i in range(n):
        C[3 * i : 3 * i + 3, :3] = M[i, :3, :3]
        C[3 * i : 3 * i + 3, 3:] = -I3
        d[3 * i : 3 * i + 3] = Ry @ A[i, :3, 3] - M[i, :3, 3]
    sol, *_ = np.linalg.lstsq(C, d, rcond=None)
    sc = np.linalg.svd(C, compute_uv=False)
    cond_trans = float(sc[0] / sc[5]) if sc[5] > 0 else float("inf")
    Xb = np.eye(4)
    Xb[:3, :3], Xb[:3, 3] = Rxb, sol[:3]
    Y = np.eye(4)
    Y[:3, :3], Y[:3, 3] = Ry, sol[3:]
    return inverse(Xb), inverse(Y), cond_rot, cond_trans


# --- refinement ----------------------------------------------------------------------------


def whitening(X: np.ndarray, noise: Noise) -> np.ndarray:
    """6x6 ``L^-1`` with ``L L^T`` the covariance of the loop error ``(omega [rad], v [mm])``."""

    def cov(trans_mm: float, rot_deg: float) -> np.ndarray:
        return np.diag([np.deg2rad(rot_deg) ** 2] * 3 + [trans_mm**2] * 3)

    Ad = adjoint(inverse(X))
    S = cov(noise.tracker_trans_mm, noise.tracker_rot_deg)
    with np.errstate(over="ignore", invalid="ignore"):
        S = S + Ad @ cov(noise.robot_trans_mm, noise.robot_rot_deg) @ Ad.T
    try:
        if not np.all(np.isfinite(S)):
            raise np.linalg.LinAlgError("entries beyond a float")
        return np.linalg.inv(np.linalg.cholesky(S))
    except np.linalg.LinAlgError as e:  # S is positive definite in exact arithmetic
        raise DataError(
            f"hand-eye: the loop error covariance at the solution is not positive definite "
            f"({e}): marker_in_flange translation {np.round(X[:3, 3], 3).tolist()} mm; "
            "allowed: poses whose solution is a plausible marker mount (a few hundred mm from "
            "the flange)"
        ) from e


def loop_errors(
    X: np.ndarray, Y: np.ndarray, A: np.ndarray, M: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Loop errors ``E_i = (Y A_i X)^-1 M_i`` as (N, 3) rotation vectors [rad], (N, 3) [mm]."""
    P = Y @ A @ X
    E = inverse_batch(P) @ M
    return log_rotations(E[:, :3, :3]), E[:, :3, 3]


def _perturb(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ rotation_exp(p[:3])
    out[:3, 3] = T[:3, 3] + T[:3, :3] @ p[3:]
    return out


def _robust_cost(r: np.ndarray) -> float:
    """Huber cost of whitened residuals (scipy's definition, ``f_scale = HUBER_SCALE``)."""
    z = (r / HUBER_SCALE) ** 2
    rho = np.where(z <= 1, z, 2 * np.sqrt(z) - 1)
    return float(0.5 * HUBER_SCALE**2 * rho.sum())


def _whitened(X, Y, A, M, W) -> np.ndarray:
    w, t = loop_errors(X, Y, A, M)
    return (np.hstack([w, t]) @ W.T).ravel()


def refine(
    X0: np.ndarray, Y0: np.ndarray, A: np.ndarray, M: np.ndarray, noise: Noise
) -> tuple[np.ndarray, np.ndarray, float, float, bool]:
    """Robust ML refinement of X, Y from a start; returns ``(X, Y, cost0, cost, refined)``."""
    W = whitening(X0, noise)

    def fun(p: np.ndarray) -> np.ndarray:
        return _whitened(_perturb(X0, p[:6]), _perturb(Y0, p[6:]), A, M, W)

    cost0 = _robust_cost(fun(np.zeros(12)))
    sol = least_squares(
        fun,
        np.zeros(12),
        loss="huber",
        f_scale=HUBER_SCALE,
        x_scale="jac",
        method="trf",
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    X, Y = _perturb(X0, sol.x[:6]), _perturb(Y0, sol.x[6:])
    cost = _robust_cost(fun(sol.x))
    if not np.isfinite(cost) or cost >= cost0:
        return X0, Y0, cost0, cost0, False
    return X, Y, cost0, cost, True


def _outliers(X, Y, A, M, W) -> np.ndarray:
    r = _whitened(X, Y, A, M, W).reshape(-1, 6)
    d = np.linalg.norm(r, axis=1)
    s = max(1.0, float(np.median(d)) / np.sqrt(chi2.ppf(0.5, 6)))
    return np.flatnonzero(d > s * np.sqrt(chi2.ppf(1 - OUTLIER_P, 6)))


@dataclass(frozen=True)
class _RowsSolution:
    """The hand-eye solution from one set of rows: the closed form and its refinement.

    Attributes:
        closed_form: (marker_in_flange, tracker_in_base) of the closed form [mm].
        cond_rot: Condition number of the closed form's rotation system.
        cond_trans: Condition number of its translation system.
        X: (4, 4) marker_in_flange after the refinement [mm].
        Y: (4, 4) base_in_tracker after the refinement [mm].
        cost_start: Robust cost at the closed form.
        cost_final: Robust cost at the solution.
        refined: The refinement lowered the cost (else X, Y are the closed form).
    """

    closed_form: tuple[np.ndarray, np.ndarray]
    cond_rot: float
    cond_trans: float
    X: np.ndarray
    Y: np.ndarray
    cost_start: float
    cost_final: float
    refined: bool


def _solve_rows(A: np.ndarray, M: np.ndarray, noise: Noise, refine_solution: bool) -> _RowsSolution:
    """The closed form of the rows ``A``, ``M`` (refused when ill-conditioned), refined
    (``refine_solution``) or with its cost only.

    Raises:
        DataError: a condition number beyond :data:`COND_MAX`.
    """
    Xc, Tc, cond_rot, cond_trans = shah_closed_form(A, M)
    cond = max(cond_rot, cond_trans)
    if not cond <= COND_MAX:
        raise DataError(
            f"hand-eye system is ill-conditioned: condition number {cond:.3g} "
            f"(rotation {cond_rot:.3g}, translation {cond_trans:.3g}) exceeds {COND_MAX:g}; "
            "record poses with larger, more varied rotations"
        )
    Yc = inverse(Tc)
    if refine_solution:
        X, Y, cost0, cost, refined = refine(Xc, Yc, A, M, noise)
    else:
        W = whitening(Xc, noise)
        X, Y, refined = Xc, Yc, False
        cost0 = cost = _robust_cost(_whitened(X, Y, A, M, W))
    return _RowsSolution((Xc, Tc), cond_rot, cond_trans, X, Y, cost0, cost, refined)


def _rows_without_outliers(
    solution: _RowsSolution,
    A: np.ndarray,
    M: np.ndarray,
    noise: Noise,
    labels: Sequence[str] | None,
    notes: list[str],
) -> tuple[np.ndarray | None, np.ndarray]:
    """The outliers of ``solution`` over all rows, and the rows to solve again without them:
    None (keep ``solution``) when there are none, too few poses would remain or the rest is
    degenerate (each said in ``notes``).

    Returns:
        (rows to solve again with or None, the outlier rows flagged).
    """
    n = len(A)
    bad = _outliers(solution.X, solution.Y, A, M, whitening(solution.X, noise))
    if bad.size == 0 or n - bad.size < MIN_POSES:
        if bad.size:
            notes.append("outliers flagged but not dropped: too few poses would remain")
            return None, bad
        return None, np.array([], dtype=int)
    used = np.setdiff1d(np.arange(n), bad)
    try:
        check_hand_eye_data(A[used], M[used], [_label(labels, int(i)) for i in used])
    except DataError as e:
        notes.append(f"outliers flagged but not dropped: {e}")
        return None, bad
    return used, bad


def solve_hand_eye(
    flange_in_base: np.ndarray,
    marker_in_tracker: np.ndarray,
    *,
    noise: Noise | None = None,
    refine_solution: bool = True,
    reject_outliers: bool = True,
    labels: Sequence[str] | None = None,
) -> HandEyeResult:
    """Solve ``marker_in_tracker_i = base_in_tracker * flange_in_base_i * marker_in_flange``.

    Args:
        flange_in_base: (N, 4, 4) flange poses A_i [mm].
        marker_in_tracker: (N, 4, 4) marker poses M_i [mm].
        noise: Measurement noise model used for weighting (default :class:`Noise`).
        refine_solution: Run the robust SE(3) refinement after the closed form.
        reject_outliers: Drop flagged rows and solve again.
        labels: Row labels for messages (default ``"row <i+1>"``).

    Returns:
        The :class:`HandEyeResult`.

    Raises:
        DataError: for degenerate data (see :func:`check_hand_eye_data`, :data:`COND_MAX`).
    """
    noise = noise or Noise()
    A = np.asarray(flange_in_base, dtype=float)
    M = np.asarray(marker_in_tracker, dtype=float)
    check_hand_eye_data(A, M, labels)
    n = len(A)
    used = np.arange(n)
    notes: list[str] = []
    outliers: np.ndarray = np.array([], dtype=int)
    solution = _solve_rows(A[used], M[used], noise, refine_solution)
    if reject_outliers:
        again, outliers = _rows_without_outliers(solution, A, M, noise, labels, notes)
        if again is not None:
            used = again
            solution = _solve_rows(A[used], M[used], noise, refine_solution)
    X, Y = solution.X, solution.Y
    w, t = loop_errors(X, Y, A, M)
    rot = np.rad2deg(np.linalg.norm(w, axis=1))
    trans = np.linalg.norm(t, axis=1)
    return HandEyeResult(
        marker_in_flange=X,
        tracker_in_base=inverse(Y),
        residual_rot_deg=rot,
        residual_trans_mm=trans,
        rms_rot_deg=float(np.sqrt(np.mean(rot[used] ** 2))),
        rms_trans_mm=float(np.sqrt(np.mean(trans[used] ** 2))),
        n_poses=n,
        n_used=len(used),
        outlier_rows=[int(i) for i in outliers],
        cond_rot=solution.cond_rot,
        cond_trans=solution.cond_trans,
        closed_form=solution.closed_form,
        cost_start=solution.cost_start,
        cost_final=solution.cost_final,
        refined=solution.refined,
        notes=notes,
    )


# --- expected error (Cramer-Rao bound) -------------------------------------------------------


@dataclass(frozen=True)
class ExpectedError:
    """RMS errors of the hand-eye result that the measurement noise alone causes.

    The covariance of the twelve local increments of X and Y is the inverse of the Fisher
    information :math:`\\sum_i J_i^T J_i` of the whitened loop errors (the Cramer-Rao bound: no
    unbiased solver does better on the same poses; :func:`solve_hand_eye` attains it to first
    order). Each figure is the square root of the trace of the 3 x 3 block (a 3D RMS).

    Attributes:
        marker_in_flange_trans_mm: RMS translation error of X [mm].
        marker_in_flange_rot_deg: RMS rotation error of X [deg].
        tracker_in_base_trans_mm: RMS translation error of ``Y^-1`` [mm].
        tracker_in_base_rot_deg: RMS rotation error of ``Y^-1`` [deg].
        covariance: (12, 12) covariance of the increments ``(X: omega [rad], v [mm]; Y: ...)``.
    """

    marker_in_flange_trans_mm: float
    marker_in_flange_rot_deg: float
    tracker_in_base_trans_mm: float
    tracker_in_base_rot_deg: float
    covariance: np.ndarray


def information_blocks(
    flange_in_base: np.ndarray,
    marker_in_flange: np.ndarray,
    base_in_tracker: np.ndarray,
    noise: Noise,
) -> np.ndarray:
    """(N, 6, 12) Jacobians of each pose's whitened loop error with respect to the local
    increments of X and Y at ``(X, Y)`` (central differences); pose ``i`` adds
    ``J_i^T J_i`` to the Fisher information.

    Args:
        flange_in_base: (N, 4, 4) flange poses A_i [mm].
        marker_in_flange: (4, 4) X [mm].
        base_in_tracker: (4, 4) Y [mm].
        noise: The :class:`Noise` model.
    """
    A = np.asarray(flange_in_base, dtype=float)
    X, Y = np.asarray(marker_in_flange, float), np.asarray(base_in_tracker, float)
    W = whitening(X, noise)
    M = Y @ A @ X  # noise-free measurements: the loop errors are 0 there
    J = np.empty((len(A), 6, 12))
    for j in range(12):
        step = np.zeros(12)
        step[j] = 1e-6 if j % 6 < 3 else 1e-4  # [rad], [mm]
        r = []
        for sign in (1.0, -1.0):
            w, t = loop_errors(_perturb(X, sign * step[:6]), _perturb(Y, sign * step[6:]), A, M)
            r.append(np.hstack([w, t]) @ W.T)
        J[:, :, j] = (r[0] - r[1]) / (2.0 * step[j])
    return J


def error_from_information(info: np.ndarray, tracker_in_base: np.ndarray) -> ExpectedError:
    """:class:`ExpectedError` from a (12, 12) Fisher information at ``tracker_in_base``.

    Raises:
        DataError: the information is singular (the poses do not determine X and Y).
    """
    try:
        if not np.linalg.cond(info) < 1e14:
            raise np.linalg.LinAlgError("singular information")
        C = np.linalg.inv(info)
    except np.linalg.LinAlgError as e:
        raise DataError("hand-eye: the poses do not determine both transforms") from e
    if not np.all(np.isfinite(C)) or np.any(np.diag(C) < 0):
        raise DataError("hand-eye: the poses do not determine both transforms")
    # Y' = Y Exp(omega, v): T' = Y'^-1 has translation t_T - v - omega x t_T to first order.
    G = np.hstack([skew(tracker_in_base[:3, 3]), -np.eye(3)])
    CT = G @ C[6:, 6:] @ G.T
    return ExpectedError(
        marker_in_flange_trans_mm=float(np.sqrt(np.trace(C[3:6, 3:6]))),
        marker_in_flange_rot_deg=float(np.rad2deg(np.sqrt(np.trace(C[:3, :3])))),
        tracker_in_base_trans_mm=float(np.sqrt(np.trace(CT))),
        tracker_in_base_rot_deg=float(np.rad2deg(np.sqrt(np.trace(C[6:9, 6:9])))),
        covariance=C,
    )


def expected_error(
    flange_in_base: np.ndarray,
    marker_in_flange: np.ndarray,
    tracker_in_base: np.ndarray,
    noise: Noise | None = None,
) -> ExpectedError:
    """Propagated noise: the RMS errors to expect from these flange poses (see
    :class:`ExpectedError`).

    Args:
        flange_in_base: (N, 4, 4) planned or recorded flange poses [mm].
        marker_in_flange: (4, 4) X (a nominal value is enough) [mm].
        tracker_in_base: (4, 4) ``Y^-1`` (likewise) [mm].
        noise: The :class:`Noise` model (default :class:`Noise`).

    Raises:
        DataError: the poses do not determine both transforms.
    """
    noise = noise or Noise()
    J = information_blocks(flange_in_base, marker_in_flange, inverse(tracker_in_base), noise)
    info = np.einsum("nki,nkj->ij", J, J)
    return error_from_information(info, np.asarray(tracker_in_base, dtype=float))


# --- synthetic cells (tests, bench, dry runs) ---------------------------------------------


def perturb_body(T: np.ndarray, trans_mm: float, rot_deg: float, rng: np.random.Generator):
    """Poses ``T_i Exp(xi_i)`` with body-frame noise, per-axis std ``trans_mm``, ``rot_deg``."""
    out = np.array(T, dtype=float, copy=True)
    for i in range(len(out)):
        w = np.deg2rad(rot_deg) * rng.standard_normal(3)
        v = trans_mm * rng.standard_normal(3)
        out[i] = _perturb(out[i], np.hstack([w, v]))
    return out


def random_pose(rng: np.random.Generator, trans_mm: float) -> np.ndarray:
    """A pose with a uniformly random rotation and a translation of length ``trans_mm``."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(q)
    d = rng.standard_normal(3)
    T[:3, 3] = trans_mm * d / np.linalg.norm(d)
    return T


def simulate_hand_eye(
    n: int,
    rng: np.random.Generator,
    *,
    box_mm: float = 300.0,
    spread_deg: float = 30.0,
    noise_trans_mm: float = 0.0,
    noise_rot_deg: float = 0.0,
    tracker_distance_mm: float = 2000.0,
    marker_offset_mm: float = 100.0,
) -> dict[str, np.ndarray]:
    """A synthetic cell with known truth.

    Flange positions are uniform in a ``box_mm`` cube centred at (600, 0, 400) mm; orientations
    are a tool-down nominal times a rotation vector uniform in ``+-spread_deg`` per axis. Noise
    is body-frame, per-axis Gaussian on both the flange and the marker measurements.

    Returns:
        Dict with ``flange_in_base``, ``marker_in_tracker`` (noisy, (n, 4, 4) [mm]) and the
        truth ``marker_in_flange``, ``tracker_in_base``.
    """
    X = random_pose(rng, marker_offset_mm)
    T = random_pose(rng, tracker_distance_mm)
    Y = inverse(T)
    down = np.diag([1.0, -1.0, -1.0, 1.0])
    A = np.empty((n, 4, 4))
    for i in range(n):
        A[i] = down
        A[i, :3, :3] = down[:3, :3] @ rotation_exp(
            np.deg2rad(rng.uniform(-spread_deg, spread_deg, 3))
        )
        A[i, :3, 3] = np.array([600.0, 0.0, 400.0]) + rng.uniform(-box_mm / 2, box_mm / 2, 3)
    M = Y @ A @ X
    return {
        "flange_in_base": perturb_body(A, noise_trans_mm, noise_rot_deg, rng),
        "marker_in_tracker": perturb_body(M, noise_trans_mm, noise_rot_deg, rng),
        "marker_in_flange": X,
        "tracker_in_base": T,
    }


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """``(rotation error [deg], translation error [mm])`` between two poses."""
    dR = T_est[:3, :3].T @ T_true[:3, :3]
    return float(rotation_angle_deg(dR[None])[0]), float(
        np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])
    )
