"""The ``usoctl`` command: one thin module per subcommand, parsing arguments and calling the
package.

- ``run`` (:mod:`.run`): cut a planned osteotomy (simulated robot or FRI).
- ``check`` (:mod:`.check`): the checks before a cut, without moving the robot.
- ``analyze`` (:mod:`.analyze`): the paper's metrics of tracked trials (or of run logs).
- ``replay`` (:mod:`.replay`): the summary, state timeline and metrics of a past run.
- ``report`` (:mod:`.report`): one self-contained HTML report of a run or a tracked trial.
- ``calibrate``, ``register`` (:mod:`.calibrate`): cell calibration.
- ``identify`` (:mod:`.identify`): the joint compliance of the (simulated) cell, into a bench
  cell file for the deflection compensator.
- ``plan``, ``register-image``, ``export`` (:mod:`.plan`, :mod:`.register_image`,
  :mod:`.export`): 3D Slicer plans, image-to-robot registration, review exports.
- ``sim-robot`` (:mod:`.sim_robot`): the simulated KUKA controller.
- ``study`` (:mod:`.study`): a seeded Monte-Carlo safety study (local or a Dask cluster).

Exit codes (:mod:`.common`): 0 success, 1 the supervisor stopped the run, 2 bad input or a
refusal before the first command. Every error of usoctl (:class:`~usoctl.errors.UsoctlError`:
a bad file or value, a bad argument, a refusal) is reported as one line on stderr, never a
traceback; so are argument errors (:class:`.common.OneLineParser`).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import UsoctlError
from .common import EXIT_FAULT, EXIT_OK, EXIT_USAGE, OneLineParser, report_error

__all__ = ["EXIT_FAULT", "EXIT_OK", "EXIT_USAGE", "SUBCOMMANDS", "build_parser", "main"]

#: The modules of the subcommands, in help order (imported when the parser is built, so that
#: ``python -m usoctl.cli.sim_robot`` loads only what the simulated controller needs).
SUBCOMMANDS = (
    "run",
    "check",
    "analyze",
    "replay",
    "report",
    "calibrate",
    "identify",
    "plan",
    "register_image",
    "export",
    "sim_robot",
    "study",
)


def build_parser(subcommands: tuple[str, ...] = SUBCOMMANDS) -> argparse.ArgumentParser:
    """The ``usoctl`` argument parser with the given subcommands (default: every one)."""
    from .. import __version__

    parser = OneLineParser(
        prog="usoctl",
        description="Control software of a robotic ultrasonic osteotomy cell (KUKA LBR Med 14).",
    )
    parser.add_argument("--version", action="version", version=f"usoctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in subcommands:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None, subcommands: tuple[str, ...] = SUBCOMMANDS) -> int:
    """Run ``usoctl`` with ``argv`` (default: the process arguments); return the exit code.

    Returns:
        The subcommand's exit code; :data:`EXIT_USAGE` for any :class:`UsoctlError` (a
        :class:`~usoctl.errors.ConfigError`, :class:`~usoctl.errors.UsageError` or
        :class:`~usoctl.errors.DataError` for bad input, or a refusal before the first
        command), reported as one line on stderr.

    Raises:
        SystemExit: for ``--help`` (0) and argument errors (2, one line on stderr).
    """
    parser = build_parser(subcommands)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsoctlError as e:
        return report_error(f"usoctl {args.command}", e)


if __name__ == "__main__":
    sys.exit(main())
