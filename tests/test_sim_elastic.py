"""Elastic-joint plant of the bench (usoctl.sim.elastic_plant)."""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.errors import ConfigError
from usoctl.model.kinematics import RobotModel
from usoctl.model.tool import load_tool
from usoctl.sim import load_bench_cell, resolve_bench_cell
from usoctl.sim.elastic_plant import ElasticPlant, true_stiffness


@pytest.fixture(scope="module")
def bench():
    return resolve_bench_cell("default")


@pytest.fixture(scope="module")
def robot(bench):
    return RobotModel.load(bench.cell, load_tool(bench.cell.tool))


def test_cell_files_load_and_refuse_unknown_keys(tmp_path, bench):
    stress = resolve_bench_cell("stress")
    assert bench.fri.period == pytest.approx(5e-3) and bench.fri.delay_cycles == 1
    assert stress.fri.delay_cycles == 3 and stress.fri.jitter == pytest.approx(1e-3)
    np.testing.assert_allclose(stress.servo.kp, bench.servo.kp / 2)
    np.testing.assert_allclose(stress.joints.stiffness, bench.joints.stiffness / 2)
    text = open(bench.source).read().replace("[tool]\n", "[tool]\nmass_lb = 2\n")
    (tmp_path / "cell.toml").write_text(open(bench.cell.source).read())
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('base_cell = "cell.toml"', f'base_cell = "{bench.cell.source}"'))
    with pytest.raises(Exception, match="mass_lb"):
        load_bench_cell(bad)
    assert stress.compensation.release_time == pytest.approx(0.02)
    assert bench.compensation.release_time is None
    slow = text.replace("mass_lb = 2\n", "").replace(
        "filter_ms = 20.0\n", "filter_ms = 20.0\nrelease_ms = 30.0\n"
    )
    bad.write_text(slow.replace('base_cell = "cell.toml"', f'base_cell = "{bench.cell.source}"'))
    with pytest.raises(ConfigError, match="release_ms"):
        load_bench_cell(bad)


def test_true_stiffness_is_seeded_within_the_spread(bench):
    k1, k2 = true_stiffness(bench, 1), true_stiffness(bench, 2)
    assert np.array_equal(k1, true_stiffness(bench, 1)) and not np.allclose(k1, k2)
    ratio = k1 / bench.joints.stiffness
    assert np.all(np.abs(ratio - 1.0) <= bench.joints.stiffness_spread)


def test_at_rest_the_link_sits_at_the_command(bench, robot):
    plant = ElasticPlant(bench, robot.tool, None, seed=3)
    q0 = bench.cell.home
    np.testing.assert_allclose(plant.start(q0), q0, atol=1e-12)
    for _ in range(100):
        plant.command(q0, bench.fri.period)
    np.testing.assert_allclose(plant.link_positions(), q0, atol=1e-9)
    np.testing.assert_allclose(plant.true_tip()[:3, 3], robot.tip_pose(q0)[:3, 3], atol=1e-9)
    tau = np.zeros(7)
    assert plant.external_torque(tau)
    np.testing.assert_allclose(tau, 0.0, atol=1e-6)


def test_static_tip_force_gives_the_predicted_deflection(bench, robot):
    plant = ElasticPlant(bench, robot.tool, None, seed=4)
    q0 = bench.cell.home
    plant.start(q0)
    F = np.array([3.0, -2.0, 4.0])
    plant.extra_force[:] = F
    for _ in range(600):  # 3 s: the 5 % damped modes settle
        plant.command(q0, bench.fri.period)
    state = robot.state(q0)
    J = state.jacobian[:3]
    predicted = J @ ((J.T @ F) / plant.k)  # Cartesian compliance with the TRUE stiffness
    deflection = plant.true_tip()[:3, 3] - state.position
    assert np.linalg.norm(predicted) > 1e-4  # a tenth of a millimetre or more
    np.testing.assert_allclose(deflection, predicted, atol=0.01 * np.linalg.norm(predicted))
    # The motor side (what the robot reports) does not see it; the torques do: -J^T F.
    np.testing.assert_allclose(plant.measured(np.zeros(7)), q0, atol=1e-9)
    tau = np.zeros(7)
    plant.external_torque(tau)
    np.testing.assert_allclose(tau, -J.T @ F, atol=0.01 * np.abs(J.T @ F).max())


def test_command_delay_in_cycles(bench, robot):
    plant = ElasticPlant(bench, robot.tool, None, seed=5)
    q0 = bench.cell.home
    plant.start(q0)
    q1 = q0.copy()
    q1[0] += 1e-3
    plant.command(q1, bench.fri.period)  # 1 cycle of delay: nothing moves in this cycle
    np.testing.assert_allclose(plant.measured(np.zeros(7)), q0, atol=1e-12)
    plant.command(q1, bench.fri.period)
    assert plant.measured(np.zeros(7))[0] > q0[0] + 1e-6


def _cut_through_phantom(bench, robot, compiled: bool):
    """200 FRI cycles (1 s) of a tip moving 4 mm along x, 2-3 mm deep in the phantom (cutting
    force with noise, and in the stress cell density patches, spikes and jitter), plus a
    constant extra force: the plant's history, its reports and its MuJoCo state."""
    q0 = bench.cell.home
    frame = robot.tip_pose(q0).copy()
    frame[:3, 3] += 2e-3 * frame[:3, 2]  # the surface 2 mm above the tip: 2 mm deep
    plant = ElasticPlant(bench, robot.tool, frame, seed=7, compiled=compiled)
    assert (plant._compiled is not None) == compiled
    plant.start(q0)
    plant.extra_force[:] = (0.0, 0.5, 0.0)
    state = robot.state(q0)
    J = state.jacobian
    step = np.linalg.lstsq(J, np.r_[4e-3 * frame[:3, 0] - 1e-3 * frame[:3, 2], 0, 0, 0])[0]
    measured, tau = [], []
    for i in range(200):
        plant.command(q0 + step * min(1.0, i / 150), bench.fri.period)
        measured.append(plant.measured(np.zeros(7)))
        t = np.zeros(7)
        plant.external_torque(t)
        tau.append(t)
    return plant.history(), np.array(measured), np.array(tau), plant.data.qvel.copy()


@pytest.mark.parametrize("cell", ["default", "stress"])
def test_the_compiled_substeps_reproduce_the_python_loop(cell, robot):
    """The compiled loop runs the same steps: tip, force, reports within 1e-9 of the Python
    loop's (measured: about 1e-14 m; only the order of floating-point sums differs)."""
    bench = resolve_bench_cell(cell)
    ref = _cut_through_phantom(bench, robot, compiled=False)
    new = _cut_through_phantom(bench, robot, compiled=True)
    assert np.linalg.norm(ref[0]["force"], axis=1).max() > 0.5  # the phantom pushes back
    span = np.ptp(ref[0]["tip"], axis=0).max()
    assert span > 3e-3  # the tip moved millimetres
    np.testing.assert_array_equal(new[0]["t"], ref[0]["t"])
    np.testing.assert_allclose(new[0]["tip"], ref[0]["tip"], rtol=0, atol=1e-9)  # [m]
    np.testing.assert_allclose(new[0]["rot"], ref[0]["rot"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(new[0]["force"], ref[0]["force"], rtol=0, atol=1e-6)  # [N]
    np.testing.assert_allclose(new[1], ref[1], rtol=0, atol=1e-9)  # [rad]
    np.testing.assert_allclose(new[2], ref[2], rtol=0, atol=1e-4)  # [Nm]
    np.testing.assert_allclose(new[3], ref[3], rtol=0, atol=1e-7)  # [rad/s]


def test_a_curved_path_keeps_the_python_loop(bench, robot):
    from usoctl.plan import load_plan

    plan = load_plan("constraints/sacral_s_curve.toml")
    plant = ElasticPlant(bench, robot.tool, plan.plan_frame, path=plan.path, seed=1)
    assert plant._compiled is None


def test_the_springs_torque_gives_the_deflection_as_it_is_the_external_torque_as_it_will_be(
    robot,
):
    """A tip force step on the stress cell's lightly damped joints: while the links ring, the
    deflection from the springs' torque (``deflecting_torque``) is the true one within 2 %, the
    one from the external torque (the static deflection the force will cause) is off by tens
    of percent while the ring lasts (2 % damping: seconds)."""
    bench = resolve_bench_cell("stress")
    plant = ElasticPlant(bench, robot.tool, None, seed=5)
    q0 = bench.cell.home
    plant.start(q0)
    state = robot.state(q0)
    J = state.jacobian[:3]
    plant.extra_force[:] = (6.0, -3.0, 8.0)
    tau_d, tau_ext, q_meas = np.zeros(7), np.zeros(7), np.zeros(7)
    dynamic, static = [], []
    for _ in range(400):  # 2 s
        plant.command(q0, bench.fri.period)
        plant.measured(q_meas)
        true = plant.true_tip()[:3, 3] - robot.tip_pose(q_meas)[:3, 3]
        assert plant.deflecting_torque(tau_d) and plant.external_torque(tau_ext)
        scale = np.linalg.norm(true)
        dynamic.append(np.linalg.norm(J @ (-tau_d / plant.k) - true) / scale)
        static.append(np.linalg.norm(J @ (-tau_ext / plant.k) - true) / scale)
    assert max(dynamic[2:]) < 0.02
    assert max(static[2:40]) > 0.2  # the first 0.2 s: the links still ring
    assert np.mean(static[-100:]) < 0.5 * np.mean(static[2:40])  # the ring decays
