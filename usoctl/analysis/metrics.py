"""The paper's osteotomy metrics on tracked tip trajectories, the plan frame and reports.

One implementation serves ``usoctl analyze`` (recorded manual or robotic trials) and
``usoctl run`` (the simulated trial), so simulated and real trials are compared like for like.

Definitions (issue 3; all lengths [mm], times [s]):

Everything is computed in the **plan frame**: origin at the planned line's start on the bone
surface, x along the planned line, z along the outward surface normal (z < 0 is inside the
bone), y = z cross x (lateral). L is the line length, D the target depth.

- Samples **in the bone**: tip samples with z < 0 and 0 <= x <= L.
- ``rmse_mm``: RMS of the lateral distance |y| of the samples in the bone (the perpendicular
  deviation from the planned line seen from above, the paper's trajectory accuracy).
  ``max_lateral_mm``: max |y| of the samples in the bone.
- Depth profile: [0, L] is split into K = ceil(L / bin_mm) uniform bins of width L / K (K = 100
  for L = 100 mm and bin_mm = 1 mm); sample x falls in bin floor(x K / L), x = L in the last bin.
  d_j = -min z over the samples in the bone in bin j (positive). Bins with no sample are NaN and
  counted in ``empty_bins``, never filled in. ``depth_mm`` = mean of the non-empty d_j,
  ``depth_std_mm`` their (population, ddof=0) standard deviation, ``max_depth_mm`` = max d_j,
  ``overcut_mm`` = max(0, max_depth_mm - D).
- ``length_mm``: max x - min x over the samples with z < 0 (no clipping to [0, L]: an overrun
  counts), the tracked stand-in for the caliper length.
- ``time_s``: time from the first to the last sample with z < 0 (active cutting time, computed as
  max t - min t over those samples); ``total_time_s``: first to last valid sample.
- ``samples``: valid samples (finite time and position); ``samples_in_bone``; ``dropped_rows``:
  rows without a valid pose (counted by the reader, plus rows with NaN given to
  :func:`compute_metrics`).

A metric without any sample to compute it from is NaN (``None`` in :meth:`CutMetrics.to_dict`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import DataError
from ..geometry.path import SurfacePath
from ..transforms import frame_from_line

#: Scalar metric keys of :meth:`CutMetrics.to_dict`, in report order.
METRIC_KEYS: tuple[str, ...] = (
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
    "bins",
    "bin_mm",
    "line_length_mm",
    "target_depth_mm",
)

_ORTHO_TOL = 1e-6


# --------------------------------------------------------------------------------------------
# Plan frame
# --------------------------------------------------------------------------------------------


def _check_plan_frame(plan_frame_mm: np.ndarray) -> np.ndarray:
    """Validate a 4x4 rigid transform (orthonormal, right-handed rotation); return it as float."""
    T = np.asarray(plan_frame_mm, dtype=float)
    if T.shape != (4, 4):
        raise DataError(f"plan frame must be a 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.all(np.isfinite(T)):
        raise DataError("plan frame contains non-finite values")
    if np.max(np.abs(R.T @ R - np.eye(3))) > _ORTHO_TOL or np.linalg.det(R) < 0:
        raise DataError("plan frame rotation is not a proper rotation (orthonormal, det +1)")
    return T


def to_plan_frame(points_mm: np.ndarray, plan_frame_mm: np.ndarray) -> np.ndarray:
    """Express points given in the robot base frame in the plan frame.

    Args:
        points_mm: (N, 3) points in the base frame [mm]. NaN rows stay NaN.
        plan_frame_mm: (4, 4) pose of the plan frame in the base frame, translation [mm].

    Returns:
        (N, 3) points in the plan frame [mm]: p_plan = R^T (p - t).

    Raises:
        DataError: Wrong shapes or a plan frame that is not a rigid transform.
    """
    T = _check_plan_frame(plan_frame_mm)
    P = np.asarray(points_mm, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise DataError(f"points must have shape (N, 3), got {P.shape}")
    plan_points: np.ndarray = (P - T[:3, 3]) @ T[:3, :3]
    return plan_points


def plan_frame_from_points(
    start_mm: Sequence[float], end_mm: Sequence[float], normal: Sequence[float]
) -> tuple[np.ndarray, float]:
    """Build the plan frame from the line's ends on the surface and the outward normal.

    Same convention as :func:`usoctl.transforms.frame_from_line` (used by ``usoctl run``):
    z = normal / |normal|; x = the component of (end - start) perpendicular to z, normalised;
    y = z cross x; origin at ``start``. L is the length of that perpendicular component.

    Args:
        start_mm: (3,) line start on the surface, base frame [mm].
        end_mm: (3,) line end on the surface, base frame [mm].
        normal: (3,) outward surface normal in the base frame (any length, unitless).

    Returns:
        (plan_frame_mm (4, 4) with translation [mm], line length L [mm]).

    Raises:
        DataError: Non-finite values, a zero normal, or a line (nearly) along the normal.
    """
    s = np.asarray(start_mm, dtype=float).reshape(3)
    e = np.asarray(end_mm, dtype=float).reshape(3)
    n = np.asarray(normal, dtype=float).reshape(3)
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(e)) and np.all(np.isfinite(n))):
        raise DataError("line start, end and normal must be finite")
    nn = float(np.linalg.norm(n))
    if nn == 0.0:
        raise DataError(f"normal {n.tolist()} must not be zero")
    z = n / nn
    d = e - s
    length = float(np.linalg.norm(d - np.dot(d, z) * z))
    if length <= 1e-9 * max(1.0, float(np.linalg.norm(d))):
        raise DataError(
            f"line from {s.tolist()} to {e.tolist()} has no length across the normal {n.tolist()}"
        )
    return frame_from_line(s, e, n), length


# --------------------------------------------------------------------------------------------
# Metric functions (plan-frame arrays)
# --------------------------------------------------------------------------------------------


def in_bone_mask(p_plan_mm: np.ndarray, line_length_mm: float) -> np.ndarray:
    """Samples in the bone: z < 0 and 0 <= x <= L.

    Args:
        p_plan_mm: (N, 3) plan-frame points [mm].
        line_length_mm: L [mm].

    Returns:
        (N,) bool mask.
    """
    x, z = p_plan_mm[:, 0], p_plan_mm[:, 2]
    return (z < 0.0) & (x >= 0.0) & (x <= line_length_mm)


def lateral_rmse(p_plan_mm: np.ndarray, line_length_mm: float) -> float:
    """RMS of |y| over the samples in the bone [mm] (NaN if there is none)."""
    y = p_plan_mm[in_bone_mask(p_plan_mm, line_length_mm), 1]
    return float(np.sqrt(np.mean(y * y))) if y.size else math.nan


def max_lateral(p_plan_mm: np.ndarray, line_length_mm: float) -> float:
    """Max |y| over the samples in the bone [mm] (NaN if there is none)."""
    y = p_plan_mm[in_bone_mask(p_plan_mm, line_length_mm), 1]
    return float(np.max(np.abs(y))) if y.size else math.nan


def bin_count(line_length_mm: float, bin_mm: float) -> int:
    """Number of uniform depth bins K = ceil(L / bin_mm) (at least 1; tolerant to rounding)."""
    if not (np.isfinite(line_length_mm) and line_length_mm > 0):
        raise DataError(f"line length must be > 0 mm, got {line_length_mm}")
    if not (np.isfinite(bin_mm) and bin_mm > 0):
        raise DataError(f"bin width must be > 0 mm, got {bin_mm}")
    return max(1, math.ceil(line_length_mm / bin_mm - 1e-9))


def depth_profile(
    p_plan_mm: np.ndarray, line_length_mm: float, bin_mm: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per-bin deepest point d_j = -min z over the samples in the bone in bin j.

    Args:
        p_plan_mm: (N, 3) plan-frame points [mm].
        line_length_mm: L [mm].
        bin_mm: Requested bin width [mm]; K = ceil(L / bin_mm) bins of width L / K.

    Returns:
        (edges (K+1,) [mm], d (K,) [mm]) with NaN for bins without a sample.
    """
    K = bin_count(line_length_mm, bin_mm)
    edges = np.linspace(0.0, line_length_mm, K + 1)
    sel = p_plan_mm[in_bone_mask(p_plan_mm, line_length_mm)]
    idx = np.clip(np.floor(sel[:, 0] * (K / line_length_mm)).astype(int), 0, K - 1)
    depth = np.full(K, -np.inf)
    np.maximum.at(depth, idx, -sel[:, 2])
    depth[np.isneginf(depth)] = np.nan
    return edges, depth


def cut_length(p_plan_mm: np.ndarray) -> float:
    """max x - min x over the samples with z < 0, unclipped [mm] (NaN if there is none)."""
    x = p_plan_mm[p_plan_mm[:, 2] < 0.0, 0]
    return float(np.max(x) - np.min(x)) if x.size else math.nan


def cutting_time(t_s: np.ndarray, p_plan_mm: np.ndarray) -> float:
    """Time from the first to the last sample with z < 0 [s] (NaN if there is none)."""
    t = t_s[p_plan_mm[:, 2] < 0.0]
    return float(np.max(t) - np.min(t)) if t.size else math.nan


def _nan_stat(fn: Callable[[np.ndarray], Any], values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    return float(fn(v)) if v.size else math.nan


# --------------------------------------------------------------------------------------------
# CutMetrics
# --------------------------------------------------------------------------------------------


def _json_number(v: float | int) -> float | int | None:
    if isinstance(v, (int, np.integer)):
        return int(v)
    return None if not math.isfinite(float(v)) else float(v)


@dataclass(frozen=True)
class CutMetrics:
    """Metrics of one tracked trial (definitions in the module docstring).

    Attributes:
        rmse_mm: RMS lateral distance |y| of the samples in the bone [mm].
        max_lateral_mm: Max |y| of the samples in the bone [mm].
        depth_mm: Mean of the non-empty per-bin depths d_j [mm].
        depth_std_mm: Population standard deviation of the non-empty d_j [mm].
        max_depth_mm: Max d_j [mm].
        overcut_mm: max(0, max_depth_mm - target_depth_mm) [mm].
        length_mm: max x - min x of the samples with z < 0 [mm].
        time_s: First to last sample with z < 0 [s].
        total_time_s: First to last valid sample [s].
        samples: Valid samples.
        samples_in_bone: Samples with z < 0 and 0 <= x <= L.
        dropped_rows: Rows without a valid pose.
        empty_bins: Depth bins without a sample.
        bins: Number of depth bins K.
        bin_mm: Actual bin width L / K [mm].
        line_length_mm: L [mm].
        target_depth_mm: D [mm].
        profile_edges_mm: (K+1,) bin edges along x [mm].
        profile_depth_mm: (K,) d_j [mm], NaN for empty bins.
    """

    rmse_mm: float
    max_lateral_mm: float
    depth_mm: float
    depth_std_mm: float
    max_depth_mm: float
    overcut_mm: float
    length_mm: float
    time_s: float
    total_time_s: float
    samples: int
    samples_in_bone: int
    dropped_rows: int
    empty_bins: int
    bins: int
    bin_mm: float
    line_length_mm: float
    target_depth_mm: float
    profile_edges_mm: np.ndarray = field(repr=False, compare=False)
    profile_depth_mm: np.ndarray = field(repr=False, compare=False)

    def to_dict(self, profile: bool = False) -> dict[str, Any]:
        """JSON-able dict of the scalar metrics (NaN becomes ``None``).

        Args:
            profile: Also include ``profile_edges_mm`` and ``profile_depth_mm`` as lists.
        """
        out: dict[str, Any] = {k: _json_number(getattr(self, k)) for k in METRIC_KEYS}
        if profile:
            out["profile_edges_mm"] = [_json_number(v) for v in self.profile_edges_mm]
            out["profile_depth_mm"] = [_json_number(v) for v in self.profile_depth_mm]
        return out


def valid_rows(t_s: np.ndarray, tip_mm: np.ndarray) -> np.ndarray:
    """(N,) mask of the samples with a finite time and position (shapes (N,), (N, 3))."""
    t = np.asarray(t_s, dtype=float)
    P = np.asarray(tip_mm, dtype=float)
    if t.ndim != 1 or P.ndim != 2 or P.shape != (t.shape[0], 3):
        raise DataError(f"expected t_s (N,) and tip_mm (N, 3), got {t.shape} and {P.shape}")
    mask: np.ndarray = np.isfinite(t) & np.all(np.isfinite(P), axis=1)
    return mask


def compute_metrics(
    t_s: np.ndarray,
    tip_mm: np.ndarray,
    plan_frame_mm: np.ndarray,
    line_length_mm: float,
    target_depth_mm: float,
    bin_mm: float = 1.0,
    dropped_rows: int = 0,
) -> CutMetrics:
    """Compute all metrics of one trial (definitions in the module docstring).

    Args:
        t_s: (N,) sample times [s].
        tip_mm: (N, 3) tip positions in the robot base frame [mm].
        plan_frame_mm: (4, 4) pose of the plan frame in the base frame, translation [mm]
            (origin at the line start on the surface, x along the line, z outward normal,
            y = z cross x).
        line_length_mm: Planned line length L [mm].
        target_depth_mm: Target depth D [mm] (positive).
        bin_mm: Depth-profile bin width [mm] (K = ceil(L / bin_mm) bins of width L / K).
        dropped_rows: Rows already dropped by the reader; rows with NaN in ``t_s`` or
            ``tip_mm`` are excluded and added to this count.

    Returns:
        The :class:`CutMetrics`.

    Raises:
        DataError: Bad shapes, a non-rigid plan frame, L <= 0 or bin_mm <= 0.
    """
    valid = valid_rows(t_s, tip_mm)
    P = to_plan_frame(np.asarray(tip_mm, dtype=float)[valid], plan_frame_mm)
    return metrics_from_plan_points(
        np.asarray(t_s, dtype=float)[valid],
        P,
        line_length_mm,
        target_depth_mm,
        bin_mm,
        int(dropped_rows) + int(np.count_nonzero(~valid)),
    )


def compute_path_metrics(
    t_s: np.ndarray,
    tip_mm: np.ndarray,
    path: SurfacePath,
    target_depth_mm: float,
    bin_mm: float = 1.0,
    dropped_rows: int = 0,
) -> CutMetrics:
    """The metrics of a trial along a curved path (:class:`usoctl.geometry.path.SurfacePath`).

    The definitions of the module docstring with the plan-frame coordinates (x, y, z)
    replaced by the path coordinates of each tip sample: x the arc length of its closest
    path point, y the lateral distance from the cut surface there, z the height above the
    local surface (negative: depth below it); L the path's arc length; the depth bins run
    along the arc length. On a straight path on a plane these are the plan-frame coordinates
    and the metrics are those of :func:`compute_metrics`.

    Args:
        t_s: (N,) sample times [s].
        tip_mm: (N, 3) tip positions in the robot base frame [mm].
        path: The cut path (in metres).
        target_depth_mm: Target depth D [mm] (positive).
        bin_mm: Depth-profile bin width [mm].
        dropped_rows: Rows already dropped by the reader.
    """
    valid = valid_rows(t_s, tip_mm)
    P = path.coordinates(np.asarray(tip_mm, dtype=float)[valid] / 1e3) * 1e3
    return metrics_from_plan_points(
        np.asarray(t_s, dtype=float)[valid],
        P,
        path.length * 1e3,
        target_depth_mm,
        bin_mm,
        int(dropped_rows) + int(np.count_nonzero(~valid)),
    )


def metrics_from_plan_points(
    t: np.ndarray,
    P: np.ndarray,
    line_length_mm: float,
    target_depth_mm: float,
    bin_mm: float,
    dropped_rows: int,
) -> CutMetrics:
    """The metrics of valid samples ``t`` (N,) [s] at plan (or path) coordinates ``P`` (N, 3)
    [mm] (definitions in the module docstring)."""
    L = float(line_length_mm)
    edges, d = depth_profile(P, L, bin_mm)
    max_depth = _nan_stat(np.max, d)
    overcut = max(0.0, max_depth - float(target_depth_mm)) if math.isfinite(max_depth) else math.nan
    return CutMetrics(
        rmse_mm=lateral_rmse(P, L),
        max_lateral_mm=max_lateral(P, L),
        depth_mm=_nan_stat(np.mean, d),
        depth_std_mm=_nan_stat(np.std, d),
        max_depth_mm=max_depth,
        overcut_mm=overcut,
        length_mm=cut_length(P),
        time_s=cutting_time(t, P),
        total_time_s=float(np.max(t) - np.min(t)) if t.size else math.nan,
        samples=int(t.size),
        samples_in_bone=int(np.count_nonzero(in_bone_mask(P, L))),
        dropped_rows=int(dropped_rows),
        empty_bins=int(np.count_nonzero(np.isnan(d))),
        bins=int(d.size),
        bin_mm=L / d.size,
        line_length_mm=L,
        target_depth_mm=float(target_depth_mm),
        profile_edges_mm=edges,
        profile_depth_mm=d,
    )


# --------------------------------------------------------------------------------------------
# Groups and Table-I style report
# --------------------------------------------------------------------------------------------

#: Columns of the Table-I style report: (key, header, format).
TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("target_depth_mm", "Target D (mm)", "{:.1f}"),
    ("speed_mm_s", "Speed (mm/s)", "{:.2f}"),
    ("rmse_mm", "RMSE (mm)", "{:.2f}"),
    ("max_lateral_mm", "Max lat (mm)", "{:.2f}"),
    ("length_mm", "Length (mm)", "{:.1f}"),
    ("time_s", "Time (s)", "{:.2f}"),
    ("depth_mm", "Depth (mm)", "{:.2f}"),
    ("max_depth_mm", "Max depth (mm)", "{:.2f}"),
    ("overcut_mm", "Overcut (mm)", "{:.2f}"),
    ("empty_bins", "Empty bins", "{:.0f}"),
    ("dropped_rows", "Dropped", "{:.0f}"),
)


def row_values(m: CutMetrics | Mapping[str, float | int | None]) -> dict[str, float]:
    """Scalar metrics plus ``speed_mm_s`` = length_mm / time_s (the paper's average speed).

    Args:
        m: Metrics or a dict from :meth:`CutMetrics.to_dict`.

    Returns:
        Dict of floats (NaN for missing values).
    """
    d = m.to_dict() if isinstance(m, CutMetrics) else dict(m)
    out = {k: (math.nan if (v := d.get(k)) is None else float(v)) for k in METRIC_KEYS}
    ln, tm = out["length_mm"], out["time_s"]
    out["speed_mm_s"] = (
        ln / tm if (math.isfinite(ln) and math.isfinite(tm) and tm > 0) else math.nan
    )
    return out


def summarize(trials: Iterable[CutMetrics]) -> dict[str, dict[str, float | int | None]]:
    """Mean and sample standard deviation (ddof=1, as in Table I) of each metric over trials.

    NaN values of a metric are left out of its mean/std; the std of fewer than two values is
    NaN. Values are JSON-able (NaN becomes ``None``).

    Returns:
        ``{"n": {"value": count}, key: {"mean": ..., "std": ...}, ...}`` for every key of
        :func:`row_values`.
    """
    rows = [row_values(m) for m in trials]
    out: dict[str, dict[str, float | int | None]] = {"n": {"value": len(rows)}}
    if not rows:
        return out
    for key in rows[0]:
        v = np.array([r[key] for r in rows], dtype=float)
        v = v[np.isfinite(v)]
        mean = float(np.mean(v)) if v.size else math.nan
        std = float(np.std(v, ddof=1)) if v.size > 1 else math.nan
        out[key] = {"mean": _json_number(mean), "std": _json_number(std)}
    return out


def _fmt(fmt: str, v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else fmt.format(v)


def format_table(
    trials: Sequence[tuple[str, CutMetrics]],
    groups: Mapping[str, Sequence[CutMetrics]] | None = None,
    markdown: bool = True,
) -> str:
    """Table-I style report: one row per trial, then mean ± std per group.

    Args:
        trials: (name, metrics) per trial.
        groups: Optional group name -> metrics of its trials.
        markdown: Markdown pipe table if True, else aligned plain text.

    Returns:
        The table as text (ends with a newline).
    """
    header = ["Trial", *[h for _, h, _ in TABLE_COLUMNS]]
    rows: list[list[str]] = []
    for name, m in trials:
        r = row_values(m)
        rows.append([name, *[_fmt(f, r[k]) for k, _, f in TABLE_COLUMNS]])
    for gname, members in (groups or {}).items():
        s = summarize(members)
        cells = [f"{gname} (n={s['n']['value']})"]
        for k, _, f in TABLE_COLUMNS:
            mean, std = (s.get(k) or {}).get("mean"), (s.get(k) or {}).get("std")
            cells.append(_fmt(f, mean) + ("" if std is None else " ± " + _fmt(f, std)))
        rows.append(cells)
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines) + "\n"
    widths = [max(len(c) for c in col) for col in zip(header, *rows, strict=True)]

    def fmt_row(r: Sequence[str]) -> str:
        return "  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True))

    return "\n".join([fmt_row(header), *[fmt_row(r) for r in rows]]) + "\n"
