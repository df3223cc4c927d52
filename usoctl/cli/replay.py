"""``usoctl replay``: the summary, the state timeline and the metrics of a past run.

Usage::

    usoctl replay LOG [--json] [--plot DIR]

``LOG`` is a run folder written by ``usoctl run`` (:mod:`usoctl.records.runlog`):
``ticks.json`` (the columns and the run's plan), ``ticks.bin`` (one float64 row per tick) and,
when the run ended, ``summary.json``. Replay prints

- the summary figures: from ``summary.json``; for a run killed before it could write one
  (SIGKILL, power loss) the ones the log holds are recomputed from it (the tip track's metrics,
  the commanded blade's floor violation from the logged ``margin_depth_floor``); the kerf cut
  by the blade's edge needs the cell's kinematics and is left out (``None``);
- the state timeline from the log's ``state``, ``phase`` and ``generator`` columns: every
  change with its program time (with the reason ``summary.json`` gives for a state change),
  the pauses, and how the run ended (completed, its fault, or killed);
- the paper's metrics recomputed from the logged measured tip track
  (:func:`usoctl.records.summary.trial_metrics`, with the plan rebuilt from ``ticks.json``).

A killed run's log is readable up to its last flushed block; a torn last row (a size of
``ticks.bin`` that is not a multiple of the row width) is dropped, and replay says so.

Exit codes: 0 the run completed, 1 it was stopped (a fault or the operator) or killed (no
``summary.json``), 2 ``LOG`` is not a run folder or holds a malformed file (one line on stderr
naming the file and what is allowed).
"""

from __future__ import annotations

import enum
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..plan import Plan
from ..records.run_folder import RunFolder, json_float, read_run_folder
from .common import EXIT_FAULT, EXIT_OK, output_folder
from .video import add_video_arguments, check_video, write_video

#: Prefix of the obstacle clearance columns [m] (:mod:`usoctl.control.virtual_fixtures.clearance`).
CLEARANCE_COLUMN = "margin_clearance_"
#: The column of the depth floor's margin [m] (the commanded blade; NaN while unarmed).
FLOOR_MARGIN_COLUMN = "margin_depth_floor"
#: The floor's column in a curved cut's log written before the fixtures were one family.
LEGACY_FLOOR_MARGIN_COLUMN = "margin_local_floor"
#: The summary figures replay reports, in order.
FIGURES = (
    "completed",
    "fault",
    "fault_message",
    "rmse_mm",
    "depth_mm",
    "length_mm",
    "kerf_length_mm",
    "edge_max_depth_mm",
    "floor_violation_mm",
    "ticks",
    "duration_s",
)


def register(subparsers) -> None:
    """Add the ``replay`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "replay",
        help="summary, state timeline and metrics of a past run (also a killed one)",
        description="Read a run folder of usoctl run (also of a run killed with SIGKILL) and "
        "print its summary figures, the timeline of its states, phases and generator "
        "switchings, and the paper's metrics recomputed from the logged tip track.",
    )
    p.add_argument("log", metavar="LOG", help="run folder (usoctl run --log)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument(
        "--plot", metavar="DIR", help="write the side/top view PNGs of usoctl run --plot to DIR"
    )
    p.add_argument("--cell", help="cell file of the run, for --video (default: the shipped one)")
    add_video_arguments(p)
    p.set_defaults(func=cmd_replay)


# -- what replay reports --------------------------------------------------------------------


def _enum_name(kind: type[enum.IntEnum], value: float) -> str:
    if math.isfinite(value) and value == int(value):
        try:
            return kind(int(value)).name.lower()
        except ValueError:
            pass
    return f"unknown ({value:g})"


def _changes(values: np.ndarray, initial: float | None = None) -> np.ndarray:
    """Indices of the rows whose value differs from the row before (row 0 unless it equals
    ``initial``); NaN equals NaN."""
    if not values.size:
        return np.zeros(0, dtype=int)
    prev = np.concatenate([[np.nan if initial is None else initial], values[:-1]])
    same = (values == prev) | (np.isnan(values) & np.isnan(prev))
    if initial is None:
        same[0] = False
    return np.flatnonzero(~same)


def killed_note(run: RunFolder) -> str:
    """``"killed: no summary; log readable up to t = ... s[; a torn last row (N bytes) was
    dropped]"``."""
    t = run.last_t_s
    text = "killed: no summary; " + (
        f"log readable up to t = {t:.3f} s" if t is not None else "no tick in the log"
    )
    if run.dropped_bytes:
        text += f"; a torn last row ({run.dropped_bytes} bytes) was dropped"
    return text


def _tick_s(run: RunFolder) -> float:
    """The run's control period [s] (the header's ``tick_s``; 1 ms if it has none)."""
    tick = json_float(run.header.get("tick_s"))
    return tick if tick is not None and tick > 0 else 1e-3


def _transitions(run: RunFolder, tick: float) -> dict[tuple[str, int | None], tuple[float, str]]:
    """``summary.json``'s ``procedure`` entries: (state, tick number) -> (time, reason)."""
    out: dict[tuple[str, int | None], tuple[float, str]] = {}
    for p in (run.summary or {}).get("procedure") or []:
        t = json_float(p.get("t_s")) if isinstance(p, dict) else None
        if t is not None and isinstance(p.get("state"), str):
            out.setdefault((p["state"], _tick_number(t, tick)), (t, str(p.get("reason", ""))))
    return out


def _tick_number(t: float, tick: float) -> int | None:
    """The number of the tick at program time ``t`` [s] (``None`` beyond any tick)."""
    n = t / tick
    return round(n) if math.isfinite(n) else None


def timeline(run: RunFolder) -> dict[str, list[dict[str, Any]]]:
    """The state timeline of a run, from its log's ``state``, ``phase`` and ``generator``.

    Returns:
        ``{"events": [...], "pauses": [...]}``. Events in time order, each ``{"t_s", "kind",
        "value"}``: kind ``"state"`` (a :class:`~usoctl.engine.procedure.ProcedureState`
        name, with the ``"reason"`` from ``summary.json`` when it gives one; a change the log
        holds no tick of, such as the HELD the loop ends on, from ``summary.json``),
        ``"phase"`` (a :class:`~usoctl.motion.Phase` name, with the 1-based ``"pass"`` of a
        pass's phases), ``"generator"`` (``"on"``/``"off"``) and, last, ``"end"``
        (``"completed"``, the fault's name with its ``"reason"``, or ``"killed"``). Pauses:
        ``{"start_s", "end_s", "duration_s"}`` from entering PAUSING (or PAUSED) to leaving
        PAUSED (``end_s`` is ``None`` when the log ends paused).
    """
    ticks = run.ticks
    events = _phase_events(ticks)  # (t, order, event): states first, then phases, generator
    pauses: list[dict[str, Any]] = []
    if "state" in ticks:
        states = _state_events(run)
        events += [(event["t_s"], 0, event) for event in states]
        pauses = _pauses(states)
    events += _generator_events(run)
    events.sort(key=lambda e: (e[0], e[1]))
    out = [e for _, _, e in events]
    end_t = run.last_t_s
    if out and (end_t is None or out[-1]["t_s"] > end_t):
        end_t = out[-1]["t_s"]  # a last state change the loop ended on before logging it
    out.append(_end_event(run, end_t))
    return {"events": out, "pauses": pauses}


def _phase_events(ticks) -> list[tuple[float, int, dict[str, Any]]]:
    """The phase changes of the log, with the 1-based pass of a pass's phases."""
    from ..motion import Phase

    t = ticks["t_s"]
    events: list[tuple[float, int, dict[str, Any]]] = []
    for i in _changes(ticks["phase"]):
        name = _enum_name(Phase, float(ticks["phase"][i]))
        event: dict[str, Any] = {"t_s": float(t[i]), "kind": "phase", "value": name}
        pass_index = float(ticks["pass"][i])
        if name in ("insert", "cut", "retract") and 0 <= pass_index < 2**31:
            event["pass"] = int(pass_index) + 1
        events.append((float(t[i]), 1, event))
    return events


def _state_events(run: RunFolder) -> list[dict[str, Any]]:
    """The procedure state changes of the log in time order, with ``summary.json``'s reasons,
    and the changes it holds no tick of (the last one: the loop ends as it is entered)."""
    from ..engine.procedure import ProcedureState

    ticks = run.ticks
    t = ticks["t_s"]
    tick = _tick_s(run)
    transitions = _transitions(run, tick)
    changes = [
        (float(t[i]), _enum_name(ProcedureState, float(ticks["state"][i])))
        for i in _changes(ticks["state"])
    ]
    states: list[dict[str, Any]] = []
    for t_i, name in changes:
        event = {"t_s": t_i, "kind": "state", "value": name}
        known = transitions.pop((name, _tick_number(t_i, tick)), None)
        if known is not None:
            event["reason"] = known[1]
        states.append(event)
    states += [
        {"t_s": t_i, "kind": "state", "value": name, "reason": reason}
        for (name, _), (t_i, reason) in transitions.items()
    ]
    states.sort(key=lambda e: e["t_s"])
    return states


def _pauses(states: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The pauses of the state events in time order: from entering PAUSING (or PAUSED) to
    leaving PAUSED (``end_s`` None when the log ends paused)."""
    from ..engine.procedure import ProcedureState

    paused = (ProcedureState.PAUSING.name.lower(), ProcedureState.PAUSED.name.lower())
    pauses: list[dict[str, Any]] = []
    for event in states:
        t_i, name = event["t_s"], event["value"]
        if name in paused and (not pauses or pauses[-1]["end_s"] is not None):
            pauses.append({"start_s": t_i, "end_s": None, "duration_s": None})
        elif name not in paused and pauses and pauses[-1]["end_s"] is None:
            pauses[-1]["end_s"] = t_i
            pauses[-1]["duration_s"] = t_i - pauses[-1]["start_s"]
    return pauses


def _generator_events(run: RunFolder) -> list[tuple[float, int, dict[str, Any]]]:
    """The generator's switchings in the log, and the ones it cannot show
    (``summary.json``'s ``generator_notes``)."""
    ticks = run.ticks
    events: list[tuple[float, int, dict[str, Any]]] = []
    if "generator" in ticks:
        t = ticks["t_s"]
        for i in _changes(ticks["generator"], initial=0.0):
            on = float(ticks["generator"][i]) == 1.0
            event = {"t_s": float(t[i]), "kind": "generator", "value": "on" if on else "off"}
            events.append((float(t[i]), 2, event))
    # A switching the log cannot show: the session ended with the generator on, and the
    # controller switched its output off ("off (session lost)", after the last row).
    for note in (run.summary or {}).get("generator_notes") or []:
        if isinstance(note, dict) and isinstance(note.get("t_s"), (int, float)):
            event = {"t_s": float(note["t_s"]), "kind": "generator", "value": str(note["note"])}
            events.append((float(note["t_s"]), 2, event))
    return events


def _end_event(run: RunFolder, end_t: float | None) -> dict[str, Any]:
    """The timeline's last event at ``end_t`` [s]: completed, stopped (the fault and its
    message) or killed (no summary)."""
    if run.summary is None:
        reason = "no summary.json: the process ended before the run did"
        return {"t_s": end_t, "kind": "end", "value": "killed", "reason": reason}
    if run.completed:
        return {"t_s": end_t, "kind": "end", "value": "completed"}
    fault = run.summary.get("fault")
    return {
        "t_s": end_t,
        "kind": "end",
        "value": str(fault) if fault is not None else "stopped",
        "reason": str(run.summary.get("fault_message") or ""),
    }


def summary_figures(run: RunFolder, metrics: dict[str, Any]) -> dict[str, Any]:
    """The run's summary figures (:data:`FIGURES`), with ``"source"``: where they come from.

    From ``summary.json`` when the run wrote one; for a killed run from the log: the tip
    track's ``metrics``, the floor violation of the commanded blade from the logged depth
    floor margin, no kerf figures (they need the cell's kinematics).
    """
    t = run.last_t_s
    duration = t if t is not None else 0.0
    if run.summary is not None:
        s = run.summary
        out = {k: s.get(k) for k in FIGURES if k != "duration_s"}
        out["completed"] = run.completed
        out["duration_s"] = duration
        out["source"] = "summary.json"
        return out
    floor = run.ticks.get(FLOOR_MARGIN_COLUMN, run.ticks.get(LEGACY_FLOOR_MARGIN_COLUMN))
    violation = None
    if floor is not None:
        armed = floor[np.isfinite(floor)]
        violation = max(0.0, -float(armed.min())) * 1e3 if armed.size else 0.0
    return {
        "completed": False,
        "fault": None,
        "fault_message": None,
        "rmse_mm": metrics.get("rmse_mm"),
        "depth_mm": metrics.get("depth_mm"),
        "length_mm": metrics.get("length_mm"),
        "kerf_length_mm": None,
        "edge_max_depth_mm": None,
        "floor_violation_mm": violation,
        "ticks": int(run.ticks["t_s"].size),
        "duration_s": duration,
        "source": "log (killed: no summary)",
    }


def notes(run: RunFolder) -> list[str]:
    """What a reader of the replay must know about the log: killed, a torn row, lost rows."""
    out = []
    if run.killed:
        out.append(killed_note(run))
    elif run.dropped_bytes:
        out.append(f"a torn last row ({run.dropped_bytes} bytes) was dropped")
    if run.summary is not None:
        expected = run.summary.get("ticks")
        held = int(run.ticks["t_s"].size)
        if isinstance(expected, int) and expected != held:
            out.append(f"the log holds {held} of the summary's {expected} ticks")
    return out


def _edge_width_mm(plan: Plan) -> float:
    """The width of the blade's cutting edge [mm]: the plan's tool, else the shipped one."""
    from ..model.cell import load_cell
    from ..model.tool import load_tool

    tool = plan.tool if plan.tool is not None else load_tool(load_cell(None).tool)
    return tool.blade_width * 1e3


def depth_bins_line(m: dict[str, Any]) -> str:
    """The depth bins in words: how many hold a tip sample, why the others are empty."""
    text = f"{m['bins'] - m['empty_bins']} of {m['bins']} depth bins hold a tip sample"
    beyond, gap = m.get("empty_bins_beyond_the_tip", 0), m.get("empty_bins_within_reach", 0)
    if beyond:
        text += (
            f"; the {beyond} empty ones lie within {m['edge_width_mm'] / 2:g} mm (half the "
            "blade's edge) of the line's ends: cut by the edge, never under the tip"
        )
    if gap:
        text += f"; {gap} empty within the tip's reach (a gap, or the cut ended early)"
    return text


def replay(path: str | Path) -> tuple[RunFolder, dict[str, Any]]:
    """Everything ``usoctl replay`` reports of the run folder ``path``.

    Returns:
        (the :class:`RunFolder`, the report as a JSON-able dict with ``log``, ``status``
        (``"completed"``, ``"stopped"`` or ``"killed"``), ``notes``, ``summary``,
        ``timeline``, ``metrics`` and ``plan``).

    Raises:
        DataError: ``path`` is not a run folder or holds a malformed file.
    """
    from ..analysis.report import bins_beyond_the_tip
    from ..records.summary import trial_metrics

    run = read_run_folder(path)
    cut_metrics = trial_metrics(run.plan, run.folder)[3]
    metrics = cut_metrics.to_dict()
    # Why bins are empty: the tip (the edge's centre) stays half an edge inside the line's
    # ends, so the bins there are cut by the edge but never hold a tip sample.
    edge_mm = _edge_width_mm(run.plan)
    overrun_mm = run.plan.tolerances.end_overrun * 1e3
    beyond, gap = bins_beyond_the_tip(cut_metrics, edge_mm, overrun_mm)
    metrics["edge_width_mm"] = edge_mm
    metrics["empty_bins_beyond_the_tip"] = beyond
    metrics["empty_bins_within_reach"] = gap
    status = "killed" if run.killed else "completed" if run.completed else "stopped"
    report = {
        "log": str(run.folder),
        "status": status,
        "notes": notes(run),
        "summary": summary_figures(run, metrics),
        "timeline": timeline(run),
        "metrics": metrics,
        "plan": run.header["plan"],
        "min_clearance": logged_clearances(run.ticks),
    }
    return run, report


def logged_clearances(ticks: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per obstacle the smallest logged clearance of the commanded arm beyond its margin
    (the ``margin_clearance_<name>`` columns: ``mm``, ``t_s``), a killed run's too; ``{}``
    for a run without obstacles."""
    out = {}
    for column, values in ticks.items():
        if column.startswith(CLEARANCE_COLUMN) and np.isfinite(values).any():
            k = int(np.nanargmin(values))
            out[column[len(CLEARANCE_COLUMN) :]] = {
                "mm": float(values[k]) * 1e3,
                "t_s": float(ticks["t_s"][k]),
            }
    return out


# -- output ---------------------------------------------------------------------------------


def _fmt(v: Any, fmt: str = "{:.4f}", unit: str = "") -> str:
    x = json_float(v)
    return "n/a" if x is None else fmt.format(x) + unit


def _event_line(e: dict[str, Any]) -> str:
    t = "      end" if e["t_s"] is None else f"{e['t_s']:9.3f}"
    text = f"{e['kind']} {e['value']}"
    if "pass" in e:
        text += f" (pass {e['pass']})"
    if e.get("reason"):
        text += f": {e['reason']}"
    return f"  {t} s  {text}"


def format_replay(report: dict[str, Any]) -> str:
    """The replay as text: summary figures, timeline, pauses, metrics."""
    s, plan = report["summary"], report["plan"]
    if report["status"] == "completed":
        status = "completed"
    elif report["status"] == "killed":
        status = "KILLED"
    else:
        status = f"STOPPED: {s['fault']}: {s['fault_message']}"
    rows = [
        ("run", report["log"]),
        ("status", status),
        *(("note", n) for n in report["notes"]),
        ("plan", f"{plan.get('name', '')} ({plan.get('source', '')})"),
        ("figures from", s["source"]),
        ("trajectory RMSE", _fmt(s["rmse_mm"], unit=" mm")),
        ("depth (mean of 1 mm bins)", _fmt(s["depth_mm"], unit=" mm")),
        ("executed length (tip)", _fmt(s["length_mm"], "{:.2f}", " mm")),
        ("kerf length (blade edge)", _fmt(s["kerf_length_mm"], "{:.2f}", " mm")),
        ("edge max depth", _fmt(s["edge_max_depth_mm"], unit=" mm")),
        ("floor violation", _fmt(s["floor_violation_mm"], unit=" mm")),
        ("ticks", str(s["ticks"])),
        ("duration", _fmt(s["duration_s"], "{:.3f}", " s")),
        *(
            (f"min clearance {name}", f"{c['mm']:.4f} mm beyond its margin at {c['t_s']:.3f} s")
            for name, c in report.get("min_clearance", {}).items()
        ),
    ]
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    lines += ["", "timeline (program time):"]
    lines += [_event_line(e) for e in report["timeline"]["events"]]
    pauses = report["timeline"]["pauses"]
    if pauses:
        lines += ["", "pauses:"]
        for p in pauses:
            end = "end of log" if p["end_s"] is None else f"{p['end_s']:.3f} s"
            lines.append(
                f"  {p['start_s']:.3f} s to {end}"
                + ("" if p["duration_s"] is None else f" ({p['duration_s']:.3f} s)")
            )
    m = report["metrics"]
    lines += [
        "",
        "metrics (recomputed from the logged tip track):",
        f"  RMSE {_fmt(m['rmse_mm'])} mm, max lateral {_fmt(m['max_lateral_mm'])} mm, "
        f"depth {_fmt(m['depth_mm'])} ± {_fmt(m['depth_std_mm'])} mm, "
        f"max depth {_fmt(m['max_depth_mm'])} mm, overcut {_fmt(m['overcut_mm'])} mm",
        f"  executed length (the tip's travel along the line in the bone) "
        f"{_fmt(m['length_mm'], '{:.2f}')} mm of the {_fmt(m['line_length_mm'], '{:.2f}')} mm "
        f"line, time in bone {_fmt(m['time_s'], '{:.2f}')} s, {m['samples_in_bone']} of "
        f"{m['samples']} samples in the bone",
        f"  {depth_bins_line(m)}",
    ]
    return "\n".join(lines)


def cmd_replay(args) -> int:
    """Run ``usoctl replay``; print the replay (text or JSON) to stdout.

    Returns:
        0 the run completed, 1 it was stopped or killed. Bad input raises a
        :class:`~usoctl.errors.DataError` or :class:`~usoctl.errors.UsageError`, which
        :func:`usoctl.cli.main` reports as one line (exit 2).
    """
    from .run import _plot  # the plots of usoctl run --plot (it needs only the plan)

    plot_dir = output_folder("--plot", args.plot) if args.plot else None
    video = check_video(args)
    run, report = replay(args.log)
    if plot_dir is not None:
        report["plots"] = [str(p) for p in _plot(run, run.folder, plot_dir)]
    if video is not None:
        from ..model.cell import load_cell
        from ..model.tool import load_tool

        cell = load_cell(args.cell)
        tool = run.plan.tool if run.plan.tool is not None else load_tool(cell.tool)
        write_video(video, run.plan, cell, tool, run.folder, args.video_fps, not args.json)
        report["video"] = str(video)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_replay(report))
        for p in report.get("plots", []):
            print(f"wrote {p}", file=sys.stderr)
    return EXIT_OK if run.completed else EXIT_FAULT
