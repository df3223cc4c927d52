"""CLI round trips on temporary CSVs: calibrate hand-eye / pivot / tip, register."""

from __future__ import annotations

import json

import numpy as np

from usoctl.calibration import handeye as he
from usoctl.calibration import io, pivot
from usoctl.calibration.calibration_file import (
    CellCalibration,
    load_cell_calibration,
    save_cell_calibration,
)
from usoctl.cli import main

POSE = ("x", "y", "z", "qw", "qx", "qy", "qz")


def _pose_cols(T):
    q = np.array([io.rot_to_quat(R) for R in T[:, :3, :3]])
    return np.hstack([T[:, :3, 3], q])


def _write_csv(path, header, rows):
    lines = [",".join(header)] + [",".join(f"{v:.10f}" for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")


def _run(capsys, argv):
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_hand_eye_cli_round_trip(tmp_path, capsys):
    d = he.simulate_hand_eye(15, np.random.default_rng(0), noise_trans_mm=0.07, noise_rot_deg=0.06)
    M = d["marker_in_tracker"].copy()
    M[9, :3, 3] += [5.0, 0.0, 0.0]
    header = [f"ee_{c}" for c in POSE] + [f"tool_{c}" for c in POSE]
    csv = tmp_path / "poses.csv"
    _write_csv(csv, header, np.hstack([_pose_cols(d["flange_in_base"]), _pose_cols(M)]))
    out = tmp_path / "cell.toml"
    code, text, err = _run(capsys, ["calibrate", "hand-eye", str(csv), "--json", "--out", str(out)])
    assert code == 0, err
    res = json.loads(text)
    assert res["outlier_rows"] == [10] and res["n_used"] == 14 and res["n_poses"] == 15
    assert len(res["residual_trans_mm"]) == 15
    cal = load_cell_calibration(out)
    assert np.allclose(cal.tracker_in_base, res["tracker_in_base"], atol=1e-9)
    assert he.pose_error(cal.tracker_in_base, d["tracker_in_base"])[1] < 3.0
    assert he.pose_error(cal.marker_in_flange, d["marker_in_flange"])[1] < 0.5
    assert cal.inputs["poses.csv"].startswith("sha256:")


def test_hand_eye_cli_reports_bad_quaternion(tmp_path, capsys):
    csv = tmp_path / "poses.csv"
    header = [f"ee_{c}" for c in POSE] + [f"tool_{c}" for c in POSE]
    _write_csv(csv, header, [[0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 2, 0, 0, 0]])
    code, _, err = _run(capsys, ["calibrate", "hand-eye", str(csv)])
    assert code == 2 and "row 1 (line 2): non-unit quaternion" in err


def test_hand_eye_from_joint_angles(tmp_path, capsys):
    from usoctl.model.kinematics import RobotModel

    model = RobotModel.load()
    rng = np.random.default_rng(1)
    home = np.deg2rad([0.0, 35.0, 0.0, -85.0, 0.0, 60.0, 0.0])
    Q = home + np.deg2rad(rng.uniform(-20, 20, (12, 7)))
    A = np.array([model.flange_pose(q) for q in Q])
    A[:, :3, 3] *= 1e3
    X, T = he.random_pose(rng, 100.0), he.random_pose(rng, 2000.0)
    M = he.inverse(T) @ A @ X
    csv = tmp_path / "joints.csv"
    header = [f"q{i}" for i in range(1, 8)] + [f"tool_{c}" for c in POSE]
    _write_csv(csv, header, np.hstack([np.rad2deg(Q), _pose_cols(M)]))
    code, text, err = _run(capsys, ["calibrate", "hand-eye", str(csv), "--json"])
    assert code == 0, err
    res = json.loads(text)
    assert np.allclose(res["marker_in_flange"], X, atol=1e-6)
    assert np.allclose(res["tracker_in_base"], T, atol=1e-5)


def test_pivot_cli(tmp_path, capsys):
    d = pivot.simulate_pivot(30, np.random.default_rng(2), noise_trans_mm=0.07, noise_rot_deg=0.06)
    csv = tmp_path / "pivot.csv"
    _write_csv(csv, POSE, _pose_cols(d["marker_in_tracker"]))
    out = tmp_path / "cell.toml"
    code, text, err = _run(capsys, ["calibrate", "pivot", str(csv), "--json", "--out", str(out)])
    assert code == 0, err
    res = json.loads(text)
    assert np.linalg.norm(np.array(res["tip_in_marker_mm"]) - d["tip_in_marker_mm"]) < 0.3
    assert res["rmse_mm"] < 1.0
    assert np.allclose(load_cell_calibration(out).tip_in_marker_mm, res["tip_in_marker_mm"])
    _write_csv(csv, POSE, _pose_cols(d["marker_in_tracker"][:5]))
    code, _, err = _run(capsys, ["calibrate", "pivot", str(csv)])
    assert code == 2 and "at least 10 poses" in err


def test_tip_cli_writes_tool_file(tmp_path, capsys):
    rng = np.random.default_rng(3)
    d = he.simulate_hand_eye(8, rng)
    A, T = d["flange_in_base"], d["tracker_in_base"]
    truth = np.array([0.5, -1.0, 182.0])
    p_base = np.einsum("nij,j->ni", A[:, :3, :3], truth) + A[:, :3, 3]
    Ti = he.inverse(T)
    p = p_base @ Ti[:3, :3].T + Ti[:3, 3]
    cell = tmp_path / "cell.toml"
    save_cell_calibration(CellCalibration(T, d["marker_in_flange"], None), cell)
    csv = tmp_path / "tip.csv"
    _write_csv(
        csv, [f"ee_{c}" for c in POSE] + ["tip_x", "tip_y", "tip_z"], np.hstack([_pose_cols(A), p])
    )
    tool_out = tmp_path / "tool.toml"
    code, text, err = _run(
        capsys,
        [
            "calibrate",
            "tip",
            str(csv),
            "--calibration",
            str(cell),
            "--json",
            "--tool-out",
            str(tool_out),
        ],
    )
    assert code == 0, err
    assert np.allclose(json.loads(text)["tip_in_flange_mm"], truth, atol=1e-6)
    from usoctl.model.tool import load_tool

    tool = load_tool(tool_out)
    assert np.allclose(tool.tip_in_flange[:3, 3], truth * 1e-3, atol=1e-8)
    assert "# A tip calibration" in tool_out.read_text()  # comments kept


def test_register_cli(tmp_path, capsys):
    from usoctl import plan as plan_mod
    from usoctl.resources import default_constraint_set

    rng = np.random.default_rng(4)
    T = he.random_pose(rng, 2000.0)
    cell = tmp_path / "cell.toml"
    save_cell_calibration(CellCalibration(T, None, None), cell)
    Ti = he.inverse(T)
    entry = np.array([560.0, -48.0, 203.0])
    end = entry + np.array([0.0, 100.0, 0.0])
    surf = entry + np.array([[10.0, 0, 0], [0, 20.0, 0], [-15.0, 30.0, 0]])
    pts = np.vstack([entry, end, surf]) @ Ti[:3, :3].T + Ti[:3, 3]
    csv = tmp_path / "points.csv"
    labels = ["entry", "end", "surface", "surface", "surface"]
    csv.write_text(
        "label,x,y,z\n"
        + "".join(
            f"{lab},{p[0]:.10f},{p[1]:.10f},{p[2]:.10f}\n"
            for lab, p in zip(labels, pts, strict=True)
        )
    )
    out = tmp_path / "registered.toml"
    code, text, err = _run(
        capsys,
        [
            "register",
            str(csv),
            "--calibration",
            str(cell),
            "--constraints",
            str(default_constraint_set()),
            "--out",
            str(out),
            "--json",
        ],
    )
    assert code == 0, err
    plan = plan_mod.load_plan(out)
    assert np.allclose(plan.entry * 1e3, entry, atol=1e-5)
    assert np.allclose(plan.end * 1e3, end, atol=1e-5)
    assert np.allclose(plan.normal, [0, 0, 1], atol=1e-8)
    assert "# The planned cut line" in out.read_text()
    res = json.loads(text)
    assert res["counts"] == {"entry": 1, "end": 1, "surface": 3}
