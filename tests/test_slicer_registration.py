"""``usoctl register-image``: paired-point registration recovers a known transform."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from slicer_scenes import known_transform, to_image, write_markups

from usoctl.calibration.calibration_file import CellCalibration, save_cell_calibration
from usoctl.cli import main
from usoctl.errors import DataError
from usoctl.slicer.markups import markup_object
from usoctl.slicer.registration import (
    apply,
    load_registration,
    register_paired_points,
)
from usoctl.transforms import rotation_log

#: Fiducials on a bone-sized block in the base frame [mm] (8 points, not coplanar).
FIDUCIALS_BASE = np.array(
    [
        [520.0, -70.0, 140.0],
        [585.0, -65.0, 146.0],
        [515.0, 60.0, 138.0],
        [580.0, 72.0, 152.0],
        [548.0, 0.0, 128.0],
        [552.0, 5.0, 162.0],
        [530.0, -20.0, 158.0],
        [570.0, 30.0, 131.0],
    ]
)
SIGMA_MM = 0.1


def test_known_transform_and_noise_are_recovered_within_the_noise():
    T = known_transform()
    rng = np.random.default_rng(7)
    P = to_image(T, FIDUCIALS_BASE)
    n, trials = len(P), 200
    fre2, rot_deg, trans_mm, tre2 = [], [], [], []
    target = np.array([550.0, 0.0, 150.0])  # the middle of the planned line
    for _ in range(trials):
        Q = FIDUCIALS_BASE + rng.normal(0.0, SIGMA_MM, FIDUCIALS_BASE.shape)
        r = register_paired_points(P, Q)
        fre2.append(r.fre_rms_mm**2)
        dR = r.image_in_base[:3, :3] @ T[:3, :3].T
        rot_deg.append(math.degrees(float(np.linalg.norm(rotation_log(dR)))))
        trans_mm.append(float(np.linalg.norm(r.image_in_base[:3, 3] - T[:3, 3])))
        tp = to_image(T, target)
        tre2.append(float(np.sum((apply(r.image_in_base, tp)[0] - target) ** 2)))
    # Fitzpatrick: E[FRE^2] = (1 - 2/N) FLE^2 with FLE^2 = 3 sigma^2.
    expected_fre2 = (1 - 2 / n) * 3 * SIGMA_MM**2
    assert np.mean(fre2) == pytest.approx(expected_fre2, rel=0.15)
    # The error at a target inside the fiducials' hull is below the localisation error.
    assert math.sqrt(np.mean(tre2)) < math.sqrt(3) * SIGMA_MM
    assert max(rot_deg) < 0.5 and np.median(trans_mm) < 1.0


def test_exact_points_give_the_exact_transform_and_zero_errors():
    T = known_transform()
    r = register_paired_points(to_image(T, FIDUCIALS_BASE), FIDUCIALS_BASE)
    np.testing.assert_allclose(r.image_in_base, T, atol=1e-9)
    assert r.fre_rms_mm < 1e-9 and r.loo_rms_mm < 1e-9 and r.outliers == []


def test_a_moved_point_is_flagged_as_the_outlier():
    T = known_transform()
    rng = np.random.default_rng(3)
    Q = FIDUCIALS_BASE + rng.normal(0.0, SIGMA_MM, FIDUCIALS_BASE.shape)
    Q[5] += [3.0, -2.0, 2.0]  # a pointer slip of ~4 mm
    r = register_paired_points(to_image(T, FIDUCIALS_BASE), Q)
    assert r.outliers == [5]
    assert r.loo_mm[5] > 3.0


def test_too_few_collinear_or_reflected_points_are_refused():
    T = known_transform()
    with pytest.raises(DataError, match="at least 3"):
        register_paired_points(to_image(T, FIDUCIALS_BASE[:2]), FIDUCIALS_BASE[:2])
    line = np.array([[500.0, 0.0, 100.0], [520.0, 0.0, 100.0], [540.0, 0.1, 100.0], [560, 0, 100]])
    with pytest.raises(DataError, match="collinear"):
        register_paired_points(to_image(T, line), line)
    # Mirrored points: the best proper rotation, never a reflection.
    mirrored = FIDUCIALS_BASE * [1.0, -1.0, 1.0]
    r = register_paired_points(to_image(T, FIDUCIALS_BASE), mirrored)
    assert np.linalg.det(r.image_in_base[:3, :3]) == pytest.approx(1.0)
    assert r.fre_rms_mm > 10.0


def test_cli_reads_the_files_pairs_by_label_and_writes_a_registration(tmp_path, capsys):
    T = known_transform()
    tracker = np.eye(4)
    tracker[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    tracker[:3, 3] = [1200.0, 100.0, 800.0]
    save_cell_calibration(CellCalibration(tracker, None, None), tmp_path / "cell.toml")
    P = to_image(T, FIDUCIALS_BASE)
    labels = [f"F-{i + 1}" for i in range(len(P))]
    write_markups(tmp_path / "f.mrk.json", markup_object("Fiducial", P, labels=labels))
    inv = np.linalg.inv(tracker)
    rows = ["label,x,y,z"]
    for i in reversed(range(len(P))):  # another order: pairing goes by label
        q = inv[:3, :3] @ FIDUCIALS_BASE[i] + inv[:3, 3]
        rows.append(f"{labels[i]}," + ",".join(f"{v:.6f}" for v in q))
    (tmp_path / "d.csv").write_text("\n".join(rows) + "\n")
    argv = ["register-image", str(tmp_path / "f.mrk.json"), str(tmp_path / "d.csv")]
    argv += ["--calibration", str(tmp_path / "cell.toml"), "--out", str(tmp_path / "reg.toml")]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fre_rms_mm"] < 1e-5 and out["outliers"] == []
    reg = load_registration(tmp_path / "reg.toml")
    np.testing.assert_allclose(reg.image_in_base, T, atol=1e-6)
    assert reg.residuals["fre_rms_mm"] == pytest.approx(out["fre_rms_mm"])
    # A digitised label that is no fiducial: exit 2, one line naming the file.
    (tmp_path / "d.csv").write_text("label,x,y,z\nF-99,1,2,3\n")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "F-99" in err and "d.csv" in err and err.count("\n") == 1


@pytest.mark.parametrize("status", ["missing", "undefined", "preview"])
def test_a_fiducial_not_defined_is_refused_by_register_image(tmp_path, capsys, status):
    T = known_transform()
    P = to_image(T, FIDUCIALS_BASE)
    labels = [f"F-{i + 1}" for i in range(len(P))]
    fiducials = markup_object("Fiducial", P, labels=labels, name="fids")
    fiducials["controlPoints"][2]["positionStatus"] = status
    write_markups(tmp_path / "f.mrk.json", fiducials)
    rows = [
        "label,x,y,z",
        *(f"{lab},{p[0]},{p[1]},{p[2]}" for lab, p in zip(labels, P, strict=True)),
    ]
    (tmp_path / "d.csv").write_text("\n".join(rows) + "\n")
    save_cell_calibration(CellCalibration(np.eye(4), None, None), tmp_path / "cell.toml")
    argv = ["register-image", str(tmp_path / "f.mrk.json"), str(tmp_path / "d.csv")]
    argv += ["--calibration", str(tmp_path / "cell.toml")]
    assert main([*argv, "--out", str(tmp_path / "reg.toml")]) == 2
    err = capsys.readouterr().err
    assert "controlPoints[2] (label 'F-3')" in err and f"positionStatus {status!r}" in err, err
    assert "('fids')" in err and err.count("\n") == 1 and not (tmp_path / "reg.toml").exists()
