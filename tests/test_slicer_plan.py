"""``usoctl plan``: a Slicer Line markup (+ normal) becomes a constraint set that cuts."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scenes import write_short_constraint_set
from slicer_scenes import (
    known_transform,
    ras_markup,
    to_image,
    write_markups,
    write_registration,
)

from usoctl.cli import main
from usoctl.plan import load_plan
from usoctl.slicer.markups import markup_object, read_markups_json

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "examples" / "slicer"
ENTRY, END = np.array([550.0, -50.0, 150.0]), np.array([550.0, -40.0, 150.0])
UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture
def scene(tmp_path):
    T = known_transform()
    reg = write_registration(tmp_path / "reg.toml", T)
    template = tmp_path / "short.toml"
    write_short_constraint_set(template)
    return tmp_path, T, reg, template


def _plan(tmp_path, reg, template, *files, extra=()) -> tuple[int, Path]:
    out = tmp_path / "my_cut.toml"
    argv = ["plan", *map(str, files), "--registration", str(reg), "--depth", "1"]
    code = main([*argv, "--template", str(template), "--out", str(out), *extra])
    return code, out


def plan_from_ras_line_and_third_point(tmp_path, T, reg, template) -> Path:
    """``usoctl plan`` of a RAS Line and a third point above the bone; the written file."""
    line = ras_markup("Line", to_image(T, [ENTRY, END]), "cut")
    above = markup_object("Fiducial", to_image(T, [ENTRY + np.array([0.0, 5.0, 25.0])]), name="up")
    cut = write_markups(tmp_path / "cut.mrk.json", line, above)
    code, out = _plan(tmp_path, reg, template, cut)
    assert code == 0
    return out


def test_ras_line_and_third_point_plan_the_line(scene):
    # That the plan cuts: test_slicer_export runs it (one short run for both).
    tmp_path, T, reg, template = scene
    out = plan_from_ras_line_and_third_point(tmp_path, T, reg, template)
    assert out.read_text().startswith("# usoctl constraint set written by `usoctl plan`")
    plan = load_plan(out)
    np.testing.assert_allclose(plan.entry * 1e3, ENTRY, atol=1e-5)
    np.testing.assert_allclose(plan.end * 1e3, END, atol=1e-5)
    np.testing.assert_allclose(plan.normal, UP, atol=1e-8)
    assert plan.target_depth == pytest.approx(1e-3)


def test_lps_and_ras_files_give_the_same_plan(scene):
    tmp_path, T, reg, template = scene
    pts = to_image(T, [ENTRY, END])
    lps = write_markups(tmp_path / "lps.mrk.json", markup_object("Line", pts, name="cut"))
    ras = write_markups(tmp_path / "ras.mrk.json", ras_markup("Line", pts, "cut"))
    plans = []
    for f in (lps, ras):
        code, out = _plan(tmp_path, reg, template, f, extra=("--normal", "0,0,1"))
        assert code == 0
        plans.append(load_plan(out))
    np.testing.assert_allclose(plans[0].entry, plans[1].entry, atol=1e-12)
    # Read as the other system, the points would be mirrored: the reading honours the field.
    m = read_markups_json(ras)[0]
    np.testing.assert_allclose(m.points, pts, atol=1e-9)


def test_plane_markup_gives_the_normal_and_a_tilt_is_removed(scene, capsys):
    tmp_path, T, reg, template = scene
    tilted = np.array([0.0, np.sin(np.radians(5.0)), np.cos(np.radians(5.0))])  # 5 deg to +y
    plane = markup_object("Plane", to_image(T, [ENTRY]), name="surface")
    plane["normal"] = (T[:3, :3].T @ tilted).tolist()
    line = markup_object("Line", to_image(T, [ENTRY, END]), name="cut")
    files = (
        write_markups(tmp_path / "a.mrk.json", line),
        write_markups(tmp_path / "b.mrk.json", plane),
    )
    code, out = _plan(tmp_path, reg, template, *files, extra=("--json",))
    assert code == 0
    s = json.loads(capsys.readouterr().out)
    assert s["normal_tilt_deg"] == pytest.approx(5.0, abs=1e-6)
    np.testing.assert_allclose(load_plan(out).normal, UP, atol=1e-8)


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        ("{not json", "not UTF-8 JSON"),
        ('{"markups": []}', 'no non-empty "markups" list'),
        (
            '{"markups": [{"type": "Line", "coordinateSystem": "XYZ", "controlPoints": []}]}',
            "coordinateSystem 'XYZ' not allowed",
        ),
        (
            '{"markups": [{"type": "Angle", "controlPoints": []}]}',
            "markup type 'Angle' not allowed",
        ),
        (
            '{"markups": [{"type": "Curve", "controlPoints": []}]}',
            "the Curve has 0 defined control points; allowed: at least 2",
        ),
        (
            '{"markups": [{"type": "Line", "controlPoints": [{"position": [1, 2, 3]}]}]}',
            "the Line has 1 defined control points",
        ),
        (
            '{"markups": [{"type": "Line", "controlPoints": [{"position": [1, 2]}]}]}',
            "position must be a list of 3 numbers",
        ),
        (
            '{"markups": [{"type": "Fiducial", "controlPoints": [{"position": [1, 2, 3]}]}]}',
            "0 Line markups",
        ),
    ],
)
def test_bad_markups_exit_2_with_the_reason(scene, capsys, content, reason):
    tmp_path, _, reg, template = scene
    bad = tmp_path / "bad.mrk.json"
    bad.write_text(content)
    code, out = _plan(tmp_path, reg, template, bad, extra=("--normal", "0,0,1"))
    err = capsys.readouterr().err
    assert code == 2 and reason in err and str(bad) in err, err
    assert err.count("\n") == 1 and not out.exists()


@pytest.mark.parametrize("status", ["missing", "undefined", "preview", "placed", 3, None])
def test_a_point_not_defined_is_refused_naming_it(scene, capsys, status):
    # Slicer writes "missing" (PositionMissing: placement should not be attempted) with the
    # position at the image origin: planned as a point, it made a 170 mm line to the origin.
    tmp_path, T, reg, template = scene
    line = markup_object("Line", to_image(T, [ENTRY, END]), labels=["entry", "end"], name="cut")
    line["controlPoints"][1]["positionStatus"] = status
    line["controlPoints"][1]["position"] = [0.0, 0.0, 0.0]
    cut = write_markups(tmp_path / "cut.mrk.json", line)
    code, out = _plan(tmp_path, reg, template, cut, extra=("--normal", "0,0,1"))
    err = capsys.readouterr().err
    assert code == 2 and not out.exists(), err
    assert f"{cut}: markups[0] ('cut').controlPoints[1] (label 'end')" in err, err
    assert f"positionStatus {status!r}" in err and 'allowed: "defined"' in err, err
    assert err.count("\n") == 1


def test_defined_and_absent_status_are_placed_points(scene):
    # A file that predates positionStatus (no field) plans as one with "defined".
    tmp_path, T, reg, template = scene
    line = markup_object("Line", to_image(T, [ENTRY, END]), name="cut")
    del line["controlPoints"][0]["positionStatus"]
    cut = write_markups(tmp_path / "cut.mrk.json", line)
    (markup,) = read_markups_json(cut)
    np.testing.assert_allclose(markup.points, to_image(T, [ENTRY, END]))
    code, out = _plan(tmp_path, reg, template, cut, extra=("--normal", "0,0,1"))
    assert code == 0 and out.exists()


def test_a_normal_along_the_line_or_missing_is_refused(scene, capsys):
    tmp_path, T, reg, template = scene
    line = write_markups(tmp_path / "l.mrk.json", markup_object("Line", to_image(T, [ENTRY, END])))
    code, _ = _plan(tmp_path, reg, template, line)
    assert code == 2 and "needs exactly one source" in capsys.readouterr().err
    code, _ = _plan(tmp_path, reg, template, line, extra=("--normal", "0,1,0.5"))
    assert code == 2 and "off perpendicular to the line" in capsys.readouterr().err


@pytest.mark.slow
def test_the_shipped_example_plans_a_cut_that_runs(tmp_path):
    """README's workflow on the shipped files, as a user types it; the speeds of the quick
    test template (about 10 s)."""
    files = ("fiducials.mrk.json", "digitised.csv", "cell_calibration.toml", "cut.mrk.json")
    for name in (*files, "curve.mrk.json", "surface.mrk.json"):
        shutil.copy(EXAMPLES / name, tmp_path)
    write_short_constraint_set(tmp_path / "quick.toml", depth_mm=4.0, cutting_mm_s=20.0)

    def usoctl(*args: str) -> str:
        done = subprocess.run(
            [sys.executable, "-m", "usoctl", *args], cwd=tmp_path, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr
        return done.stdout

    usoctl(
        "register-image",
        "fiducials.mrk.json",
        "digitised.csv",
        "--calibration",
        "cell_calibration.toml",
        "--out",
        "reg.toml",
    )
    usoctl(
        "plan",
        "cut.mrk.json",
        "--registration",
        "reg.toml",
        "--depth",
        "4",
        "--template",
        "quick.toml",
        "--out",
        "c.toml",
    )
    s = json.loads(usoctl("run", "c.toml", "--json", "--log", "log", "--quiet"))
    assert s["completed"] and s["floor_violation_mm"] == 0.0
    assert abs(s["depth_mm"] - 4.0) <= 0.01 and abs(s["length_mm"] - (100.0 - 6.4)) <= 0.05
    # The curved example: the Curve and the Plane markup plan a 60 mm path; its preview.
    usoctl("plan", "curve.mrk.json", "surface.mrk.json", "--registration", "reg.toml",
           "--depth", "4", "--template", "quick.toml", "--out", "curve.toml",
           "--tick-ms", "4")  # fmt: skip
    assert abs(load_plan(tmp_path / "curve.toml").length * 1e3 - 60.0) < 0.01
    preview = json.loads(
        usoctl("export", "curve.toml", "--registration", "reg.toml", "--out", "p", "--json")
    )
    assert preview["path_points"] == 61 and abs(preview["kerf_volume_mm3"] - 240.0) < 0.1


def test_plan_refuses_what_check_refuses_a_normal_into_the_bone(scene, capsys):
    """A Plane markup whose normal points into the bone: refused by the envelope preflight
    that check and run make, with check's own reason, and the file is not kept."""
    tmp_path, T, reg, template = scene
    line = markup_object("Line", to_image(T, [ENTRY, END]), name="cut")
    plane = markup_object("Plane", to_image(T, [ENTRY]), name="bone")
    plane["normal"] = (T[:3, :3].T @ -UP).tolist()  # into the bone
    cut = write_markups(tmp_path / "cut.mrk.json", line, plane)
    code, out = _plan(tmp_path, reg, template, cut)
    err = capsys.readouterr().err
    assert code == 2 and not out.exists() and err.count("\n") == 1, err
    assert "not kept: the planned cut is refused before any motion" in err
    # usoctl check of the same set (the plan made with the outward normal, turned): the same
    # refusal.
    code, good = _plan(tmp_path, reg, template, cut, extra=("--normal", "0,0,1"))
    assert code == 0
    flipped = tmp_path / "flipped.toml"
    text = good.read_text()
    flipped.write_text(
        text.replace(
            "normal = [0.000000000, 0.000000000, 1.000000000]", "normal = [0.0, 0.0, -1.0]"
        )
    )
    assert flipped.read_text() != text
    capsys.readouterr()
    assert main(["check", str(flipped), "--json"]) == 1
    refusal = json.loads(capsys.readouterr().out)["envelope"]["refusal"]
    assert "bone_keep_out" in refusal and refusal in err


@pytest.mark.parametrize(
    ("end", "reason"),
    [
        (ENTRY + np.array([0.0, 5.0, 0.0]), "it must be longer than the blade's edge, 6.4 mm"),
        (None, "out of reach"),
    ],
)
def test_plan_refuses_a_line_too_short_or_out_of_reach(scene, capsys, end, reason):
    tmp_path, T, reg, template = scene
    entry = ENTRY if end is not None else np.array([1500.0, 0.0, 150.0])
    end = end if end is not None else entry + np.array([0.0, 20.0, 0.0])
    line = write_markups(tmp_path / "l.mrk.json", markup_object("Line", to_image(T, [entry, end])))
    code, out = _plan(tmp_path, reg, template, line, extra=("--normal", "0,0,1"))
    err = capsys.readouterr().err
    assert code == 2 and reason in err and not out.exists() and err.count("\n") == 1, err


@pytest.mark.parametrize("command", ["plan", "register-image", "export", "run"])
def test_an_unwritable_out_or_log_is_one_line_naming_it(scene, capsys, command):
    """The round trip's outputs in a folder nobody may write to (/proc): one line, exit 2."""
    tmp_path, T, reg, template = scene
    line = write_markups(tmp_path / "l.mrk.json", markup_object("Line", to_image(T, [ENTRY, END])))
    if command == "plan":
        argv = ["plan", str(line), "--registration", str(reg), "--depth", "1", "--normal"]
        argv += ["0,0,1", "--template", str(template), "--out", "/proc/x.toml"]
        said = "/proc/x.toml: cannot write the constraint set"
    elif command == "register-image":
        argv = ["register-image", str(EXAMPLES / "fiducials.mrk.json")]
        argv += [str(EXAMPLES / "digitised.csv"), "--calibration"]
        argv += [str(EXAMPLES / "cell_calibration.toml"), "--out", "/proc/x.toml"]
        said = "/proc/x.toml: cannot write the registration file"
    elif command == "export":
        argv = ["export", str(template), "--registration", str(reg), "--out", "/proc/x"]
        said = "--out '/proc/x': cannot create the folder"
    else:
        argv = ["run", str(template), "--log", "/proc/x.toml"]
        said = "--log '/proc/x.toml': cannot create the folder"
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usoctl {command}: error: ") and said in err, err
    assert err.count("\n") == 1


def test_usoctl_version(capsys):
    import usoctl

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out == f"usoctl {usoctl.__version__}\n"
