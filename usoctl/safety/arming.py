"""When each fixture is armed, and the floor of each pass.

The bone keep-out is armed from the first tick to the last (the controller arms the fixtures
marked ``armed_from_start`` itself). The procedure's other fixtures (corridor, floor,
orientation) are armed when the first insertion starts: the approach ends at rest above the
entry in the cutting orientation, which is inside all of them, so the commanded blade enters
their sets continuously. That is checked, not assumed: a blade outside any of them at that tick
is a fault (nothing unverified is sent; the QP is never built with a row its current state
violates). The floor of pass ``k`` is its own depth plus the floor margin; it moves (deeper)
when pass ``k`` starts to insert, with the blade above the surface.
"""

from __future__ import annotations

from ..control.controller import DiffIKController
from ..control.virtual_fixtures import DepthFloor
from ..model.blade import BladeState
from ..motion import Phase
from ..plan import Plan
from .supervisor import Fault, FaultReport, violation_words

#: A fixture can be armed with the blade at most this far outside it [m or sin] (the
#: controller's verification tolerance).
ARMING_TOLERANCE = 5e-10


class FixtureSchedule:
    """Arms the procedure's fixtures and moves the pass floor as the program goes on.

    Args:
        controller: The controller whose fixtures are scheduled (disarmed here).
        plan: The plan (its pass floors).
    """

    def __init__(self, controller: DiffIKController, plan: Plan):
        self.controller = controller
        self.pass_floors = plan.pass_floor_depths()
        self.floor = next((f for f in controller.fixtures if isinstance(f, DepthFloor)), None)
        self._pass = -1
        controller.armed = False
        self._set_pass(0)

    def _set_pass(self, k: int) -> None:
        if k == self._pass or k < 0 or k >= len(self.pass_floors):
            return
        self._pass = k
        if self.floor is not None:
            self.floor.set_floor_depth(float(self.pass_floors[k]))

    @property
    def floor_depth(self) -> float:
        """The current pass's floor depth [m]."""
        return float(self.pass_floors[max(self._pass, 0)])

    def update(self, phase: Phase, pass_index: int, state: BladeState) -> FaultReport | None:
        """Apply the program's ``phase`` and pass to the fixtures, before this tick's step.

        Args:
            phase: The phase of this tick's target.
            pass_index: Its pass (-1 during the approach).
            state: The commanded blade state the step starts from.

        Returns:
            A fault when a fixture to arm does not hold at ``state``, else ``None``.
        """
        ctrl = self.controller
        if phase == Phase.INSERT:
            self._set_pass(pass_index)
        if phase >= Phase.INSERT and not ctrl.armed:
            for fixture in ctrl.fixtures[ctrl.start_fixtures :]:
                margin = fixture.clearance_margin(state)
                if margin < -ARMING_TOLERANCE:
                    return FaultReport(
                        Fault.FIXTURE_VIOLATION,
                        f"cannot arm the {fixture.name} fixture when the insertion starts: the "
                        f"blade is {violation_words(fixture, -margin)} outside it (the approach "
                        "did not end inside the cutting fixtures)",
                    )
            ctrl.armed = True
        return None
