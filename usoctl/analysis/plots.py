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


def plot_side_view(
    p_plan_mm: np.ndarray,
    metrics: CutMetrics,
    path: str | Path,
    title: str = "",
    floor_mm: float | None = None,
    along_path: bool = False,
) -> Path:
    """Side view: x [mm] against z [mm] with the samples, the per-bin deepest profile -d_j,
    the bone surface (z = 0), the target depth -D (with the band down to the floor fixture
    -floor_mm if given), the mean depth and the plan's ends.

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
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(p_plan_mm[:, 0], p_plan_mm[:, 2], ".", ms=2, color="0.6", label="tip samples")
    e, d = metrics.profile_edges_mm, metrics.profile_depth_mm
    ax.stairs(-d, e, baseline=None, color="C3", lw=1.5, label="deepest per bin (-d_j)")
    D, L = metrics.target_depth_mm, metrics.line_length_mm
    ax.axhline(0.0, color="k", lw=0.8, label="surface z = 0")
    ax.hlines(-D, 0.0, L, colors="C0", linestyles="--", label=f"target depth {D:g} mm")
    if floor_mm is not None:
        ax.fill_between(
            [0.0, L],
            -D,
            -floor_mm,
            color="C0",
            alpha=0.2,
            label=f"target to floor ({floor_mm:g} mm)",
        )
    if math.isfinite(metrics.depth_mm):
        ax.hlines(-metrics.depth_mm, 0.0, L, colors="C2", linestyles=":", label="mean depth")
    ax.axvline(0.0, color="0.3", lw=0.5)
    ax.axvline(L, color="0.3", lw=0.5)
    if along_path:
        ax.set_xlabel("s along the path [mm]")
        ax.set_ylabel("height above the local surface [mm]")
    else:
        ax.set_xlabel("x along the planned line [mm]")
        ax.set_ylabel("z (outward normal) [mm]")
    ax.set_title(title or "side view")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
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
    """Top view: x [mm] against lateral y [mm]; samples in the bone highlighted, the planned
    line y = 0 and, if given, the tolerance band |y| <= tolerance_mm (the corridor).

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
    L = metrics.line_length_mm
    inside = in_bone_mask(p_plan_mm, L)
    fig, ax = plt.subplots(figsize=(10, 3.5))
    if tolerance_mm is not None:
        ax.fill_between(
            [0.0, L],
            -tolerance_mm,
            tolerance_mm,
            color="C0",
            alpha=0.15,
            label=f"tolerance ±{tolerance_mm:g} mm",
        )
    ax.plot(
        p_plan_mm[~inside, 0],
        p_plan_mm[~inside, 1],
        ".",
        ms=2,
        color="0.7",
        label="outside the bone",
    )
    rm = "-" if not math.isfinite(metrics.rmse_mm) else f"{metrics.rmse_mm:.3f}"
    ax.plot(
        p_plan_mm[inside, 0],
        p_plan_mm[inside, 1],
        ".",
        ms=2,
        color="C3",
        label=f"in the bone (RMSE {rm} mm)",
    )
    ax.plot(
        [0.0, L], [0.0, 0.0], "k-", lw=0.8, label="planned path" if along_path else "planned line"
    )
    if along_path:
        ax.set_xlabel("s along the path [mm]")
        ax.set_ylabel("lateral from the path [mm]")
    else:
        ax.set_xlabel("x along the planned line [mm]")
        ax.set_ylabel("y lateral [mm]")
    ax.set_title(title or "top view")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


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
