"""Helpers for the tests: random feasible cutting scenes and short constraint sets.

A *scene* is a robot configuration plus a plan whose fixtures the blade satisfies at that
configuration: the plan frame is built around the blade, with random offsets inside every
tolerance, so that property tests can start from random feasible states anywhere in the
workspace.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from usoctl.model.kinematics import RobotModel
from usoctl.motion import cutting_orientation
from usoctl.plan import Plan, load_plan
from usoctl.records.runlog import read_log
from usoctl.transforms import rotation_exp


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_configuration(
    robot: RobotModel, rng: np.random.Generator, spread: float = 0.6
) -> np.ndarray:
    """A configuration near the home pose (within ``spread`` [rad] per joint and the limits)."""
    home = robot.cell.home if robot.cell is not None else np.zeros(robot.nq)
    q = home + rng.uniform(-spread, spread, size=robot.nq)
    margin = np.deg2rad(5.0)
    return np.clip(q, robot.q_lower + margin, robot.q_upper - margin)


def plan_around_blade(
    plan: Plan, robot: RobotModel, q: np.ndarray, rng: np.random.Generator
) -> Plan:
    """A copy of ``plan`` moved so that the blade at ``q`` is strictly inside its fixtures.

    The blade's cutting orientation is perturbed by less than a quarter of the orientation
    tolerance, the tip is placed at a random point along the line (away from the ends), within
    0.4 of the lateral tolerance, between 80 % of the target depth below and 5 mm above the
    surface.
    """
    tip = robot.tip_pose(q)
    tol = plan.tolerances
    tilt = rotation_exp(_random_unit(rng) * rng.uniform(0.0, 0.25) * tol.orientation)
    # The cutting orientation of a plan frame P is P.R @ C with C fixed; invert it.
    base = cutting_orientation(np.eye(4))
    rotation = tip[:3, :3] @ tilt @ base.T  # plan frame axes in the base frame
    w = robot.tool.blade_width / 2
    x0 = rng.uniform(w + tol.lateral, plan.length - w - tol.lateral)
    y0 = rng.uniform(-0.4, 0.4) * tol.lateral
    z0 = rng.uniform(-0.8 * plan.target_depth, 0.005)
    origin = tip[:3, 3] - rotation @ np.array([x0, y0, z0])
    return dataclasses.replace(
        plan,
        entry=origin,
        end=origin + plan.length * rotation[:, 0],
        normal=rotation[:, 2].copy(),
    )


def random_target(
    pose: np.ndarray, rng: np.random.Generator, reach: float = 0.02, angle: float = 0.3
) -> np.ndarray:
    """A tip pose target up to ``reach`` [m] and ``angle`` [rad] away from ``pose``."""
    target = pose.copy()
    target[:3, 3] += _random_unit(rng) * rng.uniform(0.0, reach)
    target[:3, :3] = pose[:3, :3] @ rotation_exp(_random_unit(rng) * rng.uniform(0.0, angle))
    return target


def short_default_plan(line_m: float, **overrides) -> Plan:
    """The default plan on a shorter line (the default's start and direction), with the
    :meth:`~usoctl.plan.Plan.with_overrides` given (e.g. ``cutting_speed_mm_s=3.0``)."""
    plan = load_plan(None)
    if overrides:
        plan = plan.with_overrides(**overrides)
    direction = (plan.end - plan.entry) / np.linalg.norm(plan.end - plan.entry)
    return dataclasses.replace(plan, end=plan.entry + direction * line_m)


def write_short_constraint_set(
    path,
    length_mm: float = 10.0,
    depth_mm: float = 1.0,
    per_pass_mm: float | None = None,
    cutting_mm_s: float = 5.0,
    fast: bool = True,
) -> None:
    """Write a quick variant of the default constraint set (for tests: seconds, not minutes).

    Args:
        path: Output TOML path.
        length_mm: Line length [mm] (along the default line's direction).
        depth_mm: Target depth [mm].
        per_pass_mm: Depth per pass [mm] (default: ``depth_mm``, one pass).
        cutting_mm_s: Cutting speed [mm/s].
        fast: Faster insertion, retraction, approach and limits than the default's (``False``:
            the default's, which the bench's elastic arm follows within the supervisor's
            thresholds).
    """
    from pathlib import Path

    from usoctl.resources import default_constraint_set

    text = default_constraint_set().read_text()
    replacements = {
        "end_mm = [550.0, 50.0, 150.0]": f"end_mm = [550.0, {-50.0 + length_mm}, 150.0]",
        "target_mm = 4.0": f"target_mm = {depth_mm}",
        "per_pass_mm = 4.0": f"per_pass_mm = {per_pass_mm or depth_mm}",
        "cutting_mm_s = 3.0": f"cutting_mm_s = {cutting_mm_s}",
    }
    fast_motion = {
        "insertion_mm_s = 1.0": "insertion_mm_s = 5.0",
        "retraction_mm_s = 5.0": "retraction_mm_s = 20.0",
        "approach_height_mm = 10.0": "approach_height_mm = 3.0",
        "approach_mm_s = 20.0": "approach_mm_s = 50.0",
        "max_acceleration_mm_s2 = 50.0": "max_acceleration_mm_s2 = 200.0",
        "max_jerk_mm_s3 = 500.0": "max_jerk_mm_s3 = 5000.0",
    }
    if fast:
        replacements.update(fast_motion)
    for old, new in replacements.items():
        if old not in text:
            raise ValueError(f"the default constraint set no longer contains {old!r}")
        text = text.replace(old, new)
    Path(path).write_text(text)


def write_cell(path, **timing) -> None:
    """Write a copy of the shipped cell file with other ``[timing]`` values.

    Args:
        path: Output TOML path (anywhere: the robot, MJCF and tool files are referenced by
            absolute paths).
        **timing: ``[timing]`` keys and values, e.g. ``preflight_s=0.5``.
    """
    import re
    from pathlib import Path

    from usoctl.resources import robot_file, robots_dir

    text = robot_file("cell.toml").read_text()
    for key in ("urdf", "mjcf", "tool"):
        line = re.search(rf'^{key} = "([^"]+)"$', text, flags=re.M)
        assert line is not None, key
        absolute = (robots_dir() / line.group(1)).as_posix()
        text, n = re.subn(rf"^{key} = .*$", f'{key} = "{absolute}"', text, flags=re.M)
        assert n == 1, key
    for key, value in timing.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        assert n == 1, f"no [timing] key {key!r} in the shipped cell file"
    Path(path).write_text(text)


def cut_over_fri(
    folder,
    plan,
    period_ms: int = 5,
    sim_options=(),
    clock: str = "virtual",
    timing=None,
    hook=None,
    tick_ms: float | None = None,
    version: str = "2.5",
    cell=None,
    limits=None,
    **driver_kw,
):
    """Cut ``plan`` over loopback FRI against ``usoctl sim-robot`` in a subprocess.

    Args:
        folder: Where the run log and the controller's stats go.
        plan: The plan.
        period_ms: The controller's send period [ms] (also the control tick, unless
            ``tick_ms``).
        sim_options: Further sim-robot options.
        clock: The controller's clock: ``"virtual"`` (correctness: CPU load cannot decide the
            outcome) or ``"wall"``.
        timing: The run's :class:`~usoctl.model.cell.TimingSpec` (default: no preflight).
        hook: ``hook(k, sim, driver)`` called at the start of every tick.
        tick_ms: Control tick [ms] if not the send period.
        version: FRI version of both sides.
        cell: The cell (``None``: the shipped one).
        limits: The supervisor's thresholds (``None``: the cell's).
        **driver_kw: For :class:`~usoctl.drivers.fri.FriDriver` (default: a patient
            ``receive_timeout_ms`` of 2 s).

    Returns:
        (setup, result, summary, driver, the controller's stats).
    """
    from pathlib import Path

    from usoctl.drivers.fri import FriDriver
    from usoctl.model.cell import TimingSpec
    from usoctl.runtime.cut import build_cut
    from usoctl.runtime.run import run_cut
    from usoctl.sim.fri_process import SimRobotProcess

    folder = Path(folder)
    setup = build_cut(plan, cell, tick_s=(tick_ms or period_ms) * 1e-3)
    driver_kw.setdefault("receive_timeout_ms", 2000.0)
    driver = FriDriver(
        setup.controller.limits, host="127.0.0.1", port=0, version=version, **driver_kw
    )
    options = ["--send-period-ms", period_ms, "--fri-version", version, "--clock", clock]
    options += ["--seed", 1, *sim_options]
    sim = SimRobotProcess(driver.port, options, stats_path=folder / "sim.json")
    try:
        loop_hook = (lambda k: hook(k, sim, driver)) if hook else None
        result, summary = run_cut(
            setup,
            driver,
            folder / "run",
            loop_hook=loop_hook,
            timing=timing if timing is not None else TimingSpec(preflight_s=0.0),
            limits=limits,
        )
    finally:
        driver.stop()
        sim.close()
    return setup, result, summary, driver, sim.stats()


def assert_nothing_unsafe_commanded(setup, stats) -> None:
    """Nothing the simulated controller received was beyond the joint or velocity limits."""
    import numpy as np

    if not stats:  # a killed controller writes none
        return
    assert stats["violations"] == []
    assert stats["max_step_ratio"] <= 1.0
    lim = setup.controller.limits
    if stats["q_cmd_min"] is not None:
        assert np.all(np.asarray(stats["q_cmd_min"]) >= lim.lower - 1e-12)
        assert np.all(np.asarray(stats["q_cmd_max"]) <= lim.upper + 1e-12)


#: [m] Accepted excursion of an independently computed blade point past a boundary.
LOG_CHECK_TOL = 1e-8


def blade_samples(robot: RobotModel) -> np.ndarray:
    """Points of the blade box in the tip frame: 4 long edges x 11 heights, (44, 3) [m]."""
    corners = robot.tool.edge_corners()
    heights = np.linspace(0.0, robot.tool.blade_length, 11)
    return np.vstack([corners - np.array([0.0, 0.0, h]) for h in heights])


def check_log_independently(plan: Plan, folder, tick_s: float) -> dict[str, float]:
    """Every logged tick, from its commanded joints with a second robot model: no blade point
    in the bone outside the kerf (nor inside the clearance outside the slot), no edge corner
    below its pass floor, the edge within the line's ends. Returns the worst figures [m]."""
    robot = RobotModel.load(None, plan.tool)  # a model of its own: independent of the run's
    ticks = read_log(folder)
    q = np.column_stack([ticks[f"q_cmd_{i + 1}"] for i in range(robot.nq)])
    frame = plan.plan_frame
    origin, axes = frame[:3, 3], frame[:3, :3]
    tol = plan.tolerances
    half_width = tol.lateral + robot.tool.blade_thickness / 2
    points = blade_samples(robot)
    corners = robot.tool.edge_corners()
    floors = plan.pass_floor_depths()
    worst = {"keep_out": 0.0, "floor": 0.0, "line_ends": 0.0}
    for k, qk in enumerate(q):
        pose = robot.tip_pose(qk)
        p = (points @ pose[:3, :3].T + (pose[:3, 3] - origin)) @ axes
        in_slot = (
            (p[:, 0] >= -tol.end_overrun - LOG_CHECK_TOL)
            & (p[:, 0] <= plan.length + tol.end_overrun + LOG_CHECK_TOL)
            & (np.abs(p[:, 1]) <= half_width + LOG_CHECK_TOL)
        )
        outside = ~in_slot
        if outside.any():
            # Outside the slot every point is above the clearance plane.
            worst["keep_out"] = max(
                worst["keep_out"], float(tol.surface_clearance - p[outside, 2].min())
            )
        below = p[:, 2] < 0.0
        if below.any():
            past_ends = max(-p[below, 0].min(), p[below, 0].max() - plan.length)
            worst["line_ends"] = max(worst["line_ends"], float(past_ends - tol.end_overrun))
        c = (corners @ pose[:3, :3].T + (pose[:3, 3] - origin)) @ axes
        pass_index = max(int(ticks["pass"][k]), 0)
        worst["floor"] = max(worst["floor"], float(-c[:, 2].min() - floors[pass_index]))
    assert worst["keep_out"] <= LOG_CHECK_TOL, worst
    assert worst["floor"] <= LOG_CHECK_TOL, worst
    assert worst["line_ends"] <= LOG_CHECK_TOL, worst
    return worst


def short_base(tmp_path: Path) -> Plan:
    path = tmp_path / "short.toml"
    write_short_constraint_set(path)
    return load_plan(path)


def random_plan(base: Plan, rng: np.random.Generator) -> Plan:
    """A valid plan anywhere around the default cell: entry, direction, normal tilt, depth,
    passes, speeds and tolerances drawn inside their documented ranges."""
    tilt_axis = rng.normal(size=3)
    tilt_axis[2] = 0.0
    tilt_axis /= np.linalg.norm(tilt_axis)
    normal = rotation_exp(tilt_axis * math.radians(rng.uniform(0.0, 30.0))) @ np.array(
        [0.0, 0.0, 1.0]
    )
    seed_direction = rotation_exp(normal * rng.uniform(0.0, 2 * math.pi)) @ np.cross(
        normal, tilt_axis
    )
    direction = seed_direction - (seed_direction @ normal) * normal
    direction /= np.linalg.norm(direction)
    length = rng.uniform(7.0, 20.0) * 1e-3
    entry = np.array([rng.uniform(0.40, 0.70), rng.uniform(-0.25, 0.25), rng.uniform(0.06, 0.16)])
    depth = rng.uniform(0.3, 3.0) * 1e-3
    pass_depth = depth / rng.integers(1, 4) * (1 + 1e-9)
    speeds = dataclasses.replace(
        base.speeds,
        approach=rng.uniform(10.0, 80.0) * 1e-3,
        insertion=rng.uniform(0.5, 5.0) * 1e-3,
        cutting=rng.uniform(0.5, 10.0) * 1e-3,
        retraction=rng.uniform(1.0, 20.0) * 1e-3,
    )
    tolerances = dataclasses.replace(
        base.tolerances,
        lateral=rng.uniform(0.02, 0.5) * 1e-3,
        floor_margin=rng.uniform(0.0, 0.2) * 1e-3,
        orientation=math.radians(rng.uniform(0.5, 5.0)),
        surface_clearance=rng.uniform(0.0, 1.5) * 1e-3,
        end_overrun=rng.choice([0.0, rng.uniform(0.0, 1.0) * 1e-3]),
    )
    return dataclasses.replace(
        base,
        entry=entry,
        end=entry + length * direction,
        normal=normal,
        target_depth=depth,
        pass_depth=max(pass_depth, 1e-4),
        approach_height=rng.uniform(2.0, 10.0) * 1e-3,
        speeds=speeds,
        tolerances=tolerances,
    )


def load_speed_sweep():
    """``bench/speed_sweep.py`` as a module (registered in ``sys.modules``: its dataclasses need
    it)."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "bench" / "speed_sweep.py"
    spec = importlib.util.spec_from_file_location("speed_sweep", path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules["speed_sweep"] = module
    spec.loader.exec_module(module)
    return module
