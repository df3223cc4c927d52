"""``usoctl study``: a seeded Monte-Carlo safety study on this PC or a Dask cluster.

Usage::

    usoctl study [STUDY.toml] --out DIR [--workers N]
                 [--scheduler tcp://host:port | --scheduler-file FILE] [--case N]

``STUDY.toml`` (default: the shipped ``usoctl/study/default_study.toml``) gives the
distributions of the plans, cells and faults, the number of runs and the seed
(:mod:`usoctl.study.spec`). Every case runs through the public API, its tick log is audited
independently, and its row goes to ``DIR/results.sqlite`` as it finishes; a rerun of the same
command skips the cases already done. At the end ``DIR/report.md`` (and ``accuracy.png``)
report violations with Wilson 95 % intervals, refusals, accuracy and the worst cases.
``--case N`` reruns one case into ``DIR/case_N`` with its plan, log, row and plots.

Exit codes: 0 done, 1 interrupted (Ctrl-C) or cases failed on the cluster (rerun to resume),
2 bad input.
"""

from __future__ import annotations

import json
import sys

from .common import EXIT_FAULT, EXIT_OK, flag_error, output_folder

#: The cluster arguments of :func:`~usoctl.study.engine.run_study` -> the flags that set them.
CLUSTER_FLAGS = {
    "workers": "--workers",
    "scheduler": "--scheduler",
    "scheduler_file": "--scheduler-file",
}


def register(subparsers) -> None:
    """Add the ``study`` subcommand."""
    p = subparsers.add_parser(
        "study",
        help="a seeded Monte-Carlo safety study of plans, cells and faults (local or Dask)",
        description="Run every case of a study file (seeded: case N is the same anywhere) "
        "through the public API on a local Dask cluster (one worker process per core) or any "
        "Dask scheduler; audit each tick log independently; append one row per case to "
        "DIR/results.sqlite (a rerun skips the cases done); write DIR/report.md. Exit 0: "
        "done, 1: interrupted or cases failed on the cluster (rerun to resume), 2: bad input.",
    )
    p.add_argument(
        "study",
        metavar="STUDY.toml",
        nargs="?",
        default=None,
        help="the study file (default: the shipped default study)",
    )
    p.add_argument(
        "--out", metavar="DIR", required=True, help="output folder (results table, report)"
    )
    p.add_argument(
        "--workers",
        metavar="N",
        type=int,
        default=None,
        help="local worker processes (default: one per core)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", metavar="ADDRESS", help="a Dask scheduler's address, tcp://host:port"
    )
    where.add_argument("--scheduler-file", metavar="FILE", help="a Dask scheduler file")
    p.add_argument(
        "--case",
        metavar="N",
        type=int,
        default=None,
        help="rerun case N alone (in this process) into DIR/case_N",
    )
    p.set_defaults(func=cmd_study)


def cmd_study(args) -> int:
    from ..errors import ConfigError, UsageError
    from ..study.engine import run_study
    from ..study.report import write_report
    from ..study.runner import reproduce_case
    from ..study.spec import default_study_file, load_study

    study = load_study(args.study)
    shown_file = args.study or str(default_study_file())
    out = output_folder("--out", args.out)
    if args.case is not None:
        if not 0 <= args.case < study.runs:
            raise UsageError(
                f"--case {args.case} not allowed; allowed: 0 to {study.runs - 1} (runs = "
                f"{study.runs} in {shown_file})"
            )
        row = reproduce_case(study, args.case, out / f"case_{args.case}")
        print(json.dumps(row, indent=1, default=str))
        print(
            f"case {args.case}: {row['status']} ({row['fault'] or 'no fault'}); "
            f"plan, log, row and plots in {out / f'case_{args.case}'}",
            file=sys.stderr,
        )
        return EXIT_OK
    try:
        report = run_study(
            study,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            scheduler_file=args.scheduler_file,
        )
    except ConfigError as e:
        raise flag_error(e, CLUSTER_FLAGS) from e
    path = write_report(out, shown_file)
    print(
        f"study: {report['ran']} cases run, {report['skipped']} already done, of "
        f"{report['total']}; {report['wall_s']:.1f} s on {report['workers']} workers; "
        f"report {path}",
        file=sys.stderr,
    )
    if report["failed"]:
        print(
            f"study: {len(report['failed'])} cases failed on the cluster (no row): "
            f"{report['failed'][:20]}; rerun the same command to try them again",
            file=sys.stderr,
        )
    if report["interrupted"]:
        print("study: interrupted; rerun the same command to resume", file=sys.stderr)
    if report["interrupted"] or report["failed"]:
        return EXIT_FAULT
    return EXIT_OK
