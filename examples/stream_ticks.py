"""A cut with a per-tick callback that streams the state (one CSV line every 0.1 s).

The callback runs off the robot's reply path; here it prints, in a lab's cell it might put
the state on a queue for a GUI or a socket. The :class:`usoctl.Step` it gets is filled in place
every tick: copy what you keep. Run: ``python examples/stream_ticks.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import usoctl

EVERY_S = 0.1


def main() -> int:
    cut = usoctl.Cut.from_plan(Path(__file__).with_name("short_cut.toml"), tick_s=0.004)
    every = max(1, round(EVERY_S / cut.tick_s))
    print("t_s,phase,pass,state,generator,tip_z_mm,floor_margin_mm")
    lowest = {"margin": float("inf")}

    def on_tick(step: usoctl.Step) -> None:
        floor = step.margin("depth_floor")
        if floor < lowest["margin"]:  # NaN (not armed yet) compares False
            lowest["margin"] = floor
        if step.tick % every == 0:
            print(
                f"{step.t:.3f},{step.phase.name.lower()},{step.pass_index + 1},"
                f"{step.procedure.name.lower()},{int(step.generator_on)},"
                f"{step.tip[2] * 1e3:.3f},{floor * 1e3:.4f}"
            )

    outcome = cut.run("kinematic", on_tick=on_tick)
    print(f"completed: {outcome.completed}; lowest floor margin {lowest['margin'] * 1e3:.4f} mm")
    return 0 if outcome.completed else 1


if __name__ == "__main__":
    sys.exit(main())
