"""What every subcommand shares: exit codes, the one-line error report and argument types.

Every bad input (a file, a value in it, a command-line argument) ends the command with
:data:`EXIT_USAGE` and ONE line on stderr naming the file or flag, the value and what is
allowed; :data:`EXIT_FAULT` is only for a run the supervisor stopped.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import NoReturn

from ..errors import UsageError

#: Exit codes: success; the supervisor stopped the run; bad input (nothing was commanded).
EXIT_OK, EXIT_FAULT, EXIT_USAGE = 0, 1, 2

#: Highest CPU number ``--cpu`` accepts.
MAX_CPU = 4095


def error_line(prefix: str, error: BaseException) -> str:
    """``"<prefix>: error: <message>"`` on one line (the lines of a longer message joined)."""
    lines = [part.strip() for part in str(error).splitlines() if part.strip()]
    return f"{prefix}: error: {' | '.join(lines) or type(error).__name__}"


def report_error(prefix: str, error: BaseException) -> int:
    """Print :func:`error_line` on stderr; return :data:`EXIT_USAGE`."""
    print(error_line(prefix, error), file=sys.stderr)
    return EXIT_USAGE


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit 2), without the usage.

    Subparsers made by :meth:`add_subparsers` are of the same class.
    """

    def error(self, message: str) -> NoReturn:
        message = " ".join(message.split())
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def output_folder(flag: str, path: str) -> Path:
    """A folder to write into (created when needed): not an existing file.

    Raises:
        UsageError: ``path`` is a file, or the folder cannot be created (naming the flag).
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"{flag} {path!r}: is a file, not a folder; allowed: a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(
            f"{flag} {path!r}: cannot create the folder: {e.strerror or e}; allowed: a folder "
            "that can be created"
        ) from e
    return folder


def output_file(flag: str, path: str) -> Path:
    """A file to write (checked before any work): not a folder, in an existing folder.

    Raises:
        UsageError: ``path`` is a folder, or its folder does not exist (naming the flag).
    """
    file = Path(path)
    if file.is_dir():
        raise UsageError(f"{flag} {path!r}: is a folder; allowed: a file name to write")
    if not file.parent.is_dir():
        raise UsageError(
            f"{flag} {path!r}: the folder {str(file.parent)!r} does not exist; allowed: a file "
            "in an existing folder"
        )
    return file


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0")
    return v


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return v


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    v = non_negative_float(text)
    if v > 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be in [0, 1]")
    return v


def _integer_in(text: str, low: int, high: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not low <= v <= high:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed: {low} to {high}")
    return v


def port_number(text: str) -> int:
    """An argparse type: a UDP port, 1 to 65535."""
    return _integer_in(text, 1, 65535)


def cpu_number(text: str) -> int:
    """An argparse type: a CPU number, 0 to :data:`MAX_CPU`."""
    return _integer_in(text, 0, MAX_CPU)
