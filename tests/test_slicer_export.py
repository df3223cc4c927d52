"""``usoctl export``: a run's plan, tip path, depth profile and kerf in image coordinates."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scenes import write_short_constraint_set
from slicer_scenes import known_transform, write_registration
from test_slicer_plan import plan_from_ras_line_and_third_point

from usoctl.cli import main
from usoctl.motion import EDGE_INSET
from usoctl.plan import load_plan
from usoctl.records.runlog import read_log
from usoctl.slicer.markups import read_markups_json
from usoctl.slicer.registration import load_registration

KERF_SHORTFALL_MM = 2e3 * EDGE_INSET  # [mm] the kerf: the line less the planned inset at each end


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A short cut planned in Slicer (``usoctl plan``), run: (folder, the plan file)."""
    tmp = tmp_path_factory.mktemp("export")
    template = tmp / "short.toml"
    write_short_constraint_set(template)
    reg = write_registration(tmp / "reg.toml", known_transform())
    plan = plan_from_ras_line_and_third_point(tmp, known_transform(), reg, template)
    assert main(["run", str(plan), "--log", str(tmp / "log"), "--quiet", "--json"]) == 0
    return tmp, plan


def test_the_slicer_plan_cuts(short_run, capsys):
    tmp, _ = short_run
    s = json.loads((tmp / "log" / "summary.json").read_text())
    assert s["completed"] and s["floor_violation_mm"] == 0.0
    assert (
        abs(s["depth_mm"] - 1.0) <= 0.01
        and abs(s["kerf_length_mm"] - (10.0 - KERF_SHORTFALL_MM)) <= 0.01
    )


def _read_obj(path):
    v, f = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:]])
        elif line.startswith("f "):
            f.append([int(x) - 1 for x in line.split()[1:]])
    return np.array(v), np.array(f)


def test_export_writes_the_cut_in_image_coordinates(short_run, tmp_path, capsys):
    tmp, plan_path = short_run
    T = known_transform()
    reg_path = write_registration(tmp_path / "reg.toml", T)
    out = tmp_path / "review"
    capsys.readouterr()
    argv = ["export", str(tmp / "log"), "--registration", str(reg_path), "--out", str(out)]
    assert main([*argv, "--json"]) == 0
    written = json.loads(capsys.readouterr().out)
    names = sorted(p.split("/")[-1] for p in written["files"])
    assert names == [
        "depth_profile.mrk.json",
        "kerf.obj",
        "planned_line.mrk.json",
        "tip_path.mrk.json",
    ]
    reg = load_registration(reg_path)
    plan = load_plan(plan_path)
    frame = plan.plan_frame.copy()
    frame[:3, 3] *= 1e3

    def in_plan(points_lps):
        base = reg.to_base(points_lps)
        return (base - frame[:3, 3]) @ frame[:3, :3]

    (line,) = read_markups_json(out / "planned_line.mrk.json")
    assert line.type == "Line"
    np.testing.assert_allclose(
        reg.to_base(line.points), np.vstack([plan.entry, plan.end]) * 1e3, atol=1e-6
    )
    # The path's points are logged tip positions (measured), mapped to the image.
    (path,) = read_markups_json(out / "tip_path.mrk.json")
    ticks = read_log(tmp / "log")
    tips = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
    d = np.linalg.norm(reg.to_base(path.points)[:, None, :] - tips[None, ::5, :], axis=2).min(
        axis=1
    )
    assert path.type == "Curve" and len(path.points) > 20 and d.max() < 0.3
    # The deepest points lie on the cut plane at the target depth (1 mm).
    (profile,) = read_markups_json(out / "depth_profile.mrk.json")
    p = in_plan(profile.points)
    np.testing.assert_allclose(p[:, 1], 0.0, atol=1e-6)
    assert np.all(np.abs(-p[:, 2] - 1.0) < 0.01)
    # The kerf: inside the planned slot, as wide as the blade, over the whole line (the edge).
    v, f = _read_obj(out / "kerf.obj")
    assert f.shape[1] == 3 and f.max() < len(v) and len(f) == 12 * len(v) // 8
    k = in_plan(v)
    thickness = plan.tool.blade_thickness * 1e3
    assert k[:, 0].min() == pytest.approx(0.0, abs=1e-6)
    assert k[:, 0].max() == pytest.approx(plan.length * 1e3, abs=1e-6)
    np.testing.assert_allclose(np.abs(k[:, 1]), thickness / 2, atol=1e-6)
    assert k[:, 2].max() == pytest.approx(0.0, abs=1e-6) and k[:, 2].min() > -1.01


def test_a_track_needs_its_plan_and_a_missing_registration_exits_2(short_run, tmp_path, capsys):
    tmp, _ = short_run
    track = tmp_path / "t.csv"
    track.write_text("t,x,y,z\n0,550,-50,150\n")
    reg = write_registration(tmp_path / "reg.toml", known_transform())
    argv = ["export", str(track), "--registration", str(reg), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert "needs --constraints" in capsys.readouterr().err
    argv = [
        "export",
        str(tmp / "log"),
        "--registration",
        str(tmp_path / "no.toml"),
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(argv) == 2
    assert "no.toml" in capsys.readouterr().err
