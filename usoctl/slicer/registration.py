r"""Image-to-robot registration: paired points, the registration file.

Fiducials picked on the image (LPS [mm], :mod:`.markups`) are paired with the same points
digitised in the robot base frame [mm]. The rigid transform minimising

.. math:: \sum_i \| R\,p_i + t - q_i \|^2

is found in closed form (Arun, Huang & Blostein 1987; Umeyama 1991, without scale): with the
centroids :math:`\bar p, \bar q` and :math:`H = \sum_i (p_i - \bar p)(q_i - \bar q)^T =
U S V^T`, :math:`R = V\,\mathrm{diag}(1, 1, \det(V U^T))\,U^T` (the reflection guard) and
:math:`t = \bar q - R \bar p`.

Reported: the fiducial registration error of each point :math:`FRE_i = \|R p_i + t - q_i\|`
and its RMS; the leave-one-out error :math:`\|T_{-i} p_i - q_i\|` of each point (the
registration without point i, evaluated at point i: an estimate of the target registration
error at a point not used by the fit, plus that point's localisation error); points whose
leave-one-out error exceeds :data:`OUTLIER_FACTOR` times the median (and at least
:data:`OUTLIER_FLOOR_MM`) are flagged as outliers. Refused: fewer than :data:`MIN_POINTS`
pairs, or points (on either side) within :data:`MIN_SPREAD_MM` RMS of a straight line
(the rotation about that line would be undetermined).

The registration file (TOML, mm) is read by :func:`usoctl.model.registration.load_registration`
(its format in that module's docstring).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..calibration.calibration_file import check_rigid
from ..errors import ConfigError, DataError

# The registration file lives in the model (a constraint set's image-frame obstacles read it).
from ..model.registration import ImageRegistration as ImageRegistration
from ..model.registration import apply as apply
from ..model.registration import load_registration as load_registration

MIN_POINTS = 3
MIN_SPREAD_MM = 1.0
"""[mm] Smallest RMS distance of the points from their best-fit line."""
OUTLIER_FACTOR = 3.0
OUTLIER_FLOOR_MM = 0.5
"""[mm] A leave-one-out error below this is never an outlier (tracker accuracy ~0.1 mm)."""


@dataclass(frozen=True)
class PairedRegistration:
    """Result of :func:`register_paired_points`.

    Attributes:
        image_in_base: (4, 4) pose of the image (LPS) frame in the base [mm].
        fre_mm: (N,) fiducial registration error of each point [mm].
        fre_rms_mm: RMS of ``fre_mm`` [mm].
        loo_mm: (N,) leave-one-out error of each point [mm] (empty with 3 points).
        loo_rms_mm: RMS of ``loo_mm`` [mm] (``nan`` with 3 points).
        outliers: 0-based indices of the flagged points.
        labels: (N,) the points' labels.
    """

    image_in_base: np.ndarray
    fre_mm: np.ndarray
    fre_rms_mm: float
    loo_mm: np.ndarray
    loo_rms_mm: float
    outliers: list[int]
    labels: tuple[str, ...] = field(default=())


def rigid_fit(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(4, 4) least-squares rigid transform taking points ``P`` (N, 3) onto ``Q`` (N, 3)."""
    p0, q0 = P.mean(axis=0), Q.mean(axis=0)
    H = (P - p0).T @ (Q - q0)
    U, _, Vt = np.linalg.svd(H)
    V = Vt.T
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(V @ U.T))) or 1.0])
    R = V @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = q0 - R @ p0
    return T


def line_spread_mm(P: np.ndarray) -> float:
    """RMS distance [mm] of points (N, 3) from their best-fit straight line."""
    C = P - P.mean(axis=0)
    s = np.linalg.svd(C, compute_uv=False)
    return float(math.sqrt(float(np.sum(s[1:] ** 2)) / len(P)))


def register_paired_points(
    image_lps: np.ndarray, base_mm: np.ndarray, labels: tuple[str, ...] = ()
) -> PairedRegistration:
    """Register image points to base points (paired by index); see the module docstring.

    Args:
        image_lps: (N, 3) fiducials on the image, LPS [mm].
        base_mm: (N, 3) the same points in the robot base frame [mm].
        labels: (N,) names for messages.

    Raises:
        DataError: fewer than :data:`MIN_POINTS` pairs, unequal counts, or (nearly)
            collinear points.
    """
    P = np.asarray(image_lps, dtype=float).reshape(-1, 3)
    Q = np.asarray(base_mm, dtype=float).reshape(-1, 3)
    labels = labels or tuple(str(i + 1) for i in range(len(P)))
    if len(P) != len(Q):
        raise DataError(f"{len(P)} image fiducials but {len(Q)} digitised points")
    if len(P) < MIN_POINTS:
        raise DataError(
            f"{len(P)} fiducial pairs; a rigid registration needs at least {MIN_POINTS} "
            "(4 or more for a leave-one-out error estimate)"
        )
    for what, X in (("image fiducials", P), ("digitised points", Q)):
        spread = line_spread_mm(X)
        if spread < MIN_SPREAD_MM:
            raise DataError(
                f"the {what} are (nearly) collinear: RMS {spread:.3g} mm from a straight line; "
                f"allowed: at least {MIN_SPREAD_MM:g} mm (spread the fiducials over the bone)"
            )
    T = rigid_fit(P, Q)
    fre = np.linalg.norm(apply(T, P) - Q, axis=1)
    loo = np.zeros(0)
    outliers: list[int] = []
    if len(P) > MIN_POINTS:
        loo = np.empty(len(P))
        for i in range(len(P)):
            keep = np.arange(len(P)) != i
            Ti = rigid_fit(P[keep], Q[keep])
            loo[i] = float(np.linalg.norm(apply(Ti, P[i : i + 1])[0] - Q[i]))
        limit = max(OUTLIER_FLOOR_MM, OUTLIER_FACTOR * float(np.median(loo)))
        outliers = [int(i) for i in np.flatnonzero(loo > limit)]
    return PairedRegistration(
        image_in_base=T,
        fre_mm=fre,
        fre_rms_mm=float(np.sqrt(np.mean(fre**2))),
        loo_mm=loo,
        loo_rms_mm=float(np.sqrt(np.mean(loo**2))) if loo.size else math.nan,
        outliers=outliers,
        labels=tuple(labels),
    )


def _num(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise ConfigError(f"cannot write non-finite value {x!r}")
    return "0.0" if x == 0.0 else repr(x)


def registration_text(
    reg: ImageRegistration, result: PairedRegistration | None = None, comment: str = ""
) -> str:
    """The TOML text of a registration file (with per-point residuals as comments)."""
    T = check_rigid(reg.image_in_base, "image_in_base")
    rows = ",\n    ".join("[" + ", ".join(_num(v) for v in row) + "]" for row in T)
    lines = [
        "# Image-to-robot registration written by usoctl register-image (translations in mm).",
        "# image_in_base: pose of the image frame (LPS, as Slicer writes markups files) in the",
        "# robot base: p_base = R p_lps + t.",
    ]
    lines += [f"# {c}" for c in comment.splitlines()]
    if result is not None:
        lines.append("# point: FRE [mm], leave-one-out error [mm]")
        for i, label in enumerate(result.labels):
            loo = f"{result.loo_mm[i]:.4f}" if result.loo_mm.size else "n/a"
            flag = "  <- OUTLIER" if i in result.outliers else ""
            lines.append(f"#   {label}: {result.fre_mm[i]:.4f}, {loo}{flag}")
    lines += ["", "[registration]"]
    if reg.created is not None:
        lines.append(f"created = {json.dumps(reg.created)}")
    lines += ['image_coordinate_system = "LPS"', f"image_in_base = [\n    {rows},\n]"]
    if reg.residuals:
        lines += ["", "[registration.residuals]"]
        lines += [f"{k} = {_num(v)}" for k, v in sorted(reg.residuals.items())]
    if reg.inputs:
        lines += ["", "[registration.inputs]"]
        lines += [f"{json.dumps(k)} = {json.dumps(v)}" for k, v in sorted(reg.inputs.items())]
    return "\n".join(lines) + "\n"


def save_registration(
    path: str | Path, reg: ImageRegistration, result: PairedRegistration | None = None
) -> Path:
    """Write the registration file (:func:`registration_text`) to ``path``.

    Raises:
        DataError: ``path`` cannot be written (naming it and the reason).
    """
    path = Path(path)
    text = registration_text(reg, result)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as e:
        raise DataError(
            f"{path}: cannot write the registration file: {e.strerror or type(e).__name__}; "
            "allowed: a file in a folder you may write to"
        ) from e
    return path
