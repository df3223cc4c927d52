"""Virtual fixtures: each turns the blade state into QP rows ``G dq <= h`` for the next tick.

Fixtures depend on the blade's pose and Jacobian (:class:`usoctl.model.blade.BladeState`), not
on the kinematics library that produced them, nor on the file a plan came from: they are built
from plain numbers (a plan frame, tolerances, blade points) by the runtime
(:func:`usoctl.runtime.cut.fixtures_for_plan`).
"""

from .base import LINEARISATION_ALLOWANCE, Constraint, Fixture, tightened
from .clearance import ClearanceSource, ObstacleClearance
from .corridor import LineCorridor
from .fixture_set import FixtureSet
from .floor import DepthFloor
from .keep_out import BoneKeepOut, ClearancePlane
from .kerf import Kerf
from .local_floor import LocalFloor
from .orientation import BladeOrientation
from .path_keep_out import PathClearance, PathKeepOut, PathKerf
from .path_orientation import PathOrientation
from .path_points import CompiledPathPoints, PathPointFixture
from .path_tube import PathTube
from .points import CompiledPointFixtures, PointFixture

__all__ = [
    "LINEARISATION_ALLOWANCE",
    "BladeOrientation",
    "BoneKeepOut",
    "ClearancePlane",
    "ClearanceSource",
    "CompiledPathPoints",
    "CompiledPointFixtures",
    "Constraint",
    "DepthFloor",
    "Fixture",
    "FixtureSet",
    "Kerf",
    "LineCorridor",
    "LocalFloor",
    "ObstacleClearance",
    "PathClearance",
    "PathKeepOut",
    "PathKerf",
    "PathOrientation",
    "PathPointFixture",
    "PathTube",
    "PointFixture",
    "tightened",
]
