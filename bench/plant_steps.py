"""Time of one FRI cycle of the elastic plant: compiled substeps vs the Python loop (issue 14).

Both plants (:class:`usoctl.sim.elastic_plant.ElasticPlant` with ``compiled=True`` and
``compiled=False``) run the same cycles, interleaved in blocks in the same process so that a
load on the machine hits both alike: the tip 2 mm deep in the phantom (cutting force on) and
moving. Per cycle (``command``: 20 physics steps at the default 5 ms / 0.25 ms): median, p99,
max [us] and the ratio of the medians. The tip of both plants is compared at the end.

    python bench/plant_steps.py                       # default cell, 2000 cycles per plant
    python bench/plant_steps.py --cell stress --cycles 4000 --save plant_steps.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from usoctl.model.kinematics import RobotModel
from usoctl.model.tool import load_tool
from usoctl.sim import resolve_bench_cell
from usoctl.sim.elastic_plant import ElasticPlant

BLOCK = 100  # cycles per block of one plant before switching to the other


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="default", help="default|stress|FILE")
    ap.add_argument("--cycles", type=int, default=2000, help="timed cycles per plant")
    ap.add_argument("--warmup", type=int, default=100, help="untimed cycles per plant first")
    ap.add_argument("--save", type=Path, help="write the JSON here")
    args = ap.parse_args(argv)

    bench = resolve_bench_cell(args.cell)
    robot = RobotModel.load(bench.cell, load_tool(bench.cell.tool))
    q0 = bench.cell.home
    frame = robot.tip_pose(q0).copy()
    frame[:3, 3] += 2e-3 * frame[:3, 2]  # the surface 2 mm above the tip
    J = robot.state(q0).jacobian
    # A slow sweep along the line's x, 1 mm/s, back and forth: the cutting force stays on.
    dq = np.linalg.lstsq(J, np.r_[1e-3 * frame[:3, 0], 0, 0, 0])[0]
    period = bench.fri.period
    plants = {
        name: ElasticPlant(bench, robot.tool, frame, seed=1, compiled=name == "compiled")
        for name in ("compiled", "python")
    }
    times: dict[str, list[int]] = {name: [] for name in plants}
    ticks = {name: 0 for name in plants}
    for p in plants.values():
        p.start(q0)

    def run(name: str, n: int, record: bool) -> None:
        p = plants[name]
        for _ in range(n):
            k = ticks[name]
            q = q0 + dq * (2.0 * np.sin(0.2 * np.pi * k * period))
            t0 = time.perf_counter_ns()
            p.command(q, period)
            t1 = time.perf_counter_ns()
            ticks[name] += 1
            if record:
                times[name].append(t1 - t0)

    for name in plants:
        run(name, args.warmup, record=False)
    while min(len(v) for v in times.values()) < args.cycles:
        for name in plants:
            run(name, min(BLOCK, args.cycles - len(times[name])), record=True)

    stats = {}
    for name, ts in times.items():
        a = np.asarray(ts) * 1e-3
        stats[name] = {
            "median_us": float(np.median(a)),
            "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max()),
            "cycles": int(a.size),
        }
    ratio = stats["python"]["median_us"] / stats["compiled"]["median_us"]
    tip_diff = float(
        np.abs(plants["compiled"].true_tip()[:3, 3] - plants["python"].true_tip()[:3, 3]).max()
    )
    force = float(np.linalg.norm(plants["python"].history()["force"], axis=1).max())
    steps = round(period / plants["python"].h)
    print(f"elastic plant, cell {args.cell}: one FRI cycle ({steps} physics steps) [us]")
    for name, s in stats.items():
        print(
            f"  {name:9s} median {s['median_us']:8.1f}  p99 {s['p99_us']:8.1f}  "
            f"max {s['max_us']:8.1f}  ({s['cycles']} cycles)"
        )
    print(f"  python / compiled (medians): {ratio:.2f}x")
    print(
        f"  after {ticks['python']} cycles: |tip difference| {tip_diff:.2e} m, "
        f"max force {force:.2f} N"
    )
    if args.save:
        doc = {
            "cell": args.cell,
            "stats": stats,
            "ratio_python_over_compiled": ratio,
            "tip_difference_m": tip_diff,
            "max_force_n": force,
            "meta": {
                "argv": sys.argv[1:] if argv is None else list(argv),
                "machine": platform.platform(),
            },
        }
        args.save.parent.mkdir(parents=True, exist_ok=True)
        args.save.write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.save}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
