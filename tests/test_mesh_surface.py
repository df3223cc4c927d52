"""The bone surface as a triangle mesh (STL, OBJ, PLY): the shipped sacrum mesh agrees with the
height map it was made from within the triangulation's error, the S-curve on it plans and cuts
like on the height map, and every bad mesh is refused with its file, reason and what is allowed.

The triangulation's error, stated: the mesh interpolates the height map's grid samples linearly
on triangles of longest edge d (the 1 mm grid cells' diagonals, d = sqrt(2) mm), so its height
is within M d^2 / 8 of the bicubic spline's, M the largest second directional derivative of the
spline (the spectral norm of its Hessian; M d^2 / 8 = 1.7 um here), plus the float32 rounding
of a binary STL (1e-5 mm at 550 mm). The blended vertex normals are measured within 5.6e-4 deg
of the spline's (checked against 2e-3 deg); the facets' own slopes are only within M d / 2 rad
(0.27 deg), the bound the blend beats.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from fuzzing import byte_edits, check_message, cli, fuzz_settings, refusal, write
from hypothesis import given
from hypothesis import strategies as st

from usoctl.drivers.kinematic import KinematicPlant
from usoctl.errors import UsoctlError
from usoctl.geometry.mesh import MeshSurface, read_mesh
from usoctl.motion import CutProgram
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut
from usoctl.runtime.run import run_cut

ROOT = Path(__file__).resolve().parents[1]
CONSTRAINTS = ROOT / "constraints"
HEIGHT_SET = CONSTRAINTS / "sacral_s_curve.toml"
MESH_SET = CONSTRAINTS / "sacral_s_curve_mesh.toml"
STL = CONSTRAINTS / "sacrum_patch.stl"
#: [mm] The mesh's band of the patch (examples/make_sacrum_mesh.py).
X_RANGE_MM = (520.0, 580.0)
#: [m] The longest triangle edge (a 1 mm cell's diagonal) and the float32 rounding of an STL.
EDGE = np.sqrt(2.0) * 1e-3
FLOAT32 = 2e-8
#: [deg] The blended normals' measured agreement (5.6e-4 deg), with margin.
NORMAL_TOL_DEG = 2e-3


@pytest.fixture(scope="module")
def plans():
    return load_plan(HEIGHT_SET), load_plan(MESH_SET)


def curvature_bound(surface) -> float:
    """M [1/m]: the largest spectral norm of the height map's Hessian over the mesh's band."""
    x = surface.x[(surface.x >= X_RANGE_MM[0] / 1e3) & (surface.x <= X_RANGE_MM[1] / 1e3)]
    y = surface.y
    hxx = surface._spline(x, y, dx=2)
    hyy = surface._spline(x, y, dy=2)
    hxy = surface._spline(x, y, dx=1, dy=1)
    hessians = np.stack([np.stack([hxx, hxy], -1), np.stack([hxy, hyy], -1)], -2)
    return float(np.abs(np.linalg.eigvalsh(hessians)).max())


def random_points(count: int, seed: int = 0, inset_mm: float = 0.5) -> np.ndarray:
    """Random points over the mesh, ``inset_mm`` inside its edges."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(X_RANGE_MM[0] + inset_mm, X_RANGE_MM[1] - inset_mm, count) / 1e3
    y = rng.uniform(-65.0 + inset_mm, 65.0 - inset_mm, count) / 1e3
    return np.column_stack([x, y, np.zeros(count)])


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.einsum("kj,kj->k", a, b), -1.0, 1.0)))


def test_the_mesh_agrees_with_the_height_map_it_was_made_from(plans):
    height_map, mesh = plans[0].surface, plans[1].surface
    assert isinstance(mesh, MeshSurface)
    bound = curvature_bound(height_map) * EDGE**2 / 8.0
    assert 1e-6 < bound < 2e-6  # the patch's radii of 150 and 250 mm: 1.7 um
    p = random_points(20000)
    assert mesh.contains(p).all()
    dh = np.abs(mesh.height(p) - height_map.height(p))
    assert dh.max() <= bound + FLOAT32, dh.max()
    assert dh.max() > 0.2 * bound  # the linear interpolation's error, seen
    # Normals: within the facet slopes' bound everywhere; one cell in from the edges (where the
    # vertex normals average triangles on every side) within the measured agreement.
    facet_slope_bound = np.degrees(curvature_bound(height_map) * EDGE / 2.0)
    dn = angles_deg(mesh.normal(p), height_map.normal(p))
    assert dn.max() <= facet_slope_bound, dn.max()
    inner = random_points(20000, inset_mm=1.5)
    dn = angles_deg(mesh.normal(inner), height_map.normal(inner))
    assert dn.max() <= NORMAL_TOL_DEG < facet_slope_bound, dn.max()
    # At the vertices, the mesh is the grid sample (up to the STL's float32).
    vertices = mesh.vertices[::97]
    np.testing.assert_allclose(mesh.height(vertices), vertices[:, 2], atol=1e-12)
    np.testing.assert_allclose(height_map.height(vertices), vertices[:, 2], atol=FLOAT32)


@pytest.mark.parametrize("file_type", ["stl_ascii", "obj", "ply"])
def test_every_format_reads_the_same_surface(tmp_path, file_type):
    vertices, faces = read_mesh(STL)
    stl = MeshSurface(vertices, faces)
    out = tmp_path / f"patch.{file_type.split('_')[0]}"
    trimesh.Trimesh(vertices * 1e3, faces, process=False).export(out, file_type=file_type)
    other = MeshSurface(*read_mesh(out))
    assert len(other.faces) == len(faces) == 15600
    p = random_points(2000, seed=1)
    np.testing.assert_allclose(other.height(p), stl.height(p), atol=1e-9)
    assert angles_deg(other.normal(p), stl.normal(p)).max() < 1e-5


def test_the_s_curve_on_the_mesh_plans_like_on_the_height_map(plans):
    a, b = plans
    bound = curvature_bound(a.surface) * EDGE**2 / 8.0 + FLOAT32
    assert a.path.stations == b.path.stations
    assert b.length == pytest.approx(a.length, abs=1e-6)
    assert np.abs(b.path.c - a.path.c).max() <= 2 * bound  # heights, and the arc they stretch
    assert angles_deg(b.path.n, a.path.n).max() <= NORMAL_TOL_DEG
    # Tangents: station chords on the facets, within the facet slopes' bound M d / 2.
    facet_slope_bound = np.degrees(curvature_bound(a.surface) * EDGE / 2.0)
    assert angles_deg(b.path.t, a.path.t).max() <= facet_slope_bound
    np.testing.assert_array_equal(b.pass_depths(), a.pass_depths())
    assert b.summary_dict()["path"]["surface"] == "triangle mesh"
    # The motion program: the same segments, every target within the surface's agreement.
    start = np.eye(4)
    start[:3, 3] = a.path.c[0] + 0.05 * a.path.n[0]
    pa, pb = CutProgram(a, start), CutProgram(b, start)
    assert [s.phase for s in pa.segments] == [s.phase for s in pb.segments]
    assert pb.duration == pytest.approx(pa.duration, abs=1e-3)
    ta, tb = np.eye(4), np.eye(4)
    worst_p, worst_r = 0.0, 0.0
    for sa, sb in zip(pa.segments, pb.segments, strict=True):
        assert sb.duration == pytest.approx(sa.duration, abs=1e-3)
        for f in np.linspace(0.02, 0.98, 40):  # the same fraction of each segment
            assert pa.sample(sa.t0 + f * sa.duration, ta) == pb.sample(sb.t0 + f * sb.duration, tb)
            worst_p = max(worst_p, float(np.linalg.norm(ta[:3, 3] - tb[:3, 3])))
            worst_r = max(worst_r, float(np.abs(ta[:3, :3] - tb[:3, :3]).max()))
    assert worst_p <= 2e-6, worst_p  # [m]: the heights' 1.7 um, and the timing's 1e-3 s x speed
    assert worst_r <= np.radians(facet_slope_bound), worst_r  # the orientation follows t, n


def _mesh_set(tmp_path: Path, mesh: Path | str, *, short: bool = False) -> Path:
    """The mesh S-curve set reading ``mesh`` (its first 15 mm, 1 mm deep, at quick speeds
    when ``short``)."""
    text = MESH_SET.read_text().replace('mesh = "sacrum_patch.stl"', f'mesh = "{mesh}"')
    if short:
        points = re.search(r"points_mm = \[\n(.*?)\n\]", text, re.S)
        assert points is not None
        first = "\n".join(points.group(1).splitlines()[:4])
        text = text.replace(points.group(0), f"points_mm = [\n{first}\n]")
        for old, new in {
            "target_mm = 4.0": "target_mm = 1.0",
            "per_pass_mm = 4.0": "per_pass_mm = 1.0",
            "approach_height_mm = 10.0": "approach_height_mm = 3.0",
            "cutting_mm_s = 3.0": "cutting_mm_s = 6.0",
            "insertion_mm_s = 1.0": "insertion_mm_s = 5.0",
            "retraction_mm_s = 5.0": "retraction_mm_s = 20.0",
            "approach_mm_s = 20.0": "approach_mm_s = 50.0",
            "max_acceleration_mm_s2 = 50.0": "max_acceleration_mm_s2 = 200.0",
            "max_jerk_mm_s3 = 500.0": "max_jerk_mm_s3 = 5000.0",
        }.items():
            assert old in text
            text = text.replace(old, new)
    out = tmp_path / "mesh_set.toml"
    out.write_text(text)
    return out


def test_a_short_cut_on_the_mesh_completes_with_no_floor_violation(tmp_path, robot):
    plan = load_plan(_mesh_set(tmp_path, STL, short=True))
    assert isinstance(plan.surface, MeshSurface) and 15e-3 < plan.length < 16e-3
    setup = build_cut(plan, tick_s=4e-3, robot=robot)
    result, summary = run_cut(setup, KinematicPlant(), tmp_path / "run")
    assert result.completed, summary["fault_message"]
    assert summary["floor_violation_mm"] == 0.0
    assert summary["steps_held"] == 0
    assert summary["rmse_mm"] <= 1e-3
    assert abs(summary["depth_mm"] - 1.0) <= 0.01


# -- refusals ---------------------------------------------------------------------------------


def _patch() -> tuple[np.ndarray, np.ndarray]:
    """The shipped mesh's vertices [mm] and faces."""
    vertices, faces = read_mesh(STL)
    return vertices * 1e3, faces


def _near(vertices: np.ndarray, faces: np.ndarray, x: float, y: float, r: float) -> np.ndarray:
    """(F,) mask of the triangles with a corner within ``r`` [mm] of (x, y)."""
    corner = vertices[faces][:, :, :2]
    return (np.linalg.norm(corner - (x, y), axis=2) < r).any(axis=1)


def _extra(vertices, faces, triangles_mm) -> tuple[np.ndarray, np.ndarray]:
    tri = np.asarray(triangles_mm, dtype=float).reshape(-1, 3)
    new = len(vertices) + np.arange(len(tri)).reshape(-1, 3)
    return np.vstack([vertices, tri]), np.vstack([faces, new])


def _folded():
    v, f = _patch()
    copy = f[_near(v, f, 550.0, 0.0, 2.0)]
    top = v[copy].reshape(-1, 3) + np.array([0.0, 0.0, 2.0])  # a second sheet 2 mm above the path
    return _extra(v, f, top)


def _holed():
    v, f = _patch()
    return v, f[~_near(v, f, 549.2, 2.5, 0.8)]  # between two given points


def _cropped():
    v, f = _patch()
    return v, f[(v[f][:, :, 1] >= -40.0).all(axis=1)]


def _degenerate():
    v, f = _patch()
    return _extra(v, f, [[549.5, -0.5, 155.0], [550.5, 0.5, 155.0], [550.0, 0.0, 155.0]])


def _vertical():
    v, f = _patch()
    return _extra(v, f, [[549.5, -0.5, 150.0], [550.5, 0.5, 150.0], [550.0, 0.0, 160.0]])


def _stacked():
    v, f = _patch()
    big = [[515.0, -70.0, 100.0], [590.0, -70.0, 100.0], [550.0, 75.0, 100.0]]
    return _extra(v, f, np.array(big * 4000) - np.repeat(np.arange(4000.0), 3)[:, None] * 0.01)


def _in_metres():
    v, f = _patch()
    return v / 1e3, f


MESH_REFUSALS = {
    "two surface points above one another": (_folded, "not a height field at ("),
    "a hole under the path": (_holed, "the path leaves the triangle mesh"),
    "the path leaving the mesh": (_cropped, "is outside the triangle mesh's triangles"),
    "a degenerate triangle": (_degenerate, "is degenerate (zero-area)"),
    "a vertical facet": (_vertical, "is vertical"),
    "a mesh in metres": (_in_metres, "under none of the path's points"),
    "thousands of stacked triangles": (_stacked, "mm bucket grid (huge or overlapping"),
}


@pytest.mark.parametrize("case", list(MESH_REFUSALS))
def test_a_bad_mesh_is_refused_with_its_reason(tmp_path, case):
    make, reason = MESH_REFUSALS[case]
    vertices, faces = make()
    mesh = tmp_path / "bad.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(mesh)
    set_path = _mesh_set(tmp_path, mesh)
    with pytest.raises(UsoctlError) as e:
        load_plan(set_path)
    message = check_message(e.value, str(set_path))
    assert reason in message, message
    assert "allowed" in message, message
    assert ("[path.mesh]" in message) == (
        case not in ("a hole under the path", "the path leaving the mesh")
    ), message


FILE_REFUSALS = {
    "missing.stl": (None, "cannot read"),
    "empty.stl": (b"", "is empty"),
    "no_solid.stl": (b"solid patch\nendsolid patch\n", "is empty (no vertices)"),
    "short.stl": (STL.read_bytes()[:5000], "not 84 + 50 n for a binary STL of n = 15600"),
    "points.ply": (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n",
        "is not a triangle mesh but a PointCloud of 3 vertices",
    ),
    "lines.obj": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\nl 2 3\n", "is not a triangle mesh"),
    "nan.obj": (b"v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite vertex coordinates"),
    "patch.vtk": (b"# vtk DataFile\n", "allowed: .stl, .obj, .ply"),
}


@pytest.mark.parametrize("name", list(FILE_REFUSALS))
def test_a_bad_mesh_file_is_refused_with_its_reason(tmp_path, capsys, name):
    data, reason = FILE_REFUSALS[name]
    mesh = tmp_path / name
    if data is not None:
        mesh.write_bytes(data)
    set_path = _mesh_set(tmp_path, mesh)
    with pytest.raises(UsoctlError) as e:
        load_plan(set_path)
    message = check_message(e.value, str(set_path), "[path.mesh]", str(mesh))
    assert reason in message, message
    code, _, err = cli(capsys, ["check", set_path])
    assert code == 2 and message in err, err


def test_mesh_keys_belong_to_a_mesh_surface(tmp_path):
    text = HEIGHT_SET.read_text().replace(
        'height_map = "sacrum_patch.csv"', f'height_map = "{CONSTRAINTS}/sacrum_patch.csv"'
    )
    bad = tmp_path / "both.toml"
    bad.write_text(
        text.replace('surface = "height_map"', f'surface = "height_map"\nmesh = "{STL}"')
    )
    with pytest.raises(UsoctlError, match="mesh"):
        load_plan(bad)
    wrong = tmp_path / "kind.toml"
    wrong.write_text(text.replace('surface = "height_map"', 'surface = "stl"'))
    with pytest.raises(UsoctlError, match=r"allowed: \['height_map', 'mesh', 'plane'\]"):
        load_plan(wrong)


# -- fuzzed mesh files ------------------------------------------------------------------------


def _small_meshes() -> dict[str, bytes]:
    """A 10 mm triangulation of the patch in each format (small, for fuzzing)."""
    v, _ = _patch()
    keep = (np.mod(v[:, 0], 10.0) == 0) & (np.mod(v[:, 1] + 65.0, 10.0) == 0)
    grid = v[keep]
    xs, ys = np.unique(grid[:, 0]), np.unique(grid[:, 1])
    index = np.arange(len(grid)).reshape(len(xs), len(ys))  # read_mesh sorts by x, then y
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
    c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
    mesh = trimesh.Trimesh(
        grid,
        np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])]),
        process=False,
    )
    out = {}
    for suffix, file_type in [
        (".stl", "stl"),
        (".stl", "stl_ascii"),
        (".obj", "obj"),
        (".ply", "ply"),
    ]:
        data = mesh.export(file_type=file_type)
        out[f"{file_type}{suffix}"] = data.encode() if isinstance(data, str) else data
    return out


_SMALL = _small_meshes()


@fuzz_settings(30)
@given(
    name=st.sampled_from(sorted(_SMALL)),
    data=st.data(),
)
def test_a_garbled_mesh_file_is_accepted_or_refused_with_a_typed_error(
    tmp_path, capsys, name, data
):
    base = _SMALL[name]
    kind = data.draw(st.sampled_from(["edits", "edits", "random"]), label="kind")
    blob = data.draw(byte_edits(base) if kind == "edits" else st.binary(max_size=400), label="f")
    mesh = write(tmp_path / f"fuzzed{Path(name).suffix}", blob)
    set_path = _mesh_set(tmp_path, mesh)
    message = refusal(lambda: load_plan(set_path), str(set_path))
    if message is not None:
        code, _, err = cli(capsys, ["check", set_path])
        assert code == 2 and message in err, (message, err)


def test_an_obj_of_two_coordinate_vertices_is_refused_naming_the_shape(tmp_path):
    # Found by the garbled-file test: trimesh reads "v x y" lines as (V, 2) vertices, and the
    # surface's normals then raised numpy's AxisError, untyped.
    from usoctl.geometry.mesh import MeshFileError

    bad = tmp_path / "flat.obj"
    bad.write_text("v 1 2\nv 3 4\nv 5 6\nf 1 2 3\n")
    with pytest.raises(MeshFileError, match=r"vertices of shape \(3, 2\); allowed: x, y, z"):
        read_mesh(bad)
