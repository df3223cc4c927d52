"""``usoctl check``: the checks before a cut, without moving the robot."""

from __future__ import annotations


def register(subparsers) -> None:
    """Add the ``check`` subcommand."""


def cmd_check(args) -> int:
    raise NotImplementedError
