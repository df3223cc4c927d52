"""The exception hierarchy of usoctl.

Every error usoctl raises to a caller derives from :class:`UsoctlError`; where a builtin says
the same thing, the class derives from it too (a :class:`ConfigError` is a ``ValueError``), so
that generic handlers keep working. Library errors are wrapped with ``raise ... from e`` so
that the original cause stays visible. Inside the control tick, outcomes are statuses, not
exceptions: only a failure the tick cannot turn into a status (the QP solver) raises.
"""

from __future__ import annotations

from typing import Any


class UsoctlError(Exception):
    """Root of every error raised by usoctl."""


class ConfigError(UsoctlError, ValueError):
    """A constraint set, tool file, cell file or parameter value is invalid.

    Attributes:
        path: File that holds the bad value (``None`` for values from the command line or
            from code).
        key: Dotted key of the bad value, e.g. ``"speeds.cutting_mm_s"``.
        detail: The message without the file and the key (for a caller that names the value
            in its own words, e.g. the command line's flag).
    """

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None):
        self.detail = message
        where = ""
        if path is not None:
            where += f"{path}: "
        if key is not None:
            where += f"[{key}] "
        super().__init__(where + message)
        self.path = path
        self.key = key


class UsageError(UsoctlError, ValueError):
    """A command-line argument is invalid or arguments contradict each other."""


class ModelError(UsoctlError, ValueError):
    """The robot model (URDF/MJCF) or the tool model cannot be loaded or is inconsistent."""


class SolverError(UsoctlError, RuntimeError):
    """The QP solver failed; carries the problem so that it can be reproduced.

    Attributes:
        problem: Dict with the QP matrices (``H``, ``c``, ``G``, ``h``, ``lb``, ``ub``) and the
            solver's exit flag.
    """

    def __init__(self, message: str, problem: dict[str, Any] | None = None):
        super().__init__(message)
        self.problem = problem or {}


class PlanningError(UsoctlError):
    """A motion profile cannot be computed (ruckig failure, unreachable target)."""


class DataError(UsoctlError, ValueError):
    """Input data (tracked trajectories, calibration records, run logs) is malformed.

    Attributes:
        key: The argument a caller can change to resolve it (e.g. ``"tool"``: which tool of a
            file to read), or ``None``.
    """

    def __init__(self, message: str, *, key: str | None = None):
        super().__init__(message)
        self.key = key


class IdentificationError(UsoctlError, ValueError):
    """Identification data (samples of a compliance fit, a rig's measurements) is unusable:
    wrong shapes, non-finite values, too few samples or a load too small to excite the joints."""


class RunLogError(UsoctlError, OSError):
    """A run folder or tick log cannot be created or written."""


class StreamError(UsoctlError, OSError):
    """The live stream of a run cannot start: its port cannot be listened on, or no client
    connected in the time allowed.

    Attributes:
        no_client: True when no client connected in time (the port was listened on).
    """

    def __init__(self, message: str, *, no_client: bool = False):
        super().__init__(message)
        self.no_client = no_client


class DriverFault(UsoctlError):
    """A robot driver refused a command or lost the robot; the robot is held (or unreachable)."""


class PreflightRefused(UsoctlError):
    """A check before the first command refused the run; nothing was commanded.

    Attributes:
        report: The measured figures that led to the refusal (JSON-able dict).
    """

    def __init__(self, message: str, report: dict[str, Any] | None = None):
        super().__init__(message)
        self.report = report or {}
