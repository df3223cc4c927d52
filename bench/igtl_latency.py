"""Tick latency of the control loop with and without the OpenIGTLink stream (``--igtl``).

Runs a short cut (the default line cut to 20 mm, 1 mm deep) on the kinematic plant, as fast
as it goes (``--realtime``: paced to the wall clock at 1 kHz, as on the robot; on a loaded
machine that run may stop on late ticks), alternately without and with the stream (30 Hz, a
pyigtl client connected on loopback, in another process), after one warm-up
run of each. Per configuration: the reply latency of every tick (measurement to command sent,
:attr:`usoctl.engine.loop.RunResult.tick_ns`) pooled over the rounds; prints median / p99 /
max [us] and the ratios with/without; ``--save`` writes them as JSON.

    python bench/igtl_latency.py                      # 3 rounds of each
    python bench/igtl_latency.py --rounds 5 --save bench/results/igtl_latency.json
"""

from __future__ import annotations

import argparse
import json
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from usoctl.model.cell import load_cell
from usoctl.plan import load_plan
from usoctl.resources import default_constraint_set
from usoctl.runtime.cut import build_cut, make_driver
from usoctl.runtime.live_stream import start_live_stream
from usoctl.runtime.run import run_cut

CLIENT = """
import sys, time, pyigtl
c = pyigtl.OpenIGTLinkClient("127.0.0.1", int(sys.argv[1]))
n = 0
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    n += len(c.get_latest_messages())
    time.sleep(0.002)
c.stop()
print(n)
"""


def short_plan(folder: Path) -> Path:
    text = default_constraint_set().read_text()
    for old, new in {
        "end_mm = [550.0, 50.0, 150.0]": "end_mm = [550.0, -30.0, 150.0]",
        "target_mm = 4.0": "target_mm = 1.0",
        "per_pass_mm = 4.0": "per_pass_mm = 1.0",
        "cutting_mm_s = 3.0": "cutting_mm_s = 10.0",
        "insertion_mm_s = 1.0": "insertion_mm_s = 5.0",
        "approach_height_mm = 10.0": "approach_height_mm = 3.0",
        "approach_mm_s = 20.0": "approach_mm_s = 50.0",
        "max_acceleration_mm_s2 = 50.0": "max_acceleration_mm_s2 = 200.0",
        "max_jerk_mm_s3 = 500.0": "max_jerk_mm_s3 = 5000.0",
    }.items():
        assert old in text, old
        text = text.replace(old, new)
    path = folder / "short.toml"
    path.write_text(text)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_run(plan_path: Path, folder: Path, igtl: bool, realtime: bool) -> tuple[np.ndarray, int]:
    """(tick latencies [ns], batches streamed) of one paced run."""
    setup = build_cut(load_plan(plan_path), load_cell(None), 1e-3)
    driver = make_driver("kinematic", setup)
    stream, client = None, None
    if igtl:
        port = free_port()
        client = subprocess.Popen(
            [sys.executable, "-c", CLIENT, str(port), "120"], stdout=subprocess.PIPE
        )
        stream = start_live_stream(setup, "127.0.0.1", port, rate_hz=30.0, wait_s=10.0)
    try:
        result, _ = run_cut(
            setup, driver, folder, realtime=realtime, tap=stream.tap if stream else None
        )
    finally:
        batches = stream.streamer.batches if stream else 0
        if stream is not None:
            stream.close(None)
        if client is not None:
            client.kill()
            client.wait()
    assert result.completed, result.fault_message
    return result.tick_ns, batches


def figures(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1e3
    return {
        "median": float(np.median(us)),
        "p99": float(np.percentile(us, 99)),
        "max": float(np.max(us)),
        "ticks": int(us.size),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--save", metavar="JSON")
    ap.add_argument("--realtime", action="store_true", help="pace the ticks to the wall clock")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        plan = short_plan(root)
        for igtl in (False, True):  # warm-up
            one_run(plan, root / f"warm{igtl}", igtl, args.realtime)
        pooled: dict[bool, list[np.ndarray]] = {False: [], True: []}
        batches = []
        t0 = time.time()
        for r in range(args.rounds):
            for igtl in (False, True) if r % 2 == 0 else (True, False):
                ns, b = one_run(plan, root / f"r{r}{igtl}", igtl, args.realtime)
                pooled[igtl].append(ns)
                if igtl:
                    batches.append(b)
    without, with_ = (figures(np.concatenate(pooled[k])) for k in (False, True))
    ratio = {k: with_[k] / without[k] for k in ("median", "p99", "max")}
    out = {
        "without_igtl_us": without,
        "with_igtl_us": with_,
        "ratio_with_over_without": ratio,
        "igtl_batches_per_run": batches,
        "rounds": args.rounds,
        "realtime": args.realtime,
        "seconds": time.time() - t0,
        "machine": platform.platform(),
        "python": sys.version.split()[0],
    }
    print(f"{'':14s}{'median':>10s}{'p99':>10s}{'max':>10s}  [us]")
    for name, f in (("without igtl", without), ("with igtl", with_)):
        print(f"{name:14s}{f['median']:10.1f}{f['p99']:10.1f}{f['max']:10.1f}")
    print(f"{'ratio':14s}" + "".join(f"{ratio[k]:10.2f}" for k in ("median", "p99", "max")))
    print(f"batches streamed per run: {batches}")
    if args.save:
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
