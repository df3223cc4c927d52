"""Metrics along a path: identical to the straight metrics on a straight path (1e-9 mm), along
the arc length and below the local surface on a curved one; ``usoctl analyze --path``."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from path_scenes import path_table, write_path_set

from usoctl.analysis.metrics import METRIC_KEYS, compute_metrics, compute_path_metrics
from usoctl.cli import main
from usoctl.plan import load_plan
from usoctl.resources import default_constraint_set

S_CURVE = Path(__file__).resolve().parents[1] / "constraints" / "sacral_s_curve.toml"


def _track(rng, n=4000):
    """A hand-held-like track along the default line [mm]: wobble, dips below the surface."""
    t = np.linspace(0.0, 60.0, n)
    y = np.linspace(-55.0, 55.0, n)
    x = 550.0 + 0.3 * np.sin(t) + rng.normal(scale=0.05, size=n)
    z = 150.0 - 4.0 * np.clip(np.sin(t / 9.0), -0.2, 1.0) + rng.normal(scale=0.1, size=n)
    tip = np.column_stack([x, y, z])
    tip[rng.integers(0, n, 20)] = np.nan  # dropouts
    return t, tip


def test_straight_path_metrics_equal_the_line_metrics(tmp_path):
    straight = tmp_path / "straight.toml"
    write_path_set(
        straight,
        default_constraint_set(),
        path_table([[550.0, -50.0, 150.0], [550.0, 50.0, 150.0]]),
        0.05,
    )
    line, path_plan = load_plan(), load_plan(straight)
    frame_mm = line.plan_frame.copy()
    frame_mm[:3, 3] *= 1e3
    t, tip = _track(np.random.default_rng(3))
    a = compute_metrics(t, tip, frame_mm, 100.0, 4.0, bin_mm=1.0, dropped_rows=2)
    b = compute_path_metrics(t, tip, path_plan.path, 4.0, bin_mm=1.0, dropped_rows=2)
    for key in METRIC_KEYS:
        va, vb = getattr(a, key), getattr(b, key)
        assert (math.isnan(va) and math.isnan(vb)) or abs(va - vb) <= 1e-9, key
    np.testing.assert_allclose(b.profile_depth_mm, a.profile_depth_mm, atol=1e-9)
    assert a.samples_in_bone > 1000 and a.empty_bins < a.bins


@pytest.mark.parametrize("tilted", [False, True])
def test_a_lines_cut_path_gives_the_papers_plan_frame_metrics(tilted: bool):
    # Every caller computes the metrics along Plan.cut_path; for a [line] it is the line as a
    # path of zero curvature, whose coordinates are the plan frame's (also beyond the ends and
    # for an end point off the surface plane: the line is its component across the normal).
    line = load_plan()
    if tilted:
        line = dataclasses.replace(
            line,
            end=line.end + 0.004 * line.normal,
            normal=line.normal + np.array([0.0, 0.05, 0.0]),
        )
        line = dataclasses.replace(line, normal=line.normal / np.linalg.norm(line.normal))
    assert line.path is None and not line.cut_path.curved
    assert line.cut_path.length == pytest.approx(line.length, abs=1e-15)
    frame_mm = line.plan_frame.copy()
    frame_mm[:3, 3] *= 1e3
    t, tip = _track(np.random.default_rng(5))
    a = compute_metrics(t, tip, frame_mm, line.length * 1e3, 4.0, dropped_rows=1)
    b = compute_path_metrics(t, tip, line.cut_path, 4.0, dropped_rows=1)
    for key in METRIC_KEYS:
        va, vb = getattr(a, key), getattr(b, key)
        assert (math.isnan(va) and math.isnan(vb)) or abs(va - vb) <= 1e-9, key
    rng = np.random.default_rng(6)
    points = line.entry + rng.uniform(-0.02, 0.12, (500, 3))
    coords = line.cut_path.coordinates(points)
    np.testing.assert_allclose(
        coords, (points - frame_mm[:3, 3] / 1e3) @ frame_mm[:3, :3], atol=1e-15
    )
    curved = load_plan(S_CURVE)
    assert curved.cut_path is curved.path


def test_curved_metrics_follow_the_path_and_the_local_surface():
    plan = load_plan(S_CURVE)
    path = plan.path
    s = np.linspace(0.0, path.length, 3000)
    frames = [path.frame_at(v) for v in s]
    # 0.1 mm to the side of the path, 3 mm below the local surface, all along it.
    tip = np.array([c + 1e-4 * ln / np.linalg.norm(ln) - 3e-3 * n for c, _, ln, n in frames])
    m = compute_path_metrics(np.linspace(0, 30, len(s)), tip * 1e3, path, 4.0)
    assert m.rmse_mm == pytest.approx(0.1, abs=1e-6)
    assert m.depth_mm == pytest.approx(3.0, abs=1e-6)
    assert m.empty_bins == 0 and m.length_mm == pytest.approx(path.length * 1e3, abs=1e-6)
    # The same track judged against the chord (the straight line entry -> end) is far off.
    frame_mm = plan.plan_frame.copy()
    frame_mm[:3, 3] *= 1e3
    chord = compute_metrics(np.linspace(0, 30, len(s)), tip * 1e3, frame_mm, 100.0, 4.0)
    assert chord.rmse_mm > 1.0


def test_analyze_path_flag(tmp_path, capsys):
    plan = load_plan(S_CURVE)
    s = np.linspace(0.0, plan.path.length, 500)
    tip = np.array([c - 2e-3 * n for c, _, _, n in (plan.path.frame_at(v) for v in s)]) * 1e3
    csv = tmp_path / "trial.csv"
    np.savetxt(csv, np.column_stack([s * 10, tip]), delimiter=",", header="t,x,y,z", comments="")
    assert main(["analyze", str(csv), "--path", str(S_CURVE), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["depth_mm"] == pytest.approx(2.0, abs=1e-6)
    assert doc["rmse_mm"] == pytest.approx(0.0, abs=1e-5)
    assert doc["line_length_mm"] == pytest.approx(plan.length * 1e3)
