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

ROBOT = RobotModel.load()
MJ = MujocoKinematics(build_model(ROBOT.cell.mjcf, ROBOT.tool))


def random_configurations(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(ROBOT.q_lower, ROBOT.q_upper, size=(n, ROBOT.nq))


def test_urdf_and_mjcf_give_the_same_tip_pose_over_1000_configurations():
    worst_pos = worst_rot = 0.0
    for q in random_configurations(1000, seed=1):
        a, b = ROBOT.state(q), MJ.state(q)
        worst_pos = max(worst_pos, np.linalg.norm(a.position - b.position))
        worst_rot = max(worst_rot, np.linalg.norm(rotation_log(a.rotation.T @ b.rotation)))
    assert worst_pos <= 1e-9
    assert worst_rot <= 1e-9


def test_urdf_and_mjcf_jacobians_agree():
    for q in random_configurations(200, seed=2):
        np.testing.assert_allclose(ROBOT.state(q).jacobian, MJ.state(q).jacobian, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_tip_jacobian_matches_finite_differences(seed):
    q = random_configurations(1, seed=10 + seed)[0]
    state = ROBOT.state(q)
    eps = 1e-6
    fd = np.zeros((6, ROBOT.nq))
    for i in range(ROBOT.nq):
        dq = np.zeros(ROBOT.nq)
        dq[i] = eps
        plus, minus = ROBOT.state(q + dq), ROBOT.state(q - dq)
        fd[:3, i] = (plus.position - minus.position) / (2 * eps)
        # Angular velocity in the base frame: log(R- ^T R+) expressed in the base frame.
        fd[3:, i] = minus.rotation @ rotation_log(minus.rotation.T @ plus.rotation) / (2 * eps)
    np.testing.assert_allclose(state.jacobian, fd, atol=1e-7)


def test_zero_pose_stands_straight_up_with_kuka_dimensions():
    flange = ROBOT.flange_pose(np.zeros(7))
    # base->A2 0.36, A2->A4 0.42, A4->A6 0.40, A6->flange 0.126 m
    np.testing.assert_allclose(flange[:3, 3], [0.0, 0.0, 0.36 + 0.42 + 0.40 + 0.126], atol=1e-12)
    np.testing.assert_allclose(flange[:3, :3], np.eye(3), atol=1e-12)


def test_a4_turns_about_minus_y():
    # A positive A4 rotation about -y tips the forearm toward -x (a flipped sign mirrors it).
    q = np.zeros(7)
    q[3] = np.pi / 2
    flange = ROBOT.flange_pose(q)
    assert flange[0, 3] == pytest.approx(-(0.40 + 0.126), abs=1e-12)
    assert flange[2, 3] == pytest.approx(0.36 + 0.42, abs=1e-12)


def test_limits_come_from_the_datasheet():
    np.testing.assert_allclose(
        np.rad2deg(ROBOT.q_upper), [170, 120, 170, 120, 170, 120, 175], atol=1e-9
    )
    np.testing.assert_allclose(np.rad2deg(ROBOT.v_max), [85, 85, 100, 75, 130, 135, 135], atol=1e-9)


def test_tool_file_defines_the_tip(tmp_path):
    tool = load_tool()
    assert tool.blade_length == pytest.approx(0.020)
    assert tool.blade_width == pytest.approx(0.0064)
    assert tool.blade_thickness == pytest.approx(0.001)
    q = ROBOT.cell.home
    tip_in_flange = np.linalg.inv(ROBOT.flange_pose(q)) @ ROBOT.tip_pose(q)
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


def test_wrong_configuration_shape_is_refused():
    with pytest.raises(ModelError, match=r"shape \(7,\)"):
        ROBOT.tip_pose(np.zeros(6))
