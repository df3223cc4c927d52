"""Where the worst ticks of a cut over FRI come from (not a test).

Runs a cut through the real loop (``usoctl.runtime.run.run_cut``: real-time request, timing
preflight, loop) against ``usoctl sim-robot`` on its wall clock, over loopback, once per load:
``none``, ``other`` (a busy-loop process pinned to the CPU the client is not on) and ``same``
(a busy loop on the client's CPU). The client is pinned to CPU 0 and the simulated controller
to CPU 1 when the machine has two. For each run it prints the preflight figures, the reply
latency median / p99 / max, and for the ticks slower than the p99 where their time went: the
loop's stages (measurement supervision, controller, command) and the time the thread was not
on the CPU (preempted, or waiting for the GIL).

    python bench/fri_cut_timing.py [--period-ms 5] [--plan short|default] [--loads none other same]
                                   [--rt] [--save fri_cut.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from usoctl.drivers.fri import FriDriver
from usoctl.engine.loop import TICK_STAGES
from usoctl.errors import PreflightRefused
from usoctl.model.cell import TimingSpec
from usoctl.plan import load_plan
from usoctl.realtime import pin_process
from usoctl.resources import default_constraint_set
from usoctl.runtime.cut import build_cut
from usoctl.runtime.run import run_cut
from usoctl.sim.fri_process import SimRobotProcess

SHORT_EDITS = {  # a 20 mm line, 1 mm deep: about 10 s of program
    "end_mm = [550.0, 50.0, 150.0]": "end_mm = [550.0, -30.0, 150.0]",
    "target_mm = 4.0": "target_mm = 1.0",
    "per_pass_mm = 4.0": "per_pass_mm = 1.0",
    "approach_height_mm = 10.0": "approach_height_mm = 3.0",
    "insertion_mm_s = 1.0": "insertion_mm_s = 5.0",
    "retraction_mm_s = 5.0": "retraction_mm_s = 20.0",
}


def _plan(kind: str, folder: Path):
    if kind == "default":
        return load_plan()
    text = default_constraint_set().read_text()
    for old, new in SHORT_EDITS.items():
        assert old in text, old
        text = text.replace(old, new)
    path = folder / "short.toml"
    path.write_text(text)
    return load_plan(path)


def breakdown(result, dt: float) -> dict:
    """Stage and off-CPU shares of the ticks slower than the p99 (and of all ticks)."""
    lat = result.tick_ns.astype(float)
    if not lat.size:
        return {}
    p99 = float(np.percentile(lat, 99))
    slow = lat > p99

    def shares(mask) -> dict:
        total = lat[mask].sum()
        stages = result.tick_stages_ns[mask].sum(axis=0)
        on_path = result.tick_ns[mask] - result.tick_stages_ns[mask][:, 0]
        off_cpu = np.maximum(on_path - result.tick_cpu_ns[mask], 0).sum()
        out = {
            f"{name}_share": float(v / total) for name, v in zip(TICK_STAGES, stages, strict=True)
        }
        out["off_cpu_share"] = float(off_cpu / total)
        out["mean_us"] = float(lat[mask].mean() * 1e-3)
        return out

    return {
        "p99_us": p99 * 1e-3,
        "ticks": int(lat.size),
        "late_ticks": int((lat > dt * 1e9).sum()),
        "slowest_1pct": shares(slow),
        "all": shares(np.ones_like(slow)),
    }


def one_run(period_ms: int, plan_kind: str, load: str, rt: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        plan = _plan(plan_kind, folder)
        setup = build_cut(plan, tick_s=period_ms * 1e-3)
        driver = FriDriver(setup.controller.limits, host="127.0.0.1", port=0)
        options = ["--send-period-ms", period_ms, "--client-timeout", 2]
        if rt:
            options += ["--rt-priority", 30]
        sim = SimRobotProcess(driver.port, options, stats_path=folder / "sim.json")
        pin_process(sim.proc.pid, {1})
        busy = None
        if load != "none":
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            pin_process(busy.pid, {0 if load == "same" else 1})
        timing = TimingSpec(
            rt_priority=20 if rt else 0, cpus=(0,) if (os.cpu_count() or 1) > 1 else ()
        )
        out: dict = {"period_ms": period_ms, "plan": plan_kind, "load": load, "rt": rt}
        try:
            result, summary = run_cut(setup, driver, folder / "run", timing=timing)
            out.update(
                completed=result.completed,
                fault=summary["fault_message"],
                preflight=summary.get("preflight"),
                realtime=summary["realtime"],
                tick_us=summary["tick_us"],
                worst=summary["tick_profile"]["worst"][:5],
                breakdown=breakdown(result, setup.controller.dt),
            )
        except PreflightRefused as e:
            out.update(completed=False, fault=str(e), preflight=e.report)
        finally:
            driver.stop()
            if busy is not None:
                busy.kill()
                busy.wait(5)
            sim.close()
        out["controller"] = {
            k: sim.stats().get(k) for k in ("replies_late", "quality_min_active", "final_state")
        }
    return out


def _fmt(r: dict) -> str:
    pre = r.get("preflight") or {}
    line = f"{r['period_ms']} ms  load={r['load']:5s}"
    if pre:
        rep = pre["reply_us"]
        line += (
            f"  preflight {'passed' if pre['passed'] else 'REFUSED'} (reply p99 "
            f"{rep['p99']:.0f} us of {pre['allowed_p99_us']:.0f})"
        )
    if "tick_us" not in r:
        return line + f"\n    {r['fault']}"
    t, b = r["tick_us"], r["breakdown"]
    s = b["slowest_1pct"]
    line += (
        f"\n    run {'completed' if r['completed'] else 'STOPPED: ' + r['fault']}: reply median "
        f"{t['median']:.0f}  p99 {t['p99']:.0f}  max {t['max']:.0f} us, "
        f"{b['late_ticks']} of {b['ticks']} ticks late"
        f"\n    slowest 1 % (mean {s['mean_us']:.0f} us): "
        + ", ".join(f"{name} {s[name + '_share']:.0%}" for name in TICK_STAGES)
        + f"; off the CPU {s['off_cpu_share']:.0%}"
        f"\n    controller: late replies {r['controller']['replies_late']}, quality min "
        f"{r['controller']['quality_min_active']}"
    )
    return line


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--period-ms", type=int, default=5, choices=[1, 2, 5, 10])
    p.add_argument("--plan", choices=["short", "default"], default="short")
    p.add_argument(
        "--loads", nargs="+", choices=["none", "other", "same"], default=["none", "other", "same"]
    )
    p.add_argument("--rt", action="store_true", help="ask for SCHED_FIFO (client and controller)")
    p.add_argument("--save", metavar="FILE", help="write the results as JSON")
    args = p.parse_args(argv)
    results = []
    for load in args.loads:
        r = one_run(args.period_ms, args.plan, load, args.rt)
        results.append(r)
        print(_fmt(r), flush=True)
    if args.save:
        doc = {
            "bench": "fri_cut_timing",
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "machine": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "results": results,
        }
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(doc, indent=1))
        print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
