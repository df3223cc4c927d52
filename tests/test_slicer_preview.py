"""``usoctl export`` of a constraint set: the planned cut, floor and kerf volume in image
coordinates, read back as Slicer reads them (markups, an OBJ model with its SPACE header)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scenes import write_short_constraint_set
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
from usoctl.slicer.markups import markup_object, read_markups_json
from usoctl.slicer.registration import load_registration


def _read_obj(path):
    v, f = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:]])
        elif line.startswith("f "):
            f.append([int(x) - 1 for x in line.split()[1:]])
    return np.array(v), np.array(f)


def _export(plan_path, reg, out, capsys) -> dict:
    capsys.readouterr()
    argv = ["export", str(plan_path), "--registration", str(reg), "--out", str(out), "--json"]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_a_line_plan_is_previewed_in_image_coordinates(tmp_path, capsys):
    plan_path = tmp_path / "short.toml"
    write_short_constraint_set(plan_path)  # 10 mm, 1 mm deep, floor margin 0.05 mm
    plan = load_plan(plan_path)
    T = known_transform()
    reg = load_registration(write_registration(tmp_path / "reg.toml", T))
    written = _export(plan_path, reg.source, tmp_path / "preview", capsys)
    names = sorted(p.split("/")[-1] for p in written["files"])
    assert names == ["short_cut.mrk.json", "short_floor.mrk.json", "short_kerf.obj"]
    folder = tmp_path / "preview"
    (cut,) = read_markups_json(folder / "short_cut.mrk.json")
    assert cut.type == "Line" and cut.labels == ("entry", "end")
    np.testing.assert_allclose(
        reg.to_base(cut.points), [plan.entry * 1e3, plan.end * 1e3], atol=1e-6
    )
    (floor,) = read_markups_json(folder / "short_floor.mrk.json")
    below = reg.to_base(floor.points) - reg.to_base(cut.points)
    np.testing.assert_allclose(below, np.tile(-plan.normal * 1.05, (2, 1)), atol=1e-6)
    # The kerf: a closed volume 10 mm long, 1 mm wide (the blade's thickness), 1 mm deep,
    # between the surface and the target depth, in the image frame.
    header = (folder / "short_kerf.obj").read_text().splitlines()[0]
    assert header == "# SPACE=LPS"
    v, f = _read_obj(folder / "short_kerf.obj")
    mesh = trimesh.Trimesh(reg.to_base(v), f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(10.0 * 1.0 * 1.0, rel=1e-6)  # positive: outward faces
    assert written["kerf_volume_mm3"] == pytest.approx(mesh.volume, rel=1e-5)  # 1e-6 mm in the file
    F = plan.plan_frame
    local = (mesh.vertices - F[:3, 3] * 1e3) @ F[:3, :3]
    np.testing.assert_allclose(local.min(axis=0), [0.0, -0.5, -1.0], atol=1e-6)
    np.testing.assert_allclose(local.max(axis=0), [10.0, 0.5, 0.0], atol=1e-6)


def test_a_curve_plan_is_previewed_along_its_path(tmp_path, capsys):
    T = known_transform()
    reg_path = write_registration(tmp_path / "reg.toml", T)
    template = curve_template(tmp_path / "t.toml")
    control = arc_control_points(np.array([630.0, -50.0, 150.0]), 80.0, 30.0, 5)
    curve = write_markups(tmp_path / "c.mrk.json", markup_object("Curve", to_image(T, control)))
    plan_path = tmp_path / "arc.toml"
    argv = ["plan", str(curve), "--registration", str(reg_path), "--depth", "1", "--normal"]
    argv += ["0,0,1", "--template", str(template), "--tick-ms", "4"]
    assert main([*argv, "--out", str(plan_path)]) == 0
    plan = load_plan(plan_path)
    written = _export(plan_path, reg_path, tmp_path / "preview", capsys)
    reg = load_registration(reg_path)
    (cut,) = read_markups_json(tmp_path / "preview" / "arc_cut.mrk.json")
    assert cut.type == "Curve" and written["path_points"] == len(cut.points) == 31  # 1 mm apart
    on_path = reg.to_base(cut.points)
    coords = plan.path.locate(on_path / 1e3).coords
    assert np.abs(coords[:, 1:]).max() < 1e-9  # on the path, on its surface
    np.testing.assert_allclose(coords[[0, -1], 0], [0.0, plan.length], atol=1e-9)
    (floor,) = read_markups_json(tmp_path / "preview" / "arc_floor.mrk.json")
    depth = -plan.path.locate(reg.to_base(floor.points) / 1e3).coords[:, 2] * 1e3
    np.testing.assert_allclose(depth, plan.floor_depth * 1e3, atol=1e-6)
    v, f = _read_obj(tmp_path / "preview" / "arc_kerf.obj")
    mesh = trimesh.Trimesh(reg.to_base(v), f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    # Along an 80 mm bend the sides are 30 (1 +- 0.5 / 80) mm long: the volume is 30 mm^3
    # (the chords between the 1 mm points shorten it by a few parts per million).
    assert mesh.volume == pytest.approx(30.0, rel=1e-4)


def test_a_constraint_set_that_does_not_load_is_refused(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[procedure]\nname = 'x'\n")
    reg = write_registration(tmp_path / "reg.toml", known_transform())
    argv = ["export", str(bad), "--registration", str(reg), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and err.count("\n") == 1
