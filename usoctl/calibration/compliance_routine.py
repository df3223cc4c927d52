r"""The compliance identification routine: poses near the cut, test loads, the fit.

The routine talks to the cell through :class:`IdentificationRig`, which a real cell can
implement as well as the simulation (:class:`usoctl.sim.identification_rig.SimulatedRig`):
move to a joint pose and settle, apply a known tip load (or wait for it) and settle, measure
the averaged external joint torques and tracked tip over a window. The robot holds a joint
position command throughout; the joints give way under the load by their compliance.

Procedure (:func:`identify_compliance`), at every pose of :func:`identification_poses`: the
blade tip above the plan's line start and end at the approach height (where the insertion
starts: out of the bone, which may be in place) with the home orientation, and small
single-joint offsets around them (each offset's sign chosen so that the tip stays at least
:data:`MIN_CLEARANCE_FRACTION` x the approach height above the surface plane, and the whole
joint-space path from the home pose through every pose is checked likewise before any
motion). The joint compliance identified there gives the Cartesian compliance at the cut pose
(a few millimetres below: :math:`J\,\mathrm{diag}(c)\,J^T` with the cut pose's Jacobian):

1. move there smoothly and settle;
2. for each axis a of the base frame: load :math:`+F e_a`, measure; load :math:`-F e_a`,
   measure (each load ramped and settled by the rig);
3. remove the load.

A sample is the difference of an opposite pair at one commanded pose: torque change
:math:`\tau_+ - \tau_-`, tracked tip change :math:`p_+ - p_-` (twice the signal of a
loaded-minus-unloaded difference; the tracker's bias and registration, gravity and any torque
offset cancel; the samples share no measurement, so their errors are independent), with
per-axis noise :math:`\sqrt{s_+^2 + s_-^2}` from the standard errors of the two averaged
windows. The fit is :func:`usoctl.calibration.compliance.fit_compliance` (Jacobian at the
measured pose).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin

from ..errors import IdentificationError
from ..model.kinematics import RobotModel
from ..plan import Plan
from .compliance import IdentifiedCompliance, fit_compliance

#: Test load per axis [N] (each applied + and -).
DEFAULT_LOAD_N = 10.0
#: Joint offsets around each cut pose [deg]: (joint index, offset).
DEFAULT_OFFSETS_DEG: tuple[tuple[int, float], ...] = ((1, 4.0), (3, -4.0), (0, 4.0), (5, -4.0))
#: Averaging window per load [s].
DEFAULT_WINDOW_S = 1.0
#: Floor of a measured tip standard error [m] (a noise-free tracker still has a resolution).
MIN_TIP_SEM = 1e-7
#: Least tip height above the surface plane, as a fraction of the plan's approach height.
MIN_CLEARANCE_FRACTION = 0.5
#: Joint-space step of the path check [rad].
PATH_CHECK_STEP = np.deg2rad(0.25)


class RigMeasurement(Protocol):
    """One averaged window of a rig (attributes, read only).

    Attributes:
        q: (n,) measured joint angles [rad] (motor side, mean over the window).
        tau_ext: (n,) mean external joint torques [Nm].
        tip: (3,) mean tracked tip position [m] (tracker frame registered to the base).
        tip_sem: (3,) standard error of that mean per axis [m].
        tracker_samples: Tracker samples averaged (dropouts excluded).
    """

    @property
    def q(self) -> np.ndarray: ...

    @property
    def tau_ext(self) -> np.ndarray: ...

    @property
    def tip(self) -> np.ndarray: ...

    @property
    def tip_sem(self) -> np.ndarray: ...

    @property
    def tracker_samples(self) -> int: ...


class IdentificationRig(Protocol):
    """What the routine needs of a cell (simulated or real)."""

    def move_to(self, q: np.ndarray) -> None:
        """Move smoothly to joint pose ``q`` (n,) [rad] and settle."""
        ...

    def apply_load(self, force: np.ndarray) -> None:
        """Bring the tip load to ``force`` (3,) [N] (base frame; zeros: no load) and settle."""
        ...

    def measure(self, window: float) -> RigMeasurement:
        """Average the torques and the tracked tip over ``window`` [s]."""
        ...


@dataclass(frozen=True)
class IdentificationRun:
    """Result of :func:`identify_compliance`.

    Attributes:
        fit: The identified compliance.
        poses: (P, n) commanded poses [rad].
        jacobians: (N, 3, n), torques: (N, n) [Nm], displacements: (N, 3) [m], noise:
            (N, 3) [m]: the samples the fit used.
        load: Test load per axis [N].
        window: Averaging window [s].
    """

    fit: IdentifiedCompliance
    poses: np.ndarray
    jacobians: np.ndarray
    torques: np.ndarray
    displacements: np.ndarray
    noise: np.ndarray
    load: float
    window: float


def pose_for_tip(
    robot: RobotModel,
    q0: np.ndarray,
    position: np.ndarray,
    rotation: np.ndarray,
    iterations: int = 100,
    tolerance: float = 1e-7,
) -> np.ndarray:
    """Joint pose (n,) [rad] whose tip is at ``position`` (3,) [m] with ``rotation`` (3, 3),
    by damped least squares from ``q0`` (a solution near it).

    Raises:
        IdentificationError: not reached within ``tolerance`` [m, rad] (out of reach).
    """
    q = np.array(q0, dtype=float)
    target = pin.SE3(np.asarray(rotation, dtype=float), np.asarray(position, dtype=float))
    st = robot.new_state()
    err = np.inf
    for _ in range(iterations):
        robot.update(q, st)
        current = pin.SE3(st.rotation.copy(), st.position.copy())
        # Error in the world-aligned tip frame: position difference, rotation log.
        e = np.concatenate(
            [
                target.translation - current.translation,
                pin.log3(target.rotation @ current.rotation.T),
            ]
        )
        err = float(np.linalg.norm(e))
        if err < tolerance:
            return q
        Jt = st.jacobian
        q += Jt.T @ np.linalg.solve(Jt @ Jt.T + 1e-8 * np.eye(6), e)
    raise IdentificationError(
        f"no joint pose puts the tip at {np.round(np.asarray(position) * 1e3, 2).tolist()} mm "
        f"(residual {err:.2e} after {iterations} steps)"
    )


def cut_targets(plan: Plan) -> list[np.ndarray]:
    """The blade tip at the plan's line start and end at the target depth (2 x (3,)) [m]."""
    down = plan.target_depth * plan.normal
    return [plan.entry - down, plan.end - down]


def approach_targets(plan: Plan) -> list[np.ndarray]:
    """The blade tip above the plan's line start and end at the approach height (2 x (3,))
    [m]: where the insertion starts, out of the bone."""
    up = plan.approach_height * plan.normal
    return [plan.entry + up, plan.end + up]


@dataclass(frozen=True)
class Surface:
    """The bone surface plane the routine keeps the blade tip above: a point (3,) [m], the
    outward unit normal (3,) and the least height [m]."""

    point: np.ndarray
    normal: np.ndarray
    min_height: float

    @classmethod
    def of_plan(cls, plan: Plan) -> Surface:
        """The plane through the line start (normal: the plan's; a ``[path]`` plan: its first
        normal), least height :data:`MIN_CLEARANCE_FRACTION` x the approach height."""
        return cls(plan.entry, plan.normal, MIN_CLEARANCE_FRACTION * plan.approach_height)

    def height(self, p: np.ndarray) -> float:
        """Height of ``p`` (3,) [m] above the plane [m]."""
        return float(np.dot(np.asarray(p) - self.point, self.normal))


def identification_poses(
    robot: RobotModel,
    home: np.ndarray,
    targets: Sequence[np.ndarray],
    offsets_deg: Sequence[tuple[int, float]] = DEFAULT_OFFSETS_DEG,
    surface: Surface | None = None,
) -> np.ndarray:
    """Poses (P, n) [rad]: per target tip position (3,) [m] the pose with the home pose's tip
    orientation (:func:`pose_for_tip` from ``home``), then that pose plus each single-joint
    offset (joint index, [deg]): small moves that vary the lever arms.

    With a ``surface``, an offset that would take the tip below its least height is taken the
    other way, and the joint-space path home -> pose 1 -> ... -> pose P (the routine's moves
    follow it; a quintic changes the timing, not the path) is checked at every
    :data:`PATH_CHECK_STEP`.

    Raises:
        IdentificationError: a target out of reach, a joint index out of range, a pose
            outside the joint limits minus the cell's margin, or (with ``surface``) a target,
            an offset both ways or a path point below the least height.
    """
    home = np.asarray(home, dtype=float)
    R = robot.state(home).rotation.copy()
    st = robot.new_state()

    def height(q: np.ndarray) -> float:
        return np.inf if surface is None else surface.height(robot.update_pose(q, st).position)

    least = -np.inf if surface is None else surface.min_height
    poses = []
    for p in targets:
        q = pose_for_tip(robot, home, p, R)
        if height(q) < least:
            raise IdentificationError(
                f"target {np.round(np.asarray(p) * 1e3, 2).tolist()} mm is "
                f"{height(q) * 1e3:.1f} mm above the surface; allowed: >= {least * 1e3:.1f} mm"
            )
        poses.append(q)
        for j, off in offsets_deg:
            if not 0 <= j < robot.nq:
                raise IdentificationError(f"joint index {j}; allowed: 0 to {robot.nq - 1}")
            for sign in (1.0, -1.0):
                qo = q.copy()
                qo[j] += sign * np.deg2rad(off)
                if height(qo) >= least:
                    poses.append(qo)
                    break
            else:
                raise IdentificationError(
                    f"an offset of A{j + 1} by +-{abs(off):g} deg takes the tip below "
                    f"{least * 1e3:.1f} mm above the surface either way"
                )
    out = np.array(poses)
    margin = robot.cell.joint_limit_margin if robot.cell is not None else 0.0
    lo, hi = robot.q_lower + margin, robot.q_upper - margin
    bad = (out < lo) | (out > hi)
    if np.any(bad):
        i, j = np.argwhere(bad)[0]
        raise IdentificationError(
            f"identification pose {i}: A{j + 1} at {np.rad2deg(out[i, j]):.1f} deg, outside its "
            f"limits {np.rad2deg(lo[j]):.1f} to {np.rad2deg(hi[j]):.1f} deg (with the margin)"
        )
    if surface is not None:
        previous = home
        for i, q in enumerate(out):
            steps = max(1, int(np.ceil(np.max(np.abs(q - previous)) / PATH_CHECK_STEP)))
            h = min(height(previous + s * (q - previous)) for s in np.linspace(0, 1, steps + 1))
            if h < least:
                raise IdentificationError(
                    f"the move to identification pose {i} passes {h * 1e3:.2f} mm above the "
                    f"surface; allowed: >= {least * 1e3:.2f} mm"
                )
            previous = q
    return out


def pair_loads(load: float) -> np.ndarray:
    """(6, 3) [N]: +-``load`` along base x, y, z, in pairs (+x, -x, +y, -y, +z, -z)."""
    return np.repeat(np.eye(3), 2, axis=0) * np.tile([load, -load], 3)[:, None]


def identify_compliance(
    rig: IdentificationRig,
    robot: RobotModel,
    poses: np.ndarray,
    nominal_stiffness: np.ndarray,
    prior_fraction: float,
    load: float = DEFAULT_LOAD_N,
    window: float = DEFAULT_WINDOW_S,
    progress: Callable[[int, int], None] | None = None,
) -> IdentificationRun:
    """Run the routine (module docstring) on ``rig`` and fit the compliance.

    Args:
        rig: The cell.
        robot: Kinematics (the tip Jacobian at each measured pose).
        poses: (P, n) joint poses [rad] (:func:`identification_poses`).
        nominal_stiffness: (n,) [Nm/rad], the prior's centre.
        prior_fraction: Prior std as a fraction of the nominal compliance.
        load: Test load per axis [N], > 0.
        window: Averaging window per load [s], > 0.
        progress: Called with (measurements done, total) after each measurement.

    Raises:
        IdentificationError: bad poses, load or window, or the fit's refusals.
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != robot.nq or poses.shape[0] < 1:
        raise IdentificationError(f"poses have shape {poses.shape}; allowed: (P >= 1, {robot.nq})")
    if not np.all(np.isfinite(poses)):
        raise IdentificationError("poses have non-finite entries; allowed: finite [rad]")
    if not (np.isfinite(load) and load > 0.0):
        raise IdentificationError(f"load {load!r} N; allowed: > 0 N")
    if not (np.isfinite(window) and window > 0.0):
        raise IdentificationError(f"window {window!r} s; allowed: > 0 s")
    loads = pair_loads(load)
    total = len(poses) * len(loads)
    done = 0
    st = robot.new_state()
    Js, taus, ds, sig = [], [], [], []
    for q in poses:
        rig.move_to(q)
        pair: list[RigMeasurement] = []
        for f in loads:
            rig.apply_load(f)
            pair.append(rig.measure(window))
            done += 1
            if progress is not None:
                progress(done, total)
            if len(pair) < 2:
                continue
            plus, minus = pair
            pair = []
            robot.update(0.5 * (plus.q + minus.q), st)
            Js.append(st.jacobian[:3].copy())
            taus.append(plus.tau_ext - minus.tau_ext)
            ds.append(plus.tip - minus.tip)
            sig.append(
                np.hypot(
                    np.maximum(plus.tip_sem, MIN_TIP_SEM), np.maximum(minus.tip_sem, MIN_TIP_SEM)
                )
            )
        rig.apply_load(np.zeros(3))
    J, tau, d, s = np.array(Js), np.array(taus), np.array(ds), np.array(sig)
    fit = fit_compliance(J, tau, d, s, nominal_stiffness, prior_fraction)
    return IdentificationRun(fit, poses, J, tau, d, s, float(load), float(window))
