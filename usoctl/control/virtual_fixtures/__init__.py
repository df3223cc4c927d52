"""Virtual fixtures: each turns the blade state into QP rows ``G dq <= h`` for the next tick.

One class per concern (the corridor, the depth floor, the bone keep-out, the orientation, the
edge points; the obstacle clearance), each over the cut path: a straight line is a path of zero
curvature (:meth:`usoctl.geometry.path.SurfacePath.straight`), on which the rows take their
affine form (:mod:`.points`). Fixtures depend on the blade's pose and Jacobian
(:class:`usoctl.model.blade.BladeState`), not on the kinematics library that produced them, nor
on the file a plan came from: they are built from plain numbers (a path, tolerances, blade
points) by the runtime (:func:`usoctl.runtime.cut.fixtures_for_plan`).
"""

from .base import LINEARISATION_ALLOWANCE, Constraint, Fixture, tightened
from .clearance import ClearanceSource, ObstacleClearance
from .corridor import LineCorridor
from .fixture_set import FixtureSet
from .floor import DepthFloor
from .keep_out import BoneKeepOut, SurfaceClearance
from .kerf import Kerf
from .orientation import BladeOrientation
from .points import CompiledPointFixtures, PointFixture

__all__ = [
    "LINEARISATION_ALLOWANCE",
    "BladeOrientation",
    "BoneKeepOut",
    "ClearanceSource",
    "CompiledPointFixtures",
    "Constraint",
    "DepthFloor",
    "Fixture",
    "FixtureSet",
    "Kerf",
    "LineCorridor",
    "ObstacleClearance",
    "PointFixture",
    "SurfaceClearance",
    "tightened",
]
