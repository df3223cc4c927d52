"""``usoctl check``: the checks before a cut, without moving the robot.

Loads and validates the plan and builds the cut exactly as ``usoctl run`` would; for a robot
over FRI it then runs the timing preflight (the client answers the controller for the cell's
``preflight_s`` while rehearsing the control tick, and measures its reply latency) and prints
the figures. Exit 0 when every check passed, 2 when one refused (the message says why).
"""

from __future__ import annotations

import json

from ..errors import PreflightRefused
from .common import EXIT_OK, EXIT_USAGE
from .run import add_cut_arguments, load_setup


def register(subparsers) -> None:
    """Add the ``check`` subcommand."""
    p = subparsers.add_parser(
        "check",
        help="check a plan and the PC's timing before a cut (nothing moves)",
        description="Validate the plan and build the cut as `usoctl run` would; over FRI, "
        "measure the reply latency while rehearsing the control tick and refuse when the PC "
        "cannot answer in time (the cell file's [timing]). Nothing is commanded.",
    )
    add_cut_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_check)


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
    from ..runtime.preflight import timing_preflight

    setup = load_setup(args)  # plan, overrides and cell validated; the cut builds
    out: dict = {"plan": setup.plan.summary_dict(), "robot": args.robot, "passed": True}
    if args.robot == "fri":
        timing = setup.cell.timing
        driver = make_driver(
            "fri", setup, port=args.port, host=args.fri_host, fri_version=args.fri_version
        )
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
    elif "preflight" in out:
        print(format_report(out["preflight"]))
    elif args.robot == "fri":
        print(f"plan {setup.plan.name!r}: valid; timing preflight off (cell preflight_s = 0)")
    else:
        print(f"plan {setup.plan.name!r}: valid; {args.robot} robot: no timing to check")
    return EXIT_OK if out["passed"] else EXIT_USAGE
