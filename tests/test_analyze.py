"""``usoctl analyze`` end to end (through :func:`usoctl.cli.main`)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from usoctl.analysis import metrics as mt
from usoctl.cli import main
from usoctl.cli.analyze import group_name
from usoctl.resources import constraints_dir
from usoctl.transforms import rotation_exp

LINE = ["--start", "550,-50,200", "--end", "550,50,200", "--normal", "0,0,1"]


def _trial(n=600, depth=4.0, lateral=0.2, overrun=2.0, seed=0):
    """A cut along base +y from (550,-50,200): plan x = base y + 50, plan y = -(base x - 550)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(-overrun, 100.0 + overrun, n)
    t = np.linspace(0.0, 40.0, n)
    z = np.where((s > 1.0) & (s < 99.0), -depth + 0.3 * rng.standard_normal(n), 1.0)
    tip = np.c_[550.0 + lateral * np.sin(s), s - 50.0, 200.0 + z]
    return t, tip


def _write_csv(path, t, tip, nan_rows=()):
    rows = ["t,x,y,z"]
    for k, (tk, p) in enumerate(zip(t.tolist(), tip.tolist(), strict=True)):
        rows.append(
            f"{tk!r},nan,nan,nan" if k in nan_rows else f"{tk!r},{p[0]!r},{p[1]!r},{p[2]!r}"
        )
    path.write_text("\n".join(rows) + "\n")
    return path


def _expected(t, tip, depth=4.0, dropped=0):
    T, length = mt.plan_frame_from_points([550, -50, 200], [550, 50, 200], [0, 0, 1])
    return mt.compute_metrics(t, tip, T, length, depth, dropped_rows=dropped).to_dict()


def test_single_csv_json_reproduces_definitions(tmp_path, capsys):
    t, tip = _trial()
    f = _write_csv(tmp_path / "M1_1.csv", t, tip, nan_rows={5, 6})
    assert main(["analyze", str(f), *LINE, "--target-depth", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    keep = np.ones(len(t), bool)
    keep[[5, 6]] = False
    exp = _expected(t[keep], tip[keep], dropped=2)
    assert out["dropped_rows"] == 2 and out["name"] == "M1_1"
    for k, v in exp.items():
        assert out[k] == pytest.approx(v, abs=1e-9), k
    # Hand check of two definitions on the plan-frame data.
    y = -(tip[keep, 0] - 550.0)
    x, z = tip[keep, 1] + 50.0, tip[keep, 2] - 200.0
    inb = (z < 0) & (x >= 0) & (x <= 100)
    assert out["rmse_mm"] == pytest.approx(np.sqrt(np.mean(y[inb] ** 2)), abs=1e-9)
    assert out["length_mm"] == pytest.approx(x[z < 0].max() - x[z < 0].min(), abs=1e-9)


def _constraint_set(tmp_path):
    """The shipped constraint set with this test's line (its other values as shipped)."""
    text = (constraints_dir() / "sacral_transverse.toml").read_text()
    text = re.sub(r"(?m)^entry_mm\s*=.*$", "entry_mm = [550.0, -50.0, 200.0]", text)
    text = re.sub(r"(?m)^end_mm\s*=.*$", "end_mm = [550.0, 50.0, 200.0]", text)
    text = re.sub(r"(?m)^normal\s*=.*$", "normal = [0.0, 0.0, 1.0]", text)
    text = re.sub(r"(?m)^target_mm\s*=.*$", "target_mm = 4.0", text)
    path = tmp_path / "plan.toml"
    path.write_text(text)
    return path


def test_constraints_file_gives_the_plan(tmp_path, capsys):
    t, tip = _trial(depth=5.0)
    f = _write_csv(tmp_path / "R1_1.csv", t, tip)
    toml = _constraint_set(tmp_path)
    assert main(["analyze", str(f), "--constraints", str(toml), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    exp = _expected(t, tip, depth=4.0)
    for k, v in exp.items():
        assert out[k] == pytest.approx(v, abs=1e-9), k
    assert out["overcut_mm"] > 0.5


def test_several_files_groups_table_json_and_plots(tmp_path, capsys):
    files = []
    for name, depth, seed in (("M1_1", 7.0, 1), ("M1_2", 6.5, 2), ("R1_1", 4.2, 3)):
        t, tip = _trial(depth=depth, seed=seed)
        files.append(str(_write_csv(tmp_path / f"{name}.csv", t, tip)))
    args = ["analyze", *files, *LINE, "--target-depth", "4", "--group"]
    assert main([*args, "--json", "--plot", str(tmp_path / "plots")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [tr["name"] for tr in out["trials"]] == ["M1_1", "M1_2", "R1_1"]
    assert set(out["groups"]) == {"M1", "R1"}
    m1 = [tr["depth_mm"] for tr in out["trials"][:2]]
    assert out["groups"]["M1"]["depth_mm"]["mean"] == pytest.approx(np.mean(m1), abs=1e-12)
    assert out["groups"]["M1"]["depth_mm"]["std"] == pytest.approx(np.std(m1, ddof=1))
    assert out["groups"]["R1"]["depth_mm"]["std"] is None
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert "groups.png" in pngs and "M1_1_side.png" in pngs and "R1_1_top.png" in pngs
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "| M1 (n=2) |" in table and "| R1_1 |" in table


def test_ndi_export_with_calibration(tmp_path, capsys):
    from usoctl.calibration.calibration_file import CellCalibration, save_cell_calibration

    T = np.eye(4)
    T[:3, :3] = rotation_exp(np.array([0.05, 0.1, -0.2]))
    T[:3, 3] = [300.0, 10.0, 1700.0]
    tip_in_marker = np.array([0.0, 0.0, 150.0])
    cal = tmp_path / "cell.toml"
    save_cell_calibration(CellCalibration(T, None, tip_in_marker), cal)
    t, tip = _trial(n=200)
    # Marker pose in the tracker frame whose tip lands on the base-frame tip.
    R = rotation_exp(np.array([0.3, -0.2, 0.1]))
    tip_tracker = (tip - T[:3, 3]) @ T[:3, :3]
    marker_t = tip_tracker - R @ tip_in_marker
    w = np.sqrt(1 + np.trace(R)) / 2
    q = [
        w,
        (R[2, 1] - R[1, 2]) / (4 * w),
        (R[0, 2] - R[2, 0]) / (4 * w),
        (R[1, 0] - R[0, 1]) / (4 * w),
    ]
    lines = [
        "Tools,Port 0x01: osteotome s/n:1,Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error"
    ]
    for k in range(len(t)):
        if k == 3:
            pose = ["Too Few Markers"] + ["-3.697314E28"] * 7
        else:
            pose = ["OK"] + [repr(float(v)) for v in q] + [repr(v) for v in marker_t[k].tolist()]
        lines.append(
            ",".join(
                ["1", "Port 0x01: osteotome s/n:1", str(k), repr(float(t[k])), "1", *pose, "0.1"]
            )
        )
    f = tmp_path / "ndi.csv"
    f.write_text("\n".join(lines) + "\n")
    argv = ["analyze", str(f), *LINE, "--target-depth", "4", "--calibration", str(cal), "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    keep = np.arange(len(t)) != 3
    exp = _expected(t[keep], tip[keep], dropped=1)
    for k, v in exp.items():
        assert out[k] == pytest.approx(v, abs=1e-6), k
    assert main(argv[:-3]) == 2  # tracker poses without a calibration
    assert "calibration" in capsys.readouterr().err


def test_errors_and_exit_codes(tmp_path, capsys):
    t, tip = _trial(n=20)
    f = _write_csv(tmp_path / "a.csv", t, tip)
    assert main(["analyze", str(f)]) == 2
    assert "plan is missing" in capsys.readouterr().err
    toml = str(constraints_dir() / "sacral_transverse.toml")
    assert main(["analyze", str(f), "--constraints", toml, *LINE]) == 2
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,z\n0,1,2,oops\n")
    assert main(["analyze", str(bad), *LINE, "--target-depth", "4"]) == 2
    err = capsys.readouterr().err
    assert "bad.csv, line 2" in err and "'oops'" in err
    with pytest.raises(SystemExit):
        main(["analyze", str(f), "--start", "1,2", *LINE[2:], "--target-depth", "4"])


def test_group_name():
    assert group_name("M1_3") == "M1" and group_name("R2") == "R2"


def test_example_data_set(capsys):
    from pathlib import Path

    data = Path(__file__).parent / "data"
    files = [str(data / "M1_1.csv"), str(data / "R1_1.csv")]
    assert main(["analyze", *files, *LINE, "--target-depth", "4", "--group", "--json"]) == 0
    m1, r1 = json.loads(capsys.readouterr().out)["trials"]
    assert m1["depth_mm"] > 6.0 and m1["overcut_mm"] > 2.0 and m1["rmse_mm"] > 0.5
    assert abs(r1["depth_mm"] - 4.0) < 0.1 and r1["rmse_mm"] < 0.15
