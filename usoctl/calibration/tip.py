"""Tip calibration (paper section 3.3): the osteotome tip in the flange frame.

An optical digitizer touches the osteotome tip at several flange orientations. Row i gives
the flange pose :math:`{}^S T_{EE,i}` and the digitizer tip :math:`{}^{OT}p_i` [mm]; with the
hand-eye result :math:`{}^S T_{OT}` (paper eq. 3)

.. math:: {}^{EE}p_{tip,i} = ({}^S T_{EE,i})^{-1}\\,{}^S T_{OT}\\,{}^{OT}p_i,
          \\qquad {}^{EE}p_{tip} = \\frac1{|U|} \\sum_{i \\in U} {}^{EE}p_{tip,i},

over the rows U kept after outlier rejection (distance from the median above
:math:`\\max(s, 0.05\\,\\text{mm})\\sqrt{\\chi^2_3(1-10^{-4})}`, s a robust per-axis scale).
Refused: fewer than :data:`MIN_POINTS` rows or a flange orientation spread (largest rotation
between two rows) below :data:`MIN_SPREAD_DEG`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from ..errors import DataError, UsoctlError
from .pivot import max_spread_deg

MIN_POINTS = 3
MIN_SPREAD_DEG = 5.0
OUTLIER_P = 1e-4
SCALE_FLOOR_MM = 0.05


@dataclass(frozen=True)
class TipResult:
    """Result of :func:`solve_tip`.

    Attributes:
        tip_in_flange_mm: (3,) tip in the flange frame [mm].
        residual_mm: (N,) distance of each row's estimate from the result [mm].
        rmse_mm: RMS of ``residual_mm`` over the rows used [mm].
        spread_deg: Largest flange rotation between two rows [deg].
        outlier_rows: 0-based indices of flagged rows.
        n_used: Rows used.
    """

    tip_in_flange_mm: np.ndarray
    residual_mm: np.ndarray
    rmse_mm: float
    spread_deg: float
    outlier_rows: list[int]
    n_used: int


def solve_tip(
    flange_in_base: np.ndarray,
    tip_in_tracker_mm: np.ndarray,
    tracker_in_base: np.ndarray,
    labels: Sequence[str] | None = None,
) -> TipResult:
    """Average the tip over the rows (see module doc).

    Args:
        flange_in_base: (N, 4, 4) [mm].
        tip_in_tracker_mm: (N, 3) digitizer tip in the tracker frame [mm].
        tracker_in_base: (4, 4) from the cell calibration [mm].
        labels: Row labels for messages.

    Raises:
        DataError: too few rows or too little orientation spread.
    """
    A = np.asarray(flange_in_base, dtype=float)
    p = np.asarray(tip_in_tracker_mm, dtype=float)
    n = len(A)
    if n < MIN_POINTS:
        raise DataError(f"tip calibration needs at least {MIN_POINTS} rows, got {n}")
    spread = max_spread_deg(A[:, :3, :3])
    if spread < MIN_SPREAD_DEG:
        raise DataError(
            f"tip calibration: flange orientation spread is {spread:.3g} deg; needs >= "
            f"{MIN_SPREAD_DEG} deg: touch the tip at several flange orientations"
        )
    T = np.asarray(tracker_in_base, dtype=float)
    p_base = p @ T[:3, :3].T + T[:3, 3]
    p_fl = np.einsum("nji,nj->ni", A[:, :3, :3], p_base - A[:, :3, 3])
    med = np.median(p_fl, axis=0)
    d = np.linalg.norm(p_fl - med, axis=1)
    s = max(SCALE_FLOOR_MM, float(np.median(d)) / np.sqrt(chi2.ppf(0.5, 3)))
    bad = np.flatnonzero(d > s * np.sqrt(chi2.ppf(1 - OUTLIER_P, 3)))
    if n - bad.size < MIN_POINTS:
        bad = np.array([], dtype=int)
    used = np.setdiff1d(np.arange(n), bad)
    tip = p_fl[used].mean(axis=0)
    res = np.linalg.norm(p_fl - tip, axis=1)
    return TipResult(
        tip_in_flange_mm=tip,
        residual_mm=res,
        rmse_mm=float(np.sqrt(np.mean(res[used] ** 2))),
        spread_deg=spread,
        outlier_rows=[int(i) for i in bad],
        n_used=len(used),
    )


_VECTOR = r"\[[^\]]*\]"


def replace_in_table(text: str, table: str, key: str, value: str) -> str:
    """Replace ``key = <value>`` inside ``[table]`` of a TOML text, keeping everything else.

    Raises:
        DataError: when the table or key is not found.
    """
    head = re.search(rf"^\s*\[{re.escape(table)}\]\s*(#.*)?$", text, flags=re.M)
    if head is None:
        raise DataError(f"table [{table}] not found")
    start = head.end()
    nxt = re.search(r"^\s*\[", text[start:], flags=re.M)
    end = start + nxt.start() if nxt else len(text)
    body = text[start:end]
    pat = re.compile(
        rf"^(\s*{re.escape(key)}\s*=\s*)({_VECTOR}|[^#\n]*?)(\s*(#.*)?)$", flags=re.M | re.S
    )
    new, count = pat.subn(lambda m: m.group(1) + value + m.group(3), body, count=1)
    if count == 0:
        raise DataError(f"key {key!r} not found in [{table}]")
    return text[:start] + new + text[end:]


def vector_text(v: np.ndarray, digits: int = 6) -> str:
    """``[a, b, c]`` with ``digits`` decimals."""
    return "[" + ", ".join(f"{float(x):.{digits}f}" for x in v) + "]"


def write_tool_tip(tool_in: str | Path, tool_out: str | Path, tip_in_flange_mm: np.ndarray):
    """Copy a tool file with ``[tip_in_flange] translation_mm`` replaced; validate it.

    Raises:
        DataError: if the tool file has no such key or the result does not load.
    """
    from ..model.tool import load_tool

    text = Path(tool_in).read_text(encoding="utf-8")
    try:
        new = replace_in_table(
            text, "tip_in_flange", "translation_mm", vector_text(tip_in_flange_mm)
        )
    except DataError as e:
        raise DataError(f"{tool_in}: {e}") from e
    Path(tool_out).write_text(new, encoding="utf-8")
    try:
        load_tool(tool_out)
    except UsoctlError as e:
        raise DataError(f"{tool_out}: the written tool file does not load: {e}") from e
