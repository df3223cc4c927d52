"""The stress bench cell's cut (issue 30), closed loop on its elastic plant: a short line at
3 mm/s, 4 mm deep, completes in every compensating mode with the true blade in the kerf.

Before issue 30's first round the tracker mode stopped in the retract here (the measured blade
0.101 mm past the bone keep-out: the servos' lag at the 5 mm/s withdrawal) and the torque mode
took the true blade 0.106 mm across the line (docs/concepts/true-blade.md).
"""

from __future__ import annotations

import pytest
from scenes import load_speed_sweep


@pytest.mark.slow  # about 4 s of elastic-plant simulation per mode
@pytest.mark.parametrize("mode", ["tracker", "torque", "identified"])
def test_a_short_stress_cut_completes_with_the_true_blade_in_the_kerf(mode: str) -> None:
    sweep = load_speed_sweep()
    case = sweep.Case("stress", 3.0, 4.0, 0, mode, None, 15.0)
    run = sweep.run_case(case)
    assert run["completed"], run["fault_message"]
    # The kerf's wall is 0.05 mm off the line, the supervisor stops 0.1 mm past it.
    assert run["max_lateral_true_mm"] <= 0.08
    assert run["floor_violation_true_mm"] <= 0.02
    assert run["cmd_within_limit"]
