"""Controller tick latency: DAQP called directly (default) vs the mink reference backend.

Both controllers run the default cut side by side, tick by tick, with all fixtures armed (from
the insertion on): each tick times one controller step of each backend (target sampling,
QP build, solve, nonlinear verification, next blade state: kinematics + Jacobian), in
alternating order so that machine drift hits both alike. Prints median / p99 / max [us] and the
ratio of the medians (mink over default); ``--save`` writes them as JSON.

``--peer DIR`` adds the default controller of another checkout (e.g. the last release:
``git worktree add /tmp/peer <commit>``), loaded in the same process under another package
name and run in the same rotation, so that a change is timed against its base in one run.

    python bench/tick_latency.py                       # 10 s of the cut (10,000 ticks)
    python bench/tick_latency.py --seconds 30 --save bench/results/tick_latency.json
    python bench/tick_latency.py --peer /tmp/peer      # this tree vs another checkout
    python bench/tick_latency.py --constraints constraints/sacral_s_curve.toml   # + curved

``--constraints SET.toml`` adds the default controller on that constraint set (``curved``: a
``[path]`` set runs the path fixtures, every step checked nonlinearly) in the same rotation,
timed from its own first insertion, next to the straight cut.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import json
import platform
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from usoctl.motion import Phase
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut

TARGET_MEDIAN_US, TARGET_P99_US, TARGET_RATIO = 40.0, 100.0, 3.0


PEER_PACKAGE = "usoctl_peer"


def load_peer(checkout: Path, into: Path):
    """Another checkout's ``usoctl`` as the package ``usoctl_peer`` (a renamed copy in ``into``).

    Returns:
        ``(build_cut, load_plan, Phase)`` of the peer, for the layout it has (``session`` before
        the layout change, ``runtime.cut`` after it).
    """
    target = into / PEER_PACKAGE
    shutil.copytree(checkout / "usoctl", target, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("robots", "constraints"):  # the shipped data, as the wheel installs it
        if (checkout / name).is_dir() and not (target / name).exists():
            shutil.copytree(checkout / name, target / name)
    for path in target.rglob("*.py"):
        text = path.read_text()
        renamed = re.sub(r"\busoctl(?=[.\s])", PEER_PACKAGE, text)
        if renamed != text:
            path.write_text(renamed)
    sys.path.insert(0, str(into))
    for module in ("runtime.cut", "session"):
        try:
            cut = importlib.import_module(f"{PEER_PACKAGE}.{module}")
            break
        except ModuleNotFoundError:
            continue
    else:
        raise SystemExit(f"{checkout}: no usoctl.runtime.cut or usoctl.session to build a cut")
    plan = importlib.import_module(f"{PEER_PACKAGE}.plan")
    motion = importlib.import_module(f"{PEER_PACKAGE}.motion")
    return cut.build_cut, plan.load_plan, motion.Phase


class Runner:
    """One backend following the cut on its own commanded state."""

    def __init__(self, backend: str, api=None, constraints: str | None = None):
        build, load, self.phase_type = api or (build_cut, load_plan, Phase)
        setup = build(load(constraints) if constraints else load(), backend=backend)
        self.ctrl, self.robot, self.program = setup.controller, setup.robot, setup.program
        self.state = self.robot.state(setup.cell.home)
        self.q_next = np.zeros(self.robot.nq)
        self.target = np.eye(4)
        self.times: list[int] = []
        #: Tick of the first insertion: ticks are counted from it.
        self.start = int(np.ceil(self.program.segments[1].t0 / self.ctrl.dt))
        for k in range(-self.start, 0):  # the approach, untimed
            self.tick(k, False)

    def tick(self, k: int, record: bool) -> None:
        t0 = time.perf_counter_ns()
        phase, _ = self.program.sample((self.start + k + 1) * self.ctrl.dt, self.target)
        if phase >= self.phase_type.INSERT:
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
    parser.add_argument(
        "--peer",
        type=Path,
        metavar="DIR",
        help="also time the default controller of this checkout, in the same rotation",
    )
    parser.add_argument(
        "--constraints",
        metavar="SET.toml",
        help="also time the default controller on this constraint set (e.g. a curved path)",
    )
    args = parser.parse_args(argv)
    runners = {"daqp": Runner("daqp"), "mink": Runner("mink")}
    if args.constraints:
        runners["curved"] = Runner("daqp", constraints=args.constraints)
    scratch = tempfile.TemporaryDirectory() if args.peer else None
    if args.peer:
        runners["peer"] = Runner("daqp", load_peer(args.peer.resolve(), Path(scratch.name)))
    first = runners["daqp"]
    start = 0  # each runner counts its ticks from its first insertion (Runner.start)
    n = int(args.seconds / first.ctrl.dt)
    gc.collect()
    gc.disable()
    try:
        if args.sequential:
            for name in runners:
                for k in range(start + args.warmup + n):
                    runners[name].tick(k, k >= start + args.warmup)
        else:
            names = list(runners)
            for k in range(start + args.warmup + n):
                record = k >= start + args.warmup
                shift = k % len(names)  # rotate the order: each goes first as often
                for name in names[shift:] + names[:shift]:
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
    if "curved" in results:
        for key in ("median_us", "p99_us"):
            curved = results["curved"][key] / results["daqp"][key]
            print(f"curved ({args.constraints}) / straight, {key[:-3]}: {curved:.2f}x")
    if "peer" in results:
        for key in ("median_us", "p99_us"):
            peer = results["daqp"][key] / results["peer"][key]
            print(f"this tree / peer ({args.peer}), {key[:-3]}: {peer:.3f}")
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
        if "curved" in results:
            out["curved_constraints"] = args.constraints
            out["ratio_curved_over_straight"] = {
                key: results["curved"][key] / results["daqp"][key]
                for key in ("median_us", "p99_us")
            }
        if "peer" in results:
            out["peer"] = str(args.peer)
            out["ratio_this_over_peer"] = {
                key: results["daqp"][key] / results["peer"][key] for key in ("median_us", "p99_us")
            }
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(out, indent=1))
        print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
