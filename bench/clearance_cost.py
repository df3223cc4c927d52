"""Tick cost of N obstacles: the compiled tick with 0, 1, 2, 4, 8 obstacles, side by side.

Each controller follows the default cut on its own commanded state with all fixtures armed
(from the insertion on). A tick is what the loop does before a command leaves: the controller
step (with obstacles: coal distances and the damper rows filled in Python, the nonlinear check
on every step), the next blade state, and the supervisor's command check (every fixture's
margin at the command, the clearances included). The controllers tick in rotating order so that
machine drift hits all alike. The bodies are the whole arm (links 1 to 7), the flange and the
handpiece: 9 pairs per obstacle. The first obstacle is the patient's body beside the cut
(within the influence distance of the handpiece on every timed tick: its damper rows are
active, their gradients computed; the share of such ticks is printed), the second the table,
the others boxes around the cell out of the influence distance (inert rows). With the broad
phase (``usoctl.model.collision``) a far pair costs no coal call: the coal pairs computed per
tick are printed; ``--exact`` adds, in the same run, the same scenes with every pair computed
every time (the ratio of the two is the broad phase's effect). Prints median / p99 / max [us]
and the ratio of each to the tick without obstacles; ``--save`` writes them as JSON.

    python bench/clearance_cost.py                      # 5 s of the cut (5,000 ticks)
    python bench/clearance_cost.py --seconds 5 --exact --save bench/results/clearance_cost.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from tick_latency import stats  # the same figures as the tick bench (bench/ on the path)

from usoctl.control.virtual_fixtures import ObstacleClearance
from usoctl.model.collision import CollisionScene
from usoctl.motion import Phase
from usoctl.plan import load_plan
from usoctl.resources import default_constraint_set
from usoctl.runtime.cut import build_cut
from usoctl.safety.supervisor import Supervisor

COUNTS = (0, 1, 2, 4, 8)

PATIENT = """
[[obstacle]]
name = "patient"
frame = "robot"
margin_mm = 10.0
box = { center_mm = [870.0, 0.0, 90.0], size_mm = [500.0, 400.0, 280.0] }
"""
TABLE = """
[[obstacle]]
name = "table"
frame = "robot"
margin_mm = 20.0
halfspace = { point_mm = [0.0, 0.0, -50.0], normal = [0.0, 0.0, 1.0] }
"""


def scene(count: int) -> str:
    """``count`` obstacles: the patient, the table, then boxes on a ring around the tool."""
    parts = [PATIENT, TABLE][:count]
    for k in range(count - 2):
        angle = 2 * math.pi * k / max(count - 2, 1) + 0.4
        x, y = 560.0 - 260.0 * math.cos(angle), 260.0 * math.sin(angle)
        parts.append(
            f'\n[[obstacle]]\nname = "box{k}"\nframe = "robot"\nmargin_mm = 5.0\n'
            f"box = {{ center_mm = [{x:.1f}, {y:.1f}, 250.0], size_mm = [40.0, 40.0, 40.0] }}\n"
        )
    return "".join(parts)


class Runner:
    """The default cut with ``count`` obstacles, on its own commanded state (``exact``: every
    pair computed every time, no broad phase)."""

    def __init__(self, count: int, folder: Path, exact: bool = False):
        path = folder / f"plan_{count}.toml"
        path.write_text(default_constraint_set().read_text() + scene(count))
        plan = load_plan(path)
        setup = build_cut(plan)
        self.count = count
        self.label = f"{count} exact" if exact else str(count)
        self.ctrl, self.robot, self.program = setup.controller, setup.robot, setup.program
        self.supervisor = Supervisor(self.robot, self.ctrl.limits, self.ctrl.fixtures, self.ctrl.dt)
        self.state = self.robot.state(setup.cell.home)
        self.state_next = self.robot.new_state()
        self.q_next = np.zeros(self.robot.nq)
        self.target = np.eye(4)
        self.times: list[int] = []
        self.tick_path = f"{self.ctrl.tick_path} ({self.ctrl.tick_note})"
        self.clearances = [f for f in self.ctrl.fixtures if isinstance(f, ObstacleClearance)]
        if exact and self.clearances:  # the same fixtures on a scene without the broad phase
            every_pair = CollisionScene(self.robot, plan.scene.obstacles)
            for fixture in self.clearances:
                fixture.scene = every_pair
        self.scene = self.clearances[0].scene if self.clearances else None
        #: Coal pairs computed over the timed ticks.
        self.coal_pairs = 0
        #: Timed ticks with a body within an obstacle's influence distance (damper rows on).
        self.active = 0

    def tick(self, k: int, record: bool) -> None:
        pairs = self.scene.coal_pairs if self.scene is not None else 0
        t0 = time.perf_counter_ns()
        phase, _ = self.program.sample((k + 1) * self.ctrl.dt, self.target)
        if phase >= Phase.INSERT:
            self.ctrl.armed = True
        # As the engine does: the controller fills the next blade state.
        self.ctrl.update(self.state, self.target, self.q_next, self.state_next)
        self.state, self.state_next = self.state_next, self.state
        active = len(self.ctrl.fixtures) if self.ctrl.armed else self.ctrl.start_fixtures
        fault = self.supervisor.check_command(self.q_next, self.state, active)
        t1 = time.perf_counter_ns()
        if fault is not None:
            raise RuntimeError(f"{self.count} obstacles, tick {k}: {fault.message}")
        if record:
            self.times.append(t1 - t0)
            self.coal_pairs += (self.scene.coal_pairs - pairs) if self.scene is not None else 0
            self.active += any(f.margins(self.state).min() < f.influence for f in self.clearances)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="cut time to time [s]")
    parser.add_argument("--warmup", type=int, default=500, help="armed ticks not timed")
    parser.add_argument("--save", metavar="JSON", help="write the numbers to this file")
    parser.add_argument(
        "--exact", action="store_true", help="add the scenes with every pair computed every time"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        runners = [Runner(n, Path(folder)) for n in COUNTS]
        if args.exact:
            runners += [Runner(n, Path(folder), exact=True) for n in COUNTS if n > 0]
    first = runners[0]
    start = int(np.ceil(first.program.segments[1].t0 / first.ctrl.dt))  # the first insertion
    ticks = int(args.seconds / first.ctrl.dt)
    for k in range(start + args.warmup + ticks):
        record = k >= start + args.warmup
        for runner in runners[k % len(runners) :] + runners[: k % len(runners)]:
            runner.tick(k, record)
    base = stats(first.times)
    results = {}
    print(
        f"{'obstacles':>9}  {'median':>8}  {'p99':>8}  {'max':>8}  median/0  p99/0  active  "
        "coal/tick  tick"
    )
    for runner in runners:
        s = stats(runner.times)
        s["median_over_none"] = s["median_us"] / base["median_us"]
        s["p99_over_none"] = s["p99_us"] / base["p99_us"]
        s["tick"] = runner.tick_path
        s["damper_active_share"] = runner.active / max(len(runner.times), 1)
        s["coal_pairs_per_tick"] = runner.coal_pairs / max(len(runner.times), 1)
        s["pairs"] = runner.count * (len(runner.scene.bodies) if runner.scene is not None else 0)
        results[runner.label.replace(" ", "_")] = s
        print(
            f"{runner.label:>9}  {s['median_us']:>6.1f}us  {s['p99_us']:>6.1f}us  "
            f"{s['max_us']:>6.0f}us  {s['median_over_none']:>8.2f}  {s['p99_over_none']:>5.2f}"
            f"  {s['damper_active_share']:>6.0%}  {s['coal_pairs_per_tick']:>4.1f}/{s['pairs']:<3d}"
            f"  {runner.tick_path}"
        )
    if args.save:
        out = {
            "bench": "clearance_cost",
            "seconds": args.seconds,
            "machine": platform.platform(),
            "python": platform.python_version(),
            "results": results,
        }
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
