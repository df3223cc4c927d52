"""Curved paths: the local frame along the path, the closest-point query, the [path] table and
the paths the blade cannot follow (each refused with its reason and where along the path)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from path_scenes import arc_points, path_table, write_path_set

from usoctl.errors import ConfigError
from usoctl.geometry import HeightMapSurface, PlaneSurface, build_path
from usoctl.geometry.path import SurfacePath, minimum_radius
from usoctl.plan import load_plan
from usoctl.resources import default_constraint_set
from usoctl.transforms import frame_from_line

S_CURVE = Path(__file__).resolve().parents[1] / "constraints" / "sacral_s_curve.toml"


def _dome():
    x = np.linspace(0.49, 0.61, 61)
    y = np.linspace(-0.08, 0.08, 81)
    X, Y = np.meshgrid(x, y)
    return HeightMapSurface(x, y, 0.155 - (X - 0.55) ** 2 / 0.4 - Y**2 / 0.6)


def _s_path(amplitude=0.005):
    surface = _dome()
    u = np.linspace(-0.05, 0.05, 21)
    pts = np.column_stack([0.55 + amplitude * np.sin(2 * np.pi * (u + 0.05) / 0.1), u, 0 * u])
    return build_path(surface.project(pts), surface), surface


def test_straight_path_coordinates_are_the_plan_frame_coordinates():
    entry, end, normal = np.array([0.55, -0.05, 0.15]), np.array([0.55, 0.05, 0.15]), np.r_[0, 0, 1]
    path = build_path(np.array([entry, end]), PlaneSurface(entry, normal))
    assert not path.curved
    frame = frame_from_line(entry, end, normal)
    rng = np.random.default_rng(1)
    p = entry + rng.uniform(-0.03, 0.13, size=(500, 3)) * [0.05, 1.0, 0.1]
    expected = (p - frame[:3, 3]) @ frame[:3, :3]
    np.testing.assert_allclose(path.coordinates(p), expected, atol=1e-15)
    np.testing.assert_allclose(path.length, 0.1, atol=1e-15)


def test_compiled_query_equals_the_numpy_definition_and_its_gradient():
    path, _ = _s_path()
    rng = np.random.default_rng(2)
    p = path.c[rng.integers(0, path.stations, 300)] + rng.normal(scale=0.004, size=(300, 3))
    p = np.vstack([p, path.c[0] - 0.003 * path.t[0], path.c[-1] + 0.002 * path.t[-1]])
    fast, ref = path.locate(p), path.locate_reference(p)
    for a, b in zip(fast, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-15)
    eps = 1e-7
    for axis in range(3):
        dp = np.zeros(3)
        dp[axis] = eps
        fd = (path.locate(p + dp).coords - path.locate(p - dp).coords) / (2 * eps)
        np.testing.assert_allclose(fast.grads[:, :, axis], fd, atol=2e-8)


def test_frame_by_arc_length_and_closest_point_agree_and_are_continuous():
    path, _ = _s_path()
    s = np.linspace(0.001, path.length - 0.001, 4001)  # many points between stations
    frames = [path.frame_at(v) for v in s]
    lateral, height = 0.2e-3, -3e-3
    p = np.array([c + lateral * ln / np.linalg.norm(ln) + height * n for c, _, ln, n in frames])
    coords = path.coordinates(p)
    np.testing.assert_allclose(coords[:, 0], s, atol=1e-8)
    np.testing.assert_allclose(coords[:, 1], lateral, atol=1e-8)
    np.testing.assert_allclose(coords[:, 2], height, atol=1e-8)
    # No jump at the stations: points just before and just after each station.
    at = path.c[1:-1] + lateral * path.l[1:-1] + height * path.n[1:-1]
    delta = 1e-10 * path.t[1:-1]
    before, after = path.coordinates(at - delta), path.coordinates(at + delta)
    np.testing.assert_allclose(after[:, 1:], before[:, 1:], atol=1e-13)
    np.testing.assert_allclose(after[:, 0] - before[:, 0], 2e-10, rtol=0.05)  # 1/(1 - kappa h)


def test_the_s_curve_example_loads_with_its_path_on_the_surface():
    plan = load_plan(S_CURVE)
    assert plan.path is not None and plan.path.curved
    assert 100e-3 <= plan.length <= 105e-3
    kg, _, _ = plan.path.curvatures()
    r_min = minimum_radius(plan.tolerances.lateral, 6.4e-3, 1e-3)
    assert 1.0 / np.abs(kg).max() >= r_min
    np.testing.assert_allclose(plan.surface.offset(plan.path.c), 0.0, atol=1e-12)
    assert plan.summary_dict()["path"]["stations"] == plan.path.stations


def test_minimum_radius_formula():
    # R = (w^2/4 - lambda^2) / (2 lambda), lambda = half the corridor: 40.9 mm at 0.25 mm.
    assert minimum_radius(0.25e-3, 6.4e-3, 1e-3) == pytest.approx(
        ((3.2e-3) ** 2 - (0.125e-3) ** 2) / 0.25e-3
    )
    # The edge chord on that radius lies exactly lambda outside the bend at its ends.
    r = minimum_radius(0.25e-3, 6.4e-3, 1e-3)
    assert math.hypot(3.2e-3, r) - r == pytest.approx(0.125e-3, rel=1e-9)


def _plane_set(tmp_path, points_mm, lateral_mm=0.25, **extra):
    table = path_table(points_mm)
    for key, value in extra.items():
        table += f"{key} = {value}\n"
    path = tmp_path / "set.toml"
    write_path_set(path, default_constraint_set(), table, lateral_mm)
    return path


def test_a_straight_path_is_the_line(tmp_path):
    path = _plane_set(tmp_path, [[550.0, -50.0, 150.0], [550.0, 50.0, 150.0]], lateral_mm=0.05)
    line, straight = load_plan(), load_plan(path)
    np.testing.assert_allclose(straight.plan_frame, line.plan_frame, atol=1e-15)
    assert straight.length == pytest.approx(line.length, abs=1e-15)
    assert not straight.path.curved


@pytest.mark.parametrize("given_as", ["line", "stations"])
def test_the_plane_frame_of_a_straight_path_gives_its_query_coordinates(given_as):
    # The fixtures' zero-curvature branch reads SurfacePath.plane_frame instead of the query:
    # its affine coordinates a^T (p - o) and constant gradients (the frame's axes) must be the
    # query's, on the line, beside it and beyond both ends; and a curved path has none.
    rng = np.random.default_rng(7)
    entry, end = np.array([0.55, -0.05, 0.15]), np.array([0.56, 0.048, 0.151])
    normal = np.array([0.02, -0.01, 1.0])
    line = SurfacePath.straight(entry, end, normal)
    path = line
    if given_as == "stations":
        plane = PlaneSurface(entry, normal)
        path = build_path(np.array([line.c[0], line.c[-1]]), plane)
        assert path.stations > 2
    frame = path.plane_frame
    assert frame is not None and not path.curved
    if given_as == "line":  # the plan's frame, bit for bit
        np.testing.assert_array_equal(frame, frame_from_line(entry, end, normal))
    points = path.c[0] + rng.uniform(-0.06, 0.16, size=(400, 1)) * frame[:3, 0]
    points += rng.normal(scale=0.01, size=(400, 3))
    query = path.locate(points)
    affine = (points - frame[:3, 3]) @ frame[:3, :3]
    np.testing.assert_allclose(affine, query.coords, rtol=0, atol=2e-16)
    # (stations rounded off the line tilt the query's gradients by ~1e-13: lu^T dc != 0)
    np.testing.assert_allclose(
        query.grads, np.broadcast_to(frame[:3, :3].T, query.grads.shape), rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(query.tangent, np.broadcast_to(frame[:3, 0], (400, 3)))
    np.testing.assert_array_equal(query.normal, np.broadcast_to(frame[:3, 2], (400, 3)))
    assert not query.d_tangent.any() and not query.d_normal.any()
    arc = arc_points(np.r_[550.0, 0, 150], np.r_[0, 1.0, 0], np.r_[1.0, 0, 0], 80.0, 60.0)
    curved = build_path(np.asarray(arc) / 1e3, PlaneSurface(np.r_[0.55, 0, 0.15], np.r_[0, 0, 1.0]))
    assert curved.curved and curved.plane_frame is None


def _refusal(tmp_path, points_mm, **kw) -> str:
    with pytest.raises(ConfigError) as e:
        load_plan(_plane_set(tmp_path, points_mm, **kw))
    return str(e.value)


def test_a_bend_tighter_than_the_blade_can_follow_is_refused_where_it_is(tmp_path):
    arc = arc_points(np.r_[550.0, 0, 150], np.r_[0, 1.0, 0], np.r_[1.0, 0, 0], 30.0, 60.0)
    msg = _refusal(tmp_path, arc)
    assert re.search(r"radius of (2\d|3\d)\.\d mm at s = \d+\.\d\d mm", msg), msg
    assert "at least 40.9 mm" in msg
    assert "path.points_mm" in msg


def test_a_polyline_corner_is_refused(tmp_path):
    corner = [[550.0, -50.0, 150.0], [550.0, 0.0, 150.0], [560.0, 40.0, 150.0]]
    msg = _refusal(tmp_path, corner, interpolation='"polyline"')
    assert re.search(r"bends with a radius of .* at s = 50\.\d\d mm", msg), msg


def test_a_path_crossing_itself_is_refused(tmp_path):
    phi = np.linspace(0.0, 2.2 * np.pi, 60)
    loop = np.column_stack([550 + 60 * np.sin(phi), 60 * (1 - np.cos(phi)) - 50, 150 + 0 * phi])
    msg = _refusal(tmp_path, loop)
    assert "comes within" in msg and "of itself" in msg


def test_a_point_off_the_surface_is_refused_not_projected(tmp_path):
    msg = _refusal(tmp_path, [[550.0, -50.0, 150.0], [550.0, 0.0, 150.3], [550.0, 50.0, 150.0]])
    assert "point 1" in msg and "0.3 mm above the plane" in msg and "s = 50.00 mm" in msg


def test_a_surface_turning_faster_than_the_orientation_tolerance_is_refused(tmp_path):
    # A dome of radius 100 mm along the path: 3.2 mm of edge turn its normal by 1.8 deg > 1.
    x, y = np.arange(500.0, 601.0), np.arange(-65.0, 66.0)
    X, Y = np.meshgrid(x, y)
    np.savetxt(tmp_path / "dome.csv", 155.0 - Y**2 / 200.0 - (X - 550) ** 2 / 400, delimiter=",")
    u = np.linspace(-40, 40, 9)
    points = np.column_stack([550 + 0 * u, u, 155.0 - u**2 / 200.0])
    surface = (
        'surface = "height_map"\nheight_map = "dome.csv"\ngrid_origin_mm = [500.0, -65.0]\n'
        "grid_spacing_mm = [1.0, 1.0]"
    )
    path = tmp_path / "set.toml"
    write_path_set(path, default_constraint_set(), path_table(points, surface))
    with pytest.raises(ConfigError, match=r"normal turns by 1\.8\d* deg .* s = "):
        load_plan(path)


def test_a_concave_surface_is_refused(tmp_path):
    x, y = np.arange(500.0, 601.0), np.arange(-65.0, 66.0)
    X, _ = np.meshgrid(x, y)
    np.savetxt(tmp_path / "bowl.csv", 150.0 + (X - 550) ** 2 / 1000.0, delimiter=",")
    points = [[550.0, -40.0, 150.0], [550.0, 40.0, 150.0]]
    surface = (
        'surface = "height_map"\nheight_map = "bowl.csv"\ngrid_origin_mm = [500.0, -65.0]\n'
        "grid_spacing_mm = [1.0, 1.0]"
    )
    path = tmp_path / "set.toml"
    write_path_set(path, default_constraint_set(), path_table(points, surface))
    with pytest.raises(ConfigError, match=r"surface rises .* above the path's local tangent"):
        load_plan(path)


def test_path_table_errors_name_the_key(tmp_path):
    path = tmp_path / "both.toml"
    text = default_constraint_set().read_text()
    path.write_text(text + "\n" + path_table([[550.0, -50, 150], [550.0, 50, 150]]))
    with pytest.raises(ConfigError, match=r"either a \[line\] or a \[path\]"):
        load_plan(path)
    with pytest.raises(ConfigError, match="unknown key"):
        load_plan(_plane_set(tmp_path, [[550.0, -50, 150], [550.0, 50, 150]], spacing_mm=1))
    bad = tmp_path / "bad.toml"
    write_path_set(
        bad,
        default_constraint_set(),
        '[path]\npoints_mm = [[550.0, -50, 150], [550.0, 50]]\nsurface = "plane"\n'
        "normal = [0.0, 0.0, 1.0]\n",
    )
    with pytest.raises(
        ConfigError, match=r"point 1: expected a list of 3 finite numbers .* got \[550\.0, 50\]"
    ):
        load_plan(bad)
    missing = tmp_path / "missing.toml"
    write_path_set(
        missing,
        default_constraint_set(),
        path_table(
            [[550.0, -50, 150], [550.0, 50, 150]],
            'surface = "height_map"\nheight_map = "nope.csv"\ngrid_origin_mm = [0.0, 0.0]\n'
            "grid_spacing_mm = [1.0, 1.0]",
        ),
    )
    with pytest.raises(ConfigError, match=r"path\.height_map.*cannot read"):
        load_plan(missing)


@pytest.mark.parametrize("station", [100, 150, 300])
def test_the_coordinates_gradient_jumps_at_a_station_by_the_chord_angle(station):
    # Why every curved step gets the nonlinear check (usoctl.control.virtual_fixtures.points):
    # between stations the frame is interpolated linearly, so on either side of a station the
    # lateral coordinate's gradient differs by about the angle between the two segments'
    # chords, kappa_g * ds, while the coordinate itself is continuous. A first-order jump:
    # no bound on second derivatives covers a step that crosses it.
    path = load_plan(S_CURVE).path
    kg, _, _ = path.curvatures()
    c, t, n = path.c[station], path.t[station], path.n[station]
    for height in (0.0, 5e-3, 15e-3):
        eps = 1e-9
        q = path.locate_reference(np.array([c + height * n - eps * t, c + height * n + eps * t]))
        assert abs(q.coords[1, 1] - q.coords[0, 1]) < 1e-10  # continuous [m]
        jump = float(np.linalg.norm(q.grads[1, 1] - q.grads[0, 1]))
        expected = abs(kg[station]) * path.seg_len[station]
        assert 0.5 * expected < jump < 2.0 * expected, (height, jump, expected)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_warm_started_buffered_query_equals_the_full_search_bit_for_bit(seed):
    # A body's points walk along and across the S-path by random steps (sub-nanometre to
    # millimetres, the sizes of a tick's step up to a jump), mostly along the path so that they
    # cross the middles between coarse stations: the buffered query, whose coarse search starts
    # warm from its last scan, gives every number of the query the full search gives.
    from usoctl.geometry._locate import WARM_FLOATS
    from usoctl.geometry.path import new_pose_key, pose_buffer_query, pose_buffer_size

    path, _ = _s_path()
    rng = np.random.default_rng(seed)
    points = rng.normal(scale=0.01, size=(6, 3)) + np.array([0.0, 0.0, 0.015])  # to ~2 cm above
    rows = len(points) + 1
    buf, key = np.zeros(pose_buffer_size(len(points), rows)), new_pose_key()
    query, _ = pose_buffer_query(buf, len(points), rows)
    warm = buf[-WARM_FLOATS * rows :].reshape(rows, WARM_FLOATS)
    position, rotation, zero = path.c[3].copy(), np.eye(3), np.zeros(3)
    kept = scanned = 0
    for _ in range(3000):
        scale = 10.0 ** rng.uniform(-10, -2.5)
        position += scale * (rng.normal(size=3) * [0.3, 1.0, 0.3])
        position[1] = np.clip(position[1], -0.06, 0.06)  # along the path, a bit past its ends
        anchors = warm[:, :3].copy()
        assert path.locate_buffered(points, (position, rotation, zero), key, buf, rows)
        moved = (warm[:, :3] != anchors).any(axis=1)
        scanned += int(moved.sum())
        kept += int((~moved).sum())
        world = np.vstack([points @ rotation.T + position, position])
        full = path.locate(world)
        for name, a, b in zip(query._fields, query, full, strict=True):
            assert np.array_equal(a, b), name
    assert kept > scanned > 0  # both branches ran, the warm one more often
