"""``usoctl plan`` of a Slicer Curve markup: a curved path through every control point, on the
plane of the normal; each curve type accepted or refused by name; a Curve cut end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from slicer_scenes import (
    arc_control_points,
    curve_template,
    known_transform,
    to_image,
    write_markups,
    write_registration,
)

from usoctl.cli import main
from usoctl.plan import load_plan
from usoctl.slicer.markups import markup_object

#: [mm] The arc the tests draw: centre, radius (above the blade's 40.9 mm at lateral 0.25 mm).
CENTRE, RADIUS = np.array([630.0, -50.0, 150.0]), 80.0


@pytest.fixture
def scene(tmp_path):
    T = known_transform()
    reg = write_registration(tmp_path / "reg.toml", T)
    template = curve_template(tmp_path / "curve_template.toml")
    return tmp_path, T, reg, template


def _plan(tmp_path, reg, template, *files, extra=()) -> tuple[int, object]:
    out = tmp_path / "curve_cut.toml"
    argv = ["plan", *map(str, files), "--registration", str(reg), "--depth", "1"]
    argv += ["--tick-ms", "4"]  # the rehearsal at the end-to-end test's tick: 4x quicker
    code = main([*argv, "--template", str(template), "--out", str(out), *extra])
    return code, out


def _curve_file(tmp_path, T, points_base, kind="Curve", name="osteotomy", extra=()):
    curve = markup_object(kind, to_image(T, points_base), name=name)
    return write_markups(tmp_path / "curve.mrk.json", curve, *extra)


def test_a_cardinal_curve_is_a_path_through_every_control_point(scene, capsys):
    tmp_path, T, reg, template = scene
    control = arc_control_points(CENTRE, RADIUS, 30.0, 5)
    curve = _curve_file(tmp_path, T, control)
    code, out = _plan(tmp_path, reg, template, curve, extra=("--normal", "0,0,1"))
    stdout = capsys.readouterr().out
    assert code == 0, capsys.readouterr().err
    assert "cardinal path through 5 control points" in stdout
    text = out.read_text()
    assert 'interpolation = "spline"' in text and "[path]" in text
    plan = load_plan(out)
    assert plan.path is not None and plan.path.curved
    # Through every control point (the stations are 0.25 mm apart: the nearest is within
    # half of that along the path, and on it).
    for p in control:
        d = np.linalg.norm(plan.path.c * 1e3 - p, axis=1)
        assert d.min() < 0.13
        coords = plan.path.locate((p / 1e3)[None]).coords[0]
        assert abs(coords[1]) < 1e-6 and abs(coords[2]) < 1e-6
    # The spline of 5 points on the arc stays on the arc (not a polygon's chords: those are
    # 0.18 mm inside it at their middles).
    r = np.linalg.norm(plan.path.c[:, :2] * 1e3 - CENTRE[:2], axis=1)
    assert np.abs(r - RADIUS).max() < 0.01
    assert plan.length * 1e3 == pytest.approx(30.0, abs=0.01)
    np.testing.assert_allclose(plan.normal, [0.0, 0.0, 1.0], atol=1e-9)
    # The written points: at most 1 mm apart (the default spacing), the control points among
    # them.
    written = np.array(
        [json.loads(line.strip().rstrip(",")) for line in text.splitlines() if line[:5] == "    ["]
    )
    assert np.linalg.norm(np.diff(written, axis=0), axis=1).max() <= 1.0 + 1e-9
    for p in control:
        assert np.linalg.norm(written - p, axis=1).min() < 1e-5


def test_the_curve_spacing_is_the_largest_step_of_the_written_points(scene):
    tmp_path, T, reg, template = scene
    control = arc_control_points(CENTRE, RADIUS, 30.0, 4)
    curve = _curve_file(tmp_path, T, control)
    extra = ("--normal", "0,0,1", "--curve-spacing", "0.4")
    code, out = _plan(tmp_path, reg, template, curve, extra=extra)
    assert code == 0
    plan = load_plan(out)
    assert plan.length * 1e3 == pytest.approx(30.0, abs=0.01)
    rows = [line for line in out.read_text().splitlines() if line.startswith("    [")]
    # 3 segments of 10 mm chord, 25 pieces each at 0.4 mm, plus the first point.
    assert len(rows) == 3 * 25 + 1


def test_a_linear_curve_is_straight_segments(scene, capsys):
    tmp_path, T, reg, template = scene
    # Straight control points: a straight polyline path.
    straight = np.array([[550.0, -50.0, 150.0], [550.0, -42.0, 150.0], [550.0, -30.0, 150.0]])
    curve = _curve_file(tmp_path, T, straight)
    code, out = _plan(
        tmp_path, reg, template, curve, extra=("--normal", "0,0,1", "--curve", "linear")
    )
    assert code == 0, capsys.readouterr().err
    assert 'interpolation = "polyline"' in out.read_text()
    plan = load_plan(out)
    assert plan.length * 1e3 == pytest.approx(20.0, abs=1e-6) and not plan.path.curved
    # The arc's points joined straight: a corner at each control point, which no blade can
    # follow: refused with where along the path.
    control = arc_control_points(CENTRE, RADIUS, 30.0, 5)
    curve = _curve_file(tmp_path, T, control)
    code, out = _plan(
        tmp_path, reg, template, curve, extra=("--normal", "0,0,1", "--curve", "linear")
    )
    err = capsys.readouterr().err
    assert code == 2 and "path refused (at s = " in err and "bend" in err, err
    assert not out.exists()


def test_a_plane_markup_gives_the_curve_its_normal(scene):
    tmp_path, T, reg, template = scene
    control = arc_control_points(CENTRE, RADIUS, 30.0, 5)
    tilted = np.array([0.05, 0.08, 1.0])  # 5.4 deg off: turned onto the points' plane
    R = T[:3, :3]
    plane = markup_object("Plane", to_image(T, control[:1]), name="bone")
    plane["normal"] = (R.T @ tilted).tolist()
    curve = _curve_file(tmp_path, T, control, extra=(plane,))
    code, out = _plan(tmp_path, reg, template, curve)
    assert code == 0
    assert "onto the control points' plane" in out.read_text()
    np.testing.assert_allclose(load_plan(out).normal, [0.0, 0.0, 1.0], atol=1e-9)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ("closed", "a ClosedCurve markup: a kerf is open"),
        ("one point", "the Curve has 1 defined control points; allowed: at least 2"),
        ("off plane", "mm off the surface plane (through the first point"),
        ("and a line", "1 Curve and 1 Line markups; allowed: exactly one Curve or one Line"),
        ("loop", "the Curve ends 0 mm from where it starts"),
        ("steep normal", "deg off the normal of the plane of the Curve's control points"),
    ],
)
def test_curves_the_blade_cannot_cut_are_refused_by_name(scene, capsys, change, reason):
    tmp_path, T, reg, template = scene
    control = arc_control_points(CENTRE, RADIUS, 30.0, 5)
    kind, extra, normal = "Curve", (), "0,0,1"
    if change == "closed":
        kind = "ClosedCurve"
    elif change == "one point":
        control = control[:1]
    elif change == "off plane":
        control[2, 2] += 0.5
    elif change == "and a line":
        extra = (markup_object("Line", to_image(T, control[[0, -1]]), name="line"),)
    elif change == "loop":
        control = np.vstack([control, control[:1]])
    elif change == "steep normal":
        normal = "0,0.5,1"
    curve = _curve_file(tmp_path, T, control, kind=kind, extra=extra)
    code, out = _plan(tmp_path, reg, template, curve, extra=("--normal", normal))
    err = capsys.readouterr().err
    assert code == 2 and reason in err and err.count("\n") == 1 and not out.exists(), err
    assert str(curve) in err or "--normal" in err, err


def test_a_curve_markup_cuts_along_its_path(scene, capsys):
    """Plan from a Curve, then cut it (a 30 mm arc 1 mm deep at 5 mm/s, 4 ms ticks: 4 s)."""
    tmp_path, T, reg, template = scene
    control = arc_control_points(CENTRE, RADIUS, 30.0, 5)
    curve = _curve_file(tmp_path, T, control)
    code, out = _plan(tmp_path, reg, template, curve, extra=("--normal", "0,0,1"))
    assert code == 0
    capsys.readouterr()
    log = tmp_path / "run"
    argv = ["run", str(out), "--log", str(log), "--json", "--quiet", "--tick-ms", "4"]
    code = main(argv)
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["completed"], summary["fault_message"]
    # The curved-path metrics (along the path, the local depth).
    assert summary["plan"]["path"]["arc_length_mm"] == pytest.approx(30.0, abs=0.01)
    assert summary["floor_violation_mm"] == 0.0 and summary["steps_held"] == 0
    assert summary["rmse_mm"] <= 1e-3
    assert abs(summary["depth_mm"] - 1.0) <= 0.01
    # The tip travels the path less the blade's edge (6.4 mm): it cuts between the ends.
    assert abs(summary["length_mm"] - (30.0 - 6.4)) <= 0.1


def _patch_model(tmp_path, T, space="LPS"):
    """A convex patch as Slicer exports a model: z = 150 - (x - 560)^2 / 300 (radius 150 mm
    across x) over a 1 mm grid around the arc, in the image frame (OBJ, with its SPACE)."""
    x = np.arange(535.0, 600.0, 1.0)
    y = np.arange(-60.0, 0.0, 1.0)
    X, Y = np.meshgrid(x, y)
    Z = 150.0 - (X - 560.0) ** 2 / 300.0
    base = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    nx = len(x)
    faces = []
    for j in range(len(y) - 1):
        for i in range(nx - 1):
            a = j * nx + i
            faces += [(a, a + 1, a + nx + 1), (a, a + nx + 1, a + nx)]
    image = to_image(T, base)
    if space == "RAS":
        image = image * [-1.0, -1.0, 1.0]
    lines = [f"# SPACE={space}"] + [f"v {a:.9f} {b:.9f} {c:.9f}" for a, b, c in image]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    model = tmp_path / f"bone_{space}.obj"
    model.write_text("\n".join(lines) + "\n")
    return model, lambda xy: 150.0 - (xy[:, 0] - 560.0) ** 2 / 300.0


@pytest.mark.parametrize("space", ["LPS", "RAS"])
def test_a_curve_on_a_surface_model_follows_the_model(scene, capsys, space):
    tmp_path, T, reg, template = scene
    model, height = _patch_model(tmp_path, T, space)
    # An arc in xy (radius 80 mm) lifted onto the patch: the control points on its surface.
    control = arc_control_points(np.array([640.0, -50.0, 0.0]), 80.0, 30.0, 5)
    control[:, 2] = height(control)
    curve = _curve_file(tmp_path, T, control)
    code, out = _plan(tmp_path, reg, template, curve, extra=("--surface-model", str(model)))
    assert code == 0, capsys.readouterr().err
    assert "on the model" in capsys.readouterr().out
    text = out.read_text()
    assert 'surface = "mesh"' in text and 'mesh = "curve_cut_surface.stl"' in text
    plan = load_plan(out)
    assert plan.surface is not None and plan.surface.kind == "triangle mesh"
    # The path lies on the patch and passes through every control point.
    c = plan.path.c * 1e3
    assert np.abs(c[:, 2] - height(c)).max() < 0.01  # the 1 mm facets: 0.8 um chord error
    for p in control:
        assert np.linalg.norm(c - p, axis=1).min() < 0.13
    # Its normals are the patch's: tilted across x by the slope.
    slope = -2.0 * (c[:, 0] - 560.0) / 300.0
    expected = np.column_stack([-slope, np.zeros_like(slope), np.ones_like(slope)])
    expected /= np.linalg.norm(expected, axis=1)[:, None]
    assert np.abs(plan.path.n - expected).max() < 0.02


def test_a_surface_model_with_a_normal_or_for_a_line_is_refused(scene, capsys):
    tmp_path, T, reg, template = scene
    model, height = _patch_model(tmp_path, T)
    control = arc_control_points(np.array([640.0, -50.0, 0.0]), 80.0, 30.0, 5)
    control[:, 2] = height(control)
    curve = _curve_file(tmp_path, T, control)
    extra = ("--surface-model", str(model), "--normal", "0,0,1")
    code, out = _plan(tmp_path, reg, template, curve, extra=extra)
    err = capsys.readouterr().err
    assert code == 2 and "a surface model" in err and "allowed: one of them" in err, err
    line = markup_object("Line", to_image(T, control[[0, -1]]), name="line")
    lines = write_markups(tmp_path / "line.mrk.json", line)
    code, _ = _plan(tmp_path, reg, template, lines, extra=extra)
    err = capsys.readouterr().err
    assert code == 2 and "for a Curve markup" in err, err
    # A control point off the model: refused by the constraint set's rule, nothing kept.
    control[2, 2] += 1.0
    curve = _curve_file(tmp_path, T, control)
    code, out = _plan(tmp_path, reg, template, curve, extra=("--surface-model", str(model)))
    err = capsys.readouterr().err
    assert code == 2 and "point 2 (" in err and "1 mm above the triangle mesh" in err, err
    assert not out.exists()
    assert not (tmp_path / "curve_cut_surface.stl").exists()
