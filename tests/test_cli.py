"""The ``usoctl`` command: run, JSON summary, overrides, bad input, the MuJoCo plant."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest
from scenes import write_short_constraint_set

from usoctl.cli import main
from usoctl.motion import EDGE_INSET
from usoctl.records.runlog import read_log
from usoctl.resources import default_constraint_set

KERF_SHORTFALL_MM = 2e3 * EDGE_INSET  # [mm] the kerf: the line less the planned inset at each end


def run_json(capsys, *args: str) -> tuple[int, dict]:
    code = main(["run", *args, "--json"])
    return code, json.loads(capsys.readouterr().out)


def test_run_json_reports_the_cut(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    code, s = run_json(capsys, str(plan), "--log", str(tmp_path / "log"))
    assert code == 0 and s["completed"]
    for key in (
        "rmse_mm",
        "max_lateral_mm",
        "depth_mm",
        "max_depth_mm",
        "floor_violation_mm",
        "length_mm",
        "time_s",
        "passes",
        "ticks",
        "tick_us",
        "deadline_misses",
    ):
        assert key in s, key
    assert set(s["tick_us"]) == {"median", "p99", "max"}
    # The default controller tick is the compiled one, and the summary says so.
    # (the QP in DAQP's C workspace, or in daqp.Model with a DAQP of no known struct layout)
    assert s["controller"]["solver"] in {"daqp-c", "daqp.Model"}
    assert {k: v for k, v in s["controller"].items() if k != "solver"} == {
        "backend": "compiled",
        "tick": "compiled",
        "note": "all fixtures compiled",
    }
    assert s["floor_violation_mm"] == 0.0
    assert s["rmse_mm"] <= 1e-3
    assert abs(s["depth_mm"] - 1.0) <= 0.01
    # The tip travels the line less the edge's width; the edge cuts exactly the line.
    assert abs(s["length_mm"] - (10.0 - 6.4 - KERF_SHORTFALL_MM)) <= 0.01
    # The kerf is the line less the planned inset at each end (KERF_SHORTFALL_MM).
    assert abs(s["kerf_length_mm"] - (10.0 - KERF_SHORTFALL_MM)) <= 0.01
    assert s["kerf_start_mm"] >= -1e-6
    assert s["kerf_end_mm"] <= 10.0 + 1e-6 and abs(s["edge_max_depth_mm"] - 1.0) <= 0.01
    assert s["envelope"]["passed"] and s["envelope"]["holds"] == 0
    assert s["passes"] == 1
    # The log holds every tick and the summary file equals what was printed.
    ticks = read_log(tmp_path / "log")
    assert len(ticks["t_s"]) == s["ticks"]
    assert json.loads((tmp_path / "log" / "summary.json").read_text()) == s


def test_overrides_depth_speed_pass_depth(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    code, s = run_json(
        capsys,
        str(plan),
        "--depth",
        "2",
        "--pass-depth",
        "0.8",
        "--speed",
        "4",
        "--tick-ms",
        "5",  # the overrides are under test, not the tick: 5x fewer ticks
        "--log",
        str(tmp_path / "log"),
    )
    assert code == 0
    assert s["tick_ms"] == 5.0
    assert s["passes"] == 3  # ceil(2 / 0.8)
    assert abs(s["depth_mm"] - 2.0) <= 0.01
    assert s["plan"]["speeds"]["cutting_mm_s"] == 4.0


def test_mujoco_plant_completes_without_floor_violation(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    code, s = run_json(capsys, str(plan), "--robot", "mujoco", "--log", str(tmp_path / "log"))
    assert code == 0 and s["completed"], s["fault_message"]
    assert s["floor_violation_mm"] == 0.0
    ticks = read_log(tmp_path / "log")
    # The servo has finite bandwidth: measured lags commanded somewhere during the run.
    lag = max(abs(ticks[f"q_meas_{i}"] - ticks[f"q_cmd_{i}"]).max() for i in range(1, 8))
    assert lag > 1e-6


def test_table_output_and_plots(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    args = ["run", str(plan), "--tick-ms", "5", "--log", str(tmp_path / "log"), "--plot"]
    code = main([*args, "--quiet"])
    out = capsys.readouterr().out
    assert code == 0
    assert "trajectory RMSE" in out and "floor violation" in out and "completed" in out
    assert sorted(p.name for p in (tmp_path / "log").glob("*.png"))


@pytest.mark.parametrize(
    ("old", "new", "key", "value"),
    [
        ("target_mm = 4.0", "", "depth.target_mm", "missing"),
        ("cutting_mm_s = 3.0", "cutting_m_s = 0.003", "cutting_m_s", "unit"),
        ("insertion_mm_s = 1.0", "insertion_mm_s = -1.0", "speeds.insertion_mm_s", "-1"),
        ("target_mm = 4.0", "target_mm = 25.0", "depth.target_mm", "25"),
    ],
)
def test_broken_constraint_file_exits_nonzero_naming_the_key(
    tmp_path, capsys, old, new, key, value
):
    text = default_constraint_set().read_text()
    assert old in text
    bad = tmp_path / "broken.toml"
    bad.write_text(text.replace(old, new))
    code = main(["run", str(bad), "--json"])
    err = capsys.readouterr().err
    assert code == 2
    assert "broken.toml" in err and key in err and value in err


def test_bad_override_names_the_flag(capsys):
    code = main(["run", "--speed", "-3", "--json"])
    err = capsys.readouterr().err
    assert code == 2 and "--speed" in err and "-3" in err


@pytest.mark.skipif(shutil.which("usoctl") is None, reason="console script not installed")
def test_console_script_is_installed_and_finds_the_shipped_data(tmp_path):
    # The installed command (not the source tree) must find robots/ and constraints/.
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    out = subprocess.run(
        ["usoctl", "run", str(plan), "--json", "--tick-ms", "5", "--log", str(tmp_path / "log")],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
    )
    assert json.loads(out.stdout)["completed"]


def test_run_reads_the_cell_calibration_for_the_tip(tmp_path, capsys):
    import numpy as np

    from usoctl.calibration.calibration_file import CellCalibration, save_cell_calibration
    from usoctl.cli.run import calibrated_tool

    marker_in_flange = np.eye(4)
    marker_in_flange[:3, 3] = [1.0, -2.0, 100.0]  # mm
    cal = CellCalibration(np.eye(4), marker_in_flange, np.array([0.0, 0.0, 81.5]), source="")
    path = tmp_path / "cell_cal.toml"
    save_cell_calibration(cal, path)
    tool = calibrated_tool(str(path), None)
    np.testing.assert_allclose(tool.tip_in_flange[:3, 3], [0.001, -0.002, 0.1815], atol=1e-12)
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    code, s = run_json(capsys, str(plan), "--calibration", str(path), "--log", str(tmp_path / "l"))
    assert code == 0 and s["completed"] and s["floor_violation_mm"] == 0.0
    # Without the marker_in_flange, the calibration cannot place the tip: a clear error.
    save_cell_calibration(CellCalibration(np.eye(4), None, None, source=""), path)
    assert main(["run", str(plan), "--calibration", str(path), "--json"]) == 2
    assert "marker_in_flange" in capsys.readouterr().err


def test_any_qpsolvers_solver_runs_the_cut(tmp_path, capfd):
    # --backend qpsolvers --solver osqp: every step checked with the full kinematics (OSQP
    # stops at a tolerance), the cut completes, and nothing but the JSON goes to stdout (capfd:
    # a solver's C library writes to the file descriptor, past Python's sys.stdout).
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan, length_mm=8.0)
    backend = ["--backend", "qpsolvers", "--solver", "osqp", "--tick-ms", "5"]
    code, s = run_json(capfd, str(plan), *backend, "--log", str(tmp_path / "l"))
    assert code == 0 and s["completed"], s["fault_message"]
    assert s["floor_violation_mm"] == 0.0 and s["rmse_mm"] <= 1e-3
    assert abs(s["depth_mm"] - 1.0) <= 0.01
    assert main(["run", str(plan), "--backend", "daqp", "--solver", "osqp", "--json"]) == 2
    assert "only chosen with the 'qpsolvers' backend" in capfd.readouterr().err


def test_check_validates_the_plan_without_running_it(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # `usoctl run` would log to ./runs
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    assert main(["check", str(plan), "--tick-ms", "5"]) == 0
    text = capsys.readouterr().out
    assert "valid" in text and "kinematic robot: no timing to check" in text
    assert re.search(r"envelope preflight +passed", text) and "min margin depth_floor" in text
    assert re.search(r"controller tick +compiled \(all fixtures compiled\)", text)
    assert "joint headroom A1..A7" in text
    assert main(["check", str(plan), "--json", "--tick-ms", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] and out["plan"]["length_mm"] == 10.0 and "preflight" not in out
    envelope = out["envelope"]
    assert envelope["passed"] and envelope["refusal"] == ""
    assert envelope["min_fixture_margin"]["depth_floor"]["mm"] == pytest.approx(0.05, abs=1e-6)
    assert len(envelope["joint_headroom_deg"]) == 7 and min(envelope["joint_headroom_deg"]) > 0
    assert 0 < envelope["cost_ratio"] < 1
    bad = tmp_path / "bad.toml"
    bad.write_text(plan.read_text().replace("cutting_mm_s = 5.0", "cutting_mm_s = 50.0"))
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "speeds.cutting_mm_s" in err and "50" in err
    # Nothing ran, so nothing was logged (a run logs to ./runs by default):
    assert not (tmp_path / "runs").exists()
    assert main(["run", str(plan), "--json"]) == 0 and (tmp_path / "runs").is_dir()


@pytest.mark.parametrize("compensation", ["off", "torque", "tracker"])
def test_the_bench_cells_elastic_robot_runs_with_each_compensation(tmp_path, capsys, compensation):
    """``--robot elastic``: the bench cell's cell, its FRI period as the tick, the estimate of
    the true blade the option names, and the plant's own figures in the printed summary and in
    the run folder's."""
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan, depth_mm=2.0, cutting_mm_s=3.0, fast=False)
    log = tmp_path / "log"
    code, s = run_json(
        capsys,
        str(plan),
        *("--robot", "elastic", "--compensation", compensation, "--seed", "3"),
        *("--log", str(log)),
    )
    assert s["completed"], s["fault_message"]
    # The default cell's arm swings the true blade out of the 0.05 mm corridor as it leaves
    # the bone (0.12 mm, every mode; issue 30): completed out of tolerance, exit 3.
    assert code == (3 if s["tolerance_breaches"] else 0)
    assert s["outcome"] == ("completed_out_of_tolerance" if code == 3 else "completed")
    assert s["tick_ms"] == pytest.approx(5.0) and s["bench_cell"] == {"name": "default", "seed": 3}
    kind = {"off": "monitor", "torque": "torque", "tracker": "tracker"}[compensation]
    assert s["compensation"]["kind"] == kind
    true = s["true_blade"]
    assert 1.9 < true["depth_mm"] < 2.1 and true["rmse_mm"] < 0.05
    if compensation == "off":
        assert true["command_below_floor_mm"] == 0.0  # the command as planned
    assert json.loads((log / "summary.json").read_text())["true_blade"] == true


def test_the_elastic_robot_refuses_a_cell_file_and_another_tick(capsys):
    for args, words in (
        (["--cell", "robots/cell.toml"], "--bench-cell alone"),
        (["--tick-ms", "1"], "allowed: 5 ms"),
        (["--bench-cell", "nowhere.toml"], "neither one of"),
    ):
        assert main(["run", "--robot", "elastic", *args]) != 0
        assert words in capsys.readouterr().err


def test_the_elastic_robots_table_names_the_bench_cell_and_the_true_blade(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan, cutting_mm_s=3.0, fast=False)
    code = main(["run", str(plan), "--robot", "elastic", "--log", str(tmp_path / "log"), "--quiet"])
    out = capsys.readouterr().out
    assert code in (0, 3)  # completed, within every tolerance or with the breaches listed
    assert ("OUT OF TOLERANCE" in out) == (code == 3) and ("breach:" in out) == (code == 3)
    assert re.search(r"bench cell\s+default, seed 0", out)
    assert re.search(r"true blade \(the plant's\)\s+RMSE \d\.\d{4} mm", out)
    assert re.search(r"compensation\s+off \(command as planned\)", out)
