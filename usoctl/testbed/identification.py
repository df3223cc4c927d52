"""The compliance identification on the bench cell's simulated rig, for ``usoctl identify`` and
``bench/speed_sweep.py`` (one place for both).

The routine (:mod:`usoctl.calibration.compliance_routine`) on
:class:`usoctl.sim.identification_rig.SimulatedRig`: the bench cell's elastic plant of a seed
and its tracker.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the heavy modules (Pinocchio, MuJoCo) load when the routine runs
    from ..calibration.compliance_routine import IdentificationRun
    from ..model.kinematics import RobotModel
    from ..plan import Plan
    from ..sim.bench_cell import BenchCell
    from ..sim.identification_rig import SimulatedRig

#: Prior spread used when the bench cell claims an exact stiffness (spread 0).
FALLBACK_PRIOR_SPREAD = 0.2


def prior_spread(bench: BenchCell, given: float | None = None) -> float:
    """The prior std of each compliance as a fraction of the nominal one: ``given``, else the
    cell's stiffness spread (:data:`FALLBACK_PRIOR_SPREAD` when that is 0)."""
    if given is not None:
        return float(given)
    spread = bench.joints.stiffness_spread
    return spread if spread > 0.0 else FALLBACK_PRIOR_SPREAD


@dataclass(frozen=True)
class SimulatedIdentification:
    """What :func:`identify_simulated` ran: the routine's result, the rig (its plant holds
    the true stiffness) and the kinematics."""

    run: IdentificationRun
    rig: SimulatedRig
    robot: RobotModel
    #: (7,) the cut pose [rad]: the blade tip at the line start at the target depth, the home
    #: orientation (where the printed Cartesian compliance is evaluated).
    cut_pose: np.ndarray


def identify_simulated(
    bench: BenchCell,
    seed: int,
    plan: Plan | None = None,
    *,
    quick: bool = False,
    load: float | None = None,
    window: float | None = None,
    prior: float | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> SimulatedIdentification:
    """The identification routine on the simulated cell of ``seed`` (the plant that the
    speed sweep's trial ``seed`` cuts with); ``run.fit.stiffness`` is the compensator's.

    Args:
        bench: The bench cell.
        seed: Seed of the plant's true stiffness and of the tracker.
        plan: The cut (poses at its line start and end); ``None``: the shipped plan.
        quick: Only the two cut poses (no joint offsets).
        load: Test load per axis [N] (``None``: the routine's default, 10 N).
        window: Averaging window per load [s] (``None``: the routine's default, 1 s).
        prior: Prior spread (:func:`prior_spread` when ``None``).
        progress: Called with (measurements done, total, simulated time [s]).
    """
    from ..calibration.compliance_routine import (
        DEFAULT_LOAD_N,
        DEFAULT_OFFSETS_DEG,
        DEFAULT_WINDOW_S,
        Surface,
        approach_targets,
        cut_targets,
        identification_poses,
        identify_compliance,
        pose_for_tip,
    )
    from ..model.kinematics import RobotModel
    from ..plan import load_plan
    from ..sim.identification_rig import SimulatedRig

    plan = plan if plan is not None else load_plan(None)
    robot = RobotModel.load(bench.cell)
    offsets = () if quick else DEFAULT_OFFSETS_DEG
    home = np.asarray(bench.cell.home, dtype=float)
    poses = identification_poses(
        robot, home, approach_targets(plan), offsets, Surface.of_plan(plan)
    )
    cut_pose = pose_for_tip(robot, home, cut_targets(plan)[0], robot.state(home).rotation)
    rig = SimulatedRig(bench, seed, robot)
    run = identify_compliance(
        rig,
        robot,
        poses,
        bench.joints.stiffness,
        prior_spread(bench, prior),
        load=DEFAULT_LOAD_N if load is None else load,
        window=DEFAULT_WINDOW_S if window is None else window,
        progress=None if progress is None else (lambda d, t: progress(d, t, rig.time)),
    )
    return SimulatedIdentification(run, rig, robot, cut_pose)
