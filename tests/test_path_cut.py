"""Cuts along a path: a straight [path] commands exactly what the [line] does, a curved cut on
the curved patch completes with no floor violation and the edge within the tube at every tick,
checked by an independent evaluation of the blade against the path."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from path_scenes import dense_curve, path_table, write_path_set
from scenes import write_short_constraint_set
from scipy.interpolate import RectBivariateSpline
from scipy.spatial import cKDTree

from usoctl.analysis.metrics import compute_path_metrics
from usoctl.drivers.kinematic import KinematicPlant
from usoctl.model.kinematics import RobotModel
from usoctl.motion import EDGE_INSET, Phase
from usoctl.plan import load_plan
from usoctl.records.run_folder import read_run_folder
from usoctl.records.runlog import read_log
from usoctl.runtime.cut import build_cut
from usoctl.runtime.run import run_cut
from usoctl.safety.arming import FixtureSchedule

KERF_SHORTFALL_MM = 2e3 * EDGE_INSET  # [mm] the kerf: the line less the planned inset at each end

CONSTRAINTS = Path(__file__).resolve().parents[1] / "constraints"
S_CURVE = CONSTRAINTS / "sacral_s_curve.toml"
#: [m] Slack of the independent check (the dense curve is within ~1e-8 m of the stations).
CHECK_TOL = 1e-6


def commands(setup) -> np.ndarray:
    """The commanded joints of every tick of ``setup``'s program (kinematic, no supervisor)."""
    ctrl, program, robot = setup.controller, setup.program, setup.robot
    schedule = FixtureSchedule(ctrl, setup.plan)
    state = robot.state(setup.cell.home)
    q_next, target, out = np.zeros(robot.nq), np.eye(4), []
    for k in range(int(np.ceil(program.duration / ctrl.dt)) + 1):
        phase, pass_index = program.sample((k + 1) * ctrl.dt, target)
        assert schedule.update(phase, pass_index, state) is None
        ctrl.update(state, target, q_next)
        out.append(q_next.copy())
        state = robot.state(q_next)
    return np.array(out)


def test_a_straight_path_commands_what_the_line_commands(tmp_path, robot):
    line = tmp_path / "line.toml"
    write_short_constraint_set(line, length_mm=12.0, depth_mm=1.0, cutting_mm_s=6.0)
    straight = tmp_path / "path.toml"
    write_path_set(straight, line, path_table([[550.0, -50.0, 150.0], [550.0, -38.0, 150.0]]), 0.05)
    a = build_cut(load_plan(line), tick_s=4e-3, robot=robot)
    b = build_cut(load_plan(straight), tick_s=4e-3, robot=robot)
    assert b.plan.path is not None and not b.plan.path.curved
    assert [s.phase for s in a.program.segments] == [s.phase for s in b.program.segments]
    qa, qb = commands(a), commands(b)
    assert len(qa) > 500
    assert np.abs(qa - qb).max() <= 1e-9


def _short_s_set(tmp_path) -> Path:
    """The S-curve example cut over its first 15 mm (the bend tightening from a straight
    start), 1 mm deep, at the quick test speeds."""
    text = S_CURVE.read_text()
    points = re.search(r"points_mm = \[\n(.*?)\n\]", text, re.S)
    assert points is not None
    first = "\n".join(points.group(1).splitlines()[:4])
    text = text.replace(points.group(0), f"points_mm = [\n{first}\n]")
    text = text.replace(
        'height_map = "sacrum_patch.csv"', f'height_map = "{CONSTRAINTS}/sacrum_patch.csv"'
    )
    for old, new in {
        "target_mm = 4.0": "target_mm = 1.0",
        "per_pass_mm = 4.0": "per_pass_mm = 1.0",
        "approach_height_mm = 10.0": "approach_height_mm = 3.0",
        "cutting_mm_s = 3.0": "cutting_mm_s = 6.0",
        "insertion_mm_s = 1.0": "insertion_mm_s = 5.0",
        "retraction_mm_s = 5.0": "retraction_mm_s = 20.0",
        "approach_mm_s = 20.0": "approach_mm_s = 50.0",
        "max_acceleration_mm_s2 = 50.0": "max_acceleration_mm_s2 = 200.0",
        "max_jerk_mm_s3 = 500.0": "max_jerk_mm_s3 = 5000.0",
    }.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "short_s.toml"
    path.write_text(text)
    return path


def _points_and_surface(set_path: Path):
    """The given points [mm] and an own spline of the height map (not usoctl's)."""
    text = Path(set_path).read_text()
    block = re.search(r"points_mm = \[\n(.*?)\n\]", text, re.S)
    assert block is not None
    points = np.array(
        [[float(v) for v in row.strip(" [],").split(",")] for row in block.group(1).splitlines()]
    )
    heights = np.loadtxt(CONSTRAINTS / "sacrum_patch.csv", delimiter=",")
    x, y = 500.0 + np.arange(heights.shape[1]), -65.0 + np.arange(heights.shape[0])
    spline = RectBivariateSpline(x, y, heights.T, kx=3, ky=3, s=0)
    return points, spline


def check_against_path(plan, set_path: Path, folder: Path) -> dict[str, float]:
    """Every tick of the cut (its commanded joints, a robot model of its own): the edge ends
    within the lateral tolerance of the path, the edge corners above the floor below the
    local surface, both measured from a dense spline of the given points on the height map
    (scipy, independent of usoctl.geometry). Returns the worst figures [m]."""
    points_mm, spline = _points_and_surface(set_path)
    curve = dense_curve(points_mm, lambda x, y: spline.ev(x, y))
    tangent = np.gradient(curve, axis=0)
    normal = np.column_stack(
        [
            -spline.ev(curve[:, 0], curve[:, 1], dx=1),
            -spline.ev(curve[:, 0], curve[:, 1], dy=1),
            np.ones(len(curve)),
        ]
    )
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    tangent -= (tangent * normal).sum(axis=1)[:, None] * normal
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    lateral_axis = np.cross(normal, tangent)
    tree = cKDTree(curve)
    robot = RobotModel.load(None, plan.tool)
    ticks = read_log(folder)
    q = np.column_stack([ticks[f"q_cmd_{i + 1}"] for i in range(robot.nq)])
    armed = ticks["phase"] >= Phase.INSERT
    ends, corners = robot.tool.edge_ends(), robot.tool.edge_corners()
    worst = {"lateral": 0.0, "below_floor": -np.inf}
    floor_mm = plan.floor_depth * 1e3
    for qk in q[armed]:
        pose = robot.tip_pose(qk)
        for local, kind in ((ends, "lateral"), (corners, "floor")):
            p = (local @ pose[:3, :3].T + pose[:3, 3]) * 1e3
            _, j = tree.query(p)
            rel = p - curve[j]
            if kind == "lateral":
                lat = np.abs((rel * lateral_axis[j]).sum(axis=1)).max()
                worst["lateral"] = max(worst["lateral"], float(lat) / 1e3)
            else:
                depth = -(rel * normal[j]).sum(axis=1).min()
                worst["below_floor"] = max(worst["below_floor"], float(depth - floor_mm) / 1e3)
    return worst


def test_a_short_curved_cut_on_the_curved_patch(tmp_path, robot):
    set_path = _short_s_set(tmp_path)
    plan = load_plan(set_path)
    assert plan.path.curved and 15e-3 < plan.length < 16e-3
    setup = build_cut(plan, tick_s=4e-3, robot=robot)
    result, summary = run_cut(setup, KinematicPlant(), tmp_path / "run")
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    assert summary["steps_held"] == 0
    assert summary["rmse_mm"] <= 1e-3
    assert abs(summary["depth_mm"] - 1.0) <= 0.01
    # The edge cut between the path's ends, never pressed on the kerf's end walls (the normals
    # fan out below the convex surface: the tip starts and ends farther in than half the edge).
    assert 0.0 < summary["kerf_start_mm"] and summary["kerf_end_mm"] < plan.length * 1e3
    assert summary["min_fixture_margin"]["bone_keep_out"] > 0.0
    worst = check_against_path(plan, set_path, tmp_path / "run")
    assert worst["lateral"] <= plan.tolerances.lateral + CHECK_TOL, worst
    assert worst["below_floor"] <= CHECK_TOL, worst
    # The run log keeps the path: its plan read back measures along it, as the run did.
    logged = read_run_folder(tmp_path / "run").plan
    assert logged.path is not None
    np.testing.assert_allclose(logged.path.c, plan.path.c, atol=1e-12)
    ticks = read_log(tmp_path / "run")
    tip_mm = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
    again = compute_path_metrics(ticks["t_s"], tip_mm, logged.path, 1.0)
    assert again.depth_mm == pytest.approx(summary["depth_mm"], abs=1e-9)
    assert again.rmse_mm == pytest.approx(summary["rmse_mm"], abs=1e-9)


@pytest.mark.slow
def test_the_s_curve_example_cuts_with_no_floor_violation(tmp_path, robot):
    plan = load_plan(S_CURVE)
    setup = build_cut(plan, tick_s=8e-3, robot=robot)  # 8 ms: the slow set's time budget
    result, summary = run_cut(setup, KinematicPlant(), tmp_path / "run")
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    assert summary["steps_held"] == 0
    assert summary["rmse_mm"] <= 1e-3
    assert abs(summary["depth_mm"] - 4.0) <= 0.01
    assert summary["kerf_length_mm"] == pytest.approx(
        plan.length * 1e3 - KERF_SHORTFALL_MM, abs=0.01
    )
    worst = check_against_path(plan, S_CURVE, tmp_path / "run")
    assert worst["lateral"] <= plan.tolerances.lateral + CHECK_TOL, worst
    assert worst["below_floor"] <= CHECK_TOL, worst


def test_an_abort_mid_curve_retracts_along_the_local_normal(tmp_path, robot):
    from usoctl.engine.loop import ControlLoop
    from usoctl.engine.procedure import ProcedureState
    from usoctl.records.runlog import TickLogWriter, tick_columns
    from usoctl.safety.supervisor import Fault

    plan = load_plan(_short_s_set(tmp_path))
    setup = build_cut(plan, tick_s=4e-3, robot=robot)
    ctrl = setup.controller
    cut = next(s for s in setup.program.segments if s.phase == Phase.CUT)
    abort_at = round((cut.t0 + 0.6 * cut.duration) / ctrl.dt)
    log = TickLogWriter(tmp_path / "log", tick_columns(robot.nq, ctrl.fixture_names))
    loop = ControlLoop(robot, ctrl, KinematicPlant(), setup.program, log, None)

    def operator(k: int) -> None:
        if k == abort_at:
            loop.procedure.request_abort("test abort")

    loop.before_tick = operator
    try:
        result = loop.run(setup.cell.home)
    finally:
        log.close()
    assert result.fault == Fault.OPERATOR_ABORT and not result.completed
    ticks = read_log(tmp_path / "log")
    tip = np.column_stack([ticks[f"tip_cmd_{a}_m"] for a in "xyz"])
    coords = plan.path.coordinates(tip)
    retract = ticks["state"] == ProcedureState.RETRACTING
    assert retract.sum() > 20
    # Straight out along the local normal where the tip was: the same arc length and lateral
    # offset all the way up, ending at the approach height above the local surface.
    assert np.ptp(coords[retract, 0]) < 1e-6 and np.ptp(coords[retract, 1]) < 1e-6
    assert coords[-1, 2] == pytest.approx(plan.approach_height, abs=1e-6)
    assert 0.3 * plan.length < coords[retract, 0].mean() < 0.9 * plan.length
    assert result.floor_violation == 0.0
