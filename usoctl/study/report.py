"""The study's report: violations with Wilson intervals, refusals, accuracy, worst cases.

:func:`write_report` reads the results table and writes ``report.md`` and ``accuracy.png`` in
the output folder: violations by kind and blade with Wilson 95 % score intervals (0 of N
gives 0 and the interval's upper bound), the supervisor's faults and the refusals by reason,
the accuracy distributions (rmse, depth error, of the measured and the true blade), the
audit's disagreements with the summaries, and the worst cases with the command that reruns
each.
"""

from __future__ import annotations

import collections
import math
from pathlib import Path
from typing import Any

import numpy as np

from .audit import KINDS
from .store import read_results

#: z of a two-sided 95 % interval.
Z95 = 1.959963984540054
#: The blades of the audit, in words.
BLADES = {
    "cmd": "commanded",
    "true": "estimated true (logged)",
    "sim": "simulated true (elastic cell)",
}
#: Worst cases listed.
WORST = 10


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of ``k`` successes in ``n`` trials (``(0, 1)`` for n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denominator
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def _ran(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if r["status"] in ("completed", "fault")]


def _percent(v: float) -> str:
    return f"{100 * v:.2f} %"


def violation_table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per blade and kind: cases past the limit ``k`` of the cases that moved ``n``, and the
    Wilson 95 % interval of the rate."""
    ran = _ran(rows)
    out = []
    for blade in BLADES:
        pool = [r for r in ran if r.get(f"violation_floor_{blade}") is not None]
        for kind in KINDS:
            k = sum(bool(r[f"violation_{kind}_{blade}"]) for r in pool)
            lo, hi = wilson(k, len(pool))
            out.append(
                {"blade": blade, "kind": kind, "k": k, "n": len(pool), "low": lo, "high": hi}
            )
    return out


def _counts(rows: list[dict[str, Any]], key: str) -> list[tuple[str, int]]:
    return collections.Counter(str(r[key]) for r in rows).most_common()


def _values(rows: list[dict[str, Any]], key: str) -> np.ndarray:
    return np.array([float(r[key]) for r in rows if r.get(key) is not None], dtype=float)


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [dict(r) for r in rows if r["status"] == "completed"]
    for r in done:  # the deepest point past the target [mm]
        for blade in ("", "true_"):
            deepest = r.get(f"{blade}max_depth_mm")
            r[f"{blade}overcut_mm"] = None if deepest is None else deepest - r["target_depth_mm"]
    panels = (
        ("rmse_mm", "true_rmse_mm", "lateral RMSE [mm]"),
        ("depth_error_mm", "true_depth_error_mm", "depth error (mean depth - target) [mm]"),
        ("overcut_mm", "true_overcut_mm", "max depth - target [mm]"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (measured, true, label) in zip(axes, panels, strict=True):
        for key, name in ((measured, "measured blade"), (true, "true blade")):
            v = _values(done, key)
            if v.size:
                ax.hist(v, bins=20, alpha=0.6, label=f"{name} (n={v.size})")
        ax.set_xlabel(label)
        ax.set_ylabel("cases")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(f"Accuracy of the {len(done)} completed cases")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _worst(rows: list[dict[str, Any]]) -> list[tuple[float, dict[str, Any]]]:
    scored = []
    for r in _ran(rows):
        excursions = [
            float(r[k]) for k in r if k.startswith("audit_") and k.endswith("_mm") and r[k]
        ]
        scored.append((max(excursions, default=0.0), r))
    scored.sort(key=lambda x: (-x[0], x[1]["index"]))
    return scored[:WORST]


def _summary_lines(rows: list[dict[str, Any]], study_file: str) -> list[str]:
    lines = []
    lines.append("| blade | kind | cases past the limit | rate | Wilson 95 % interval |")
    lines.append("|---|---|---|---|---|")
    for v in violation_table(rows):
        rate = v["k"] / v["n"] if v["n"] else float("nan")
        lines.append(
            f"| {BLADES[v['blade']]} | {v['kind']} | {v['k']} of {v['n']} | "
            f"{_percent(rate) if v['n'] else '-'} | "
            f"{_percent(v['low'])} to {_percent(v['high'])} |"
        )
    return lines


def write_report(folder: str | Path, study_file: str) -> Path:
    """Write ``report.md`` and ``accuracy.png`` of the study in ``folder``; return the
    report's path."""
    folder = Path(folder)
    rows = read_results(folder)
    ran = _ran(rows)
    lines = [f"# Study report: {study_file}", ""]
    lines.append(
        f"{len(rows)} cases: {sum(r['status'] == 'completed' for r in rows)} completed, "
        f"{sum(r['status'] == 'fault' for r in rows)} stopped by the supervisor, "
        f"{sum(r['status'] == 'refused' for r in rows)} refused before motion, "
        f"{sum(r['status'] == 'invalid' for r in rows)} invalid plans, "
        f"{sum(r['status'] == 'error' for r in rows)} errors (see the table's message)."
    )
    lines += ["", "## Violations (independent audit of the tick logs)", ""]
    lines.append(
        "A case is past the limit when the audited blade went past the boundary by more than "
        "its allowance (commanded blade: 0, or the cell's maximum compensation when the "
        "command is compensated; true blade: the supervisor's measured thresholds). "
        f"Of the {len(ran)} cases that moved."
    )
    lines.append("")
    lines += _summary_lines(rows, study_file)
    disagree = [r for r in ran if not r["audit_agrees"]]
    lines += ["", "## Audit against the run summaries", ""]
    lines.append(
        f"The audit disagrees with the run's own summary in {len(disagree)} of {len(ran)} cases."
    )
    for r in disagree[:WORST]:
        lines.append(f"- case {r['index']}: {r['disagreement']}")
    out_of_tolerance = [r for r in rows if r["status"] == "completed" and r["tolerance_breaches"]]
    lines += ["", "## Completed out of tolerance", ""]
    lines.append(
        f"{len(out_of_tolerance)} of {sum(r['status'] == 'completed' for r in rows)} completed "
        "cases left a tolerance of the plan within the supervisor's allowance (the run's "
        "tolerance_breaches; usoctl run exits 3 for them):"
    )
    lines += ["", "| tolerance (blade) | cases |", "|---|---|"]
    breaches = [b for r in out_of_tolerance for b in r["tolerance_breaches"].split("; ")]
    lines += [f"| {k} | {n} |" for k, n in collections.Counter(breaches).most_common()]
    lines += ["", "## Supervisor faults by reason", "", "| fault | cases |", "|---|---|"]
    lines += [
        f"| {k} | {n} |" for k, n in _counts([r for r in rows if r["status"] == "fault"], "fault")
    ]
    lines += ["", "## Refusals by reason", "", "| reason | cases |", "|---|---|"]
    lines += [
        f"| {k} | {n} |"
        for k, n in _counts([r for r in rows if r["status"] in ("refused", "invalid")], "reason")
    ]
    lines += ["", "## Injected faults", "", "| injected | cases | completed |", "|---|---|---|"]
    for name, n in _counts(rows, "injection"):
        ok = sum(r["status"] == "completed" for r in rows if r["injection"] == name)
        lines.append(f"| {name} | {n} | {ok} |")
    _plot(rows, folder / "accuracy.png")
    lines += ["", "## Accuracy of the completed cases", "", "![accuracy](accuracy.png)", ""]
    lines.append("| figure | median | p95 | max |")
    lines.append("|---|---|---|---|")
    done = [r for r in rows if r["status"] == "completed"]
    for key in ("rmse_mm", "true_rmse_mm", "depth_error_mm", "true_depth_error_mm"):
        v = _values(done, key)
        if v.size:
            lines.append(
                f"| {key} | {np.median(v):.4g} | {np.percentile(v, 95):.4g} | {v.max():.4g} |"
            )
    lines += ["", "## Worst cases (largest audited excursion past a boundary)", ""]
    lines.append("| case | excursion [mm] | status | fault | cell | shape | injected | rerun |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for value, r in _worst(rows):
        lines.append(
            f"| {r['index']} | {value:.4f} | {r['status']} | {r['fault'] or ''} | {r['cell']} | "
            f"{r['shape']} | {r['injection']} | `usoctl study {study_file} --case {r['index']}` |"
        )
    path = folder / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
