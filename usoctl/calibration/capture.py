"""Hand-eye capture (``usoctl calibrate capture``): drive through planned poses, record both.

For each planned configuration not yet in the output CSV the robot moves there on a
jerk-limited joint profile (ruckig, time-synchronised, at rest at both ends, at
``speed_share`` of the joint velocity limits and the setup's acceleration and jerk limits),
holds it while the tracker's frames are read until the marker is *still* (``samples``
consecutive frames within ``still_mm`` of their mean), and appends one row: the measured
joints, the flange pose of the robot model at them (``ee_*``) and the mean marker pose of the
still frames (``tool_*``), the columns ``usoctl calibrate hand-eye`` reads. Each row is
flushed to disk at once, and one JSON line per pose goes to the log; a capture started again
with the same plan and output skips the poses already recorded (resumable). Without a still,
visible marker within ``still_timeout_s`` the capture stops with
:class:`~usoctl.errors.DataError` naming the pose (the marker is lost): the rows recorded so
far are kept.

The robot is anything with the :class:`JointRobot` methods (the drivers'
:class:`~usoctl.drivers.base.RobotDriver`: the kinematic plant, the FRI client); the tracker
is a :class:`MarkerSource` (:class:`SimulatedMarkerTracker` here, NDI and OpenIGTLink sources
in :mod:`.tracker_sources`). The loop is paced by the robot: over FRI ``measured`` waits for
the controller's next cycle.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from ..errors import DataError
from ..transforms import inverse, rotation_exp
from . import handeye, io
from .setup import CalibrationSetup

POSE_COLUMNS = ["pose", *io.JOINT_FIELDS]
RECORD_COLUMNS = [
    "pose",
    *io.JOINT_FIELDS,
    *(f"ee_{c}" for c in io.POSE_FIELDS),
    *(f"tool_{c}" for c in io.POSE_FIELDS),
    "frames",
    "spread_mm",
]


class JointRobot(Protocol):
    """The robot as the capture drives it (a :class:`usoctl.drivers.base.RobotDriver`)."""

    def start(self, q0: np.ndarray) -> np.ndarray: ...
    def command(self, q_cmd: np.ndarray, dt: float) -> None: ...
    def measured(self, out: np.ndarray) -> np.ndarray: ...
    def stop(self) -> None: ...


class MarkerSource(Protocol):
    """Non-blocking source of marker poses in the tracker's frame.

    Attributes:
        name: For the log.
    """

    name: str

    def poll(self, out: np.ndarray) -> bool:
        """Write the newest frame not yet read into ``out`` (4, 4) [mm] and return True, or
        return False when no new frame came; a frame with the marker not seen is all NaN."""
        ...


class FlangeKinematics(Protocol):
    def flange_pose(self, q: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class CaptureSummary:
    """What a capture did.

    Attributes:
        recorded: Plan pose numbers recorded by this run.
        skipped: Plan pose numbers already in the output (resumed).
        out: The output CSV.
        log: The JSON-lines log.
    """

    recorded: list[int]
    skipped: list[int]
    out: str
    log: str


# --- files ---------------------------------------------------------------------------------


def read_plan(path: str | Path) -> tuple[np.ndarray, np.ndarray, str]:
    """``(pose numbers, (N, 7) joints [rad], sha256)`` of a pose plan CSV (``q1..q7`` [deg]).

    Raises:
        DataError: no joint columns, no rows, or pose numbers that are not distinct and >= 1.
    """
    rec = io.read_record(path)
    missing = [c for c in io.JOINT_FIELDS if c not in rec.columns]
    if missing:
        raise DataError(f"{rec.path}: missing columns {missing}; a pose plan has q1..q7 [deg]")
    if len(rec) == 0:
        raise DataError(f"{rec.path}: the pose plan has no rows")
    q = np.deg2rad(np.stack([rec.columns[c] for c in io.JOINT_FIELDS], axis=1))
    numbers = rec.columns["pose"] if "pose" in rec.columns else np.arange(1, len(rec) + 1)
    if np.any(numbers < 1) or np.any(numbers != np.round(numbers)) or len(set(numbers)) < len(rec):
        raise DataError(f"{rec.path}: column 'pose' must hold distinct whole numbers >= 1")
    return numbers.astype(int), q, rec.sha256


def write_plan(path: str | Path, q: np.ndarray, comments: list[str]) -> None:
    """Write a pose plan CSV: ``pose, q1..q7`` [deg], comment lines first."""
    lines = [f"# {c}" for c in comments] + [",".join(POSE_COLUMNS)]
    for i, row in enumerate(np.rad2deg(q), start=1):
        lines.append(",".join([str(i), *(f"{v:.6f}" for v in row)]))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def _plan_line(plan_sha: str) -> str:
    return f"# usoctl calibrate capture of plan {plan_sha}"


def recorded_poses(out: Path, plan_sha: str) -> set[int]:
    """Pose numbers already in an output CSV of the same plan (empty if there is none).

    Raises:
        DataError: the file was recorded from another plan, or has other columns.
    """
    if not out.exists() or out.stat().st_size == 0:
        return set()
    first = out.read_text(encoding="utf-8", errors="replace").splitlines()[:1]
    if not first or first[0].strip() != _plan_line(plan_sha):
        raise DataError(
            f"{out}: exists and was not recorded from this plan ({plan_sha[:19]}...); "
            "allowed: a new output file, or the output of an interrupted capture of the same plan"
        )
    rec = io.read_record(out)
    if sorted(rec.columns) != sorted(RECORD_COLUMNS):
        raise DataError(f"{out}: columns differ from a capture's {RECORD_COLUMNS}")
    return {int(p) for p in rec.columns["pose"]}


def _append(out: Path, row: list[float], header: str | None) -> None:
    text = "" if header is None else header
    text += ",".join(f"{v:.9g}" if i else str(int(v)) for i, v in enumerate(row)) + "\n"
    with open(out, "a", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _log(log: Path, entry: dict[str, Any]) -> None:
    with open(log, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
        f.flush()


# --- motion --------------------------------------------------------------------------------


def joint_move(
    q0: np.ndarray, q1: np.ndarray, v_max: np.ndarray, a_max: float, j_max: float
) -> Trajectory:
    """Jerk-limited, time-synchronised joint profile from rest at ``q0`` to rest at ``q1``.

    Raises:
        DataError: ruckig finds no profile.
    """
    n = len(q0)
    otg, inp, traj = Ruckig(n), InputParameter(n), Trajectory(n)
    inp.current_position = list(map(float, q0))
    inp.target_position = list(map(float, q1))
    inp.max_velocity = list(map(float, v_max))
    inp.max_acceleration = [float(a_max)] * n
    inp.max_jerk = [float(j_max)] * n
    result = otg.calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise DataError(f"capture: no joint profile to {np.rad2deg(q1).round(2).tolist()} deg")
    return traj


def _drive(robot: JointRobot, traj: Trajectory, dt: float, q: np.ndarray) -> None:
    t, duration = 0.0, float(traj.duration)
    while t < duration:
        t = min(t + dt, duration)
        pos, _, _ = traj.at_time(t)
        robot.command(np.asarray(pos, dtype=float), dt)
        robot.measured(q)


def mean_pose(frames: np.ndarray) -> np.ndarray:
    """Mean (4, 4) of (K, 4, 4) poses: mean position, chordal mean rotation."""
    T = np.eye(4)
    T[:3, :3] = handeye.project_so3(frames[:, :3, :3].sum(axis=0))
    T[:3, 3] = frames[:, :3, 3].mean(axis=0)
    return T


def wait_still(
    robot: JointRobot,
    tracker: MarkerSource,
    q_hold: np.ndarray,
    dt: float,
    setup: CalibrationSetup,
    q: np.ndarray,
) -> tuple[np.ndarray, float, int]:
    """Hold ``q_hold`` until ``samples`` visible frames are still; ``(mean, spread, frames)``.

    Raises:
        DataError: no still, visible marker within ``still_timeout_s`` (lost marker).
    """
    frames: list[np.ndarray] = []
    frame = np.eye(4)
    t, seen, hidden = 0.0, 0, 0
    while t < setup.still_timeout_s:
        robot.command(q_hold, dt)
        robot.measured(q)
        t += dt
        while tracker.poll(frame):
            seen += 1
            if not np.all(np.isfinite(frame)):
                hidden += 1
                frames.clear()
                continue
            frames.append(frame.copy())
            window = np.array(frames[-setup.samples :])
            if len(window) == setup.samples:
                p = window[:, :3, 3]
                spread = float(np.max(np.linalg.norm(p - p.mean(axis=0), axis=1)))
                if spread <= setup.still_mm:
                    return mean_pose(window), spread, seen
    why = (
        f"{hidden} of {seen} frames without the marker"
        if hidden
        else (f"{seen} frames, none still within {setup.still_mm:g} mm" if seen else "no frames")
    )
    raise DataError(
        f"the tracker lost the marker: no still, visible marker within "
        f"{setup.still_timeout_s:g} s ({why}); check the line of sight and the volume"
    )


# --- the capture ---------------------------------------------------------------------------


@dataclass
class CaptureJob:
    """A capture's inputs (see :func:`run_capture`)."""

    plan: str | Path
    out: str | Path
    setup: CalibrationSetup
    model: FlangeKinematics
    v_max: np.ndarray
    dt: float = 0.01
    log: str | Path | None = None
    progress: Callable[[str], None] = field(default=lambda line: None)
    limits: tuple[np.ndarray, np.ndarray] | None = None
    """``(lower, upper)`` joint limits [rad] every planned pose must be within."""


def check_plan_limits(
    path: str | Path, numbers: np.ndarray, q: np.ndarray, limits: tuple[np.ndarray, np.ndarray]
) -> None:
    """Refuse a plan with a pose outside the joint limits (naming the pose and joint).

    Raises:
        DataError: the first pose and joint beyond its limit.
    """
    lower, upper = limits
    bad = np.argwhere((q < lower) | (q > upper))
    if bad.size:
        i, j = (int(v) for v in bad[0])
        raise DataError(
            f"{path}: pose {int(numbers[i])}: q{j + 1} = {np.rad2deg(q[i, j]):.3f} deg is outside "
            f"the joint limits less the cell's margin [{np.rad2deg(lower[j]):.3f}, "
            f"{np.rad2deg(upper[j]):.3f}] deg; nothing was commanded"
        )


def run_capture(job: CaptureJob, robot: JointRobot, tracker: MarkerSource) -> CaptureSummary:
    """Drive through the plan's poses not yet recorded and record them (module doc).

    Raises:
        DataError: a bad plan or output, no joint profile, or a lost marker (naming the pose;
            the poses recorded so far stay in the output).
    """
    numbers, plan_q, sha = read_plan(job.plan)
    if job.limits is not None:
        check_plan_limits(job.plan, numbers, plan_q, job.limits)
    out = Path(job.out)
    log = Path(job.log) if job.log is not None else out.with_name(out.name + ".log.jsonl")
    done = recorded_poses(out, sha)
    header = None if done else _plan_line(sha) + "\n" + ",".join(RECORD_COLUMNS) + "\n"
    if header is not None and out.exists():
        out.unlink()  # empty: start anew
    todo = [i for i, k in enumerate(numbers) if int(k) not in done]
    skipped = [int(k) for k in numbers if int(k) in done]
    if skipped:
        job.progress(f"resuming: {len(skipped)} of {len(numbers)} poses already in {out}")
        _log(log, {"event": "resume", "skipped": skipped})
    recorded: list[int] = []
    if not todo:
        return CaptureSummary(recorded, skipped, str(out), str(log))
    v = job.setup.speed_share * np.asarray(job.v_max, dtype=float)
    q = np.array(robot.start(plan_q[todo[0]]), dtype=float)
    try:
        for count, i in enumerate(todo, start=1):
            k = int(numbers[i])
            where = f"pose {k} ({count} of {len(todo)} to record, plan row {i + 1})"
            traj = joint_move(q, plan_q[i], v, job.setup.acceleration, job.setup.jerk)
            _drive(robot, traj, job.dt, q)
            try:
                M, spread, frames = wait_still(robot, tracker, plan_q[i], job.dt, job.setup, q)
            except DataError as e:
                _log(log, {"event": "lost", "pose": k, "error": str(e)})
                raise DataError(
                    f"capture: {where}: {e}; the {len(done) + len(recorded)} poses recorded so "
                    f"far are in {out}: run the same command again to resume"
                ) from e
            A = np.array(job.model.flange_pose(q), dtype=float)
            A[:3, 3] *= 1e3
            row = [k, *np.rad2deg(q), *_pose_row(A), *_pose_row(M), frames, spread]
            _append(out, row, header)
            header = None
            recorded.append(k)
            _log(
                log,
                {
                    "event": "pose",
                    "pose": k,
                    "q_deg": np.rad2deg(q).tolist(),
                    "duration_s": float(traj.duration),
                    "frames": frames,
                    "spread_mm": spread,
                },
            )
            job.progress(
                f"[{len(done) + len(recorded)}/{len(numbers)}] pose {k}: moved "
                f"{traj.duration:.1f} s, still within {spread:.3f} mm over {frames} frames"
            )
    finally:
        robot.stop()
    return CaptureSummary(recorded, skipped, str(out), str(log))


def _pose_row(T: np.ndarray) -> list[float]:
    return [*T[:3, 3], *io.rot_to_quat(T[:3, :3])]


# --- the simulated cell ----------------------------------------------------------------------


def _offset(rng: np.random.Generator, trans_mm: float, rot_deg: float) -> np.ndarray:
    """A pose of rotation angle ``rot_deg`` and translation norm ``trans_mm`` (seeded axes)."""
    T = np.eye(4)
    a, b = rng.standard_normal(3), rng.standard_normal(3)
    T[:3, :3] = rotation_exp(np.deg2rad(rot_deg) * a / np.linalg.norm(a))
    T[:3, 3] = trans_mm * b / np.linalg.norm(b)
    return T


class _SmoothNoise:
    """A deterministic body-frame error as a function of a vector: per-axis std ``trans_mm``,
    ``rot_deg``, decorrelated over ``scale`` (random Fourier features, seeded)."""

    def __init__(
        self, rng: np.random.Generator, dim: int, scale: float, trans_mm: float, rot_deg: float
    ):
        self.W = rng.standard_normal((6, 16, dim)) / scale
        self.phase = rng.uniform(0.0, 2.0 * np.pi, (6, 16))
        self.sigma = np.array([np.deg2rad(rot_deg)] * 3 + [trans_mm] * 3)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        f = np.cos(self.W @ x + self.phase)  # (6, 16), each entry var 1/2
        xi = self.sigma * f.sum(axis=1) / np.sqrt(8.0)
        E = np.eye(4)
        E[:3, :3] = rotation_exp(xi[:3])
        E[:3, 3] = xi[3:]
        return E


class SimulatedCell:
    """The simulated calibration cell: a plant with a clock and an optical tracker.

    The true tracker and marker poses are the setup's nominal ones times seeded offsets
    (``[simulation]``); the true flange is the model's one times the robot's kinematic error
    (a smooth function of the joints, ``robot_noise``); the tracker sees the true marker with
    its volumetric error (a smooth function of the position, ``tracker_noise``) and
    frame-to-frame jitter, at ``rate_hz``. It reports NaN frames when the marker is outside
    the volume, faces away by more than the limit plus 10 deg, or sits at a hidden pose.

    Args:
        plant: The robot plant (e.g. :class:`usoctl.drivers.kinematic.KinematicPlant`).
        model: Forward kinematics (flange pose [m] of joints [rad]).
        setup: The calibration setup.
        hidden_q: (H, 7) configurations [rad] at which the marker is hidden.
    """

    name = "sim"

    def __init__(
        self,
        plant: JointRobot,
        model: FlangeKinematics,
        setup: CalibrationSetup,
        hidden_q: np.ndarray | None = None,
    ):
        sim = setup.simulation
        rng = np.random.default_rng([sim.seed, 0xCA1])
        self.plant, self.model, self.setup = plant, model, setup
        self.t = 0.0
        self.tracker_in_base = setup.tracker_in_base @ _offset(
            rng, sim.tracker_offset_mm, sim.tracker_offset_deg
        )
        self.marker_in_flange = setup.marker_in_flange @ _offset(
            rng, sim.marker_offset_mm, sim.marker_offset_deg
        )
        self._robot_error = _SmoothNoise(rng, 7, 0.05, sim.robot_noise_mm, sim.robot_noise_deg)
        self._tracker_error = _SmoothNoise(
            rng, 3, 20.0, sim.tracker_noise_mm, sim.tracker_noise_deg
        )
        self._rng = np.random.default_rng([sim.seed, 0xF4A])
        self._hidden = np.zeros((0, 7)) if hidden_q is None else np.asarray(hidden_q, float)
        self.q_now = np.zeros(7)
        self._next_frame = 0.0
        self.robot = _ClockedPlant(self)

    def true_marker_in_tracker(self, q: np.ndarray) -> np.ndarray:
        """The true marker pose in the tracker [mm] at joints ``q`` (no tracker error)."""
        A = np.array(self.model.flange_pose(q), dtype=float)
        A[:3, 3] *= 1e3
        return inverse(self.tracker_in_base) @ A @ self._robot_error(q) @ self.marker_in_flange

    def _visible(self, M: np.ndarray) -> bool:
        if len(self._hidden) and np.min(np.max(np.abs(self._hidden - self.q_now), axis=1)) < 1e-3:
            return False
        volume = self.setup.volume
        if volume.depth_margin(M[:3, 3])[0] + volume.margin_mm < 0:  # outside the faces
            return False
        cos = float(M[:3, 2] @ (-M[:3, 3] / np.linalg.norm(M[:3, 3])))
        return bool(np.rad2deg(np.arccos(np.clip(cos, -1, 1))) <= self.setup.facing_limit_deg + 10)

    def poll(self, out: np.ndarray) -> bool:
        """The :class:`MarkerSource` of the cell: one frame every ``1 / rate_hz`` [s]."""
        if self.t + 1e-12 < self._next_frame:
            return False
        # One frame per period from now on (no burst of frames after a poll-free move).
        self._next_frame = max(self._next_frame, self.t) + 1.0 / self.setup.simulation.rate_hz
        M = self.true_marker_in_tracker(self.q_now)
        if not self._visible(M):
            out[:] = np.nan
            return True
        sim = self.setup.simulation
        M = M @ self._tracker_error(M[:3, 3])
        out[:] = handeye.perturb_body(M[None], sim.jitter_mm, sim.jitter_deg, self._rng)[0]
        return True


class _ClockedPlant:
    """The cell's plant with the cell's clock: every command advances it by ``dt``."""

    def __init__(self, cell: SimulatedCell):
        self.cell = cell

    def start(self, q0: np.ndarray) -> np.ndarray:
        q = np.array(self.cell.plant.start(self.cell.setup.home), dtype=float)
        self.cell.q_now[:] = q
        return q

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        self.cell.plant.command(q_cmd, dt)
        self.cell.t += dt

    def measured(self, out: np.ndarray) -> np.ndarray:
        self.cell.plant.measured(out)
        self.cell.q_now[:] = out
        return out

    def stop(self) -> None:
        self.cell.plant.stop()
