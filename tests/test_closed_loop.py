"""Closed loop on the kinematic plant: the paper's task at 1, 2, 3 mm/s and 4 and 8 mm.

Every tick of the log is checked: no blade corner below the floor, the tip on the line,
the right depth and number of passes.
"""

from __future__ import annotations

import numpy as np
import pytest

from usoctl.drivers import KinematicPlant
from usoctl.motion import EDGE_INSET, Phase
from usoctl.plan import load_plan
from usoctl.records.runlog import read_log
from usoctl.runtime.cut import build_cut
from usoctl.runtime.run import run_cut

KERF_SHORTFALL_MM = 2e3 * EDGE_INSET  # [mm] the kerf: the line less the planned inset at each end

#: The README's task (3 mm/s, 4 mm) runs by default; the other speeds and the two-pass 8 mm
#: cut (up to a minute or two each on a slow machine) are in the slow set that CI runs too.
CASES = [
    pytest.param(speed, depth, marks=[] if (speed, depth) == (3.0, 4.0) else [pytest.mark.slow])
    for speed in (1.0, 2.0, 3.0)
    for depth in (4.0, 8.0)
]


@pytest.mark.parametrize(("speed", "depth"), CASES)
def test_paper_task_on_the_kinematic_plant(tmp_path, speed, depth):
    plan = load_plan().with_overrides(
        target_depth_mm=depth, cutting_speed_mm_s=speed, pass_depth_mm=4.0
    )
    setup = build_cut(plan)
    result, summary = run_cut(setup, KinematicPlant(), tmp_path / "run")
    assert result.completed, summary["fault_message"]
    assert summary["passes"] == int(np.ceil(depth / 4.0))
    assert summary["floor_violation_mm"] == 0.0
    assert summary["rmse_mm"] <= 1e-3
    assert summary["max_lateral_mm"] <= 1e-3
    assert abs(summary["depth_mm"] - depth) <= 0.01
    assert abs(summary["max_depth_mm"] - depth) <= 0.01
    # The tip travels the line less the edge's width, the edge cuts the line (less the insets).
    assert abs(summary["length_mm"] - (100.0 - 6.4 - KERF_SHORTFALL_MM)) <= 0.01
    assert abs(summary["kerf_length_mm"] - (100.0 - KERF_SHORTFALL_MM)) <= 1e-4
    assert -1e-6 <= summary["kerf_start_mm"] and summary["kerf_end_mm"] <= 100.0 + 1e-6

    ticks = read_log(tmp_path / "run")
    assert len(ticks["t_s"]) == result.ticks
    # Every tick: the measured blade corners stay above the floor.
    assert np.all(ticks["floor_margin_meas_m"] >= -1e-9)
    # The keep-out from the first tick, the procedure's fixtures from the first insertion.
    assert np.all(ticks["margin_bone_keep_out"] >= -1e-9)
    armed = ticks["phase"] >= Phase.INSERT
    for name in ("line_corridor", "depth_floor", "blade_orientation"):
        assert np.all(ticks[f"margin_{name}"][armed] >= -1e-9), name
        assert np.all(np.isnan(ticks[f"margin_{name}"][~armed])), name
    # Every tick below the surface: the tip within 1 um of the cut plane.
    frame = plan.plan_frame
    tip = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"])
    rel = (tip - frame[:3, 3]) @ frame[:3, :3]
    below = rel[:, 2] < 0
    assert np.abs(rel[below, 1]).max() <= 1e-6
    # Each cut pass runs at its depth: the last exactly at the target.
    for k, pass_depth in enumerate(plan.pass_depths()):
        cut = (ticks["phase"] == Phase.CUT) & (ticks["pass"] == k)
        assert cut.any()
        np.testing.assert_allclose(-rel[cut, 2], pass_depth, atol=1e-8)
        # Cruise speed along the line equals the cutting speed.
        dx = np.diff(rel[cut, 0]) / np.diff(ticks["t_s"][cut])
        assert dx.max() == pytest.approx(speed * 1e-3, rel=1e-6)
