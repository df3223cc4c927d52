"""Controller tick latency: DAQP called directly (default) vs the mink reference backend.

Both controllers run the default cut side by side, tick by tick, with all fixtures armed (from
the insertion on): each tick times one controller step of each backend (target sampling,
QP build, solve, nonlinear verification, next blade state: kinematics + Jacobian), in
alternating order so that machine drift hits both alike. Prints median / p99 / max [us] and the
ratio of the medians (mink over default); ``--save`` writes them as JSON.

    python bench/tick_latency.py                       # 10 s of the cut (10,000 ticks)
    python bench/tick_latency.py --seconds 30 --save bench/results/tick_latency.json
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
from usoctl.runtime.cut import build_cut

TARGET_MEDIAN_US, TARGET_P99_US, TARGET_RATIO = 40.0, 100.0, 3.0


class Runner:
    """One backend following the cut on its own commanded state."""

    def __init__(self, backend: str):
        setup = build_cut(load_plan(), backend=backend)
        self.ctrl, self.robot, self.program = setup.controller, setup.robot, setup.program
        self.state = self.robot.state(setup.cell.home)
        self.q_next = np.zeros(self.robot.nq)
        self.target = np.eye(4)
        self.times: list[int] = []

    def tick(self, k: int, record: bool) -> None:
        t0 = time.perf_counter_ns()
        phase, _ = self.program.sample((k + 1) * self.ctrl.dt, self.target)
        if phase >= Phase.INSERT:
            self.ctrl.armed = True
        self.ctrl.update(self.state, self.target, self.q_next)
        self.robot.update(self.q_next, self.state)
        t1 = time.perf_counter_ns()
        if record:
            self.times.append(t1 - t0)


def stats(ns: list[int]) -> dict[str, float]:
    us = np.asarray(ns, dtype=float) * 1e-3
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "ticks": int(us.size),
    }


def plot(runners: dict[str, Runner], results: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    bins = np.linspace(
        0, max(float(np.percentile(r.times, 99.9)) for r in runners.values()) * 1e-3, 80
    )
    for name, r in runners.items():
        s = results[name]
        ax.hist(
            np.asarray(r.times) * 1e-3,
            bins=bins,
            alpha=0.6,
            label=f"{name}: median {s['median_us']:.0f} us, p99 {s['p99_us']:.0f} us",
        )
    ax.axvline(TARGET_MEDIAN_US, color="k", ls=":", label=f"target median {TARGET_MEDIAN_US:g} us")
    ax.axvline(TARGET_P99_US, color="r", ls=":", label=f"target p99 {TARGET_P99_US:g} us")
    ax.set_xlabel("controller tick, fixtures armed [us]")
    ax.set_ylabel("ticks")
    ax.set_title("Controller tick time along the default cut (1 kHz budget: 1000 us)")
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="cut time to time [s]")
    parser.add_argument("--warmup", type=int, default=500, help="armed ticks not timed")
    parser.add_argument("--save", metavar="JSON", help="write the numbers to this file")
    parser.add_argument("--plot", metavar="PNG", help="write a histogram of the tick times")
    parser.add_argument(
        "--sequential",
        action="store_true",
        help="run the backends one after the other instead of alternating tick by tick "
        "(no cache sharing between them; drift is not shared either)",
    )
    args = parser.parse_args(argv)
    runners = {"daqp": Runner("daqp"), "mink": Runner("mink")}
    first = runners["daqp"]
    start = int(np.ceil(first.program.segments[1].t0 / first.ctrl.dt))  # first insertion tick
    n = int(args.seconds / first.ctrl.dt)
    gc.collect()
    gc.disable()
    try:
        if args.sequential:
            for name in runners:
                for k in range(start + args.warmup + n):
                    runners[name].tick(k, k >= start + args.warmup)
        else:
            for k in range(start + args.warmup + n):
                record = k >= start + args.warmup
                order = ("daqp", "mink") if k % 2 == 0 else ("mink", "daqp")
                for name in order:
                    runners[name].tick(k, record)
    finally:
        gc.enable()
    assert all(r.ctrl.armed for r in runners.values())
    results = {name: stats(r.times) for name, r in runners.items()}
    ratio = results["mink"]["median_us"] / results["daqp"]["median_us"]
    print(f"{'backend':8s} {'median':>9s} {'p99':>9s} {'max':>9s}  [us]   ticks (fixtures armed)")
    for name, s in results.items():
        print(
            f"{name:8s} {s['median_us']:9.1f} {s['p99_us']:9.1f} {s['max_us']:9.1f}        "
            f"{s['ticks']}"
        )
    print(f"ratio of medians mink / daqp: {ratio:.2f}x")
    d = results["daqp"]
    for label, ok in (
        (f"median <= {TARGET_MEDIAN_US:g} us", d["median_us"] <= TARGET_MEDIAN_US),
        (f"p99 <= {TARGET_P99_US:g} us", d["p99_us"] <= TARGET_P99_US),
        (f"mink / daqp >= {TARGET_RATIO:g}x", ratio >= TARGET_RATIO),
    ):
        print(f"target {label}: {'met' if ok else 'NOT met'}")
    if args.plot:
        plot(runners, results, Path(args.plot))
        print(f"wrote {args.plot}")
    if args.save:
        out = {
            "bench": "tick_latency",
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "machine": platform.platform(),
            "python": platform.python_version(),
            "seconds": args.seconds,
            "mode": "sequential" if args.sequential else "alternated",
            "backends": results,
            "ratio_median_mink_over_default": ratio,
        }
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(out, indent=1))
        print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
