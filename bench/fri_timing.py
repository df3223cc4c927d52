"""FRI reply timing against ``usoctl sim-robot``, fast codec vs full codec (not a test).

For each send period (1, 2, 5 ms) and without / with a busy-loop process on the other core,
the FRI client answers the simulated controller for ``--seconds`` (default 60) with a small
joint motion (a sine well inside the limits), once with the fast codec (offsets learnt from the
first message, ``usoctl.drivers.fri.fast_codec``) and once with the full codec, alternated (the
order swaps from one configuration to the next). Reported per run:

- client side: reply latency, receive to send, median / p99 / max [us], and its ratio to the
  period; % of replies sent within the period; missed (superseded), late, lost messages;
- controller side (``sim-robot``'s stats): send-to-reply latency median / p99 / max [us]; % of
  the COMMANDING_ACTIVE messages answered within their reply window (one period; the target's
  figure); the lowest quality in COMMANDING_ACTIVE and how many of its messages were below
  GOOD;
- the fast decoder's counts (decoded at learnt offsets / fully / layouts learnt).

Then a codec micro-bench: decode of a monitoring message + encode of the reply per cycle, full
vs fast alternated cycle by cycle over messages as ``sim-robot`` sends them, median / p99 [us].

The client runs pinned to core 0, the controller and the load to core 1 (when the machine has
two cores); the client's garbage collector is off during a run (as in ``usoctl run``). ``--rt``
asks for SCHED_FIFO for the client (20) and the controller (30); whether it was granted is
printed. The load average of the machine before and after is printed too (other processes
share it).

    python bench/fri_timing.py [--seconds 60] [--periods 1 2 5] [--rt] [--save fri.json]
"""

from __future__ import annotations

import argparse
import gc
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
from usoctl.drivers.fri.fast_codec import FastCommandEncoder, FastMonitoringDecoder  # noqa: E402
from usoctl.drivers.fri.messages import (  # noqa: E402
    CommandEncoder,
    IoDirection,
    IoType,
    IoValue,
    MonitoringMessage,
    SessionState,
    decode_monitoring,
    encode_monitoring,
)
from usoctl.model.cell import load_cell  # noqa: E402
from usoctl.model.kinematics import RobotModel  # noqa: E402
from usoctl.realtime import pin_process  # noqa: E402
from usoctl.runtime.cut import joint_limits  # noqa: E402
from usoctl.sim.fri_process import SimRobotProcess  # noqa: E402

QUALITY = ("POOR", "FAIR", "GOOD", "EXCELLENT")


def one_run(period_ms: int, seconds: float, load: bool, rt: bool, fast: bool) -> dict:
    cell = load_cell()
    robot = RobotModel.load(cell)
    limits = joint_limits(robot, cell)
    other = 1 if (os.cpu_count() or 1) > 1 else 0
    driver = FriDriver(
        limits, host="127.0.0.1", port=0, rt_priority=20 if rt else 0, fast_codec=fast
    )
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
            gc.collect()  # before the session: a collection takes milliseconds
            gc.disable()
            q0 = driver.start(cell.home)
            out = np.zeros(7)
            amp = 0.05  # [rad]
            w = 2 * np.pi * 0.2  # [rad/s]: steps far below the velocity limit
            shape = np.array([1, 0.5, 1, 0.5, 1, 0.5, 1])
            k = 0
            fault = None
            t_end = time.perf_counter() + seconds
            try:
                while time.perf_counter() < t_end:
                    k += 1
                    q = q0 + amp * np.sin(w * k * dt) * shape
                    driver.command(q, dt)
                    driver.measured(out)
            except DriverFault as e:
                fault = str(e)
            timing = driver.timing()
        finally:
            gc.enable()
            driver.stop()
            if load_proc is not None:
                load_proc.kill()
                load_proc.wait(5)
            sim.close()
        stats = sim.stats()
    lat = timing["latency_us"]
    period_us = period_ms * 1e3
    judged = stats.get("judged_active") or 0
    qmin = stats.get("quality_min_active")
    return {
        "period_ms": period_ms,
        "load": load,
        "rt": rt,
        "codec": timing["codec"],
        "seconds": seconds,
        "cycles": k,
        "fault": fault,
        "realtime": [t for _, t in driver.events if "priority" in t or "SCHED" in t],
        "latency_us": lat,
        "latency_over_period": {
            key: (v / period_us if v is not None else None) for key, v in lat.items()
        },
        "within_period_pct": timing["within_period_pct"],
        "missed": timing["missed"],
        "late": timing["late"],
        "lost": timing["lost"],
        "codec_counts": timing.get("codec_counts"),
        "controller_reply_latency_us": stats.get("reply_latency_us"),
        "controller_answered_pct": 100.0 * stats.get("judged_active_answered", 0) / judged
        if judged
        else None,
        "controller_judged": judged,
        "controller_replies_late": stats.get("replies_late"),
        "controller_quality_min": QUALITY[qmin] if qmin is not None else None,
        "controller_below_good": stats.get("quality_below_good_active"),
        "controller_final_state": stats.get("final_state"),
        "controller_sends_late": stats.get("sends_late"),
        "controller_send_lag_max_us": stats.get("send_lag_max_us"),
        "controller_rebased": stats.get("rebased"),
        "controller_rebased_s": stats.get("rebased_s"),
    }


def sim_like_messages(count: int, seed: int = 0) -> list[bytes]:
    """Monitoring messages as ``sim-robot`` sends them in COMMANDING_ACTIVE (FRI 2.5)."""
    rng = np.random.default_rng(seed)
    m = MonitoringMessage()
    m.has_robot_info = True
    m.drive_states[:] = [2] * 7
    m.has_measured_joint_position = m.has_measured_torque = True
    m.has_commanded_torque = m.has_external_torque = m.has_ipo_joint_position = True
    m.has_timestamp = True
    m.session_state, m.quality = SessionState.COMMANDING_ACTIVE, 3
    m.send_period_ms, m.receive_multiplier = 1, 1
    m.client_command_mode, m.overlay_type = 1, 1
    m.io_values[:] = [IoValue("Cell.Us", IoType.BOOLEAN, IoDirection.OUTPUT, 1)]
    q = rng.uniform(-1, 1, 7)
    out = []
    for k in range(count):
        m.sequence_counter = 100_000 + k
        m.reflected_sequence_counter = 99_999 + k
        q += rng.normal(0, 1e-4, 7)
        m.measured_joint_position[:] = q
        m.ipo_joint_position[:] = q
        m.external_torque[:] = rng.normal(0, 1, 7)
        m.timestamp_sec = 1_760_000_000 + k // 1000
        m.timestamp_nanosec = (k % 1000) * 1_000_000 + 123_456
        m.tracking_performance = 1.0
        out.append(encode_monitoring(m))
    return out


def codec_micro(cycles: int) -> dict:
    """Decode + encode per cycle [us], full vs fast alternated cycle by cycle."""
    msgs = sim_like_messages(cycles)
    fast_dec, full_buf = FastMonitoringDecoder(), bytearray(2048)
    full_view = memoryview(full_buf)
    fast_enc, full_enc = FastCommandEncoder(), CommandEncoder()
    m_fast, m_full = MonitoringMessage(), MonitoringMessage()
    t = {"full": np.zeros(cycles, dtype=np.int64), "fast": np.zeros(cycles, dtype=np.int64)}
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for i, data in enumerate(msgs):
            n = len(data)
            fast_dec.buffer[:n] = data  # the socket's job, outside the timing
            full_buf[:n] = data
            order = ("full", "fast") if i % 2 else ("fast", "full")
            for which in order:
                if which == "fast":
                    t0 = clock()
                    msg = fast_dec.decode(n, m_fast)
                    fast_enc.joint_position(i, msg.sequence_counter, msg.ipo_joint_position)
                    t["fast"][i] = clock() - t0
                else:
                    t0 = clock()
                    msg = decode_monitoring(full_view[:n], m_full)
                    full_enc.joint_position(i, msg.sequence_counter, msg.ipo_joint_position)
                    t["full"][i] = clock() - t0
    finally:
        gc.enable()
    warm = min(500, cycles // 4)
    res: dict = {"cycles": cycles - warm, "codec_counts": dict(fast_dec.counts)}
    for key, arr in t.items():
        us = arr[warm:] * 1e-3
        res[key] = {"median": float(np.median(us)), "p99": float(np.percentile(us, 99))}
    res["ratio_median"] = res["full"]["median"] / res["fast"]["median"]
    return res


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f}"


def _fmt(x, spec: str = "7.1f") -> str:
    return format(x, spec) if x is not None else "   n/a"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--periods", type=int, nargs="+", default=[1, 2, 5])
    p.add_argument("--rt", action="store_true", help="ask for SCHED_FIFO (client and controller)")
    p.add_argument("--micro-cycles", type=int, default=20000, help="codec micro-bench cycles")
    p.add_argument("--save", metavar="FILE", help="write the results as JSON")
    args = p.parse_args(argv)
    load_before = _load()
    print(f"load average before: {load_before} ({os.cpu_count()} CPUs)", flush=True)
    micro = codec_micro(args.micro_cycles)
    print(
        f"codec decode+encode per cycle: full median {micro['full']['median']:.1f} p99 "
        f"{micro['full']['p99']:.1f} us; fast median {micro['fast']['median']:.1f} p99 "
        f"{micro['fast']['p99']:.1f} us; full/fast {micro['ratio_median']:.2f}x "
        f"(fast decoder: {micro['codec_counts']})",
        flush=True,
    )
    results = []
    i = 0
    for period in args.periods:
        for load in (False, True):
            order = (True, False) if i % 2 == 0 else (False, True)
            i += 1
            for fast in order:
                r = one_run(period, args.seconds, load, args.rt, fast)
                results.append(r)
                lat, cl = r["latency_us"], r["controller_reply_latency_us"] or {}
                ratio = _fmt(r["latency_over_period"]["p99"], ".3f")
                within = _fmt(r["within_period_pct"], "8.4f")
                answered = _fmt(r["controller_answered_pct"], "8.4f")
                print(
                    f"{period:2d} ms load={'yes' if load else 'no ':3s} {r['codec']:4s} "
                    f"rx->tx {_fmt(lat['median'])} / {_fmt(lat['p99'])} / "
                    f"{_fmt(lat['max'], '8.1f')} us (p99 {ratio} x period)  ctrl tx->reply "
                    f"{_fmt(cl.get('median'))} / {_fmt(cl.get('p99'))} / "
                    f"{_fmt(cl.get('max'), '8.1f')} us  within period {within} %  ctrl "
                    f"answered {answered} % of {r['controller_judged']}  missed {r['missed']} "
                    f"late {r['late']} lost {r['lost']} ctrl late replies "
                    f"{r['controller_replies_late']}  quality min "
                    f"{r['controller_quality_min']} below GOOD {r['controller_below_good']}  "
                    f"ctrl sends > half a period late {r['controller_sends_late']} (max "
                    f"{_fmt(r['controller_send_lag_max_us'], '.0f')} us), stalls > a period "
                    f"{r['controller_rebased']} ({_fmt(r['controller_rebased_s'], '.3f')} s)"
                    + (f"  FAULT: {r['fault']}" if r["fault"] else ""),
                    flush=True,
                )
                for note in r["realtime"]:
                    print(f"      client: {note}", flush=True)
    load_after = _load()
    print(f"load average after: {load_after}", flush=True)
    for r in results:
        if r["period_ms"] == 1:
            met = (
                r["fault"] is None
                and (r["controller_answered_pct"] or 0) >= 99.99
                and r["controller_below_good"] == 0
                and r["controller_quality_min"] in ("GOOD", "EXCELLENT")
            )
            answered = _fmt(r["controller_answered_pct"], ".4f")
            print(
                f"target 1 ms {r['codec']} load={'yes' if r['load'] else 'no'}: "
                f"{'met' if met else 'NOT met'} (answered {answered} %, quality min "
                f"{r['controller_quality_min']}, {r['controller_below_good']} below GOOD)"
            )
    if args.save:
        doc = {
            "bench": "fri_timing",
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "machine": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_average_before": load_before,
            "load_average_after": load_after,
            "codec_micro": micro,
            "results": results,
        }
        Path(args.save).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
