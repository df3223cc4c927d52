"""Step the cut controller from your own loop (the embedding example of docs/embedding.md).

Run: ``python examples/own_loop.py [CONSTRAINT_SET.toml]`` (default: the short cut beside it).
The "robot" here goes exactly where it is commanded; send ``step.command`` to yours.
"""

import sys
from pathlib import Path

import usoctl

plan = sys.argv[1] if len(sys.argv) > 1 else Path(__file__).with_name("short_cut.toml")
cut = usoctl.Cut.from_plan(plan, tick_s=0.004)
controller = cut.controller
report = controller.preflight()  # rehearse the whole program before any motion
print("envelope:", "accepted" if report["passed"] else report["refusal"])

q, t = cut.home, 0.0  # the robot's measured joints [rad] and the time [s]
while True:
    # Everything the robot reports goes in: here the joints and the time; a real robot adds
    # tau_ext (external joint torques [N m]), link ("ok", "lost" or FRI's quality) and, with a
    # tracker, tracked_tip / tracked_t. Every check of `usoctl run` applies to them.
    step = controller.update(usoctl.Measurement(q, t))
    q = step.command.copy()  # send step.command to the robot, read its joints back
    t += controller.dt
    if step.ended:  # done, a fault (hold step.command) or refused before motion
        break
floor_mm = step.margin("depth_floor") * 1e3
print(f"{step.status.name}: {step.message}; {step.tick + 1} ticks, floor margin {floor_mm:.3f} mm")
sys.exit(0 if step.status is usoctl.TickStatus.DONE else 1)
