"""What every subcommand shares: exit codes and argument types."""

from __future__ import annotations

import argparse
import math

#: Exit codes: success; the supervisor stopped the run; bad input (nothing was commanded).
EXIT_OK, EXIT_FAULT, EXIT_USAGE = 0, 1, 2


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
