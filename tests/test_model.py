"""Robot model: URDF (Pinocchio) and MJCF (MuJoCo) agree; Jacobians match finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.errors import ConfigError, ModelError
from usoctl.model.kinematics import RobotModel
from usoctl.model.mjcf import build_model
from usoctl.model.mujoco_kinematics import MujocoKinematics
from usoctl.model.tool import load_tool
from usoctl.transforms import rotation_log


@pytest.fixture(scope="module")
def mujoco_kinematics(robot):
    """The same robot in MuJoCo (MJCF + the same tool file)."""
    return MujocoKinematics(build_model(robot.cell.mjcf, robot.tool))


def random_configurations(robot, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.q_lower, robot.q_upper, size=(n, robot.nq))


def test_urdf_and_mjcf_give_the_same_tip_pose_over_1000_configurations(robot, mujoco_kinematics):
    worst_pos = worst_rot = 0.0
    for q in random_configurations(robot, 1000, seed=1):
        a, b = robot.state(q), mujoco_kinematics.state(q)
        worst_pos = max(worst_pos, np.linalg.norm(a.position - b.position))
        worst_rot = max(worst_rot, np.linalg.norm(rotation_log(a.rotation.T @ b.rotation)))
    assert worst_pos <= 1e-9
    assert worst_rot <= 1e-9


def test_urdf_and_mjcf_jacobians_agree(robot, mujoco_kinematics):
    for q in random_configurations(robot, 200, seed=2):
        np.testing.assert_allclose(
            robot.state(q).jacobian, mujoco_kinematics.state(q).jacobian, atol=1e-9
        )


@pytest.mark.parametrize("seed", range(5))
def test_tip_jacobian_matches_finite_differences(robot, seed):
    q = random_configurations(robot, 1, seed=10 + seed)[0]
    state = robot.state(q)
    eps = 1e-6
    fd = np.zeros((6, robot.nq))
    for i in range(robot.nq):
        dq = np.zeros(robot.nq)
        dq[i] = eps
        plus, minus = robot.state(q + dq), robot.state(q - dq)
        fd[:3, i] = (plus.position - minus.position) / (2 * eps)
        # Angular velocity in the base frame: log(R- ^T R+) expressed in the base frame.
        fd[3:, i] = minus.rotation @ rotation_log(minus.rotation.T @ plus.rotation) / (2 * eps)
    np.testing.assert_allclose(state.jacobian, fd, atol=1e-7)


def test_zero_pose_stands_straight_up_with_kuka_dimensions(robot):
    flange = robot.flange_pose(np.zeros(7))
    # base->A2 0.36, A2->A4 0.42, A4->A6 0.40, A6->flange 0.126 m
    np.testing.assert_allclose(flange[:3, 3], [0.0, 0.0, 0.36 + 0.42 + 0.40 + 0.126], atol=1e-12)
    np.testing.assert_allclose(flange[:3, :3], np.eye(3), atol=1e-12)


def test_a4_turns_about_minus_y(robot):
    # A positive A4 rotation about -y tips the forearm toward -x (a flipped sign mirrors it).
    q = np.zeros(7)
    q[3] = np.pi / 2
    flange = robot.flange_pose(q)
    assert flange[0, 3] == pytest.approx(-(0.40 + 0.126), abs=1e-12)
    assert flange[2, 3] == pytest.approx(0.36 + 0.42, abs=1e-12)


def test_limits_come_from_the_datasheet(robot):
    np.testing.assert_allclose(
        np.rad2deg(robot.q_upper), [170, 120, 170, 120, 170, 120, 175], atol=1e-9
    )
    np.testing.assert_allclose(np.rad2deg(robot.v_max), [85, 85, 100, 75, 130, 135, 135], atol=1e-9)


def test_tool_file_defines_the_tip(robot, tmp_path):
    tool = load_tool()
    assert tool.blade_length == pytest.approx(0.020)
    assert tool.blade_width == pytest.approx(0.0064)
    assert tool.blade_thickness == pytest.approx(0.001)
    q = robot.cell.home
    tip_in_flange = np.linalg.inv(robot.flange_pose(q)) @ robot.tip_pose(q)
    np.testing.assert_allclose(tip_in_flange, tool.tip_in_flange, atol=1e-12)
    # A calibrated tool file replaces the tip without touching the URDF.
    text = tmp_path / "t.toml"
    src = open(tool.source).read().replace("[0.0, 0.0, 180.0]", "[1.0, -2.0, 181.5]")
    text.write_text(src)
    moved = RobotModel.load(tool=load_tool(text))
    tif = np.linalg.inv(moved.flange_pose(q)) @ moved.tip_pose(q)
    np.testing.assert_allclose(tif[:3, 3], [0.001, -0.002, 0.1815], atol=1e-12)


def test_bad_tool_file_names_the_key(tmp_path):
    src = open(load_tool().source).read().replace("width_mm = 6.4", "width_mm = -6.4")
    path = tmp_path / "bad_tool.toml"
    path.write_text(src)
    with pytest.raises(ConfigError, match=r"bad_tool\.toml.*blade\.width_mm.*-6\.4"):
        load_tool(path)


def test_wrong_configuration_shape_is_refused(robot):
    with pytest.raises(ModelError, match=r"shape \(7,\)"):
        robot.tip_pose(np.zeros(6))
