"""``usoctl check``: the checks before a cut, without moving the robot.

Loads and validates the plan and builds the cut exactly as ``usoctl run`` would, then runs the
envelope preflight (the whole program rehearsed on the kinematic model: the verdict, the
smallest margin of each fixture, the headroom of each joint); for a robot over FRI it then runs
the timing preflight (the client answers the controller for the cell's ``preflight_s`` while
rehearsing the control tick, and measures its reply latency) and prints the figures.

Exit 0 when every check passed, 1 when a preflight refused the cut (the report says why), 2 for
bad input (the plan, the cell, a flag).
"""

from __future__ import annotations

import json

from ..errors import PreflightRefused
from .common import EXIT_FAULT, EXIT_OK
from .run import TICK_MS_RANGE, add_cut_arguments, load_setup


def register(subparsers) -> None:
    """Add the ``check`` subcommand."""
    p = subparsers.add_parser(
        "check",
        help="check a plan, its whole program and the PC's timing before a cut (nothing moves)",
        description="Validate the plan and build the cut as `usoctl run` would; rehearse the "
        "whole program on the kinematic model with the real controller, fixtures and "
        "supervisor and print the verdict, the smallest margin of each fixture and the joint "
        "headroom; over FRI, measure the reply latency while rehearsing the control tick and "
        "refuse when the PC cannot answer in time (the cell file's [timing]). Nothing is "
        "commanded. Exit 0: accepted, 1: refused, 2: bad input.",
    )
    add_cut_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_check)


def format_envelope(report: dict) -> str:
    """The envelope preflight's verdict, fixture margins and joint headroom as a small table."""
    rows = [("envelope preflight", "passed" if report["passed"] else "REFUSED")]
    if not report["passed"]:
        rows.append(("refused", report["refusal"]))
        if report.get("turned_refusal"):
            rows.append(("blade turned 180 deg", f"refused too: {report['turned_refusal']}"))
    elif report.get("blade_turned"):
        rows.append(("blade", "turned 180 deg about its axis (the other way was refused)"))
    for name, margin in report.get("min_fixture_margin", {}).items():
        ((unit, value),) = margin.items()
        rows.append((f"min margin {name}", f"{value:.6g} {unit}"))
    for name, c in report.get("min_clearance", {}).items():
        rows.append(
            (
                f"min clearance {name}",
                f"{c['mm']:.6g} mm beyond its {c['margin_mm']:g} mm margin ({c['body']}, "
                f"{c['when']})",
            )
        )
    headroom = report.get("joint_headroom_deg")
    if headroom:
        rows.append(("joint headroom A1..A7", " ".join(f"{v:.1f}" for v in headroom) + " deg"))
    if report.get("controller_tick"):
        rows.append(("controller tick", report["controller_tick"]))
    ratio = report.get("cost_ratio")
    rows.append(
        (
            "rehearsal",
            f"{report['preflight_s']:.2f} s for a {report['program_duration_s']:.2f} s program"
            + (f" (ratio {ratio:.3f})" if ratio is not None else ""),
        )
    )
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def format_report(report: dict) -> str:
    """The preflight figures as a small table."""

    def us(v):
        return "n/a" if v is None else f"{v:.0f}"

    r = report["reply_us"]
    t = report["rehearsed_tick_us"]
    rows = [
        ("timing preflight", "passed" if report["passed"] else "REFUSED"),
        ("period", f"{report['period_ms']:g} ms"),
        ("replies", str(report["replies"])),
        ("reply median / p99 / max", f"{us(r['median'])} / {us(r['p99'])} / {us(r['max'])} us"),
        ("allowed p99", f"{report['allowed_p99_us']:.0f} us"),
        ("rehearsed tick median / p99", f"{us(t['median'])} / {us(t['p99'])} us"),
        ("controller quality min / last", f"{report['quality_min']} / {report['quality_last']}"),
        *(("note", note) for note in report["notes"]),
    ]
    if not report["passed"]:
        rows.append(("refused", report["refusal"]))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def cmd_check(args) -> int:
    from ..realtime import request_realtime
    from ..runtime.cut import make_driver
    from ..runtime.envelope import plan_envelope
    from ..runtime.preflight import timing_preflight
    from .fri_tick import tick_from_robot

    setup = load_setup(args)  # plan, overrides and cell validated; the cut builds
    driver = None
    if args.robot == "fri":
        driver = make_driver(
            "fri", setup, port=args.port, host=args.fri_host, fri_version=args.fri_version
        )
        setup = tick_from_robot(args, setup, driver, TICK_MS_RANGE)  # rehearse at its tick
    envelope = plan_envelope(setup)
    out: dict = {
        "plan": setup.plan.summary_dict(),
        "robot": args.robot,
        "passed": envelope["passed"],
        "envelope": envelope,
    }
    if driver is not None and not envelope["passed"]:
        driver.stop()
    if driver is not None and envelope["passed"]:
        timing = setup.cell.timing
        grant = request_realtime(timing.rt_priority, timing.cpus)
        try:
            report = timing_preflight(setup, driver, timing)
        except PreflightRefused as e:
            report = e.report
        finally:
            driver.stop()
            grant.restore()
        if report is not None:
            report["notes"] = [*grant.notes, *report["notes"]]
            out["preflight"] = report
            out["passed"] = report["passed"]
    if args.json:
        print(json.dumps(out))
    else:
        print(f"plan {setup.plan.name!r}: valid")
        print(format_envelope(envelope))
        if "preflight" in out:
            print(format_report(out["preflight"]))
        elif args.robot == "fri" and envelope["passed"]:
            print("timing preflight off (cell preflight_s = 0)")
        elif envelope["passed"]:
            print(f"{args.robot} robot: no timing to check")
    return EXIT_OK if out["passed"] else EXIT_FAULT
