"""usoctl: control software of an autonomous robotic ultrasonic osteotomy cell.

A KUKA LBR Med 14 holds an ultrasonic osteotome; usoctl cuts a planned osteotomy in passes
(insert, cut, retract) while hard virtual fixtures keep the blade on the planned line and above
the depth floor.

The public API is the names of :data:`__all__` (semantic versioning: see the README); they are
imported on first use (:mod:`usoctl.api`), so ``import usoctl`` loads no robot model. Every
other module is internal.

Example::

    import usoctl

    cut = usoctl.Cut.from_plan("my_cut.toml")
    outcome = cut.run("kinematic")
    print(outcome.completed, outcome.summary["rmse_mm"])
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .errors import UsoctlError

if TYPE_CHECKING:
    from .api import (
        CellSpec,
        ConfigError,
        Cut,
        CutController,
        CutMetrics,
        DataError,
        DeflectionCompensator,
        DeflectionMonitor,
        DriverFault,
        Fault,
        FusionSpec,
        KinematicPlant,
        LinkStatus,
        Measurement,
        Phase,
        Plan,
        PreflightRefused,
        ProcedureState,
        RobotDriver,
        RunOutcome,
        RunRequests,
        RunResult,
        Step,
        SupervisorLimits,
        TickStatus,
        Track,
        TrackedDeflection,
        TrackerSource,
        compute_metrics,
        load_cell,
        load_plan,
        plan_frame_from_points,
        read_log,
        read_track,
    )

__version__ = "0.1.0"
__all__ = [
    "CellSpec",
    "ConfigError",
    "Cut",
    "CutController",
    "CutMetrics",
    "DataError",
    "DeflectionCompensator",
    "DeflectionMonitor",
    "DriverFault",
    "Fault",
    "FusionSpec",
    "KinematicPlant",
    "LinkStatus",
    "Measurement",
    "Phase",
    "Plan",
    "PreflightRefused",
    "ProcedureState",
    "RobotDriver",
    "RunOutcome",
    "RunRequests",
    "RunResult",
    "Step",
    "SupervisorLimits",
    "TickStatus",
    "Track",
    "TrackedDeflection",
    "TrackerSource",
    "UsoctlError",
    "__version__",
    "compute_metrics",
    "load_cell",
    "load_plan",
    "plan_frame_from_points",
    "read_log",
    "read_track",
]


if not TYPE_CHECKING:  # a type checker sees the imports above (and no catch-all)

    def __getattr__(name: str) -> Any:
        """The public names, imported from :mod:`usoctl.api` on first use (PEP 562)."""
        if name in __all__:
            from . import api

            value = getattr(api, name)
            globals()[name] = value
            return value
        raise AttributeError(f"module 'usoctl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
