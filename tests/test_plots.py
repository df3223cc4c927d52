"""The trial plots zoom on the in-bone part: depth and lateral error along the kerf at the
scale of the plan's tolerances (0.05 mm visible), the whole motion in a panel of its own."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest

from usoctl.analysis import metrics as mt
from usoctl.analysis import plots

L, D = 100.0, 4.0


def trial(depth_error_mm: float = 0.03, lateral_mm: float = 0.02):
    """A straight cut with an approach from 50 mm above: samples [mm] and their metrics."""
    rng = np.random.default_rng(7)
    approach = np.c_[np.full(200, 3.2), np.zeros(200), np.linspace(50.0, 0.1, 200)]
    x = np.linspace(3.2, L - 3.2, 3000)
    cut = np.c_[
        x,
        lateral_mm * np.sin(x / 5.0),
        -D - depth_error_mm * (0.5 + 0.5 * np.sin(x / 7.0)) + rng.normal(0, 1e-4, x.size),
    ]
    p = np.vstack([approach, cut, approach[::-1] + np.array([L - 6.4, 0.0, 0.0])])
    t = np.arange(len(p)) * 0.01
    return p, mt.compute_metrics(t, p, np.eye(4), L, D)


def test_the_depth_panel_shows_tenths_of_a_millimetre_with_the_floor_band():
    p, m = trial()
    fig, ax = plt.subplots()
    plots.depth_error_axes(ax, p, m, floor_mm=D + 0.05)
    lo, hi = ax.get_ylim()
    plt.close(fig)
    assert lo <= -0.03 and hi >= 0.05  # the deepest bin error and the floor band are in view
    assert hi - lo < 0.3  # 0.05 mm is a sixth of the axis or more (the whole motion: 54 mm)


def test_the_lateral_panel_is_zoomed_on_the_tolerance_band():
    p, m = trial(lateral_mm=0.02)
    fig, ax = plt.subplots()
    plots.lateral_error_axes(ax, p, m, tolerance_mm=0.05)
    lo, hi = ax.get_ylim()
    plt.close(fig)
    assert lo <= -0.05 and hi >= 0.05 and hi - lo < 0.2


@pytest.mark.parametrize("error", [0.3, 1.0])
def test_an_error_beyond_the_band_stays_in_view(error):
    p, m = trial(depth_error_mm=error, lateral_mm=error)
    fig, (a, b) = plt.subplots(1, 2)
    plots.depth_error_axes(a, p, m, floor_mm=D + 0.05)
    plots.lateral_error_axes(b, p, m, tolerance_mm=0.05)
    assert a.get_ylim()[1] >= error * 0.99 and b.get_ylim()[1] >= error * 0.99
    plt.close(fig)


def test_the_views_have_a_zoomed_panel_and_the_whole_motion(tmp_path, monkeypatch):
    p, m = trial()
    figures = []
    real_savefig = plt.Figure.savefig

    def keep(fig, *args, **kwargs):
        figures.append([ax.get_ylim() for ax in fig.axes])
        return real_savefig(fig, *args, **kwargs)

    monkeypatch.setattr(plt.Figure, "savefig", keep)
    side = plots.plot_side_view(p, m, tmp_path / "side.png", floor_mm=D + 0.05)
    top = plots.plot_top_view(p, m, tmp_path / "top.png", tolerance_mm=0.05)
    assert side.read_bytes()[:4] == top.read_bytes()[:4] == b"\x89PNG"
    (zoom, whole), (zoom_top, _) = figures
    assert zoom[1] - zoom[0] < 0.3 and zoom_top[1] - zoom_top[0] < 0.2
    assert whole[1] >= 50.0 and whole[0] <= -D  # the approach from 50 mm and the kerf's depth
