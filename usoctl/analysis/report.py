"""The HTML report of one trial (a run of ``usoctl run`` or a tracked trial): one file.

The report is self-contained: its figures are PNGs inline as base64 ``data:`` URIs, its style
is in the page, it names no external URL and loads nothing, so it opens offline in any browser
and can be archived as it is. It holds the metrics against the plan's tolerances with
pass/fail (:func:`tolerance_checks`), the depth and lateral error along the path, a top view
of the kerf, the phase and event timeline, the faults and operator actions, the plan, the
cell, the versions and the command that made it.

The caller reads the run folder or the trial file (the command line: ``usoctl report``) and
hands :func:`render_report` a :class:`ReportInput`.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from . import plots
from .metrics import CutMetrics

#: Distributions whose versions the report lists (those installed).
VERSIONED = ("usoctl", "numpy", "scipy", "pin", "mujoco", "daqp", "ruckig", "numba", "matplotlib")


@dataclass(frozen=True)
class Check:
    """One metric held against a tolerance of the plan.

    Attributes:
        name: What is checked.
        value: The measured value, formatted with its unit.
        allowed: The tolerance in words, with its unit.
        passed: Whether it holds (``None``: not measurable here).
        note: Where the tolerance comes from or why it could not be checked.
    """

    name: str
    value: str
    allowed: str
    passed: bool | None
    note: str = ""


@dataclass(frozen=True)
class ReportInput:
    """Everything a report shows, read by the caller.

    Attributes:
        title: The report's title (the plan's name and the source).
        source: The run folder or the trial file.
        kind: ``"run"`` (a run folder of usoctl run) or ``"trial"`` (a tracked trial file).
        metrics: The paper's metrics of the tip track.
        samples_mm: (N, 3) valid tip samples in the plan frame, or in path coordinates for a
            curved path (arc length, lateral, height above the local surface) [mm].
        plan: The plan as the run summary writes it (``Plan.summary_dict``: ``name``,
            ``tolerances`` with ``lateral_mm``, ``floor_margin_mm``, ``end_overrun_mm``, ...).
        along_path: The samples are path coordinates.
        summary: The run's ``summary.json`` (``None`` for a tracked trial or a killed run).
        status: ``"completed"``, ``"stopped"``, ``"killed"`` or ``"tracked trial"``.
        events: Timeline events in time order, each ``{"t_s", "kind", "value"}`` with an
            optional ``"reason"`` and ``"pass"`` (``usoctl replay``'s timeline).
        pauses: Operator pauses, each ``{"start_s", "end_s", "duration_s"}``.
        notes: What a reader must know about the data (a killed run, dropped rows, ...).
        cell: The cell file's text, or ``None``.
        cell_source: Where the cell text comes from, in words.
        blade_thickness_mm: The blade's thickness for the kerf's top view [mm], or ``None``.
        edge_width_mm: The width of the blade's cutting edge [mm] (why bins near the line's
            ends hold no tip sample), or ``None``.
        command: The command line that made the report.
    """

    title: str
    source: str
    kind: str
    metrics: CutMetrics
    samples_mm: np.ndarray
    plan: Mapping[str, Any]
    along_path: bool = False
    summary: Mapping[str, Any] | None = None
    status: str = "tracked trial"
    events: Sequence[Mapping[str, Any]] = field(default_factory=list)
    pauses: Sequence[Mapping[str, Any]] = field(default_factory=list)
    notes: Sequence[str] = field(default_factory=list)
    cell: str | None = None
    cell_source: str = ""
    blade_thickness_mm: float | None = None
    edge_width_mm: float | None = None
    command: str = ""


def _mm(value: float | None, digits: int = 4) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f} mm"


def _finite(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def tolerance_checks(inp: ReportInput) -> list[Check]:
    """The trial's metrics against the plan's tolerances, each with pass/fail.

    - the lateral error of the tip in the bone (max and RMS) within the corridor half-width
      ``lateral_mm``;
    - the deepest bin no deeper than the floor (target + ``floor_margin_mm``) and the mean
      depth within ``floor_margin_mm`` of the target;
    - for a run: the commanded blade never below its floor, every fixture's smallest margin
      not negative, the kerf within the line's ends (``end_overrun_mm``) and the run
      completed.

    Returns:
        The checks, in that order.
    """
    m, tol = inp.metrics, inp.plan.get("tolerances", {})
    lateral = _finite(tol.get("lateral_mm"))
    margin = _finite(tol.get("floor_margin_mm"))
    D = m.target_depth_mm
    checks = []
    if lateral is not None:
        for name, value in (("max lateral error", m.max_lateral_mm), ("lateral RMSE", m.rmse_mm)):
            ok = math.isfinite(value) and value <= lateral
            checks.append(
                Check(
                    name,
                    _mm(value),
                    f"<= {lateral:g} mm",
                    ok if math.isfinite(value) else None,
                    "the corridor half-width (lateral_mm); the tip in the bone",
                )
            )
    if margin is not None:
        deepest = m.max_depth_mm
        checks.append(
            Check(
                "deepest bin",
                _mm(deepest),
                f"<= {D + margin:g} mm (the floor)",
                deepest <= D + margin + 1e-9 if math.isfinite(deepest) else None,
                f"target {D:g} mm + floor_margin_mm {margin:g}",
            )
        )
        mean = m.depth_mm
        checks.append(
            Check(
                "mean depth",
                _mm(mean),
                f"{D:g} ± {margin:g} mm",
                abs(mean - D) <= margin + 1e-9 if math.isfinite(mean) else None,
                "target depth within the floor margin",
            )
        )
    if inp.summary is not None:
        checks += _run_checks(inp.summary, inp.plan, m)
    return checks


def _run_checks(s: Mapping[str, Any], plan: Mapping[str, Any], m: CutMetrics) -> list[Check]:
    """The checks only a run can give: commanded blade, fixtures, kerf, completion."""
    checks = []
    floor = _finite(s.get("floor_violation_mm"))
    checks.append(
        Check(
            "commanded blade below its floor",
            _mm(floor),
            "0 mm",
            floor == 0.0 if floor is not None else None,
            "the depth floor fixture",
        )
    )
    for name, value in (s.get("min_fixture_margin") or {}).items():
        v = _finite(value)
        unit_mm = name != "blade_orientation" and not name.endswith("orientation")
        shown = (
            _mm(v * 1e3)
            if (v is not None and unit_mm)
            else (f"sin {v:.2e}" if v is not None else "n/a")
        )
        checks.append(
            Check(
                f"smallest margin: {name}",
                shown,
                ">= 0",
                v >= 0.0 if v is not None else None,
                "the fixture held at every tick",
            )
        )
    start, end = _finite(s.get("kerf_start_mm")), _finite(s.get("kerf_end_mm"))
    overrun = _finite(plan.get("tolerances", {}).get("end_overrun_mm")) or 0.0
    if start is not None and end is not None:
        ok = start >= -overrun - 1e-6 and end <= m.line_length_mm + overrun + 1e-6
        checks.append(
            Check(
                "kerf within the line's ends",
                f"{start:.3f} to {end:.3f} mm",
                f"0 to {m.line_length_mm:g} mm ± {overrun:g}",
                ok,
                "end_overrun_mm; the edge placed from the measured joints",
            )
        )
    completed = bool(s.get("completed"))
    fault = s.get("fault")
    checks.append(
        Check(
            "run completed",
            "yes" if completed else f"no: {fault}",
            "yes",
            completed,
            str(s.get("fault_message") or ""),
        )
    )
    return checks


def bins_beyond_the_tip(
    metrics: CutMetrics, edge_width_mm: float, end_overrun_mm: float = 0.0
) -> tuple[int, int]:
    """The empty depth bins, split: those the tip cannot reach and those it could.

    The tip is the centre of the blade's cutting edge, and the edge stays between the line's
    ends (plus ``end_overrun_mm``), so the tip stays half an edge width inside them: a bin
    wholly within that distance of an end is cut by the edge but never holds a tip sample.

    Args:
        metrics: The trial's metrics (the depth profile).
        edge_width_mm: Width of the blade's cutting edge [mm].
        end_overrun_mm: How far the edge may pass each end [mm].

    Returns:
        (empty bins beyond the tip's reach, empty bins within it: a gap in the cut).
    """
    edges = np.asarray(metrics.profile_edges_mm, dtype=float)
    empty = ~np.isfinite(np.asarray(metrics.profile_depth_mm, dtype=float))
    reach = edge_width_mm / 2 - max(end_overrun_mm, 0.0)
    L = metrics.line_length_mm
    beyond = (edges[1:] <= reach + 1e-9) | (edges[:-1] >= L - reach - 1e-9)
    return int(np.count_nonzero(empty & beyond)), int(np.count_nonzero(empty & ~beyond))


def depth_bins_text(metrics: CutMetrics, edge_width_mm: float | None, overrun_mm: float) -> str:
    """The depth bins in words: how many hold a tip sample, and why the others are empty."""
    held = metrics.bins - metrics.empty_bins
    text = f"{held} of {metrics.bins} depth bins hold a tip sample"
    if not metrics.empty_bins or edge_width_mm is None:
        return text
    beyond, gap = bins_beyond_the_tip(metrics, edge_width_mm, overrun_mm)
    if beyond:
        text += (
            f"; {beyond} within {edge_width_mm / 2:g} mm (half the blade's edge) of the line's "
            "ends: cut by the edge, never under the tip"
        )
    if gap:
        text += f"; {gap} empty within the tip's reach (a gap, or the cut ended early)"
    return text


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def figures(inp: ReportInput) -> list[tuple[str, bytes]]:
    """The report's figures as (caption, PNG bytes): depth and lateral error along the path,
    the kerf from above, the whole motion."""
    m, P, along = inp.metrics, inp.samples_mm, inp.along_path
    tol = _finite(inp.plan.get("tolerances", {}).get("lateral_mm"))
    margin = _finite(inp.plan.get("tolerances", {}).get("floor_margin_mm"))
    floor = m.target_depth_mm + margin if margin is not None else None
    s = inp.summary or {}
    start, end = _finite(s.get("kerf_start_mm")), _finite(s.get("kerf_end_mm"))
    kerf = (start, end) if start is not None and end is not None else None
    draws: list[tuple[str, Callable[[Any], None], tuple[float, float]]] = [
        (
            "Depth along the kerf: each bin's deepest tip point minus the target, the band down "
            "to the floor",
            lambda ax: plots.depth_error_axes(ax, P, m, floor, along),
            (10, 3.6),
        ),
        (
            "Lateral error of the tip in the bone along the kerf, the tolerance band",
            lambda ax: plots.lateral_error_axes(ax, P, m, tol, along),
            (10, 3.4),
        ),
        (
            "The kerf from above: the bone the blade's edge cut"
            + ("" if kerf else " (a tracked trial: the extent of the tip in the bone)"),
            lambda ax: plots.kerf_top_axes(ax, P, m, kerf, inp.blade_thickness_mm, tol, along),
            (10, 3.0),
        ),
        (
            "The whole motion from the side (the approach included), at its own scale",
            lambda ax: _whole_side(ax, P, m),
            (10, 3.2),
        ),
    ]
    return [(caption, plots.figure_png(draw, size)) for caption, draw, size in draws]


def _whole_side(ax: Any, P: np.ndarray, m: CutMetrics) -> None:
    ax.plot(P[:, 0], P[:, 2], ".", ms=1, color="0.6", label="tip samples")
    ax.plot([0.0, m.line_length_mm], [0.0, 0.0], "k-", lw=0.8, label="surface, planned line")
    ax.axhline(-m.target_depth_mm, color="C0", ls="--", lw=0.8, label="target depth")
    ax.set_xlabel("x along the line [mm]")
    ax.set_ylabel("z [mm]")
    ax.grid(alpha=0.3)


def versions() -> dict[str, str]:
    """The installed versions of usoctl and the libraries of its tick (``VERSIONED``)."""
    out = {}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    import platform

    out["python"] = platform.python_version()
    return out


def _table(rows: Sequence[Sequence[str]], head: Sequence[str], cls: str = "") -> str:
    """An HTML table (cells escaped)."""
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f'<table class="{cls}"><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>'


def _checks_html(checks: Sequence[Check]) -> str:
    rows = []
    for c in checks:
        verdict = "n/a" if c.passed is None else "PASS" if c.passed else "FAIL"
        cls = "na" if c.passed is None else "pass" if c.passed else "fail"
        rows.append(
            f'<tr class="{cls}"><td>{html.escape(c.name)}</td><td>{html.escape(c.value)}</td>'
            f"<td>{html.escape(c.allowed)}</td><td><b>{verdict}</b></td>"
            f"<td>{html.escape(c.note)}</td></tr>"
        )
    head = "".join(f"<th>{h}</th>" for h in ("metric", "value", "allowed", "verdict", "from"))
    body = "".join(rows)
    return f'<table class="checks"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _metrics_rows(inp: ReportInput) -> list[tuple[str, str]]:
    m, s = inp.metrics, inp.summary
    overrun = _finite(inp.plan.get("tolerances", {}).get("end_overrun_mm")) or 0.0
    rows = [
        ("lateral RMSE / max (tip in the bone)", f"{_mm(m.rmse_mm)} / {_mm(m.max_lateral_mm)}"),
        (
            "depth: mean ± std / deepest bin",
            f"{_mm(m.depth_mm)} ± {_mm(m.depth_std_mm)} / {_mm(m.max_depth_mm)}",
        ),
        ("executed length (the tip's travel along the line in the bone)", _mm(m.length_mm, 2)),
        ("line length (plan)", _mm(m.line_length_mm, 2)),
        ("time in the bone / total", f"{m.time_s:.1f} s / {m.total_time_s:.1f} s"),
        (
            "samples: valid / in the bone / dropped",
            f"{m.samples} / {m.samples_in_bone} / {m.dropped_rows}",
        ),
        (f"depth bins ({m.bin_mm:g} mm)", depth_bins_text(m, inp.edge_width_mm, overrun)),
    ]
    if s is not None:
        start, end = _finite(s.get("kerf_start_mm")), _finite(s.get("kerf_end_mm"))
        if start is not None and end is not None:
            rows.insert(
                3,
                (
                    "kerf length (the bone cut by the blade's edge)",
                    f"{_mm(s.get('kerf_length_mm'), 2)} ({start:.3f} to {end:.3f} mm)",
                ),
            )
        for key, label in (
            ("ticks", "ticks"),
            ("tick_ms", "tick [ms]"),
            ("deadline_misses", "deadline misses (tick compute > period)"),
            ("steps_shortened", "steps shortened"),
            ("steps_held", "steps held"),
            ("max_blade_force_n", "largest blade force estimate [N]"),
        ):
            if key in s:
                rows.append((label, _short(s[key])))
        rows += _true_blade_rows(s)
    return rows


def _true_blade_rows(s: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The bench plant's own (link-side) blade beside the log's measured (motor-side) one."""
    true, bench = s.get("true_blade"), s.get("bench_cell")
    if not isinstance(true, Mapping):
        return []
    rows = []
    if isinstance(bench, Mapping):
        rows.append(("bench cell", f"{bench.get('name')}, seed {bench.get('seed')}"))
    rmse, lateral, depth, below, command = (
        _mm(_finite(true.get(key)))
        for key in (
            "rmse_mm",
            "max_lateral_mm",
            "depth_mm",
            "below_floor_mm",
            "command_below_floor_mm",
        )
    )
    rows.append(
        (
            "true blade (the plant's link side; the figures above are the measured blade's)",
            f"RMSE {rmse}, max lateral {lateral}, depth {depth}, {below} below the floor "
            f"(command {command})",
        )
    )
    return rows


def _events_html(inp: ReportInput) -> str:
    rows = []
    for e in inp.events:
        t = e.get("t_s")
        when = f"{t:.3f}" if isinstance(t, (int, float)) else "-"
        value = str(e.get("value", ""))
        if "pass" in e:
            value += f" (pass {e['pass']})"
        rows.append((when, str(e.get("kind", "")), value, str(e.get("reason", ""))))
    if not rows:
        return "<p>No timeline: a tracked trial holds no phases or events.</p>"
    return _table(rows, ("t [s]", "kind", "value", "reason"), "events")


def _faults_html(inp: ReportInput) -> str:
    s = inp.summary
    items = []
    if s is not None and s.get("fault"):
        items.append(
            f"Fault <code>{html.escape(str(s['fault']))}</code>: "
            f"{html.escape(str(s.get('fault_message') or ''))}"
        )
    operator = [
        e
        for e in inp.events
        if "operator" in str(e.get("reason", "")).lower()
        or e.get("value") in ("pausing", "paused", "resuming", "aborting")
    ]
    for e in operator:
        items.append(
            f"{e.get('t_s', 0.0):.3f} s: {html.escape(str(e.get('value')))}"
            f" ({html.escape(str(e.get('reason', '')))})"
        )
    for p in inp.pauses:
        end = p.get("end_s")
        items.append(
            f"pause from {p['start_s']:.3f} s to "
            + (f"{end:.3f} s ({p['duration_s']:.3f} s)" if end is not None else "the end")
        )
    for note in (s or {}).get("generator_notes") or []:
        if isinstance(note, Mapping):
            items.append(f"generator at {note.get('t_s')} s: {html.escape(str(note.get('note')))}")
    if inp.status == "killed":
        items.append("the process was killed: no summary.json")
    if not items:
        items.append("none" if inp.kind == "run" else "not recorded in a tracked trial file")
    return "<ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>"


def _plan_rows(plan: Mapping[str, Any]) -> list[tuple[str, str]]:
    rows = []
    for key, value in plan.items():
        if isinstance(value, Mapping):
            rows += [(f"{key}.{k}", _short(v)) for k, v in value.items()]
        else:
            rows.append((key, _short(value)))
    return rows


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        text = ", ".join(_short(v) for v in value[:12])
        return f"[{text}{', ...' if len(value) > 12 else ''}]"
    return str(value)


STYLE = (
    "body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222;"
    "padding:0 1em}"
    "h1{font-size:1.5em}"
    "h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}"
    "table{border-collapse:collapse;margin:.5em 0;font-size:.9em}"
    "td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top}"
    "th{background:#f3f3f3}tr.pass td:nth-child(4){color:#156b1b}"
    "tr.fail td:nth-child(4){color:#b00020}tr.fail{background:#fdecee}"
    ".status{font-size:1.1em;padding:.4em .8em;display:inline-block;border-radius:4px}"
    ".ok{background:#e3f4e4}.bad{background:#fdecee}"
    "img{max-width:100%;height:auto;display:block;margin:.3em 0}figure{margin:1em 0}"
    "figcaption{font-size:.85em;color:#555}"
    "pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.8em}code{font-size:.9em}"
)


def render_report(inp: ReportInput) -> str:
    """The report as one self-contained HTML document (figures inline, no external URL).

    Args:
        inp: What to show.

    Returns:
        The HTML text.
    """
    checks = tolerance_checks(inp)
    failed = [c.name for c in checks if c.passed is False]
    good = inp.status in ("completed", "tracked trial") and not failed
    verdict = f"{inp.status}; " + (
        "every checked metric within the plan's tolerances"
        if not failed
        else f"{len(failed)} outside the plan's tolerances: {', '.join(failed)}"
    )
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(inp.title)}</title><style>{STYLE}</style></head><body>",
        f"<h1>{html.escape(inp.title)}</h1>",
        f"<p>{'Run folder' if inp.kind == 'run' else 'Tracked trial'}: "
        f"<code>{html.escape(inp.source)}</code></p>",
        f'<p class="status {"ok" if good else "bad"}">{html.escape(verdict)}</p>',
    ]
    if inp.notes:
        parts.append("<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in inp.notes) + "</ul>")
    parts += [
        "<h2>Metrics against the plan's tolerances</h2>",
        _checks_html(checks),
        "<h2>Metrics</h2>",
        _table(_metrics_rows(inp), ("figure", "value"), "metrics"),
        "<h2>Along the path</h2>",
    ]
    for caption, png in figures(inp):
        parts.append(
            f"<figure>{_img(png, caption)}<figcaption>{html.escape(caption)}</figcaption></figure>"
        )
    parts += [
        "<h2>Timeline: phases, procedure states, generator</h2>",
        _events_html(inp),
        "<h2>Faults and operator actions</h2>",
        _faults_html(inp),
        "<h2>Plan</h2>",
        _table(_plan_rows(inp.plan), ("key", "value"), "plan"),
        "<h2>Cell</h2>",
        f"<p>{html.escape(inp.cell_source)}</p>",
    ]
    if inp.cell is not None:
        parts.append(
            f"<details><summary>cell file</summary><pre>{html.escape(inp.cell)}</pre></details>"
        )
    parts += [
        "<h2>Versions and command</h2>",
        _table(sorted(versions().items()), ("software", "version"), "versions"),
        "<p>The versions of the software that wrote this report (a run folder does not record "
        "the versions that ran it).</p>",
        f"<p>Made by: <code>{html.escape(inp.command)}</code></p>",
        "<p>"
        + (
            "The run folder records the run's plan but not the command line or the "
            "versions that ran it."
            if inp.kind == "run"
            else ""
        )
        + "</p>",
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"


def write_report(inp: ReportInput, out: str | Path) -> Path:
    """Write :func:`render_report` of ``inp`` to ``out`` (UTF-8); return the path."""
    path = Path(out)
    path.write_text(render_report(inp), encoding="utf-8")
    return path


__all__ = [
    "Check",
    "ReportInput",
    "bins_beyond_the_tip",
    "depth_bins_text",
    "figures",
    "render_report",
    "tolerance_checks",
    "versions",
    "write_report",
]
