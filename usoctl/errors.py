"""The exception hierarchy of usoctl.

Every error usoctl raises derives from :class:`UsoctlError`. Library errors are wrapped with
``raise ... from e`` so that the original cause stays visible.
"""

from __future__ import annotations


class UsoctlError(Exception):
    """Root of every error raised by usoctl."""


class ConfigError(UsoctlError):
    """A constraint set, tool file or cell file is invalid.

    Attributes:
        path: File that holds the bad value (``None`` for values from the command line).
        key: Dotted key of the bad value, e.g. ``"speeds.cutting_mm_s"``.
    """

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None):
        where = ""
        if path is not None:
            where += f"{path}: "
        if key is not None:
            where += f"[{key}] "
        super().__init__(where + message)
        self.path = path
        self.key = key


class ModelError(UsoctlError):
    """The robot model (URDF/MJCF) or the tool model cannot be loaded or is inconsistent."""


class SolverError(UsoctlError):
    """The QP solver failed; carries the problem so that it can be reproduced.

    Attributes:
        problem: Dict with the QP matrices (``H``, ``c``, ``G``, ``h``, ``lb``, ``ub``) and the
            solver's exit flag.
    """

    def __init__(self, message: str, problem: dict | None = None):
        super().__init__(message)
        self.problem = problem or {}


class FixtureViolation(UsoctlError):
    """A commanded or measured state violates a virtual fixture."""


class SafetyFault(UsoctlError):
    """The supervisor stopped the run in a safe state (late tick, limit, tracking error, ...)."""


class PlanningError(UsoctlError):
    """A motion profile cannot be computed (ruckig failure, unreachable target)."""


class DataError(UsoctlError):
    """Input data (tracked trajectories, calibration records) is malformed or degenerate."""
