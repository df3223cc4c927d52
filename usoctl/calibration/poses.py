"""Hand-eye pose planning (``usoctl calibrate plan-poses``).

Candidate joint configurations are drawn uniformly about the setup's home (within the joint
limits less a margin). A candidate is *feasible* when, with the nominal tracker and marker
poses of the setup:

- the marker origin is inside the tracker's measurement volume (margin kept);
- the marker faces the camera: the angle between its +z and the direction to the camera is at
  most ``facing_limit_deg``;
- the simple collision check passes: the arm's centre line (the polyline through the joint
  origins A1, A2, A4, A6 (base, shoulder, elbow, wrist), the flange and the tool tip, sampled
  every few mm), the marker and the tip stay ``clearance_mm`` above the table plane;
  non-adjacent segments of the polyline (capsules about it) stay ``self_clearance_mm`` apart;
  and the line of sight from the marker to the camera keeps ``self_clearance_mm / 2`` from the
  arm (no occlusion). It is a check of the
  centre line, not of the link meshes: choose the clearances to cover the links' radii.

Among the feasible candidates N poses are chosen greedily to minimise the *expected error*
:math:`\\mathrm{E}\\|\\delta t_X\\|^2 + \\mathrm{E}\\|\\delta t_T\\|^2` of the hand-eye result
(the propagated noise, :func:`usoctl.calibration.handeye.expected_error`): each step adds the
candidate whose Fisher information lowers the trace the most (a rank-6 update). Since the
information of AX=YB grows with the spread of the relative rotations (and of the marker
positions), this is the conditioning of the problem made exact under the noise model. The
chosen poses are ordered by a nearest-neighbour tour in joint space from home.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..errors import DataError
from ..transforms import inverse, skew
from . import handeye
from .setup import CalibrationSetup

#: Fewest poses a plan may have (the hand-eye needs rotations about two axes, and margin).
MIN_PLAN_POSES = 6
#: Spacing of the sampled points of the arm's centre line [mm].
LINE_STEP_MM = 20.0


class ArmModel(Protocol):
    """What the planner needs of the robot model (:class:`usoctl.model.kinematics.RobotModel`)."""

    model: Any  # the Pinocchio model (frame names)
    nq: int
    q_lower: np.ndarray
    q_upper: np.ndarray
    flange_id: int
    tip_id: int

    def frame_pose(self, q: np.ndarray, frame_id: int) -> np.ndarray: ...


@dataclass(frozen=True)
class Feasibility:
    """Why candidates were refused (counts) and the feasible ones."""

    q: np.ndarray
    flange_in_base: np.ndarray
    n_candidates: int
    refused: dict[str, int]


@dataclass(frozen=True)
class PosePlan:
    """A planned set of poses.

    Attributes:
        q: (N, 7) joint configurations [rad], in capture order.
        flange_in_base: (N, 4, 4) their flange poses [mm].
        expected: Propagated noise of a hand-eye from these poses.
        feasibility: Candidates drawn, refused by reason, feasible.
        verify_q: (K, 7) held-out configurations for verify (not in ``q``) [rad].
        spread_deg: RMS angle of the relative rotations between the poses [deg].
    """

    q: np.ndarray
    flange_in_base: np.ndarray
    expected: handeye.ExpectedError
    feasibility: Feasibility
    verify_q: np.ndarray
    spread_deg: float


#: Frames whose origins are the corners of the arm's centre line (then the flange and the tip).
CENTRE_LINE_FRAMES = ("A1", "A2", "A4", "A6")


def centre_line_frames(model: ArmModel) -> list[int]:
    """Frame ids of the centre line's corners: A1, A2, A4, A6 (base, shoulder, elbow, wrist), the
    flange, the tool tip."""
    return [model.model.getFrameId(f) for f in CENTRE_LINE_FRAMES] + [
        model.flange_id,
        model.tip_id,
    ]


def arm_points(model: ArmModel, q: np.ndarray, frame_ids: list[int]) -> np.ndarray:
    """(F, 3) origins [mm] of the frames at ``q`` (one forward kinematics per frame)."""
    return np.array([model.frame_pose(q, f)[:3, 3] * 1e3 for f in frame_ids])


def _polyline(points: np.ndarray) -> list[np.ndarray]:
    """Each segment of a polyline as (k, 3) points sampled every :data:`LINE_STEP_MM`."""
    out = []
    for a, b in itertools.pairwise(points):
        k = max(2, int(np.ceil(np.linalg.norm(b - a) / LINE_STEP_MM)) + 1)
        s = np.linspace(0.0, 1.0, k)[:, None]
        out.append(a + s * (b - a))
    return out


def _min_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))


def collision_reason(
    joints_mm: np.ndarray, marker_mm: np.ndarray, camera_mm: np.ndarray, setup: CalibrationSetup
) -> str | None:
    """The first failed item of the simple collision check, or ``None`` (see the module doc).

    Args:
        joints_mm: (P, 3) the centre line's corners: A1, A2, A4, A6, flange, tool tip [mm].
        marker_mm: (3,) marker origin [mm].
        camera_mm: (3,) camera position [mm].
        setup: Clearances and the table.
    """
    segments = _polyline(joints_mm)
    floor = setup.table_z_mm + setup.clearance_mm
    if min(float(np.min(s[:, 2])) for s in segments) < floor or marker_mm[2] < floor:
        return "table"
    for i in range(len(segments)):
        for j in range(i + 2, len(segments)):
            if _min_distance(segments[i], segments[j]) < setup.self_clearance_mm:
                return "self"
    sight = _polyline(np.array([marker_mm, camera_mm]))[0][1:]
    arm = np.vstack(segments[:-1])  # the line of sight starts next to the tool's segment
    if _min_distance(sight, arm) < 0.5 * setup.self_clearance_mm:
        return "line_of_sight"
    return None


def marker_reason(
    marker_in_base: np.ndarray, setup: CalibrationSetup, base_in_tracker: np.ndarray
) -> str | None:
    """``"volume"``, ``"facing"`` or ``None`` for a marker pose in the base [mm]."""
    M = base_in_tracker @ marker_in_base
    if not setup.volume.contains(M[:3, 3])[0]:
        return "volume"
    to_camera = -M[:3, 3] / np.linalg.norm(M[:3, 3])  # tracker frame
    cos = float(np.clip(M[:3, 2] @ to_camera, -1.0, 1.0))
    if np.rad2deg(np.arccos(cos)) > setup.facing_limit_deg:
        return "facing"
    return None


def feasible_candidates(
    model: ArmModel, setup: CalibrationSetup, rng: np.random.Generator, frame_ids: list[int]
) -> Feasibility:
    """Draw ``setup.candidates`` configurations and keep the feasible ones.

    Args:
        model: The robot model.
        setup: The calibration setup.
        rng: Random generator.
        frame_ids: Frames of the centre line's corners (:func:`centre_line_frames`).
    """
    lo = np.maximum(model.q_lower + setup.joint_margin, setup.home - setup.spread)
    hi = np.minimum(model.q_upper - setup.joint_margin, setup.home + setup.spread)
    if np.any(lo >= hi):
        raise DataError(
            f"{setup.source}: planner: home_deg +- spread_deg leaves no joint range inside the "
            "limits less joint_margin_deg"
        )
    Yn = inverse(setup.tracker_in_base)
    camera = setup.tracker_in_base[:3, 3]
    refused = {"volume": 0, "facing": 0, "table": 0, "self": 0, "line_of_sight": 0}
    keep_q, keep_A = [], []
    for _ in range(setup.candidates):
        q = rng.uniform(lo, hi)
        A = model.frame_pose(q, model.flange_id)
        A[:3, 3] *= 1e3
        why = marker_reason(A @ setup.marker_in_flange, setup, Yn)
        if why is None:
            marker = (A @ setup.marker_in_flange)[:3, 3]
            why = collision_reason(arm_points(model, q, frame_ids), marker, camera, setup)
        if why is not None:
            refused[why] += 1
            continue
        keep_q.append(q)
        keep_A.append(A)
    return Feasibility(
        np.array(keep_q).reshape(-1, model.nq),
        np.array(keep_A).reshape(-1, 4, 4),
        setup.candidates,
        refused,
    )


def greedy_design(J: np.ndarray, weight: np.ndarray, n: int, prior: float = 1e-6) -> list[int]:
    """Indices of ``n`` candidates chosen greedily to minimise ``trace(weight C)``.

    Args:
        J: (K, 6, 12) whitened Jacobians of the candidates.
        weight: (12, 12) weight of the covariance ``C`` of the increments.
        n: Number to choose (``<= K``).
        prior: Information of a weak prior on the increments (so the first steps are defined).
    """
    C = np.eye(12) / prior
    chosen: list[int] = []
    free = np.ones(len(J), dtype=bool)
    for _ in range(n):
        JC = J @ C  # (K, 6, 12)
        S = np.eye(6) + JC @ np.transpose(J, (0, 2, 1))  # (K, 6, 6)
        # Reduction of trace(W C): trace(W C J^T S^-1 J C) for each candidate.
        G = np.linalg.solve(S, JC)  # S^-1 J C
        gain = np.einsum("kai,ij,kaj->k", JC, weight, G)
        gain[~free] = -np.inf
        k = int(np.argmax(gain))
        chosen.append(k)
        free[k] = False
        C = C - JC[k].T @ G[k]
        C = 0.5 * (C + C.T)
    return chosen


def _tour(q: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Nearest-neighbour order of the rows of ``q`` from ``start`` (max joint distance)."""
    left = list(range(len(q)))
    order, here = [], start
    while left:
        k = min(left, key=lambda i: float(np.max(np.abs(q[i] - here))))
        order.append(k)
        left.remove(k)
        here = q[k]
    return np.array(order, dtype=int)


def relative_rotation_spread_deg(A: np.ndarray) -> float:
    """RMS angle of the rotations between every pair of poses [deg]."""
    R = A[:, :3, :3]
    ang = [
        handeye.rotation_angle_deg((R[i].T @ R[j])[None])[0]
        for i in range(len(R))
        for j in range(i + 1, len(R))
    ]
    return float(np.sqrt(np.mean(np.square(ang)))) if ang else 0.0


def plan_poses(
    model: ArmModel,
    setup: CalibrationSetup,
    n: int,
    *,
    n_verify: int = 0,
    noise: handeye.Noise | None = None,
    seed: int = 0,
) -> PosePlan:
    """Plan ``n`` hand-eye poses (and ``n_verify`` held-out ones) for a setup.

    Args:
        model: The robot model (forward kinematics, joint limits).
        setup: The calibration setup (nominal transforms, volume, limits).
        n: Number of poses, at least :data:`MIN_PLAN_POSES`.
        n_verify: Number of held-out poses for verify (drawn among the remaining feasible ones).
        noise: The noise model of the expected error (default :class:`handeye.Noise`).
        seed: Seed of the candidates.

    Raises:
        DataError: too few poses asked, or fewer feasible candidates than asked (naming the
            reasons candidates were refused).
    """
    if n < MIN_PLAN_POSES:
        raise DataError(
            f"plan-poses: {n} poses asked; a hand-eye plan needs at least {MIN_PLAN_POSES}"
        )
    noise = noise or handeye.Noise()
    frames = centre_line_frames(model)
    feas = feasible_candidates(model, setup, np.random.default_rng(seed), frames)
    have = len(feas.q)
    if have < n + n_verify:
        reasons = ", ".join(f"{k} {v}" for k, v in feas.refused.items() if v)
        raise DataError(
            f"plan-poses: only {have} of {feas.n_candidates} candidate poses are feasible, "
            f"{n + n_verify} needed (refused: {reasons or 'none'}); check the volume "
            f"({setup.volume.source}), the tracker's position and target, facing_limit_deg and "
            f"the clearances in {setup.source}, or raise planner.candidates"
        )
    Y = inverse(setup.tracker_in_base)
    J = handeye.information_blocks(feas.flange_in_base, setup.marker_in_flange, Y, noise)
    W = np.zeros((12, 12))
    W[3:6, 3:6] = np.eye(3)  # X translation
    G = np.hstack([skew(setup.tracker_in_base[:3, 3]), -np.eye(3)])
    W[6:, 6:] = G.T @ G  # T translation
    idx = np.array(greedy_design(J, W, n))
    idx = idx[_tour(feas.q[idx], setup.home)]
    rest = np.setdiff1d(np.arange(have), idx)
    verify = np.random.default_rng([seed, 1]).choice(rest, size=n_verify, replace=False)
    A = feas.flange_in_base[idx]
    handeye.check_hand_eye_data(A, Y @ A @ setup.marker_in_flange)
    expected = handeye.expected_error(A, setup.marker_in_flange, setup.tracker_in_base, noise)
    return PosePlan(
        q=feas.q[idx],
        flange_in_base=A,
        expected=expected,
        feasibility=feas,
        verify_q=feas.q[np.sort(verify)],
        spread_deg=relative_rotation_spread_deg(A),
    )
