"""Cell calibration file and CSV reading."""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.calibration import io
from usoctl.calibration.calibration_file import (
    CellCalibration,
    load_cell_calibration,
    save_cell_calibration,
)
from usoctl.calibration.handeye import random_pose
from usoctl.errors import ConfigError, DataError
from usoctl.transforms import quat_to_rot


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    cal = CellCalibration(
        random_pose(rng, 2000.0),
        random_pose(rng, 100.0),
        np.array([0.1, -2.5, 181.25]),
        created="2026-12-14T10:00:00Z",
        residuals={"hand_eye_rms_trans_mm": 0.21},
        inputs={"poses.csv": "sha256:00ff"},
    )
    path = tmp_path / "cell.toml"
    save_cell_calibration(cal, path)
    back = load_cell_calibration(path)
    assert np.array_equal(back.tracker_in_base, cal.tracker_in_base)
    assert np.array_equal(back.marker_in_flange, cal.marker_in_flange)
    assert np.array_equal(back.tip_in_marker_mm, cal.tip_in_marker_mm)
    assert back.created == cal.created and back.residuals == cal.residuals
    assert back.inputs == cal.inputs and back.source == str(path)


def test_minimal_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[calibration]\ntracker_in_base = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n")
    cal = load_cell_calibration(path)
    assert cal.marker_in_flange is None and cal.tip_in_marker_mm is None
    assert np.array_equal(cal.tracker_in_base, np.eye(4))


@pytest.mark.parametrize(
    "body, match",
    [
        ("tracker_in_base = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]", "last row"),
        ("tracker_in_base = [[1,0,0,0],[0,1,0,0],[0,0,-1,0],[0,0,0,1]]", "proper rotation"),
        ("tracker_in_base = [[1.001,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "proper rotation"),
        ("tracker_in_base = [[1,0,0],[0,1,0],[0,0,1]]", "4x4"),
        ("tracker_in_base = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\nfoo = 1", "unknown key"),
        ("marker_in_flange = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "missing required"),
        (
            "tracker_in_base = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
            "tip_in_marker_m = [0, 0, 0.1]",
            "wrong unit",
        ),
    ],
)
def test_invalid_files_refused(tmp_path, body, match):
    path = tmp_path / "c.toml"
    path.write_text("[calibration]\n" + body + "\n")
    with pytest.raises(ConfigError, match=match) as e:
        load_cell_calibration(path)
    assert str(path) in str(e.value)


def test_csv_non_unit_quaternion_names_row(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("# comment\nx,y,z,qw,qx,qy,qz\n0,0,0,1,0,0,0\n1,2,3,0.9,0.1,0,0\n")
    rec = io.read_record(path)
    with pytest.raises(DataError, match=r"row 2 \(line 4\): non-unit quaternion.*norm 0.905"):
        io.poses(rec, "")


def test_csv_bad_value_and_ragged_row(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("x,y,z\n0,0,abc\n")
    with pytest.raises(DataError, match=r"row 1 \(line 2\): column 'z' value 'abc'"):
        io.read_record(path)
    path.write_text("x,y,z\n0,0\n")
    with pytest.raises(DataError, match="2 values, header has 3"):
        io.read_record(path)
    with pytest.raises(DataError, match="missing columns"):
        io.poses(_ok(tmp_path), "ee_")


def _ok(tmp_path):
    p = tmp_path / "ok.csv"
    p.write_text("x,y,z\n0,0,0\n")
    return io.read_record(p)


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = random_pose(rng, 1.0)
        q = io.rot_to_quat(T[:3, :3])
        assert np.allclose(quat_to_rot(q), T[:3, :3], atol=1e-12)
