"""FRI reply timing against ``usoctl sim-robot`` (not a test).

For each send period (1, 2, 5 ms) and without / with a busy-loop process on the other core:
the FRI client answers the simulated controller for ``--seconds`` (default 60) with a small
joint motion (a sine well inside the limits) and reports the reply latency (receive to send)
median / p99 / max [us], missed cycles, late replies, % of replies within the period and what
the controller judged. The client runs pinned to core 0, the controller and the load to core 1
(when the machine has two cores). ``--rt`` asks for SCHED_FIFO for both.

    python bench/fri_timing.py [--seconds 60] [--periods 1 2 5] [--rt] [--save fri.json]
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from usoctl.drivers.fri import DriverFault, FriDriver  # noqa: E402
from usoctl.model.cell import load_cell  # noqa: E402
from usoctl.model.kinematics import RobotModel  # noqa: E402
from usoctl.realtime import pin_process  # noqa: E402
from usoctl.runtime.cut import joint_limits  # noqa: E402
from usoctl.sim.fri_process import SimRobotProcess  # noqa: E402


def one_run(period_ms: int, seconds: float, load: bool, rt: bool) -> dict:
    cell = load_cell()
    robot = RobotModel.load(cell)
    limits = joint_limits(robot, cell)
    other = 1 if (os.cpu_count() or 1) > 1 else 0
    driver = FriDriver(limits, host="127.0.0.1", port=0, rt_priority=20 if rt else 0)
    load_proc = None
    with tempfile.TemporaryDirectory() as tmp:
        options = ["--send-period-ms", period_ms, "--client-timeout", 2]
        if rt:
            options += ["--rt-priority", 30]
        sim = SimRobotProcess(driver.port, options, stats_path=Path(tmp) / "sim.json")
        pin_process(sim.proc.pid, {other})
        try:
            if load:
                load_proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
                pin_process(load_proc.pid, {other})
            pin_process(0, {0})
            dt = period_ms * 1e-3
            q0 = driver.start(cell.home)
            out = np.zeros(7)
            amp = 0.05  # [rad]
            w = 2 * np.pi * 0.2  # [rad/s]: steps far below the velocity limit
            k = 0
            fault = None
            t_end = time.perf_counter() + seconds
            try:
                while time.perf_counter() < t_end:
                    k += 1
                    q = q0 + amp * np.sin(w * k * dt) * np.array([1, 0.5, 1, 0.5, 1, 0.5, 1])
                    driver.command(q, dt)
                    driver.measured(out)
            except DriverFault as e:
                fault = str(e)
            timing = driver.timing()
        finally:
            driver.stop()
            if load_proc is not None:
                load_proc.kill()
                load_proc.wait(5)
            sim.close()
        stats = sim.stats()
    return {
        "period_ms": period_ms,
        "load": load,
        "rt": rt,
        "seconds": seconds,
        "cycles": k,
        "fault": fault,
        "latency_us": timing["latency_us"],
        "within_period_pct": timing["within_period_pct"],
        "missed": timing["missed"],
        "late": timing["late"],
        "lost": timing["lost"],
        "controller_replies_late": stats.get("replies_late"),
        "controller_quality_min": stats.get("quality_min_active"),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--periods", type=int, nargs="+", default=[1, 2, 5])
    p.add_argument("--rt", action="store_true", help="ask for SCHED_FIFO (client and controller)")
    p.add_argument("--save", metavar="FILE", help="write the results as JSON")
    args = p.parse_args(argv)
    results = []
    for period in args.periods:
        for load in (False, True):
            r = one_run(period, args.seconds, load, args.rt)
            results.append(r)
            lat = r["latency_us"]
            print(
                f"{period:2d} ms  load={'yes' if load else 'no ':3s}  latency median "
                f"{lat['median']:7.1f}  p99 {lat['p99']:7.1f}  max {lat['max']:8.1f} us  "
                f"within period {r['within_period_pct']:7.3f} %  missed {r['missed']:5d}  "
                f"late {r['late']:5d}  quality min {r['controller_quality_min']}"
                + (f"  FAULT: {r['fault']}" if r["fault"] else ""),
                flush=True,
            )
    if args.save:
        doc = {
            "bench": "fri_timing",
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "machine": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "results": results,
        }
        Path(args.save).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
