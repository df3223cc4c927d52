r"""Joint compliance of an elastic arm from tip loads: MAP fit with a prior at the nominal one.

A static tip force :math:`f` loads the joints with the external torques
:math:`\tau_{ext} = -J^T f` (what the robot reports), and an elastic joint :math:`j` of
compliance :math:`c_j = 1/k_j` gives way by :math:`\Delta q_j = -c_j\,\tau_{ext,j}`; the tip
moves by

.. math:: d = J\,\Delta q = -\sum_j J_{:,j}\,\tau_{ext,j}\,c_j = A(J, \tau_{ext})\,c,

**linear in c given the measured torques**: the force itself need not be known, only the
torques and the tracked tip. A sample is one load change at one pose: :math:`J_i` (3 x n)
the tip position Jacobian there, :math:`\tau_i` (n,) the change of the external torques and
:math:`d_i` (3,) the change of the tracked tip (both measured at the same commanded pose, so
that the tracker's bias, its registration error and any torque offset cancel), with per-axis
noise :math:`\sigma_i` (the tracker's noise over the averaged window).

The fit (:func:`fit_compliance`) is the maximum a-posteriori estimate with a Gaussian prior at
the nominal compliance :math:`c_0` (std :math:`s = \text{prior\_fraction}\cdot c_0`; it decides
the joints that the loads barely excite, e.g. A7 about the tool axis), in the normalised
unknown :math:`x = c / c_0`:

.. math:: \min_{x \ge x_{min}}\ \sum_i \|(A_i\,\mathrm{diag}(c_0)\,x - d_i)/\sigma_i\|^2
          + \|(x - 1)/f\|^2,

a bounded linear least-squares problem (:func:`scipy.optimize.lsq_linear`; the bound keeps
every compliance positive: a stiffness at most ``1 / MIN_FRACTION`` times the nominal one).
The posterior covariance is the inverse of the normal matrix (Laplace), scaled up by the
reduced :math:`\chi^2` when the residuals exceed the stated noise (an unmodelled error then
widens the reported uncertainty instead of hiding in it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from ..errors import IdentificationError

#: Fewest samples a fit accepts (3 equations each; 7 compliances).
MIN_SAMPLES = 3
#: Lower bound of the identified compliance, as a fraction of the nominal one.
MIN_FRACTION = 0.01
#: A joint is well identified when its posterior std is below this fraction of its prior std.
WELL_IDENTIFIED_RATIO = 0.5


@dataclass(frozen=True)
class IdentifiedCompliance:
    """Result of :func:`fit_compliance` (n joints).

    Attributes:
        compliance: (n,) identified joint compliance :math:`c` [rad/Nm].
        covariance: (n, n) posterior covariance of :math:`c` [(rad/Nm)^2].
        stiffness: (n,) identified stiffness :math:`1/c` [Nm/rad].
        stiffness_std: (n,) its std, :math:`\\sigma_c / c^2` (first order) [Nm/rad].
        nominal_stiffness: (n,) the prior's centre [Nm/rad].
        prior_fraction: Prior std of :math:`c` as a fraction of the nominal compliance.
        samples: Samples used.
        residual_rms: RMS of the fit's tip residuals over all components [m].
        chi2_per_dof: :math:`\\chi^2` of the fit over its 3 x samples degrees of freedom (about
            1 when the stated noise is right; the covariance is scaled by it when above 1).
        well_identified: (n,) posterior std below :data:`WELL_IDENTIFIED_RATIO` x prior std.
        at_bound: (n,) compliance held at the lower bound (its std is then not meaningful).
    """

    compliance: np.ndarray
    covariance: np.ndarray
    stiffness: np.ndarray
    stiffness_std: np.ndarray
    nominal_stiffness: np.ndarray
    prior_fraction: float
    samples: int
    residual_rms: float
    chi2_per_dof: float
    well_identified: np.ndarray
    at_bound: np.ndarray

    @property
    def compliance_std(self) -> np.ndarray:
        """(n,) posterior std of the compliance [rad/Nm]."""
        return np.sqrt(np.diag(self.covariance))

    def cartesian_compliance(self, jacobian: np.ndarray) -> np.ndarray:
        """Tip compliance :math:`J\\,\\mathrm{diag}(c)\\,J^T` (3, 3) [m/N] at a pose with the
        tip position Jacobian ``jacobian`` (3, n): the tip moves by it times a tip force."""
        return cartesian_compliance(jacobian, self.compliance)

    def cartesian_compliance_std(self, jacobian: np.ndarray) -> np.ndarray:
        """(3, 3) posterior std of each entry of :meth:`cartesian_compliance` [m/N]: entry
        (a, b) is :math:`g^T c` with :math:`g_j = J_{aj} J_{bj}`, of variance :math:`g^T
        \\Sigma g`."""
        J = np.asarray(jacobian, dtype=float)
        G = J[:, None, :] * J[None, :, :]  # (3, 3, n)
        return np.sqrt(np.einsum("abi,ij,abj->ab", G, self.covariance, G))


def cartesian_compliance(jacobian: np.ndarray, compliance: np.ndarray) -> np.ndarray:
    """:math:`J\\,\\mathrm{diag}(c)\\,J^T` (3, 3) [m/N] for a (3, n) Jacobian and (n,) [rad/Nm]."""
    J = np.asarray(jacobian, dtype=float)
    return (J * np.asarray(compliance, dtype=float)) @ J.T


def _array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise IdentificationError(f"{name} must be numbers, got {type(value).__name__}") from e
    if a.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, a.shape, strict=True)
    ):
        want = " x ".join("N" if s is None else str(s) for s in shape)
        raise IdentificationError(f"{name} has shape {a.shape}; allowed: ({want})")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise IdentificationError(
            f"{name}[{', '.join(map(str, bad))}] is {a[tuple(bad)]}; allowed: finite numbers"
        )
    return a


def fit_compliance(
    jacobians,
    torques,
    displacements,
    noise,
    nominal_stiffness,
    prior_fraction: float,
) -> IdentifiedCompliance:
    """MAP joint compliance from tip-load samples (see the module docstring).

    Args:
        jacobians: (N, 3, n) tip position Jacobians at the samples' poses [m/rad].
        torques: (N, n) external joint torque changes :math:`\\tau_i` [Nm].
        displacements: (N, 3) tracked tip changes :math:`d_i` [m], base frame.
        noise: Per-axis std of the displacements [m]: a number, (N,) or (N, 3); > 0.
        nominal_stiffness: (n,) nominal joint stiffness [Nm/rad], > 0 (the prior's centre).
        prior_fraction: Prior std of each compliance as a fraction of the nominal one, in
            (0, 10] (e.g. the cell's stiffness spread).

    Returns:
        The identified compliance, its posterior covariance and the fit's figures.

    Raises:
        IdentificationError: a bad shape, a non-finite value, fewer than
            :data:`MIN_SAMPLES` samples, no torque at all, a noise or stiffness <= 0, a prior
            fraction outside (0, 10].
    """
    J, tau, d, k0, sigma = _checked_samples(
        jacobians, torques, displacements, noise, nominal_stiffness, prior_fraction
    )
    N, _, n = J.shape
    c0 = 1.0 / k0
    # d_i = A_i c with A_i = -J_i diag(tau_i); in x = c / c0: columns scaled by c0.
    A = -(J * tau[:, None, :]) * c0  # (N, 3, n)
    w = 1.0 / sigma  # (N, 3)
    rows = (A * w[:, :, None]).reshape(3 * N, n)
    rhs = (d * w).reshape(3 * N)
    f = float(prior_fraction)
    M = np.vstack([rows, np.eye(n) / f])
    b = np.concatenate([rhs, np.full(n, 1.0 / f)])
    sol = lsq_linear(M, b, bounds=(MIN_FRACTION, np.inf), method="bvls")
    x = sol.x
    r = (rows @ x - rhs).reshape(N, 3)
    chi2 = float(np.sum(r * r) + np.sum(((x - 1.0) / f) ** 2))
    dof = 3 * N
    chi2_per_dof = chi2 / dof
    cov_x = np.linalg.inv(M.T @ M) * max(1.0, chi2_per_dof)
    c = x * c0
    cov = cov_x * np.outer(c0, c0)
    std_c = np.sqrt(np.diag(cov))
    residual = (A @ x).reshape(N, 3) - d
    at_bound = x <= MIN_FRACTION * (1.0 + 1e-9)
    return IdentifiedCompliance(
        compliance=c,
        covariance=cov,
        stiffness=1.0 / c,
        stiffness_std=std_c / c**2,
        nominal_stiffness=k0.copy(),
        prior_fraction=f,
        samples=N,
        residual_rms=float(np.sqrt(np.mean(residual**2))),
        chi2_per_dof=chi2_per_dof,
        well_identified=np.sqrt(np.diag(cov_x)) < WELL_IDENTIFIED_RATIO * f,
        at_bound=at_bound,
    )


def _checked_samples(
    jacobians, torques, displacements, noise, nominal_stiffness, prior_fraction: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arguments of :func:`fit_compliance` as arrays, checked: the Jacobians (N, 3, n),
    torques (N, n), displacements (N, 3), nominal stiffness (n,) and noise (N, 3).

    Raises:
        IdentificationError: as :func:`fit_compliance` says.
    """
    J = _array("jacobians", jacobians, (None, 3, None))
    N, _, n = J.shape
    tau = _array("torques", torques, (N, n))
    d = _array("displacements", displacements, (N, 3))
    k0 = _array("nominal_stiffness", nominal_stiffness, (n,))
    if N < MIN_SAMPLES:
        raise IdentificationError(
            f"{N} samples; need at least {MIN_SAMPLES} (3 equations each, {n} compliances)"
        )
    if np.any(k0 <= 0.0):
        j = int(np.argmin(k0))
        raise IdentificationError(f"nominal_stiffness[{j}] = {k0[j]:g} Nm/rad; allowed: > 0 Nm/rad")
    if not (np.isfinite(prior_fraction) and 0.0 < prior_fraction <= 10.0):
        raise IdentificationError(f"prior_fraction {prior_fraction!r}; allowed: (0, 10]")
    sigma = _checked_noise(noise, N)
    if not np.any(tau):
        raise IdentificationError("every torque is zero: no load excites the joints")
    return J, tau, d, k0, sigma


def _checked_noise(noise, N: int) -> np.ndarray:
    """The per-axis std of the displacements [m] (a number, (N,) or (N, 3)) as (N, 3), every
    entry finite and > 0.

    Raises:
        IdentificationError: another shape, or an entry not finite or <= 0.
    """
    sigma = np.asarray(noise, dtype=float)
    if sigma.ndim == 1:
        sigma = sigma[:, None]
    try:
        sigma = np.broadcast_to(sigma, (N, 3))
    except ValueError:
        raise IdentificationError(
            f"noise has shape {np.shape(noise)}; allowed: a number, ({N},) or ({N}, 3)"
        ) from None
    bad = ~(np.isfinite(sigma) & (sigma > 0.0))
    if np.any(bad):
        i, a = np.argwhere(bad)[0]
        raise IdentificationError(
            f"noise of sample {i} axis {a} is {float(sigma[i, a])!r} m; allowed: finite and > 0 m"
        )
    return sigma
