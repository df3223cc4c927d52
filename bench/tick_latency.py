"""Controller tick latency: the compiled tick (default) vs the reference tick vs mink.

Three controllers run the default cut side by side, tick by tick, with all fixtures armed (from
the insertion on): ``compiled`` (numba kernels + a persistent DAQP workspace), ``reference``
(the same tick in Python/numpy, DAQP called per tick: backend ``daqp``) and ``mink`` (the
MuJoCo reference). Each tick times one controller step of each (target sampling, QP build,
solve, nonlinear verification, next blade state: kinematics + Jacobian), in rotating order so
that machine drift hits all alike. In the same rotation the *maths floor*: one Pinocchio
frame-Jacobian call plus one ``daqp.solve`` of the compiled tick's QP from prepared copies.
After the rotation, the whole loop (``run_cut`` on the kinematic plant: supervision, tick log,
the run log writer) runs the same cut, and its reply latency is compared with the compiled
controller tick measured alone right before it. Prints median / p99 / max [us] and the ratios
against the issue's targets; ``--save`` writes them as JSON.

Tick by tick, each controller finds the caches as the others left them (mink's MuJoCo step
evicts the compiled tick's: alone it is about half as long). ``--block N`` alternates every N
ticks instead: each controller runs N ticks back to back, as it does in a control loop, and the
rotation still shares the machine's drift slower than one round (``--block 1000``: about 1 s;
a block's first ticks, cache-cold after the others, are run but not timed);
``--sequential`` runs each through the whole cut in turn (no drift shared).

``--peer DIR`` adds the default controller of another checkout (e.g. the last release:
``git worktree add /tmp/peer <commit>``), loaded in the same process under another package
name and run in the same rotation, so that a change is timed against its base in one run.

    python bench/tick_latency.py                       # 10 s of the cut (10,000 ticks)
    python bench/tick_latency.py --seconds 30 --save bench/results/tick_latency.json
    python bench/tick_latency.py --plan constraints/sacral_s_curve.toml  # + the S-curve's ticks

``--plan SET.toml`` times the same three controllers on that constraint set too (each from its
own first insertion), in the same rotation, and holds the S-curve to the same targets: compiled
>= 8x mink at the median, p99 <= 2.5x the median (``--constraints`` is its old name).
    python bench/tick_latency.py --peer /tmp/peer      # this tree vs another checkout
    python bench/tick_latency.py --peer /tmp/peer --peer-backend compiled  # their compiled ticks
"""

from __future__ import annotations

import argparse
import gc
import importlib
import inspect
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
from usoctl.runtime.cut import build_cut, make_driver

#: Targets (ratios measured in one run, so they hold on any machine).
TARGET_OVER_MINK, TARGET_OVER_REFERENCE, TARGET_P99_OVER_MEDIAN = 8.0, 3.0, 2.5
TARGET_OVER_FLOOR, TARGET_LOOP_OVER_TICK = 4.0, 1.5


PEER_PACKAGE = "usoctl_peer"
#: Ticks at the start of each block (``--block``) that are run but not timed.
BLOCK_SETTLE = 50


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
        #: Ticks this runner's program is ahead of the first runner's (another constraint
        #: set's approach lasts longer or shorter: each is timed from its own insertion).
        self.offset = 0
        self.ctrl, self.robot, self.program = setup.controller, setup.robot, setup.program
        self.state = self.robot.state(setup.cell.home)
        self.state_next = self.robot.new_state()
        self.q_next = np.zeros(self.robot.nq)
        self.target = np.eye(4)
        self.times: list[int] = []
        # As the engine does: the controller fills the next blade state (a peer checkout from
        # before that argument: the kinematics after the step, as its engine did).
        update = inspect.signature(self.ctrl.update).parameters
        self.fills_next = "next_state" in update

    def tick(self, k: int, record: bool) -> None:
        t0 = time.perf_counter_ns()
        phase, _ = self.program.sample((k + self.offset + 1) * self.ctrl.dt, self.target)
        if phase >= self.phase_type.INSERT:
            self.ctrl.armed = True
        if self.fills_next:
            self.ctrl.update(self.state, self.target, self.q_next, self.state_next)
        else:
            self.ctrl.update(self.state, self.target, self.q_next)
            self.robot.update(self.q_next, self.state_next)
        self.state, self.state_next = self.state_next, self.state
        t1 = time.perf_counter_ns()
        if record:
            self.times.append(t1 - t0)


class Floor:
    """The maths floor: one frame Jacobian and one DAQP solve of the compiled tick's QP."""

    def __init__(self, of: Runner):
        import daqp
        import pinocchio as pin

        self.of, self.daqp, self.pin = of, daqp, pin
        self.times: list[int] = []

    def tick(self, k: int, record: bool) -> None:
        qp, robot = self.of.ctrl.qp, self.of.robot
        n, m = qp.c.size, qp.active_rows
        H, c, G = qp.H.copy(), qp.c.copy(), qp.G[:m].copy()
        upper, lower = qp.upper[: n + m].copy(), qp.lower[: n + m].copy()
        sense = np.zeros(n + m, dtype=np.int32)
        q = self.of.state.q.copy()
        frame = self.pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        t0 = time.perf_counter_ns()
        self.pin.computeFrameJacobian(robot.model, robot.data, q, robot.tip_id, frame)
        self.daqp.solve(H, c, G, upper, lower, sense, primal_tol=1e-10)
        t1 = time.perf_counter_ns()
        if record:
            self.times.append(t1 - t0)


def loop_ticks(seconds: float) -> dict[str, float]:
    """Reply latency of the whole loop (kinematic plant, log on) along the default cut."""
    from usoctl.runtime.run import run_cut

    with tempfile.TemporaryDirectory() as folder:
        setup = build_cut(load_plan())
        result, _ = run_cut(setup, make_driver("kinematic", setup), Path(folder) / "run")
        tick_ns = np.asarray(result.tick_ns)
    start = int(np.ceil(setup.program.segments[1].t0 / setup.controller.dt))
    return stats(list(tick_ns[start : start + int(seconds / setup.controller.dt)]))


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
        "--block",
        type=int,
        default=1,
        metavar="N",
        help="alternate the backends every N ticks (default 1: tick by tick); each then runs "
        "N ticks back to back, as in a control loop, and machine drift slower than one "
        "rotation is still shared (--block 1000: about 1 s a rotation); the first "
        f"min({BLOCK_SETTLE}, N/10) ticks of a block, cache-cold after the others, are not timed",
    )
    parser.add_argument(
        "--peer",
        type=Path,
        metavar="DIR",
        help="also time the default controller of this checkout, in the same rotation",
    )
    parser.add_argument(
        "--peer-backend",
        choices=("daqp", "compiled"),
        default="daqp",
        help="the peer's tick: the reference (daqp, the default) or the compiled one, compared "
        "with this tree's same tick",
    )
    parser.add_argument(
        "--plan",
        "--constraints",
        dest="constraints",
        metavar="SET.toml",
        help="also time the compiled, reference and mink controllers on this constraint set "
        "(e.g. the S-curve), each from its own first insertion, in the same rotation",
    )
    args = parser.parse_args(argv)
    if args.block < 1:
        parser.error(f"--block {args.block}: a block is at least 1 tick")
    runners: dict = {"compiled": Runner("compiled"), "reference": Runner("daqp")}
    runners["mink"] = Runner("mink")
    floor = Floor(runners["compiled"])
    scratch = tempfile.TemporaryDirectory() if args.peer else None
    if args.peer:
        assert scratch is not None
        peer_api = load_peer(args.peer.resolve(), Path(scratch.name))
        runners["peer"] = Runner(args.peer_backend, peer_api)
    first = runners["compiled"]
    assert first.ctrl.tick_path == "compiled", first.ctrl.tick_note
    start = int(np.ceil(first.program.segments[1].t0 / first.ctrl.dt))  # first insertion tick
    if args.constraints:
        for name, backend in (
            ("curved", "compiled"),
            ("curved_ref", "daqp"),
            ("curved_mink", "mink"),
        ):
            curved = runners[name] = Runner(backend, constraints=args.constraints)
            insert = next(s for s in curved.program.segments if s.phase == Phase.INSERT)
            curved.offset = int(np.ceil(insert.t0 / curved.ctrl.dt)) - start
    n = int(args.seconds / first.ctrl.dt)
    gc.collect()
    gc.disable()
    try:
        total = start + args.warmup + n
        block = total if args.sequential else args.block
        # A block's first ticks find the caches as the other controllers left them: run, not
        # timed (as the warm-up), so that a block times the controller warm.
        settle = 0 if block in (1, total) else min(BLOCK_SETTLE, block // 10)
        names = list(runners)
        for b, first_tick in enumerate(range(0, total, block)):
            shift = b % len(names)  # rotate the order: each goes first as often
            for name in names[shift:] + names[:shift]:
                for k in range(first_tick, min(first_tick + block, total)):
                    record = k >= start + args.warmup and k >= first_tick + settle
                    runners[name].tick(k, record)
                    if name == "compiled":
                        floor.tick(k, record)
    finally:
        gc.enable()
    assert all(r.ctrl.armed for r in runners.values())
    results = {name: stats(r.times) for name, r in runners.items()}
    results["floor"] = stats(floor.times)
    # The whole loop, then the compiled tick alone again right before/after (same conditions).
    alone_before = Runner("compiled")
    for k in range(start + args.warmup + n):
        alone_before.tick(k, k >= start + args.warmup)
    results["loop"] = loop_ticks(args.seconds)
    results["compiled_alone"] = stats(alone_before.times)
    c, ref, mk = results["compiled"], results["reference"], results["mink"]
    ratios = {
        "mink_over_compiled": mk["median_us"] / c["median_us"],
        "reference_over_compiled": ref["median_us"] / c["median_us"],
        "compiled_p99_over_median": c["p99_us"] / c["median_us"],
        "compiled_over_floor": c["median_us"] / results["floor"]["median_us"],
        "loop_over_compiled_tick": results["loop"]["median_us"]
        / results["compiled_alone"]["median_us"],
    }
    if "curved" in results:  # the curved cut's ticks beside the straight ones
        cv = results["curved"]
        ratios["curved_mink_over_compiled"] = results["curved_mink"]["median_us"] / cv["median_us"]
        ratios["curved_reference_over_compiled"] = (
            results["curved_ref"]["median_us"] / cv["median_us"]
        )
        ratios["curved_compiled_p99_over_median"] = cv["p99_us"] / cv["median_us"]
        for key in ("median_us", "p99_us"):
            ratios[f"curved_over_reference_{key[:-3]}"] = (
                results["curved"][key] / results["reference"][key]
            )
            ratios[f"curved_over_compiled_{key[:-3]}"] = (
                results["curved"][key] / results["compiled"][key]
            )
    print(f"{'tick':16s} {'median':>9s} {'p99':>9s} {'max':>9s}  [us]   ticks (fixtures armed)")
    for name, st in results.items():
        print(
            f"{name:16s} {st['median_us']:9.1f} {st['p99_us']:9.1f} {st['max_us']:9.1f}        "
            f"{st['ticks']}"
        )
    print(
        "(floor: one Pinocchio frame Jacobian + one daqp.solve of the same QP; loop: the whole "
        "loop's reply latency on the kinematic plant, log on; compiled_alone: the compiled "
        "tick run alone just before the loop)"
    )
    if "peer" in results:
        mine = "reference" if args.peer_backend == "daqp" else "compiled"
        for key in ("median_us", "p99_us"):
            peer = results[mine][key] / results["peer"][key]
            print(f"{mine} tick of this tree / peer ({args.peer}), {key[:-3]}: {peer:.3f}")
    if "curved" in results:
        print(
            f"curved ({args.constraints}; {runners['curved'].ctrl.tick_note}) / straight "
            f"reference tick, median {ratios['curved_over_reference_median']:.2f}x, p99 "
            f"{ratios['curved_over_reference_p99']:.2f}x; / compiled, median "
            f"{ratios['curved_over_compiled_median']:.2f}x"
        )
    checks = [
        ("mink / compiled (median)", ratios["mink_over_compiled"], f">= {TARGET_OVER_MINK:g}x",),
        ("reference / compiled", ratios["reference_over_compiled"],
         f">= {TARGET_OVER_REFERENCE:g}x"),
        ("compiled p99 / median", ratios["compiled_p99_over_median"],
         f"<= {TARGET_P99_OVER_MEDIAN:g}x"),
        ("compiled / floor", ratios["compiled_over_floor"], f"<= {TARGET_OVER_FLOOR:g}x"),
        ("loop / compiled tick", ratios["loop_over_compiled_tick"],
         f"<= {TARGET_LOOP_OVER_TICK:g}x"),
    ]  # fmt: skip
    if "curved" in results:
        checks += [
            ("curved: mink / compiled", ratios["curved_mink_over_compiled"],
             f">= {TARGET_OVER_MINK:g}x"),
            ("curved: reference / compiled", ratios["curved_reference_over_compiled"],
             f">= {TARGET_OVER_REFERENCE:g}x"),
            ("curved: p99 / median", ratios["curved_compiled_p99_over_median"],
             f"<= {TARGET_P99_OVER_MEDIAN:g}x"),
        ]  # fmt: skip
    for label, value, ok in checks:
        target = float(ok.split()[1][:-1])
        met = value >= target if ok.startswith(">=") else value <= target
        print(f"{label:26s} {value:6.2f}x  target {ok}: {'met' if met else 'NOT met'}")
    if args.plot:
        plot({k: runners[k] for k in ("compiled", "reference", "mink")}, results, Path(args.plot))
        print(f"wrote {args.plot}")
    if args.save:
        out = {
            "bench": "tick_latency",
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "machine": platform.platform(),
            "python": platform.python_version(),
            "seconds": args.seconds,
            "mode": "sequential" if args.sequential else "alternated",
            "block_ticks": None if args.sequential else args.block,
            "ticks": results,
            "ratios": ratios,
        }
        if "peer" in results:
            out["peer"] = str(args.peer)
        if "curved" in results:
            out["curved_constraints"] = args.constraints
            out["curved_tick_path"] = runners["curved"].ctrl.tick_note
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(out, indent=1))
        print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
