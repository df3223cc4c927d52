"""The bench's elastic robot: a bench cell's elastic-joint plant and the true blade's estimate
that runs with it, assembled once for ``usoctl run --robot elastic`` and
``bench/speed_sweep.py``.

Compensation (``--compensation``):

- ``off``: the command as planned; the supervisor guards the true blade the springs' torque
  shows (:class:`~usoctl.estimation.deflection_monitor.DeflectionMonitor`);
- ``torque``: the joint torques and the stiffness
  (:class:`~usoctl.estimation.compensation.DeflectionCompensator`);
- ``tracker``: the torques and the bench cell's optical tracker read online
  (:class:`~usoctl.estimation.tracker_fusion.TrackedDeflection`,
  :class:`~usoctl.sim.tracker.OnlineTracker`).
"""

from __future__ import annotations

import numpy as np

from ..analysis.metrics import CutMetrics, compute_path_metrics
from ..control.virtual_fixtures import DepthFloor
from ..errors import ConfigError
from ..estimation.compensation import DeflectionCompensator
from ..estimation.deflection_monitor import DeflectionMonitor
from ..estimation.servo_lag import ServoLag
from ..estimation.tracker_fusion import TrackedDeflection
from ..plan import Plan
from ..runtime.cut import CutSetup
from ..safety.supervisor import SupervisorLimits
from ..sim.bench_cell import BenchCell
from ..sim.elastic_plant import ElasticPlant
from ..sim.tracker import OnlineTracker, Tracker

#: What ``--compensation`` allows.
COMPENSATIONS = ("off", "torque", "tracker")
#: Seed offset of the tracker in the loop from the plant's (the sweep's after-the-fact tracker,
#: its metrics, uses the plant's own seed).
ONLINE_TRACKER_SEED = 1000


def elastic_plant(bench: BenchCell, setup: CutSetup, seed: int) -> ElasticPlant:
    """The bench cell's elastic-joint plant for this cut (true stiffness seeded by ``seed``)."""
    plan = setup.plan
    return ElasticPlant(bench, setup.robot.tool, plan.plan_frame, path=plan.path, seed=seed)


def bench_servo_lag(bench: BenchCell, dt: float, on: bool | None = None) -> ServoLag | None:
    """The compensating modes' servo lag term of ``bench`` at the tick ``dt`` [s]: its
    ``[servo]`` gains, when ``on`` (``None``: the cell's ``[compensation] servo_lag``)."""
    if on is None:
        on = bench.compensation.servo_lag
    return ServoLag(bench.servo.kp, bench.servo.zeta, dt) if on else None


def bench_command_lag(bench: BenchCell) -> float:
    """How long a command takes to move the bench cell's blade [s]: its slowest joint servo's
    ramp lag (``2 zeta / sqrt(kp)``) plus the FRI command delay."""
    servo = bench.servo
    ramp_lag = float(np.max(2.0 * servo.zeta / np.sqrt(servo.kp)))
    return ramp_lag + bench.fri.delay_cycles * bench.fri.period


def bench_compensator(
    kind: str,
    bench: BenchCell,
    setup: CutSetup,
    plant: ElasticPlant,
    limits: SupervisorLimits,
    seed: int,
    stiffness: np.ndarray | None = None,
    servo_lag: bool | None = None,
) -> DeflectionMonitor | DeflectionCompensator | TrackedDeflection:
    """The true blade's estimate for a run on ``plant`` (the loop's ``compensator``).

    Args:
        kind: One of :data:`COMPENSATIONS`.
        bench: The bench cell.
        setup: The cut (its robot, plan and tick).
        plant: The bench cell's plant (the tracker reads its true blade).
        limits: The supervisor's (``max_compensation``: the commanded blade's limit).
        seed: The run's seed (the tracker's is ``seed + ONLINE_TRACKER_SEED``).
        stiffness: (7,) joint stiffness [Nm/rad]; ``None``: the bench cell's compensation
            stiffness (identified when its file has one, else the nominal one).
        servo_lag: The compensating modes also shift the command by the bench cell's servo
            lag across the motion (:class:`~usoctl.estimation.servo_lag.ServoLag` of its
            ``[servo]`` gains); ``None``: as the cell's ``[compensation] servo_lag`` says.
            ``off`` never shifts the command.

    Raises:
        ConfigError: ``kind`` not in :data:`COMPENSATIONS`.
    """
    robot, plan, dt = setup.robot, setup.plan, setup.controller.dt
    k = bench.compensation_stiffness if stiffness is None else stiffness
    if kind == "off":
        return DeflectionMonitor(robot, k, dt=dt)
    lag = bench_servo_lag(bench, dt, servo_lag)
    if kind == "torque":
        filter_time = bench.compensation.filter_time
        return DeflectionCompensator.for_plan(
            robot,
            plan,
            k,
            dt,
            limits.max_compensation,
            filter_time,
            servo_lag=lag,
            release_filter=bench.compensation.release_time,
            command_lag=bench_command_lag(bench),
        )
    if kind == "tracker":
        tracker = Tracker(
            bench.tracker, bench.calibration, plan.entry, seed=seed + ONLINE_TRACKER_SEED
        )
        online = OnlineTracker(tracker, lambda: plant.t, plant.true_tip)
        return TrackedDeflection.for_plan(
            robot, plan, k, online, dt, limits.max_compensation, servo_lag=lag
        )
    raise ConfigError(
        f"compensation mode {kind!r} not allowed; allowed: {', '.join(COMPENSATIONS)}"
    )


def plan_metrics(plan: Plan, t_s: np.ndarray, tip_m: np.ndarray) -> CutMetrics:
    """The paper's metrics of tip samples (N,) [s], (N, 3) [m] against ``plan`` (along the
    path and below the local surface for a curved plan)."""
    return compute_path_metrics(t_s, tip_m * 1e3, plan.cut_path, plan.target_depth * 1e3)


def true_blade_metrics(setup: CutSetup, plant: ElasticPlant) -> CutMetrics:
    """The paper's metrics of the plant's true (link-side) blade tip, every FRI cycle."""
    h = plant.history()
    return plan_metrics(setup.plan, h["t"], h["tip"])


def below_floor(setup: CutSetup, plant: ElasticPlant) -> tuple[float, float]:
    """The deepest any blade corner went below the depth floor [m] over the run: of the
    commanded configurations, of the plant's true blade."""
    floor = next(f for f in setup.controller.fixtures if isinstance(f, DepthFloor))
    robot, h = setup.robot, plant.history()
    st = robot.new_state()
    commanded = 0.0
    for q in h["q_cmd"]:
        robot.update_pose(q, st)
        commanded = max(commanded, -float(floor.margins(st).min()))
    true = 0.0
    for p, R in zip(h["tip"], h["rot"], strict=True):
        st.position[:] = p
        st.rotation[:] = R
        true = max(true, -float(floor.margins(st).min()))
    return commanded, true


def true_blade_summary(setup: CutSetup, plant: ElasticPlant) -> dict:
    """For the run summary (``"true_blade"``): the true blade's metrics and floor figures."""
    m = true_blade_metrics(setup, plant)
    commanded, true = below_floor(setup, plant)
    return {
        "rmse_mm": m.rmse_mm,
        "max_lateral_mm": m.max_lateral_mm,
        "depth_mm": m.depth_mm,
        "max_depth_mm": m.max_depth_mm,
        "below_floor_mm": true * 1e3,
        "command_below_floor_mm": commanded * 1e3,
    }
