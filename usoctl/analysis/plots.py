"""Plots of tracked trials: side and top views of one trial, the metrics of groups (PNG).

matplotlib (Agg backend) is imported only when a plot is drawn.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..geometry.path import SurfacePath
from .metrics import CutMetrics, in_bone_mask, to_plan_frame, valid_rows


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: Samples drawn at most per panel (evenly thinned: a 1 kHz log of a 2 min cut has 120k).
MAX_DRAWN = 6000


def _thin(P: np.ndarray) -> np.ndarray:
    step = max(1, math.ceil(len(P) / MAX_DRAWN))
    return P[::step]


def _labels(along_path: bool) -> tuple[str, str, str]:
    """(x label, lateral label, height label) in the plan frame or along a curved path."""
    if along_path:
        return (
            "s along the path [mm]",
            "lateral from the path [mm]",
            "height above the local surface [mm]",
        )
    return ("x along the planned line [mm]", "y lateral [mm]", "z (outward normal) [mm]")


def _zoom(values: np.ndarray, band: tuple[float, float], pad: float) -> tuple[float, float]:
    """Axis limits holding the tolerance ``band`` and the finite ``values``, padded."""
    finite = values[np.isfinite(values)]
    lo, hi = band
    if finite.size:
        lo, hi = min(lo, float(finite.min())), max(hi, float(finite.max()))
    span = max(hi - lo, 1e-6)
    return lo - pad * span, hi + pad * span


def depth_error_axes(
    ax,
    p_plan_mm: np.ndarray,
    metrics: CutMetrics,
    floor_mm: float | None = None,
    along_path: bool = False,
) -> None:
    """The depth along the kerf at the scale of the tolerance: each bin's deepest tip point
    minus the target depth [mm] (positive: deeper), the in-bone samples, the band from the
    target down to the floor fixture, on a y axis zoomed on the bins and the band (the
    insertion and retraction samples, far shallower, fall outside it).

    Args:
        ax: A matplotlib axes to draw into.
        p_plan_mm: (N, 3) plan-frame (or path) samples [mm].
        metrics: The trial's metrics (the profile, L, D).
        floor_mm: Depth of the floor fixture below the surface [mm], or None.
        along_path: The samples are path coordinates.
    """
    D, L = metrics.target_depth_mm, metrics.line_length_mm
    inside = in_bone_mask(p_plan_mm, L)
    P = _thin(p_plan_mm[inside])
    ax.plot(P[:, 0], -P[:, 2] - D, ".", ms=1.5, color="0.6", label="tip in the bone")
    e, d = metrics.profile_edges_mm, metrics.profile_depth_mm
    ax.stairs(d - D, e, baseline=None, color="C3", lw=1.5, label="deepest per bin - target")
    margin = (floor_mm - D) if floor_mm is not None else 0.0
    if floor_mm is not None:
        ax.fill_between(
            [0.0, L], 0.0, margin, color="C0", alpha=0.2, label=f"target to floor (+{margin:g} mm)"
        )
        ax.axhline(margin, color="C0", lw=1.0, label=f"floor {floor_mm:g} mm deep")
    ax.axhline(0.0, color="C0", ls="--", lw=1.0, label=f"target {D:g} mm")
    if math.isfinite(metrics.depth_mm):
        ax.axhline(metrics.depth_mm - D, color="C2", ls=":", lw=1.0, label="mean depth")
    band = (min(0.0, margin) - max(abs(margin), 0.05), max(0.0, margin) + max(abs(margin), 0.05))
    ax.set_ylim(*_zoom(d - D, band, 0.08))
    ax.set_xlim(-0.02 * L, 1.02 * L)
    ax.set_xlabel(_labels(along_path)[0])
    ax.set_ylabel("depth - target [mm] (+ deeper)")
    ax.grid(alpha=0.3)


def lateral_error_axes(
    ax,
    p_plan_mm: np.ndarray,
    metrics: CutMetrics,
    tolerance_mm: float | None = None,
    along_path: bool = False,
) -> None:
    """The lateral error of the tip in the bone along the kerf [mm], with the tolerance band
    |y| <= tolerance_mm, on a y axis zoomed on the band and the samples.

    Args:
        ax: A matplotlib axes to draw into.
        p_plan_mm: (N, 3) plan-frame (or path) samples [mm].
        metrics: The trial's metrics (L, the RMSE in the legend).
        tolerance_mm: Corridor half-width [mm]; no band if None.
        along_path: The samples are path coordinates.
    """
    L = metrics.line_length_mm
    inside = in_bone_mask(p_plan_mm, L)
    P = _thin(p_plan_mm[inside])
    tol = tolerance_mm if tolerance_mm is not None else 0.0
    if tolerance_mm is not None:
        ax.fill_between([0.0, L], -tol, tol, color="C0", alpha=0.15, label=f"tolerance ±{tol:g} mm")
    rm = "-" if not math.isfinite(metrics.rmse_mm) else f"{metrics.rmse_mm:.4f}"
    ax.plot(P[:, 0], P[:, 1], ".", ms=1.5, color="C3", label=f"tip in the bone (RMSE {rm} mm)")
    ax.axhline(0.0, color="k", lw=0.8, label="planned path" if along_path else "planned line")
    half = max(tol, 0.05)
    ax.set_ylim(*_zoom(P[:, 1] if len(P) else np.zeros(0), (-half, half), 0.15))
    ax.set_xlim(-0.02 * L, 1.02 * L)
    ax.set_xlabel(_labels(along_path)[0])
    ax.set_ylabel(_labels(along_path)[1])
    ax.grid(alpha=0.3)


def _overview_axes(ax, p_plan_mm: np.ndarray, metrics: CutMetrics, column: int, label: str):
    """The whole motion at its own scale (the approach included), the in-bone part red."""
    L = metrics.line_length_mm
    inside = in_bone_mask(p_plan_mm, L)
    out, bone = _thin(p_plan_mm[~inside]), _thin(p_plan_mm[inside])
    ax.plot(out[:, 0], out[:, column], ".", ms=1, color="0.7", label="outside the bone")
    ax.plot(bone[:, 0], bone[:, column], ".", ms=1, color="C3", label="in the bone")
    ax.plot([0.0, L], [0.0, 0.0], "k-", lw=0.8)
    ax.set_title("whole motion (approach included)", fontsize=8)
    ax.set_xlabel("x [mm]", fontsize=8)
    ax.set_ylabel(label, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)


def _two_panel_figure(plt, height: float):
    fig, (main, overview) = plt.subplots(
        1, 2, figsize=(12, height), gridspec_kw={"width_ratios": [3.2, 1.0]}
    )
    return fig, main, overview


def plot_side_view(
    p_plan_mm: np.ndarray,
    metrics: CutMetrics,
    path: str | Path,
    title: str = "",
    floor_mm: float | None = None,
    along_path: bool = False,
) -> Path:
    """Side view: on the left the depth along the kerf zoomed to the tolerance
    (:func:`depth_error_axes`: tenths of a millimetre, the target-to-floor band drawn), on
    the right the whole motion x against z at its own scale (the approach).

    Args:
        p_plan_mm: (N, 3) plan-frame samples [mm] (e.g. from :func:`to_plan_frame`).
        metrics: The trial's metrics (for the profile and D).
        path: PNG file to write.
        title: Plot title.
        floor_mm: Depth of the floor fixture below the surface [mm] (D + margin), or None.
        along_path: The samples are path coordinates (arc length, lateral, local height).

    Returns:
        The written path.
    """
    plt = _pyplot()
    path = Path(path)
    fig, main, overview = _two_panel_figure(plt, 4.2)
    depth_error_axes(main, p_plan_mm, metrics, floor_mm, along_path)
    main.set_title(title or "side view: depth along the kerf")
    main.legend(loc="upper left", fontsize=7, ncols=3)
    _overview_axes(overview, p_plan_mm, metrics, 2, _labels(along_path)[2])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_top_view(
    p_plan_mm: np.ndarray,
    metrics: CutMetrics,
    path: str | Path,
    title: str = "",
    tolerance_mm: float | None = None,
    along_path: bool = False,
) -> Path:
    """Top view: on the left the lateral error of the tip in the bone along the kerf zoomed
    to the tolerance band |y| <= tolerance_mm (:func:`lateral_error_axes`), on the right the
    whole motion x against y at its own scale.

    Args:
        p_plan_mm: (N, 3) plan-frame samples [mm].
        metrics: The trial's metrics (for L and the RMSE in the legend).
        path: PNG file to write.
        title: Plot title.
        tolerance_mm: Corridor half-width [mm]; no band if None.
        along_path: The samples are path coordinates (arc length, lateral, local height).

    Returns:
        The written path.
    """
    plt = _pyplot()
    path = Path(path)
    fig, main, overview = _two_panel_figure(plt, 3.8)
    lateral_error_axes(main, p_plan_mm, metrics, tolerance_mm, along_path)
    main.set_title(title or "top view: lateral error along the kerf")
    main.legend(loc="upper left", fontsize=7, ncols=3)
    _overview_axes(overview, p_plan_mm, metrics, 1, _labels(along_path)[1])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def kerf_top_axes(
    ax,
    p_plan_mm: np.ndarray,
    metrics: CutMetrics,
    kerf_mm: tuple[float, float] | None = None,
    thickness_mm: float | None = None,
    tolerance_mm: float | None = None,
    along_path: bool = False,
) -> None:
    """The kerf seen from above: the bone the blade's edge cut (from ``kerf_mm``, start and
    end along the line, the blade's thickness wide about the tip's mean lateral position),
    the planned line with its tolerance band and the tip's track in the bone.

    Args:
        ax: A matplotlib axes to draw into.
        p_plan_mm: (N, 3) plan-frame (or path) samples [mm].
        metrics: The trial's metrics (L).
        kerf_mm: (start, end) of the kerf along the line [mm], or None (a tracked trial: the
            extent of the tip in the bone).
        thickness_mm: The blade's thickness [mm], or None (then the kerf is drawn as a line).
        tolerance_mm: Corridor half-width [mm], or None.
        along_path: The samples are path coordinates.
    """
    L = metrics.line_length_mm
    inside = in_bone_mask(p_plan_mm, L)
    P = p_plan_mm[inside]
    y0 = float(np.mean(P[:, 1])) if len(P) else 0.0
    if kerf_mm is None and len(P):
        kerf_mm = (float(P[:, 0].min()), float(P[:, 0].max()))
    half = (thickness_mm or 0.0) / 2
    if kerf_mm is not None and kerf_mm[1] > kerf_mm[0]:
        a, b = kerf_mm
        label = f"kerf {a:.2f} to {b:.2f} mm ({b - a:.2f} mm long)"
        if half > 0:
            ax.fill_between([a, b], y0 - half, y0 + half, color="C1", alpha=0.35, label=label)
        else:
            ax.plot([a, b], [y0, y0], "-", color="C1", lw=4, alpha=0.5, label=label)
    if tolerance_mm is not None:
        ax.fill_between(
            [0.0, L],
            -tolerance_mm,
            tolerance_mm,
            color="C0",
            alpha=0.25,
            label=f"tolerance ±{tolerance_mm:g} mm",
        )
    ax.plot(
        [0.0, L], [0.0, 0.0], "k-", lw=0.8, label="planned path" if along_path else "planned line"
    )
    T = _thin(P)
    ax.plot(T[:, 0], T[:, 1], ".", ms=1, color="C3", label="tip in the bone")
    reach = max(half, tolerance_mm or 0.0, 0.1)
    ax.set_ylim(-3 * reach, 3 * reach)
    ax.set_xlim(-0.05 * L, 1.05 * L)
    ax.set_xlabel(_labels(along_path)[0])
    ax.set_ylabel(_labels(along_path)[1])
    ax.grid(alpha=0.3)


def figure_png(draw, size: tuple[float, float] = (10.0, 3.6), dpi: int = 110) -> bytes:
    """A figure drawn by ``draw(ax)`` as PNG bytes (for an HTML report: nothing on disk).

    Args:
        draw: Called with one matplotlib axes to draw into.
        size: Figure size [in].
        dpi: Resolution [dots per inch].
    """
    import io

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=size)
    draw(ax)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    plt.close(fig)
    return buffer.getvalue()


def plot_groups(groups: Mapping[str, Sequence[CutMetrics]], path: str | Path) -> Path:
    """Box charts of RMSE [mm] and depth [mm] per group (trial values as dots, target depth
    marked).

    Args:
        groups: Group name -> metrics of its trials.
        path: PNG file to write.

    Returns:
        The written path.
    """
    plt = _pyplot()
    path = Path(path)
    names = list(groups)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, key, label in ((axes[0], "rmse_mm", "RMSE [mm]"), (axes[1], "depth_mm", "depth [mm]")):
        data = [[v for m in groups[n] if math.isfinite(v := getattr(m, key))] for n in names]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(names) + 1), names)
        for i, vals in enumerate(data, start=1):
            ax.plot(np.full(len(vals), i), vals, "o", ms=3, color="C1")
        if key == "depth_mm":
            for i, n in enumerate(names, start=1):
                targets = {m.target_depth_mm for m in groups[n]}
                for D in targets:
                    ax.hlines(D, i - 0.4, i + 0.4, colors="C0", linestyles="--")
        ax.set_ylabel(label)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_trial(
    t_s: np.ndarray,
    tip_mm: np.ndarray,
    plan_frame_mm: np.ndarray,
    metrics: CutMetrics,
    out_dir: str | Path,
    name: str = "trial",
    tolerance_mm: float | None = None,
    floor_mm: float | None = None,
    path: SurfacePath | None = None,
) -> list[Path]:
    """Write ``<name>_side.png`` and ``<name>_top.png`` for one trial into ``out_dir``.

    Along a curved ``path`` the views are in path coordinates (arc length, lateral offset,
    height above the local surface: :func:`usoctl.analysis.metrics.compute_path_metrics`).

    Args:
        t_s: (N,) sample times [s] (NaN rows are left out like in :func:`compute_metrics`).
        tip_mm: (N, 3) tip positions in the base frame [mm].
        plan_frame_mm: (4, 4) plan frame, translation [mm].
        metrics: The trial's metrics from :func:`compute_metrics`.
        out_dir: Directory (created if missing).
        name: File-name stem.
        tolerance_mm: Corridor half-width for the top view [mm], or None.
        floor_mm: Floor fixture depth for the side view [mm], or None.

    Returns:
        The written paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    valid = valid_rows(t_s, tip_mm)
    if path is not None:
        P = path.coordinates(np.asarray(tip_mm, dtype=float)[valid] / 1e3) * 1e3
    else:
        P = to_plan_frame(np.asarray(tip_mm, dtype=float)[valid], plan_frame_mm)
    along = path is not None
    written = [
        plot_side_view(
            P,
            metrics,
            out / f"{name}_side.png",
            title=f"{name}: side view" + (" (along the path)" if along else ""),
            floor_mm=floor_mm,
            along_path=along,
        ),
        plot_top_view(
            P,
            metrics,
            out / f"{name}_top.png",
            title=f"{name}: top view" + (" (along the path)" if along else ""),
            tolerance_mm=tolerance_mm,
            along_path=along,
        ),
    ]
    if path is not None:
        written.append(
            plot_path_plan_view(
                np.asarray(tip_mm, dtype=float)[valid], P, path, out / f"{name}_path.png", name
            )
        )
    return written


def plot_path_plan_view(
    tip_mm: np.ndarray, p_path_mm: np.ndarray, path: SurfacePath, out: str | Path, name: str
) -> Path:
    """The path and the tip seen from above in the base frame (x, y [mm]): the planned path,
    the tip samples outside the bone and in it (below the local surface, between the ends).

    Args:
        tip_mm: (N, 3) valid tip samples, base frame [mm].
        p_path_mm: (N, 3) their path coordinates [mm].
        path: The cut path.
        out: PNG file to write.
        name: Trial name (title).
    """
    plt = _pyplot()
    out = Path(out)
    fig, ax = plt.subplots(figsize=(6, 7))
    c = path.c * 1e3
    ax.plot(c[:, 0], c[:, 1], "k-", lw=0.8, label="planned path")
    bone = in_bone_mask(p_path_mm, path.length * 1e3)
    ax.plot(tip_mm[~bone, 0], tip_mm[~bone, 1], ".", ms=1, color="0.7", label="outside the bone")
    ax.plot(tip_mm[bone, 0], tip_mm[bone, 1], ".", ms=1.5, color="C3", label="in the bone")
    ax.set_aspect("equal")
    lo, hi = c.min(axis=0) - 10.0, c.max(axis=0) + 10.0
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), xlabel="x [mm]", ylabel="y [mm]")
    ax.set_title(f"{name}: the path from above (base frame)")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
