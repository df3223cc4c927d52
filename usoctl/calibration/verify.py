"""Verification of a cell calibration by target registration error (``usoctl calibrate verify``).

Two kinds of targets the calibration did not see:

- **held-out poses** (a capture of poses that were not used by the hand-eye): at each, the
  calibration predicts the marker in the tracker, :math:`\\hat M_i = T^{-1} A_i X` (``T`` =
  tracker_in_base, ``X`` = marker_in_flange, ``A_i`` the robot's flange pose); the TRE is the
  distance between the predicted and the measured marker origin (and the rotation between
  them is reported);
- **pointer divots**: points whose positions in the robot base are known (``divot_x..z``, e.g.
  machined in a plate the robot's calibrated tip has touched), touched with a pivot-calibrated
  pointer whose tip the tracker reports (``tip_x..z``, tracker frame); the TRE is
  :math:`\\|T\\,p^{OT}_i - p^S_i\\|`.

Each TRE includes the noise of its own measurement, so a perfect calibration still shows the
tracker's and robot's noise. The calibration passes when the RMS TRE of every kind given is
at most the acceptance threshold (the setup's ``[acceptance] tre_mm``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from ..transforms import inverse
from . import handeye


@dataclass(frozen=True)
class VerifyResult:
    """Target registration errors and the verdict.

    Attributes:
        pose_tre_mm: (K,) marker-origin TRE of each held-out pose [mm].
        pose_rot_deg: (K,) rotation between predicted and measured marker [deg].
        divot_tre_mm: (D,) TRE of each divot [mm] (empty without divots).
        rms_pose_mm, rms_divot_mm: RMS of each kind [mm] (NaN when the kind is absent).
        threshold_mm: The acceptance threshold [mm].
        passed: Every RMS given is at most the threshold.
    """

    pose_tre_mm: np.ndarray
    pose_rot_deg: np.ndarray
    divot_tre_mm: np.ndarray
    rms_pose_mm: float
    rms_divot_mm: float
    threshold_mm: float
    passed: bool


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(v)))) if len(v) else float("nan")


def verify_calibration(
    tracker_in_base: np.ndarray,
    marker_in_flange: np.ndarray | None,
    threshold_mm: float,
    *,
    flange_in_base: np.ndarray | None = None,
    marker_in_tracker: np.ndarray | None = None,
    divot_in_base: np.ndarray | None = None,
    tip_in_tracker: np.ndarray | None = None,
) -> VerifyResult:
    """TRE of held-out poses and/or divots against the calibration (module doc).

    Args:
        tracker_in_base: (4, 4) T [mm].
        marker_in_flange: (4, 4) X [mm] (needed for held-out poses).
        threshold_mm: Acceptance threshold [mm].
        flange_in_base: (K, 4, 4) held-out flange poses [mm].
        marker_in_tracker: (K, 4, 4) their measured marker poses [mm].
        divot_in_base: (D, 3) known divot positions in the base [mm].
        tip_in_tracker: (D, 3) the pointer's tip at each, tracker frame [mm].

    Raises:
        DataError: no targets, or held-out poses without marker_in_flange.
    """
    pose_tre = pose_rot = divot_tre = np.zeros(0)
    if flange_in_base is not None and marker_in_tracker is not None and len(flange_in_base):
        if marker_in_flange is None:
            raise DataError(
                "verify: the calibration file has no marker_in_flange; held-out poses need it "
                "(write it with usoctl calibrate hand-eye --out)"
            )
        pred = inverse(tracker_in_base) @ flange_in_base @ marker_in_flange
        pose_tre = np.linalg.norm(pred[:, :3, 3] - marker_in_tracker[:, :3, 3], axis=1)
        dR = np.einsum("nji,njk->nik", pred[:, :3, :3], marker_in_tracker[:, :3, :3])
        pose_rot = handeye.rotation_angle_deg(dR)
    if divot_in_base is not None and tip_in_tracker is not None and len(divot_in_base):
        p = tip_in_tracker @ tracker_in_base[:3, :3].T + tracker_in_base[:3, 3]
        divot_tre = np.linalg.norm(p - divot_in_base, axis=1)
    if not len(pose_tre) and not len(divot_tre):
        raise DataError("verify: no targets: give held-out poses, pointer divots or both")
    rms_pose, rms_divot = _rms(pose_tre), _rms(divot_tre)
    passed = all(not (r > threshold_mm) for r in (rms_pose, rms_divot) if np.isfinite(r))
    return VerifyResult(
        pose_tre, pose_rot, divot_tre, rms_pose, rms_divot, float(threshold_mm), bool(passed)
    )
