"""The public API of usoctl: every name of :data:`usoctl.__all__`, loaded on first use.

``import usoctl`` stays light (no robot model, no solver); the first access to one of these
names imports this module. Everything else in the package is internal: it may change in any
release, these names follow semantic versioning (see the README).
"""

from __future__ import annotations

from .analysis.metrics import CutMetrics, compute_metrics, plan_frame_from_points
from .analysis.track_files import Track, read_track
from .drivers.base import LinkStatus, RobotDriver
from .drivers.kinematic import KinematicPlant
from .drivers.tracker import TrackerSource
from .errors import ConfigError, DataError, DriverFault, PreflightRefused, UsoctlError
from .model.cell import CellSpec, load_cell
from .motion import Phase
from .plan import Plan, load_plan
from .runtime.compensation import DeflectionCompensator
from .runtime.deflection_monitor import DeflectionMonitor
from .runtime.facade import Cut, RunOutcome
from .runtime.loop import RunResult
from .runtime.measurement import Measurement
from .runtime.operator import RunRequests
from .runtime.procedure import ProcedureState
from .runtime.runlog import read_log
from .runtime.step import Step, TickStatus
from .runtime.stepper import CutController
from .runtime.supervisor import Fault, SupervisorLimits
from .runtime.tracker_fusion import FusionSpec, TrackedDeflection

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
    "compute_metrics",
    "load_cell",
    "load_plan",
    "plan_frame_from_points",
    "read_log",
    "read_track",
]
