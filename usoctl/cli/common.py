"""What every subcommand shares: exit codes, the one-line error report and argument types.

Every bad input (a file, a value in it, a command-line argument) ends the command with
:data:`EXIT_USAGE` and ONE line on stderr naming the file or flag, the value and what is
allowed; :data:`EXIT_FAULT` is only for a run the supervisor stopped;
:data:`EXIT_OUT_OF_TOLERANCE` for a run that completed its program while a blade (measured,
estimated true, or the bench's true one) left a tolerance of the plan (the summary's
``tolerance_breaches``).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import NoReturn

from ..config import shown
from ..errors import ConfigError, UsageError

#: Exit codes: success; the supervisor stopped the run; bad input (nothing was commanded).
EXIT_OK, EXIT_FAULT, EXIT_USAGE = 0, 1, 2
#: Exit code of a run that completed its program out of a tolerance (not a fault: no limit of
#: the supervisor was crossed; not a plain success either).
EXIT_OUT_OF_TOLERANCE = 3

#: Highest CPU number ``--cpu`` accepts.
MAX_CPU = 4095


def error_line(prefix: str, error: BaseException) -> str:
    """``"<prefix>: error: <message>"`` on one line (the lines of a longer message joined)."""
    lines = [part.strip() for part in str(error).splitlines() if part.strip()]
    return f"{prefix}: error: {' | '.join(lines) or type(error).__name__}"


def flag_error(error: ConfigError, flags: Mapping[str, str]) -> UsageError | ConfigError:
    """A library's error about a value the command line gave, in the command line's words.

    The library names the value by its key (``depth.target_mm``); ``flags`` maps the keys the
    command line sets to its flags (``--depth``). An error of a file (it has a path) or of a
    key no flag sets is returned as it is.
    """
    flag = flags.get(error.key or "")
    if flag is None or error.path is not None:
        return error
    return UsageError(f"{flag}: {error.detail}")


def report_error(prefix: str, error: BaseException) -> int:
    """Print :func:`error_line` on stderr; return :data:`EXIT_USAGE`."""
    print(error_line(prefix, error), file=sys.stderr)
    return EXIT_USAGE


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit 2), without the usage.

    A value that starts with ``-`` but is a number or a comma-separated list of numbers is
    taken as the value of the option before it, as typed: ``--normal -0.05,0,1``, ``--start
    -550,-50,150``, ``--depth -1e-3`` (argparse alone takes them for unknown options;
    :func:`join_negative_values`). Subparsers made by :meth:`add_subparsers` are of the same
    class.
    """

    def error(self, message: str) -> NoReturn:
        message = " ".join(message.split())
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        for arg in args[: args.index("--") if "--" in args else len(args)]:
            if arg.startswith("--") and arg.endswith("=--"):  # argparse would take it for []
                self.error(f"argument {arg[:-3]}: expected one argument, not '--'")
        return super().parse_known_args(join_negative_values(args), namespace)


def is_negative_numbers(text: str) -> bool:
    """Whether ``text`` starts with ``-`` and is a number or comma-separated numbers (as
    ``float`` reads them: ``-0.05,0,1``, ``-1e-3``, ``-inf``)."""
    if not text.startswith("-"):
        return False
    try:
        for part in text.split(","):
            float(part)
    except ValueError:
        return False
    return True


def join_negative_values(args: list[str]) -> list[str]:
    """``args`` with every ``--option VALUE`` whose ``VALUE`` :func:`is_negative_numbers`
    written as ``--option=VALUE``, so that argparse takes the value for the option's.

    No option of usoctl looks like a negative number, so such a word can only be a value;
    after ``--`` nothing is changed. A flag that takes no value then refuses it by name
    (``ignored explicit argument``) instead of an unknown option.
    """
    out: list[str] = []
    for i, arg in enumerate(args):
        if arg == "--":
            return out + args[i:]
        prev = out[-1] if out else ""
        if prev.startswith("--") and "=" not in prev and prev != "--" and is_negative_numbers(arg):
            out[-1] = f"{prev}={arg}"
        else:
            out.append(arg)
    return out


def _probe(flag: str, path: str, check) -> bool:
    """``check()`` of a path given on the command line; an OS error names the flag."""
    try:
        return check()
    except OSError as e:  # a name too long, a permission denied on a parent
        raise UsageError(f"{flag} {path!r}: {e.strerror or type(e).__name__}") from e


def output_folder(flag: str, path: str) -> Path:
    """A folder to write into (created when needed): not an existing file.

    Raises:
        UsageError: ``path`` is a file, or the folder cannot be created (naming the flag).
    """
    folder = Path(path)
    if _probe(flag, path, lambda: folder.exists() and not folder.is_dir()):
        raise UsageError(f"{flag} {path!r}: is a file, not a folder; allowed: a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as e:  # ValueError: a zero byte in the name
        reason = getattr(e, "strerror", None) or e
        raise UsageError(
            f"{flag} {path!r}: cannot create the folder: {reason}; allowed: a folder that "
            "can be created"
        ) from e
    return folder


def output_file(flag: str, path: str) -> Path:
    """A file to write (checked before any work): not a folder, in an existing folder.

    Raises:
        UsageError: ``path`` is a folder, or its folder does not exist (naming the flag).
    """
    file = Path(path)
    if _probe(flag, path, file.is_dir):
        raise UsageError(f"{flag} {path!r}: is a folder; allowed: a file name to write")
    if not _probe(flag, path, file.parent.is_dir):
        raise UsageError(
            f"{flag} {path!r}: the folder {str(file.parent)!r} does not exist; "
            "allowed: a file in an existing folder"
        )
    return file


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{shown(text)} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{shown(text)} is not finite; allowed: a finite number")
    return v


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    v = _finite(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{shown(text)}: must be > 0")
    return v


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    v = _finite(text)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{shown(text)}: must be >= 0")
    return v


def number_in(low: float, high: float, unit: str = ""):
    """An argparse type: a finite number in [``low``, ``high``] (``unit`` for the message)."""
    u = f" {unit}" if unit else ""

    def number(text: str) -> float:
        v = _finite(text)
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"{shown(text)}: allowed: {low:g} to {high:g}{u}")
        return v

    number.__name__ = f"number in [{low:g}, {high:g}]"
    return number


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    v = non_negative_float(text)
    if v > 1.0:
        raise argparse.ArgumentTypeError(f"{shown(text)}: must be in [0, 1]")
    return v


def _integer_in(text: str, low: int, high: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{shown(text)} is not an integer") from None
    if not low <= v <= high:
        raise argparse.ArgumentTypeError(f"{shown(text)}: allowed: {low} to {high}")
    return v


def port_number(text: str) -> int:
    """An argparse type: a UDP port, 1 to 65535."""
    return _integer_in(text, 1, 65535)


def cpu_number(text: str) -> int:
    """An argparse type: a CPU number, 0 to :data:`MAX_CPU`."""
    return _integer_in(text, 0, MAX_CPU)
