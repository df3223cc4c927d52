"""Compliance identification: the MAP fit, the simulated routine and ``usoctl identify``."""

from __future__ import annotations

import numpy as np
import pytest
from fuzzing import NUMBERS, TEXT, cli, fuzz_settings, stop_after_checks
from hypothesis import given
from hypothesis import strategies as st

from usoctl.calibration.compliance import (
    MIN_SAMPLES,
    cartesian_compliance,
    fit_compliance,
)
from usoctl.calibration.compliance_routine import (
    DEFAULT_OFFSETS_DEG,
    Surface,
    approach_targets,
    cut_targets,
    identification_poses,
    identify_compliance,
    pair_loads,
    pose_for_tip,
)
from usoctl.cli import main
from usoctl.errors import ConfigError, IdentificationError
from usoctl.estimation.compensation import DeflectionCompensator
from usoctl.sim.bench_cell import (
    load_bench_cell,
    resolve_bench_cell,
    with_compensation_stiffness,
)
from usoctl.sim.elastic_plant import true_stiffness
from usoctl.sim.identification_rig import SimulatedRig

K0 = np.array([1.0e4, 1.0e4, 1.0e4, 1.0e4, 5.0e3, 5.0e3, 5.0e3])


def synthetic(rng, c, n_samples=12, noise=0.0, unexcited=()):
    """Random lever arms (J ~ 0.5 m), random tip forces (~10 N), exact d = -J diag(tau) c."""
    J = rng.normal(scale=0.5, size=(n_samples, 3, 7))
    J[:, :, list(unexcited)] = 0.0
    f = rng.normal(scale=10.0, size=(n_samples, 3))
    tau = -np.einsum("nai,na->ni", J, f)
    d = -np.einsum("nai,ni->na", J, tau * c)
    return J, tau, d + rng.normal(scale=noise, size=d.shape) if noise else d


# -- the fit ----------------------------------------------------------------------------------


def test_exact_samples_recover_the_compliance():
    rng = np.random.default_rng(1)
    c_true = (1.0 / K0) * rng.uniform(0.6, 1.6, 7)
    J, tau, d = synthetic(rng, c_true)
    fit = fit_compliance(J, tau, d, 1e-9, K0, 0.4)
    np.testing.assert_allclose(fit.compliance, c_true, rtol=1e-6)
    np.testing.assert_allclose(fit.stiffness, 1.0 / c_true, rtol=1e-6)
    assert fit.well_identified.all() and not fit.at_bound.any()
    assert fit.residual_rms < 1e-9 and fit.samples == 12
    Jc = J[0]
    np.testing.assert_allclose(fit.cartesian_compliance(Jc), (Jc * c_true) @ Jc.T, rtol=1e-6)


def test_an_unexcited_joint_stays_at_the_prior():
    rng = np.random.default_rng(2)
    c_true = (1.0 / K0) * rng.uniform(0.6, 1.6, 7)
    J, tau, d = synthetic(rng, c_true, unexcited=(6,))
    fit = fit_compliance(J, tau, d, 1e-6, K0, 0.4)
    assert fit.stiffness[6] == pytest.approx(K0[6], rel=1e-9)
    assert fit.compliance_std[6] == pytest.approx(0.4 / K0[6], rel=1e-6)
    assert not fit.well_identified[6] and fit.well_identified[:6].all()
    np.testing.assert_allclose(fit.compliance[:6], c_true[:6], rtol=1e-3)


def test_the_posterior_std_is_honest_over_seeded_draws():
    # Truth drawn from the prior, tracker-like noise: the errors over their posterior std must
    # look standard normal (RMS ~1, nothing beyond ~4.5 in 7 x 200 draws).
    rng = np.random.default_rng(3)
    frac, noise = 0.3, 5e-5
    z = []
    for _ in range(200):
        c_true = (1.0 / K0) * np.maximum(1.0 + frac * rng.normal(size=7), 0.05)
        J, tau, d = synthetic(rng, c_true, n_samples=4, noise=noise)
        fit = fit_compliance(J, tau, d, noise, K0, frac)
        if fit.at_bound.any():
            continue
        z.append((fit.compliance - c_true) / fit.compliance_std)
    z = np.array(z)
    assert len(z) > 190
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.85 < rms < 1.15, rms
    assert np.mean(np.abs(z) < 3.0) > 0.99
    assert np.max(np.abs(z)) < 4.5


def test_a_residual_above_the_stated_noise_widens_the_std():
    rng = np.random.default_rng(4)
    c_true = 1.0 / K0
    J, tau, d = synthetic(rng, c_true, noise=1e-4)
    honest = fit_compliance(J, tau, d, 1e-4, K0, 0.4)
    claimed = fit_compliance(J, tau, d, 1e-5, K0, 0.4)  # claims 10x less noise than there is
    assert claimed.chi2_per_dof > 20.0
    assert np.all(claimed.compliance_std > 0.5 * honest.compliance_std)


def _good():
    rng = np.random.default_rng(5)
    return synthetic(rng, 1.0 / K0, n_samples=4)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.update(J=a["J"][:, :2]), "jacobians has shape"),
        (lambda a: a.update(tau=a["tau"][:, :6]), "torques has shape"),
        (lambda a: a.update(d=a["d"][:3]), "displacements has shape"),
        (lambda a: a["d"].__setitem__((1, 2), np.nan), r"displacements\[1, 2\] is nan"),
        (lambda a: a["tau"].__setitem__((0, 0), np.inf), r"torques\[0, 0\] is inf"),
        (
            lambda a: a.update(J=a["J"][:2], tau=a["tau"][:2], d=a["d"][:2]),
            f"2 samples; need at least {MIN_SAMPLES}",
        ),
        (lambda a: a.update(tau=np.zeros_like(a["tau"])), "every torque is zero"),
        (lambda a: a.update(noise=0.0), "noise of sample 0 axis 0 is 0.0 m"),
        (lambda a: a.update(noise=np.ones(7)), r"noise has shape \(7,\)"),
        (lambda a: a.update(k0=-K0), r"nominal_stiffness\[0\] = -10000"),
        (lambda a: a.update(frac=0.0), r"prior_fraction 0.0; allowed: \(0, 10\]"),
        (lambda a: a.update(J="abc"), "jacobians must be numbers"),
    ],
)
def test_bad_input_is_refused_naming_the_value(change, message):
    J, tau, d = _good()
    a = {"J": J, "tau": tau, "d": d, "noise": 1e-5, "k0": K0.copy(), "frac": 0.4}
    change(a)
    with pytest.raises(IdentificationError, match=message):
        fit_compliance(a["J"], a["tau"], a["d"], a["noise"], a["k0"], a["frac"])


# -- the routine on the simulated cell --------------------------------------------------------


@pytest.fixture(scope="module")
def stress():
    return resolve_bench_cell("stress")


def _cut_pose(robot, cell, plan):
    """The blade tip at the line start at the target depth, the home orientation."""
    return pose_for_tip(robot, cell.home, cut_targets(plan)[0], robot.state(cell.home).rotation)


def _poses(robot, cell, plan, offsets):
    return identification_poses(
        robot, cell.home, approach_targets(plan), offsets, Surface.of_plan(plan)
    )


def test_poses_above_the_line_with_the_home_orientation_and_clear_of_the_bone(
    robot, cell, default_plan
):
    surface = Surface.of_plan(default_plan)
    poses = _poses(robot, cell, default_plan, DEFAULT_OFFSETS_DEG)
    assert poses.shape == (10, 7)
    home_R = robot.state(cell.home).rotation
    for q, p in (
        (poses[0], approach_targets(default_plan)[0]),
        (poses[5], approach_targets(default_plan)[1]),
    ):
        st = robot.state(q)
        np.testing.assert_allclose(st.position, p, atol=1e-7)
        np.testing.assert_allclose(st.rotation, home_R, atol=1e-7)
        assert surface.height(st.position) == pytest.approx(default_plan.approach_height)
    # Each offset is one joint by 4 deg, the way that keeps the tip above half the approach
    # height (A2 forward would take it 40 mm down into the bone: it goes back instead).
    for k, (j, off) in enumerate(DEFAULT_OFFSETS_DEG, start=1):
        step = np.rad2deg(poses[k] - poses[0])
        assert abs(step[j]) == pytest.approx(abs(off)) and np.count_nonzero(step) == 1
        assert surface.height(robot.state(poses[k]).position) >= surface.min_height
    forward = poses[0].copy()
    forward[1] += np.deg2rad(4.0)
    assert surface.height(robot.state(forward).position) < 0.0
    loads = pair_loads(10.0)
    np.testing.assert_array_equal(loads[0] + loads[1], 0.0)
    assert np.all(np.abs(loads).sum(axis=1) == 10.0)


def test_poses_into_the_bone_are_refused_before_motion(robot, cell, default_plan):
    surface = Surface.of_plan(default_plan)
    with pytest.raises(
        IdentificationError, match=r"is -4\.0 mm above the surface; allowed: >= 5\.0 mm"
    ):
        identification_poses(robot, cell.home, cut_targets(default_plan), (), surface)
    # Both ends 10 mm above, 500 mm apart: the joint-space path between them sags to 9.81 mm.
    strict = Surface(surface.point, surface.normal, 9.9e-3)
    ends = [np.array([0.55, -0.25, 0.16]), np.array([0.55, 0.25, 0.16])]
    with pytest.raises(
        IdentificationError,
        match=r"move to identification pose 1 passes 9\.81 mm above the surface; allowed: >= 9\.90",
    ):
        identification_poses(robot, cell.home, ends, (), strict)
    lenient = Surface(surface.point, surface.normal, 9.7e-3)
    assert identification_poses(robot, cell.home, ends, (), lenient).shape == (2, 7)


def _relative_error(C, C_true):
    return float(np.linalg.norm(C - C_true) / np.linalg.norm(C_true))


@pytest.fixture(scope="module")
def quick_stress(robot, default_plan, stress):
    """The quick routine (the 2 poses above the line, 1 s windows) on the stress cell, seed 0,
    and the cut pose."""
    poses = _poses(robot, stress.cell, default_plan, ())
    rig = SimulatedRig(stress, 0, robot)
    run = identify_compliance(rig, robot, poses, stress.joints.stiffness, 0.4, window=1.0)
    return rig, run, _cut_pose(robot, stress.cell, default_plan)


def test_the_quick_routine_identifies_the_cut_pose_compliance_of_the_stress_cell(
    robot, stress, quick_stress
):
    # Physics of the bound: a load pair (+-10 N) moves the tip by 20 N x ~0.1 mm/N = 2 mm; the
    # tracker's noise over a 1 s window at 20 Hz is 0.15 mm / sqrt(20) per window, 0.047 mm
    # per pair (2.4 %); 3 pairs per pose at 2 poses: ~2-3 % per entry of J C J^T (the
    # posterior says the same). Systematic errors are far smaller: registration rotation
    # 0.15 deg (0.3 %), Jacobian at the commanded, not the deflected pose (|dq| ~ 1e-3 rad).
    # The cut pose is 14 mm below the poses: its compliance differs from theirs by ~0.1 %.
    # 10 % is > 3 sigma; the nominal stiffness is 16 % off for this seed.
    rig, run, cut_pose = quick_stress
    np.testing.assert_array_equal(rig.true_stiffness, true_stiffness(stress, 0))
    J = robot.state(cut_pose).jacobian[:3]
    C_true = cartesian_compliance(J, 1.0 / rig.true_stiffness)
    C_id = run.fit.cartesian_compliance(J)
    C_nom = cartesian_compliance(J, 1.0 / stress.joints.stiffness)
    assert _relative_error(C_id, C_true) < 0.10
    assert _relative_error(C_nom, C_true) > 0.10  # the nominal one would fail the same bound
    # Honest: every entry within 4 of its posterior std.
    assert np.all(np.abs(C_id - C_true) < 4.0 * run.fit.cartesian_compliance_std(J))
    assert 0.3 < run.fit.chi2_per_dof < 3.0
    assert run.fit.samples == 6 and run.torques.shape == (6, 7)


def test_the_compensator_with_the_identified_stiffness_predicts_the_true_deflection(
    robot, stress, quick_stress
):
    # The end use: DeflectionCompensator's estimate from the plant's torques under a cutting-
    # like blade force (along the line against the feed, pushed out along the normal: the
    # stress cell's ~8 N), against the true deflection at the cut pose. Its error is the
    # Cartesian compliance's times the force: < 10 % as above (measured 0.4 %), the nominal
    # one's 19 %.
    rig, run, q = quick_stress
    rig.move_to(q)
    rig.apply_load(np.zeros(3))
    rig.hold(3.0)  # the stress cell's joints ring for seconds (damping ratio 0.02)
    unloaded = rig.plant.true_tip()[:3, 3].copy()
    rig.apply_load(np.array([0.0, -8.0, 4.0]))
    rig.hold(3.0)
    deflection = rig.plant.true_tip()[:3, 3] - unloaded
    tau = np.zeros(7)
    rig.plant.external_torque(tau)
    state = robot.state(q)

    def estimate(k):
        comp = DeflectionCompensator(robot, k, max_deflection=1.0)
        return comp.estimate(state, tau).copy()

    err_id = np.linalg.norm(estimate(run.fit.stiffness) - deflection)
    err_nom = np.linalg.norm(estimate(stress.joints.stiffness) - deflection)
    size = np.linalg.norm(deflection)
    assert size > 0.5e-3  # ~1 mm: a real load
    assert err_id < 0.10 * size
    assert err_nom > 0.10 * size
    assert err_id < 0.5 * err_nom


def test_a_window_with_too_few_tracker_samples_is_refused(stress, quick_stress):
    rig, _, _ = quick_stress
    with pytest.raises(IdentificationError, match=r"tracker samples in a 0.05 s window at 20 Hz"):
        rig.measure(0.05)  # at most one sample of the 20 Hz tracker


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_full_routine_on_the_stress_cell_within_its_posterior(
    robot, default_plan, stress, seed
):
    # 10 poses, 30 load pairs: ~0.8 % per entry (posterior); 3 % is > 3 sigma.
    poses = _poses(robot, stress.cell, default_plan, DEFAULT_OFFSETS_DEG)
    rig = SimulatedRig(stress, seed, robot)
    run = identify_compliance(rig, robot, poses, stress.joints.stiffness, 0.4)
    fit = run.fit
    J = robot.state(_cut_pose(robot, stress.cell, default_plan)).jacobian[:3]
    C_true = cartesian_compliance(J, 1.0 / rig.true_stiffness)
    assert _relative_error(fit.cartesian_compliance(J), C_true) < 0.03
    z = (fit.compliance - 1.0 / rig.true_stiffness) / fit.compliance_std
    assert np.all(np.abs(z) < 4.0), z
    assert fit.well_identified[[1, 3, 5]].all()  # A2, A4, A6: the tip load's main lever arms


# -- the bench cell file and the command line ------------------------------------------------


def test_the_compensation_stiffness_is_read_strictly(tmp_path):
    bench = resolve_bench_cell("default")
    np.testing.assert_array_equal(bench.compensation_stiffness, bench.joints.stiffness)
    assert "stiffness_nm_rad" not in bench.to_dict()["compensation"]
    k = bench.joints.stiffness * 1.1
    text = with_compensation_stiffness(bench, k, ["Identified by usoctl identify (test)"], tmp_path)
    # Twice: the earlier key and its comment are replaced, not repeated.
    path = tmp_path / "a.toml"
    path.write_text(text)
    again = with_compensation_stiffness(
        load_bench_cell(path), k * 1.1, ["Identified by usoctl identify (2)"], tmp_path
    )
    keys = [line for line in again.splitlines() if line.startswith("stiffness_nm_rad")]
    assert len(keys) == 2  # [joints] and [compensation]
    assert "(test)" not in again
    path.write_text(again)
    read = load_bench_cell(path)
    np.testing.assert_allclose(read.compensation_stiffness, k * 1.1, rtol=1e-5)
    np.testing.assert_array_equal(read.joints.stiffness, bench.joints.stiffness)
    assert (
        read.to_dict()["compensation"]["stiffness_nm_rad"] == read.compensation.stiffness.tolist()
    )
    for bad, message in (
        ("stiffness_nm_rad = [1.0, 2.0]", "expected a list of 7 numbers"),
        ("stiffness_nm_rad = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -7.0]", "each must be in"),
        ("stiffness_nm_deg = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]", "wrong unit"),
    ):
        path.write_text(text.replace(text.splitlines()[-1], bad))
        with pytest.raises(ConfigError, match=message):
            load_bench_cell(path)


def test_identify_writes_a_cell_file_with_the_identified_stiffness(tmp_path, capsys):
    out = tmp_path / "identified.toml"
    code = main(
        [
            "identify",
            "--bench-cell",
            "stress",
            "--seed",
            "1",
            "--quick",
            "--window",
            "0.5",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    printed = capsys.readouterr()
    assert "60/60" not in printed.err and "12/12 measurements" in printed.err
    bench = load_bench_cell(out)
    k = bench.compensation_stiffness
    assert bench.compensation.stiffness is not None
    stress = resolve_bench_cell("stress")
    np.testing.assert_array_equal(bench.joints.stiffness, stress.joints.stiffness)
    # The printed table: per joint nominal, identified (the file's values), std, true.
    rows = [line.split() for line in printed.out.splitlines() if line.startswith("A")]
    assert [r[0] for r in rows] == [f"A{j}" for j in range(1, 8)]
    np.testing.assert_allclose([float(r[2]) for r in rows], k, atol=0.51)
    np.testing.assert_allclose([float(r[5]) for r in rows], true_stiffness(stress, 1), atol=0.51)
    assert "Cartesian compliance J C J^T at the cut pose" in printed.out
    assert "# Identified by usoctl identify" in out.read_text()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seed", "-1"], "--seed: '-1': allowed: 0 to"),
        (["--load", "100"], "--load: '100': allowed: 0.5 to 40 N"),
        (["--bench-cell", "nosuch"], "bench cell 'nosuch' is neither one of"),
        (["--out", "/nonexistent/dir/x.toml"], "the folder '/nonexistent/dir' does not exist"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, message, tmp_path, capsys):
    args = ["identify", "--out", str(tmp_path / "x.toml"), *argv]
    try:
        code = main(args)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "x.toml").exists()


#: Words a numeric option meets: random text, odd numerals, numbers (also negative).
WORDS = st.one_of(
    TEXT,
    NUMBERS.filter(lambda v: not isinstance(v, str)).map(repr),
    st.sampled_from(["-1", "0", "1e400", "nan", "inf", "0.05", "5", "41", "2**32", " 5", "--"]),
)
FLAGS = ["--seed", "--load", "--window", "--prior-spread"]


@fuzz_settings(30)
@given(
    argv=st.lists(st.tuples(st.sampled_from(FLAGS), WORDS), min_size=1, max_size=3).map(
        lambda pairs: [f"{flag}={value}" for flag, value in pairs]
    )
)
def test_identify_numeric_options_are_checked_before_any_motion(tmp_path_factory, capsys, argv):
    out = tmp_path_factory.mktemp("fuzz") / "x.toml"
    with stop_after_checks("usoctl.calibration.compliance_routine:identification_poses"):
        code, _, err = cli(capsys, ["identify", "--out", out, *argv])
    assert code in (2, "accepted"), err


def test_poses_outside_the_joint_limits_are_refused(robot, cell, default_plan):
    # A4 at the home pose is -85 deg; an offset of -40 deg puts it past -120 + 2 deg.
    with pytest.raises(IdentificationError, match=r"A4 at -1\d\d\.\d deg, outside its limits"):
        identification_poses(robot, cell.home, cut_targets(default_plan), ((3, -40.0),))
    with pytest.raises(IdentificationError, match="joint index 7"):
        identification_poses(robot, cell.home, cut_targets(default_plan), ((7, 1.0),))
    with pytest.raises(IdentificationError, match="no joint pose puts the tip at"):
        identification_poses(robot, cell.home, [np.array([3.0, 0.0, 0.0])], ())


def test_the_command_defaults_are_the_routines_and_load_nothing_heavy():
    import subprocess
    import sys

    from usoctl.calibration.compliance_routine import DEFAULT_LOAD_N, DEFAULT_WINDOW_S
    from usoctl.cli import build_parser

    args = build_parser(("identify",)).parse_args(["identify", "--out", "x.toml"])
    assert (args.load, args.window, args.seed, args.bench_cell) == (
        DEFAULT_LOAD_N,
        DEFAULT_WINDOW_S,
        0,
        "default",
    )
    code = (
        "import sys; from usoctl.cli import build_parser; build_parser(('identify',)); "
        "print('pinocchio' in sys.modules, 'mujoco' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
