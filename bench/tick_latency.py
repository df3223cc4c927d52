"""Controller tick latency: DAQP called directly vs the mink reference, on the default cut.

Replays the default constraint set's program on the kinematic plant and times each controller
tick (target sampling, QP build, solve, nonlinear verification, next blade state) with
``time.perf_counter_ns``, after a warm-up, per phase group (free approach vs fixtures armed).
Prints median / p99 / max [us] and the ratio against the mink backend measured in the same run.

    python bench/tick_latency.py                 # 20 s of program per backend
    python bench/tick_latency.py --seconds 60 --save bench/results/tick_latency.json
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import time
from pathlib import Path

import numpy as np

from usoctl.motion import Phase
from usoctl.plan import load_plan
from usoctl.session import build_cut


def measure(backend: str, seconds: float, warmup: int) -> dict[str, np.ndarray]:
    setup = build_cut(load_plan(), backend=backend)
    ctrl, robot, program = setup.controller, setup.robot, setup.program
    dt = ctrl.dt
    state = robot.state(setup.cell.home)
    q_next = np.zeros(robot.nq)
    target = np.eye(4)
    n = int(seconds / dt)
    times = {"approach": [], "armed": []}
    # Start the timed window at the insertion so both groups are represented.
    start_tick = max(0, int(program.segments[1].t0 / dt) - n // 10)
    gc.collect()
    gc.disable()
    try:
        for k in range(start_tick + n):
            t0 = time.perf_counter_ns()
            phase, _ = program.sample((k + 1) * dt, target)
            if phase >= Phase.INSERT:
                ctrl.armed = True
            ctrl.update(state, target, q_next)
            robot.update(q_next, state)
            t1 = time.perf_counter_ns()
            if k >= start_tick + warmup or (k >= warmup and k < start_tick):
                times["armed" if ctrl.armed else "approach"].append(t1 - t0)
    finally:
        gc.enable()
    return {key: np.array(v, dtype=np.int64) for key, v in times.items() if v}


def stats(ns: np.ndarray) -> dict[str, float]:
    us = ns * 1e-3
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "ticks": int(us.size),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="program time per backend")
    parser.add_argument("--warmup", type=int, default=500, help="untimed ticks first")
    parser.add_argument("--save", metavar="JSON", help="write the numbers to this file")
    args = parser.parse_args(argv)
    results: dict[str, dict] = {}
    for backend in ("daqp", "mink"):
        groups = measure(backend, args.seconds, args.warmup)
        results[backend] = {g: stats(v) for g, v in groups.items()}
    print(f"{'backend':8s} {'group':9s} {'median':>9s} {'p99':>9s} {'max':>9s}  [us]  ticks")
    for backend, groups in results.items():
        for g, s in groups.items():
            print(
                f"{backend:8s} {g:9s} {s['median_us']:9.1f} {s['p99_us']:9.1f} "
                f"{s['max_us']:9.1f}        {s['ticks']}"
            )
    ratios = {}
    for g in results["daqp"]:
        if g in results["mink"]:
            ratios[g] = {
                k: results["mink"][g][k] / results["daqp"][g][k]
                for k in ("median_us", "p99_us", "max_us")
            }
            print(
                f"mink / daqp ({g}): median {ratios[g]['median_us']:.2f}x, "
                f"p99 {ratios[g]['p99_us']:.2f}x"
            )
    if args.save:
        out = {
            "bench": "tick_latency",
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "machine": platform.platform(),
            "python": platform.python_version(),
            "seconds": args.seconds,
            "results": results,
            "mink_over_daqp": ratios,
        }
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(out, indent=1))
        print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
