"""Metric definitions of issue 3 on hand-computed synthetic trajectories, plus invariants."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from usoctl.analysis import metrics as mt
from usoctl.analysis import plots
from usoctl.errors import DataError
from usoctl.transforms import frame_from_line, rotation_exp

L = 100.0
D = 4.0


def _metrics(t, p, frame=None, **kw):
    return mt.compute_metrics(
        np.asarray(t, float),
        np.asarray(p, float),
        np.eye(4) if frame is None else frame,
        L,
        D,
        **kw,
    )


def _line(x, y, z):
    x = np.asarray(x, float)
    return np.c_[x, np.broadcast_to(y, x.shape), np.broadcast_to(z, x.shape)]


def test_straight_pass_at_known_offset_and_depth():
    x = np.linspace(0.0, L, 1001)  # 0.1 mm steps, every bin populated
    p = _line(x, 0.3, -4.0)
    m = _metrics(np.arange(x.size) * 0.05, p)
    assert m.rmse_mm == pytest.approx(0.3, abs=1e-12)
    assert m.max_lateral_mm == pytest.approx(0.3, abs=1e-12)
    assert m.depth_mm == pytest.approx(4.0, abs=1e-12)
    assert m.depth_std_mm == pytest.approx(0.0, abs=1e-12)
    assert m.max_depth_mm == pytest.approx(4.0, abs=1e-12)
    assert m.overcut_mm == 0.0
    assert m.length_mm == pytest.approx(100.0, abs=1e-12)
    assert m.time_s == pytest.approx(1000 * 0.05, abs=1e-9)
    assert (m.samples, m.samples_in_bone, m.empty_bins, m.bins) == (1001, 1001, 0, 100)
    assert m.bin_mm == 1.0


def test_negative_offset_counts_as_absolute_distance():
    x = np.linspace(0.0, L, 201)
    m = _metrics(np.arange(x.size), _line(x, -0.7, -2.0))
    assert m.rmse_mm == pytest.approx(0.7, abs=1e-12)
    assert m.max_lateral_mm == pytest.approx(0.7, abs=1e-12)


def test_zigzag_and_sine_have_known_rms():
    x = np.linspace(0.0, L, 400, endpoint=False)
    zig = _line(x, 0.5, -4.0)
    zig[1::2, 1] = -0.5
    m = _metrics(np.arange(x.size), zig)
    assert m.rmse_mm == pytest.approx(0.5, abs=1e-12)
    # Sine with amplitude a over whole periods, sampled uniformly: RMS = a / sqrt(2).
    a = 1.2
    k = np.arange(400)
    sine = _line(x, 0.0, -4.0)
    sine[:, 1] = a * np.sin(2 * np.pi * 5 * k / 400)
    m = _metrics(k, sine)
    assert m.rmse_mm == pytest.approx(a / math.sqrt(2.0), abs=1e-12)
    assert m.max_lateral_mm == pytest.approx(a, abs=1e-3)


def test_overlapping_passes_deepest_point_per_bin():
    x = np.linspace(0.0, L, 1001)
    shallow = _line(x, 0.0, -2.0)  # first pass everywhere
    first_half = x < 50.0
    deep = _line(x[first_half], 0.0, -5.0)  # x in [0, 50): bins 0..49 reach 5 mm
    mid = _line(x[~first_half], 0.0, -3.0)  # x in [50, 100]: bins 50..99 reach 3 mm
    p = np.vstack([shallow, deep, mid])
    m = _metrics(np.arange(len(p)) * 0.1, p)
    assert m.depth_mm == pytest.approx(4.0, abs=1e-12)  # mean of 50 x 5 and 50 x 3
    assert m.depth_std_mm == pytest.approx(1.0, abs=1e-12)  # population std of the profile
    assert m.max_depth_mm == pytest.approx(5.0, abs=1e-12)
    assert m.overcut_mm == pytest.approx(1.0, abs=1e-12)
    assert -np.mean(p[:, 2]) != pytest.approx(m.depth_mm)  # not the mean of all z
    np.testing.assert_allclose(m.profile_depth_mm[:50], 5.0)
    np.testing.assert_allclose(m.profile_depth_mm[50:], 3.0)


def test_empty_bins_are_nan_and_counted_never_filled():
    x = np.r_[np.linspace(0.0, 29.9, 300), np.linspace(60.0, 100.0, 401)]
    z = np.where(x < 30.0, -2.0, -6.0)
    m = _metrics(np.arange(x.size), np.c_[x, 0 * x, z])
    assert m.empty_bins == 30
    assert np.all(np.isnan(m.profile_depth_mm[30:60]))
    assert not np.any(np.isnan(m.profile_depth_mm[:30]))
    assert m.depth_mm == pytest.approx((30 * 2.0 + 40 * 6.0) / 70, abs=1e-12)
    assert m.overcut_mm == pytest.approx(2.0, abs=1e-12)


def test_samples_above_surface_and_beyond_ends():
    inside = _line(np.linspace(0.0, L, 101), 0.1, -4.0)  # in the bone
    overrun = _line([-3.0, -1.0, 101.0, 105.0], 2.0, -4.5)  # z < 0 but x outside [0, L]
    above = _line([-10.0, 50.0, 120.0], 5.0, 1.0)  # above the surface
    p = np.vstack([above[:1], inside, overrun, above[1:]])
    t = np.arange(len(p), dtype=float)
    m = _metrics(t, p)
    assert m.rmse_mm == pytest.approx(0.1, abs=1e-12)  # overrun and above excluded
    assert m.max_lateral_mm == pytest.approx(0.1, abs=1e-12)
    assert m.length_mm == pytest.approx(105.0 - (-3.0), abs=1e-12)  # overrun counts
    assert m.depth_mm == pytest.approx(4.0, abs=1e-12)  # overrun not in the profile
    assert m.samples_in_bone == 101
    assert m.samples == len(p)
    assert m.time_s == pytest.approx(t[1 + 101 + 4 - 1] - t[1], abs=1e-12)
    assert m.total_time_s == pytest.approx(t[-1] - t[0], abs=1e-12)


def test_surface_sample_z_zero_is_not_in_bone_and_end_x_is_last_bin():
    p = np.array([[0.0, 0.0, 0.0], [100.0, 1.0, -3.0], [0.0, 9.0, -1.0]])
    m = _metrics([0.0, 1.0, 2.0], p)
    assert m.samples_in_bone == 2
    assert m.rmse_mm == pytest.approx(math.sqrt((1.0 + 81.0) / 2), abs=1e-12)
    assert m.profile_depth_mm[-1] == 3.0 and m.profile_depth_mm[0] == 1.0
    assert m.empty_bins == 98


def test_non_divisible_bins_are_uniform():
    edges, d = mt.depth_profile(np.array([[10.4, 0.0, -1.0]]), 10.5, 1.0)
    assert d.size == 11
    np.testing.assert_allclose(np.diff(edges), 10.5 / 11)
    assert d[-1] == 1.0 and np.isnan(d[:-1]).all()


def test_nan_rows_dropped_and_counted():
    x = np.linspace(0.0, L, 101)
    p = _line(x, 0.2, -4.0)
    t = np.arange(x.size, dtype=float)
    p[5] = np.nan
    t[7] = np.nan
    m = _metrics(t, p, dropped_rows=3)
    assert m.dropped_rows == 5
    assert m.samples == 99


def test_no_sample_in_bone_gives_nan_and_json_null():
    p = _line(np.linspace(0.0, L, 11), 0.0, 2.0)
    m = _metrics(np.arange(11), p)
    d = m.to_dict()
    assert d["rmse_mm"] is None and d["depth_mm"] is None and d["length_mm"] is None
    assert d["empty_bins"] == 100 and d["samples"] == 11 and d["total_time_s"] == 10.0
    json.dumps(d, allow_nan=False)


def test_to_dict_keys():
    m = _metrics([0.0, 1.0], [[1.0, 0.0, -1.0], [2.0, 0.0, -1.0]])
    d = m.to_dict()
    for key in (
        "rmse_mm",
        "max_lateral_mm",
        "depth_mm",
        "depth_std_mm",
        "max_depth_mm",
        "overcut_mm",
        "length_mm",
        "time_s",
        "total_time_s",
        "samples",
        "samples_in_bone",
        "dropped_rows",
        "empty_bins",
    ):
        assert key in d
    assert len(m.to_dict(profile=True)["profile_depth_mm"]) == 100
    json.dumps(m.to_dict(profile=True), allow_nan=False)


def test_rotated_translated_plan_gives_the_same_metrics():
    rng = np.random.default_rng(1)
    x = np.linspace(-2.0, 103.0, 800)
    p = np.c_[x, 0.3 * np.sin(x), -3.0 - np.cos(x / 7)]
    t = np.arange(x.size) * 0.02
    ref = _metrics(t, p).to_dict()
    T = np.eye(4)
    T[:3, :3] = rotation_exp(rng.normal(size=3))
    T[:3, 3] = [512.0, -48.0, 230.0]
    base = p @ T[:3, :3].T + T[:3, 3]
    got = _metrics(t, base, frame=T).to_dict()
    for k, v in ref.items():
        assert got[k] == pytest.approx(v, abs=1e-9), k


def test_plan_frame_from_points_matches_transforms_convention():
    s, e, n = np.array([550.0, -50.0, 200.0]), np.array([550.0, 50.0, 203.0]), np.array([0, 0, 2.0])
    T, length = mt.plan_frame_from_points(s, e, n)
    ref = frame_from_line(s, e, n / 2.0)
    np.testing.assert_allclose(T, ref, atol=1e-12)
    assert length == pytest.approx(100.0)
    np.testing.assert_allclose(mt.to_plan_frame(e[None], T), [[100.0, 0.0, 3.0]], atol=1e-12)
    with pytest.raises(DataError, match="no length"):
        mt.plan_frame_from_points(s, s + n, n)
    with pytest.raises(DataError, match="zero"):
        mt.plan_frame_from_points(s, e, [0, 0, 0])


def test_bad_inputs_raise_data_error():
    with pytest.raises(DataError, match="tip_mm"):
        mt.compute_metrics(np.zeros(3), np.zeros((3, 2)), np.eye(4), L, D)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(DataError, match="rotation"):
        mt.compute_metrics(np.zeros(1), np.zeros((1, 3)), bad, L, D)
    with pytest.raises(DataError, match="bin"):
        mt.compute_metrics(np.zeros(1), np.zeros((1, 3)), np.eye(4), L, D, bin_mm=0.0)


def test_summarize_and_table_use_sample_std():
    ms = [_metrics([0.0, t], [[0.0, 0.0, -1.0], [100.0, 0.0, -1.0]]) for t in (127.0, 127.0, 128.0)]
    s = mt.summarize(ms)
    assert s["n"]["value"] == 3
    assert s["time_s"]["mean"] == pytest.approx(127.0 + 1.0 / 3.0)
    assert s["time_s"]["std"] == pytest.approx(math.sqrt(1.0 / 3.0))  # ddof = 1
    assert s["speed_mm_s"]["mean"] == pytest.approx(np.mean([100 / 127, 100 / 127, 100 / 128]))
    table = mt.format_table([("R1_1", ms[0])], {"R1": ms})
    assert "R1 (n=3)" in table and "127.33 ± 0.58" in table
    json.dumps(s, allow_nan=False)


def test_plots_are_written(tmp_path):
    x = np.linspace(-5.0, 105.0, 300)
    p = np.c_[x, 0.2 * np.sin(x), np.where((x > 0) & (x < L), -4.0, 2.0)]
    t = np.arange(x.size) * 0.1
    m = _metrics(t, p)
    paths = plots.plot_trial(t, p, np.eye(4), m, tmp_path / "plots", "M1_1", tolerance_mm=0.5)
    paths.append(plots.plot_groups({"M1": [m, m], "R1": [m]}, tmp_path / "plots" / "groups.png"))
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------ hypothesis invariants

_coord = st.floats(-3.0, 3.0, allow_nan=False)
_points = st.lists(
    st.tuples(st.floats(0.0, 50.0), _coord, st.floats(-10.0, -0.01)), min_size=1, max_size=40
)


@settings(max_examples=60, deadline=None)
@given(_points, st.floats(0.0, 50.0))
def test_rmse_invariant_under_shift_along_x_within_bone(pts, shift):
    p = np.array(pts)
    t = np.arange(len(p), dtype=float)
    q = p.copy()
    q[:, 0] += shift  # stays in [0, L]
    assert _metrics(t, q).rmse_mm == pytest.approx(_metrics(t, p).rmse_mm, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-20, 120), _coord, st.floats(-10, 5)), min_size=1, max_size=40))
def test_rmse_at_most_max_lateral(pts):
    m = _metrics(np.arange(len(pts), dtype=float), np.array(pts))
    if m.samples_in_bone:
        assert m.rmse_mm <= m.max_lateral_mm + 1e-12
        assert m.max_depth_mm >= m.depth_mm - 1e-12
        assert m.overcut_mm >= 0.0
    else:
        assert math.isnan(m.rmse_mm) and m.empty_bins == m.bins


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-20, 120), _coord, st.floats(-10, 5)), min_size=1, max_size=30),
    st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3)),
    st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
)
def test_metrics_invariant_to_rigid_motion_of_data_and_frame(pts, w, trans):
    p = np.array(pts)
    # Keep off bin edges (integers, incl. 0 and L) and the surface: float rounding may flip them.
    near_edge = np.abs(p[:, 0] - np.round(p[:, 0])) < 1e-6
    p[near_edge, 0] += 1e-3
    p[np.abs(p[:, 2]) < 1e-6, 2] = 1e-3
    t = np.arange(len(p), dtype=float)
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = rotation_exp(np.array(w)), trans
    P0 = np.eye(4)
    P0[:3, 3] = [3.0, -2.0, 1.0]
    base = p + P0[:3, 3]
    moved = base @ G[:3, :3].T + G[:3, 3]
    a = _metrics(t, base, frame=P0).to_dict()
    b = _metrics(t, moved, frame=G @ P0).to_dict()
    for k, v in a.items():
        if v is None:
            assert b[k] is None, k
        else:
            assert b[k] == pytest.approx(v, abs=1e-6), k
