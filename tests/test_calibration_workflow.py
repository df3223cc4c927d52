"""The calibration workflow on the simulated cell: plan-poses, capture, hand-eye, verify."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest

from usoctl.calibration import capture, io, poses
from usoctl.calibration import handeye as he
from usoctl.calibration.calibration_file import load_cell_calibration, save_cell_calibration
from usoctl.calibration.setup import load_setup
from usoctl.cli import main
from usoctl.drivers.kinematic import KinematicPlant
from usoctl.errors import ConfigError, DataError
from usoctl.model.kinematics import RobotModel
from usoctl.resources import robot_file

SETUP = robot_file("calibration_setup.toml")


@pytest.fixture(scope="module")
def model():
    return RobotModel.load()


def _run(capsys, argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _setup_copy(tmp_path, replace: dict[str, str]) -> str:
    text = SETUP.read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "setup.toml"
    path.write_text(text)
    return str(path)


def _inside_pyramid(p, near, far, near_half, far_half, margin):
    """The volume test written out again (tracker frame, mm): not the library's function."""
    x, y, z = p
    if not near + margin <= z <= far - margin:
        return False
    s = (z - near) / (far - near)
    hw = near_half[0] + s * (far_half[0] - near_half[0])
    hh = near_half[1] + s * (far_half[1] - near_half[1])
    return abs(x) <= hw - margin and abs(y) <= hh - margin


def test_planned_poses_pass_independent_checks(model):
    setup = load_setup()
    plan = poses.plan_poses(model, setup, 12, n_verify=3, seed=3)
    assert plan.q.shape == (12, 7) and plan.verify_q.shape == (3, 7)
    # Independent forward kinematics: a fresh Pinocchio model of the shipped URDF.
    pm = pin.buildModelFromUrdf(str(robot_file("lbr_med14.urdf")))
    data = pm.createData()
    flange = pm.getFrameId("flange")
    lower, upper = pm.lowerPositionLimit, pm.upperPositionLimit
    base_in_tracker = np.linalg.inv(setup.tracker_in_base)
    v = setup.volume
    tip_z = float(model.tool.tip_in_flange[2, 3]) * 1e3
    for q in np.vstack([plan.q, plan.verify_q]):
        assert np.all(q >= lower + np.deg2rad(10.0) - 1e-9)
        assert np.all(q <= upper - np.deg2rad(10.0) + 1e-9)
        pin.framesForwardKinematics(pm, data, q)
        A = data.oMf[flange].homogeneous.copy()
        A[:3, 3] *= 1e3
        M = base_in_tracker @ A @ setup.marker_in_flange
        assert _inside_pyramid(M[:3, 3], v.near_mm, v.far_mm, v.near_half, v.far_half, 50.0)
        to_camera = -M[:3, 3] / np.linalg.norm(M[:3, 3])
        assert np.degrees(np.arccos(M[:3, 2] @ to_camera)) <= 60.0 + 1e-9
        tip = A[:3, 3] + A[:3, 2] * tip_z
        marker = (A @ setup.marker_in_flange)[:3, 3]
        for z in (A[2, 3], tip[2], marker[2]):
            assert z >= 80.0 - 1e-9  # table at z = 0, clearance 80 mm
    # The chosen poses beat random feasible ones on the expected error.
    feas = plan.feasibility
    rnd = np.random.default_rng(0).choice(len(feas.q), 12, replace=False)
    e_rnd = he.expected_error(
        feas.flange_in_base[rnd], setup.marker_in_flange, setup.tracker_in_base
    )
    assert plan.expected.tracker_in_base_trans_mm < e_rnd.tracker_in_base_trans_mm
    assert plan.expected.marker_in_flange_trans_mm < e_rnd.marker_in_flange_trans_mm


def test_too_few_poses_refused(model, tmp_path, capsys):
    with pytest.raises(DataError, match="at least 6"):
        poses.plan_poses(model, load_setup(), 3)
    code, _, err = _run(capsys, ["calibrate", "plan-poses", "--poses", 2, "--out", tmp_path / "p"])
    assert code == 2 and "at least 6" in err and len(err.strip().splitlines()) == 1


def test_a_volume_that_excludes_every_pose_is_refused(tmp_path, capsys):
    vol = robot_file("tracker_volume_polaris.toml").read_text()
    far = tmp_path / "far.toml"
    far.write_text(
        vol.replace("near_mm = 950.0", "near_mm = 5000.0").replace(
            "far_mm = 2400.0", "far_mm = 6000.0"
        )
    )
    argv = ["calibrate", "plan-poses", "--out", tmp_path / "p.csv", "--volume", far]
    code, _, err = _run(capsys, argv)
    assert code == 2, err
    assert "only 0 of 3000 candidate poses are feasible" in err and "(refused: volume 3000)" in err
    assert str(far) in err
    assert not (tmp_path / "p.csv").exists()


def test_setup_and_volume_files_are_strict(tmp_path):
    path = _setup_copy(tmp_path, {"tre_mm = 0.5": "tre_mm = 0.5\ntre_cm = 1"})
    with pytest.raises(ConfigError, match="tre_cm"):
        load_setup(path)
    path = _setup_copy(tmp_path, {"facing_limit_deg = 60.0": "facing_limit_deg = 95.0"})
    with pytest.raises(ConfigError, match="facing_limit_deg"):
        load_setup(path)


def _plan(tmp_path, capsys, n=8, verify=0, seed=0):
    argv = ["calibrate", "plan-poses", "--poses", n, "--out", tmp_path / "plan.csv", "--seed", seed]
    if verify:
        argv += ["--verify", verify, "--verify-out", tmp_path / "vplan.csv"]
    code, out, err = _run(capsys, argv)
    assert code == 0, err
    assert "expected error (propagated noise, RMS)" in out
    return tmp_path / "plan.csv"


def test_capture_stops_on_a_lost_marker_and_resumes(tmp_path, capsys):
    plan = _plan(tmp_path, capsys, n=8)
    out = tmp_path / "poses.csv"
    hidden = _setup_copy(tmp_path, {"hidden_poses = []": "hidden_poses = [4]"})
    code, _, err = _run(capsys, ["calibrate", "capture", plan, "--out", out, "--setup", hidden])
    assert code == 2
    line = err.strip().splitlines()[-1]
    assert "pose 4" in line and "lost the marker" in line and "run the same command again" in line
    first = out.read_text().splitlines()
    assert len([ln for ln in first if ln and not ln.startswith(("#", "pose"))]) == 3
    code, _, err = _run(capsys, ["calibrate", "capture", plan, "--out", out, "--json"])
    assert code == 0, err
    assert "resuming: 3 of 8 poses already in" in err
    assert out.read_text().splitlines()[: len(first)] == first  # the recorded rows kept
    rows = [ln for ln in out.read_text().splitlines() if ln and not ln.startswith(("#", "pose"))]
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 9))
    log = [json.loads(ln) for ln in (tmp_path / "poses.csv.log.jsonl").read_text().splitlines()]
    assert [e["pose"] for e in log if e["event"] == "pose"] == list(range(1, 9))
    assert [e["pose"] for e in log if e["event"] == "lost"] == [4]
    # Once complete, a new run records nothing; another plan's output is refused.
    code, text, _ = _run(capsys, ["calibrate", "capture", plan, "--out", out, "--json"])
    assert code == 0 and json.loads(text)["recorded"] == []
    (tmp_path / "b").mkdir()
    plan_b = _plan(tmp_path / "b", capsys, n=8, seed=5)
    code, _, err = _run(capsys, ["calibrate", "capture", plan_b, "--out", out])
    assert code == 2 and "not recorded from this plan" in err


def test_an_interrupted_capture_resumes(tmp_path, capsys, monkeypatch):
    plan = _plan(tmp_path, capsys, n=6)
    out = tmp_path / "poses.csv"
    real, calls = capture.wait_still, []

    def interrupted(*args, **kwargs):  # Ctrl-C while the third pose settles
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(capture, "wait_still", interrupted)
    code, _, err = _run(capsys, ["calibrate", "capture", plan, "--out", out])
    assert code == 130 and "interrupted; 2 poses are in" in err
    monkeypatch.setattr(capture, "wait_still", real)
    code, text, err = _run(capsys, ["calibrate", "capture", plan, "--out", out, "--json"])
    assert code == 0 and "resuming: 2 of 6 poses" in err
    res = json.loads(text)
    assert res["skipped"] == [1, 2] and res["recorded"] == [3, 4, 5, 6]


def test_capture_refuses_bad_plans(tmp_path, capsys):
    bad = tmp_path / "plan.csv"
    bad.write_text("pose,q1,q2\n1,0,0\n")
    code, _, err = _run(capsys, ["calibrate", "capture", bad, "--out", tmp_path / "o.csv"])
    assert code == 2 and "q1..q7" in err
    bad.write_text("pose,q1,q2,q3,q4,q5,q6,q7\n1,0,35,0,-85,0,60,90\n2,0,35,0,-85,0,119.5,90\n")
    code, _, err = _run(capsys, ["calibrate", "capture", bad, "--out", tmp_path / "o.csv"])
    assert code == 2 and "pose 2: q6 = 119.500 deg is outside the joint limits" in err
    assert not (tmp_path / "o.csv").exists()  # nothing commanded, nothing recorded


def test_plan_capture_calibrate_verify_recovers_the_cell(tmp_path, capsys, model):
    plan = _plan(tmp_path, capsys, n=25, verify=6)
    for name, out in ((plan, "poses.csv"), (tmp_path / "vplan.csv", "verify.csv")):
        code, _, err = _run(capsys, ["calibrate", "capture", name, "--out", tmp_path / out])
        assert code == 0, err
        assert "[1/" in err  # the progress line
    cal = tmp_path / "cell.toml"
    code, _, err = _run(capsys, ["calibrate", "hand-eye", tmp_path / "poses.csv", "--out", cal])
    assert code == 0, err
    truth = capture.SimulatedCell(KinematicPlant(), model, load_setup())
    c = load_cell_calibration(cal)
    assert he.pose_error(c.marker_in_flange, truth.marker_in_flange)[1] < 0.3
    assert he.pose_error(c.tracker_in_base, truth.tracker_in_base)[1] < 0.5
    # Pointer divots at known base positions, the pointer's tip seen by the tracker (0.1 mm).
    rng = np.random.default_rng(4)
    divots = np.array([550.0, 0.0, 150.0]) + rng.uniform(-80, 80, (5, 3))
    T = truth.tracker_in_base
    tip = (divots - T[:3, 3]) @ T[:3, :3] + rng.normal(0.0, 0.1, (5, 3))
    lines = ["label,divot_x,divot_y,divot_z,tip_x,tip_y,tip_z"]
    lines += [
        f"d{i},{','.join(f'{v:.6f}' for v in [*d, *t])}"
        for i, (d, t) in enumerate(zip(divots, tip, strict=True))
    ]
    (tmp_path / "divots.csv").write_text("\n".join(lines) + "\n")
    argv = [
        "calibrate",
        "verify",
        "--calibration",
        cal,
        "--poses",
        tmp_path / "verify.csv",
        "--divots",
        tmp_path / "divots.csv",
        "--json",
    ]
    code, text, err = _run(capsys, argv)
    res = json.loads(text)
    assert code == 0 and res["passed"], (res, err)
    assert (
        res["threshold_mm"] == 0.5
        and len(res["pose_tre_mm"]) == 6
        and len(res["divot_tre_mm"]) == 5
    )
    assert res["rms_pose_tre_mm"] < 0.5 and res["rms_divot_tre_mm"] < 0.5
    # A calibration 1 mm off fails the acceptance (exit 1), the same data.
    off = tmp_path / "off.toml"
    shifted = c.tracker_in_base.copy()
    shifted[:3, 3] += [1.0, 0.0, 0.0]
    save_cell_calibration(type(c)(shifted, c.marker_in_flange, None, created=c.created), off)
    code, text, _ = _run(
        capsys, ["calibrate", "verify", "--calibration", off, "--poses", tmp_path / "verify.csv"]
    )
    assert code == 1 and "FAIL" in text


def test_igtl_marker_source_over_loopback():
    # A TRANSFORM stream on 127.0.0.1 (a one-client server of the test, as PLUS would send):
    # the marker's device is read, another device ignored, a TransformStatus INVALID is a frame
    # without the marker.
    import socket
    import threading
    import time

    import pyigtl

    from usoctl.calibration.tracker_sources import IgtlMarkerSource

    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    T = np.eye(4)
    T[:3, 3] = [10.0, -20.0, 1500.0]

    def message(device, status=None):
        m = pyigtl.TransformMessage(matrix=T, device_name=device)
        if status is not None:
            m.header_version = 2
            m.metadata["TransformStatus"] = status
        return m.pack()

    def serve():
        conn, _ = server.accept()
        with conn:
            conn.sendall(message("OtherToTracker") + message("MarkerToTracker"))
            time.sleep(0.3)
            conn.sendall(message("MarkerToTracker", "INVALID"))
            time.sleep(0.5)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    source = IgtlMarkerSource("MarkerToTracker", "127.0.0.1", port)
    try:
        out = np.zeros((4, 4))
        frames = []
        deadline = time.monotonic() + 3.0
        while len(frames) < 2 and time.monotonic() < deadline:
            if source.poll(out):
                frames.append(out.copy())
            time.sleep(0.01)
    finally:
        source.close()
        server.close()
    assert len(frames) == 2, frames
    assert np.allclose(frames[0], T, atol=1e-3)
    assert np.all(np.isnan(frames[1]))


@pytest.mark.slow  # about 6 s: 6 poses over FRI to the simulated KUKA controller
def test_capture_over_fri_to_the_simulated_controller(tmp_path, model):
    # The capture's FRI path: the FRI client answers usoctl sim-robot (virtual clock, 10 ms),
    # the simulated tracker watches the joints the controller reports.
    from usoctl.drivers.fri import FriDriver
    from usoctl.model.joint_limits import JointLimits
    from usoctl.sim.fri_process import SimRobotProcess

    setup = load_setup()
    plan = poses.plan_poses(model, setup, 6, seed=1)
    capture.write_plan(tmp_path / "plan.csv", plan.q, ["six poses"])
    margin = model.cell.joint_limit_margin
    v_max = model.v_max * model.cell.velocity_scale
    limits = JointLimits(model.q_lower, model.q_upper, margin, v_max)
    driver = FriDriver(limits, host="127.0.0.1", port=0, start_timeout_s=10.0)
    sim = SimRobotProcess(driver.port, ["--clock", "virtual", "--send-period-ms", 10])
    try:
        cell = capture.SimulatedCell(driver, model, setup)
        job = capture.CaptureJob(
            plan=tmp_path / "plan.csv",
            out=tmp_path / "poses.csv",
            setup=setup,
            model=model,
            v_max=v_max,
            dt=0.01,
            limits=(model.q_lower + margin, model.q_upper - margin),
        )
        summary = capture.run_capture(job, cell.robot, cell)
    finally:
        sim.close()
    assert summary.recorded == [1, 2, 3, 4, 5, 6]
    rec = io.read_record(tmp_path / "poses.csv")
    q = np.stack([rec.columns[f"q{i}"] for i in range(1, 8)], axis=1)
    assert np.max(np.abs(q - np.rad2deg(plan.q))) < 0.01  # the controller reached every pose
    r = he.solve_hand_eye(io.flange_poses(rec), io.poses(rec, "tool_"))
    assert he.pose_error(r.marker_in_flange, cell.marker_in_flange)[1] < 0.3
    assert he.pose_error(r.tracker_in_base, cell.tracker_in_base)[1] < 0.5


def test_collision_check_catches_table_self_and_line_of_sight():
    setup = load_setup()  # table z = 0, clearance 80 mm, self clearance 110 mm
    camera = np.array([0.0, -2000.0, 800.0])
    up = np.array([[0, 0, 157], [0, 0, 360], [0, 0, 780], [0, 0, 1180], [0, 0, 1306], [0, 0, 1486]])
    marker = np.array([0.0, -120.0, 1300.0])
    assert poses.collision_reason(up.astype(float), marker, camera, setup) is None
    # The tool down through the table plane.
    down = up.astype(float).copy()
    down[4:, :] = [[0, 400, 1100], [0, 400, 60]]
    down[3] = [0, 300, 1150]
    assert poses.collision_reason(down, np.array([0, 300, 900.0]), camera, setup) == "table"
    # The forearm folded back along the upper arm (elbow angle ~0): self.
    folded = np.array(
        [[0, 0, 157], [0, 0, 360], [0, 0, 780], [60, 0, 380], [60, 120, 300], [60, 300, 300]],
        dtype=float,
    )
    assert poses.collision_reason(folded, np.array([60, 200, 400.0]), camera, setup) == "self"
    # The marker behind the arm as the camera sees it.
    hidden = np.array([0.0, 150.0, 700.0])
    assert poses.collision_reason(up.astype(float), hidden, camera, setup) == "line_of_sight"
