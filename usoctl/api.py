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
from .engine.loop import RunResult
from .engine.measurement import Measurement
from .engine.operator import RunRequests
from .engine.procedure import ProcedureState
from .engine.step import Step, TickStatus
from .errors import ConfigError, DataError, DriverFault, PreflightRefused, UsoctlError
from .estimation.compensation import DeflectionCompensator
from .estimation.deflection_monitor import DeflectionMonitor
from .estimation.tracker_fusion import FusionSpec, TrackedDeflection
from .model.cell import CellSpec, load_cell
from .motion import Phase
from .plan import Plan, load_plan
from .records.runlog import read_log
from .runtime.facade import Cut, RunOutcome
from .runtime.stepper import CutController
from .safety.supervisor import Fault, SupervisorLimits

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
