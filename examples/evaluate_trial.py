"""Evaluate a tracked trial from Python: the paper's metrics of a recorded tip track.

Run: ``python examples/evaluate_trial.py [TRACK.csv]`` (default: the recorded robotic trial of
the test data, ``tests/data/R1_1.csv``: a 100 mm line from (550, -50, 200) to (550, 50, 200) mm
on a surface with normal +z, 4 mm deep). Then the same metrics of a simulated run's log.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

import usoctl

HERE = Path(__file__).parent


def main() -> int:
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE.parent / "tests" / "data" / "R1_1.csv"
    track = usoctl.read_track(path)  # plain CSV t,x,y,z [s, mm]; NDI and PLUS files too
    frame, length = usoctl.plan_frame_from_points([550, -50, 200], [550, 50, 200], [0, 0, 1])
    m = usoctl.compute_metrics(
        track.t_s, track.tip_in_base(), frame, length, 4.0, dropped_rows=track.dropped_rows
    )
    print(
        f"{path.name}: RMSE {m.rmse_mm:.3f} mm, depth {m.depth_mm:.2f} mm, "
        f"length {m.length_mm:.1f} mm, time {m.time_s:.1f} s"
    )

    # A simulated run, evaluated from its log the same way (the measured tip).
    cut = usoctl.Cut.from_plan(HERE / "short_cut.toml", tick_s=0.004)
    with tempfile.TemporaryDirectory() as folder:
        cut.run("kinematic", log=folder)
        ticks = usoctl.read_log(folder)
    tip_mm = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
    plan = cut.plan
    frame_mm = plan.plan_frame.copy()
    frame_mm[:3, 3] *= 1e3
    run = usoctl.compute_metrics(
        ticks["t_s"], tip_mm, frame_mm, plan.length * 1e3, plan.target_depth * 1e3
    )
    print(f"simulated run: RMSE {run.rmse_mm:.5f} mm, depth {run.depth_mm:.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
