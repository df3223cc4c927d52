"""``usoctl sim-robot``: a simulated KUKA Sunrise controller speaking FRI over UDP.

A separate process (loopback only in tests) that plays the robot side of FRI: it sends a
monitoring message every send period on a monotonic schedule, walks the session states
IDLE -> MONITORING_WAIT -> MONITORING_READY -> COMMANDING_WAIT -> COMMANDING_ACTIVE, judges the
connection quality from the replies' timing and reflected counters, applies the commanded joint
positions to a plant (kinematic: measured = commanded; or the MuJoCo servo plant), and ends the
session (back to MONITORING_READY) on a limit or velocity violation, a quality drop or a safety
stop, as a real controller would. Packet loss, delay, jitter, duplicates, a safety stop and a
session fallback can be injected. ``--stats FILE`` writes what it saw as JSON at exit.

Quality heuristic (ours; KUKA's is not public): the fraction f of the monitoring messages of
the last 0.5 s (at least 50) that got a reply reflecting their sequence counter within one send
period plus the configured network delay and jitter (times receiveMultiplier; or
``--reply-window-ms``): f >= 0.95 EXCELLENT, >= 0.75 GOOD, >= 0.5 FAIR, else POOR (POOR until 50
messages were judged).
"""

from __future__ import annotations

import argparse
import collections
import heapq
import json
import random
import select
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np

from .drivers.fri.messages import (
    ClientCommandMode,
    CommandMessage,
    ControlMode,
    DriveState,
    MonitoringMessage,
    OperationMode,
    OverlayType,
    Quality,
    SafetyState,
    SessionState,
    decode_command,
    encode_monitoring,
)
from .drivers.fri.wire import FriDecodeError

SPIN_S = 3e-4  # busy-wait the last part of every period [s]
WINDOW_S = 0.5  # the quality is judged over the messages of the last WINDOW_S [s]
MIN_JUDGED = 50  # messages judged before the quality can rise above POOR
IDLE_CYCLES = 10  # messages sent in IDLE before monitoring starts
READY_S = 0.1  # MONITORING_READY -> COMMANDING_WAIT after this long [s]
WAIT_S = 0.1  # COMMANDING_WAIT -> COMMANDING_ACTIVE after this long [s]
QUALITY_GRACE = 3  # messages in COMMANDING_ACTIVE reporting a low quality before the fallback
STOP_CYCLES = 10  # messages with a safety stop before the session ends
_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port {port!r} is not a number") from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port {p} out of range 1..65535")
    return host, p


def _probability(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{v} not in [0, 1]")
    return v


def _non_negative(text: str) -> float:
    v = float(text)
    if not v >= 0.0:
        raise argparse.ArgumentTypeError(f"{v} must be >= 0")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The sim-robot options (shared by ``usoctl sim-robot`` and ``python -m usoctl.simrobot``)."""
    p.add_argument(
        "--client",
        type=_host_port,
        default=("127.0.0.1", 30200),
        metavar="HOST:PORT",
        help="the FRI client to send to (default 127.0.0.1:30200)",
    )
    p.add_argument("--send-period-ms", type=int, choices=[1, 2, 5, 10], default=5)
    p.add_argument("--receive-multiplier", type=int, default=1, choices=range(1, 11), metavar="N")
    p.add_argument("--fri-version", choices=["1.15", "2.5"], default="2.5")
    p.add_argument("--plant", choices=["kinematic", "mujoco"], default="kinematic")
    p.add_argument(
        "--loss",
        type=_probability,
        default=0.0,
        metavar="P",
        help="drop each packet (both directions) with probability P",
    )
    p.add_argument(
        "--duplicate",
        type=_probability,
        default=0.0,
        metavar="P",
        help="send each monitoring message twice with probability P",
    )
    p.add_argument(
        "--delay-ms",
        type=_non_negative,
        default=0.0,
        metavar="D",
        help="delay every monitoring message by D ms",
    )
    p.add_argument(
        "--jitter-ms",
        type=_non_negative,
        default=0.0,
        metavar="J",
        help="plus a uniform random delay in [0, J] ms (reorders when J > period)",
    )
    p.add_argument(
        "--safety-stop-at",
        type=_non_negative,
        metavar="S",
        help="switch the safety state to STOP1 S seconds after start",
    )
    p.add_argument(
        "--fallback-at",
        type=_non_negative,
        metavar="S",
        help="end an active session (-> MONITORING_READY) S seconds after start",
    )
    p.add_argument(
        "--reply-window-ms",
        type=_non_negative,
        metavar="W",
        help="a reply is on time within W ms of its message (default: one send period "
        "plus delay and jitter)",
    )
    p.add_argument("--cell", help="cell file (default: the shipped robots/cell.toml)")
    p.add_argument("--duration", type=_non_negative, metavar="S", help="exit after S seconds")
    p.add_argument(
        "--client-timeout",
        type=_non_negative,
        default=3.0,
        metavar="S",
        help="exit when a client that answered is silent for S seconds (0: never)",
    )
    p.add_argument("--bind", default="127.0.0.1", metavar="HOST", help="local address to send from")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run with SCHED_FIFO priority N when the OS grants it (0: do not ask)",
    )
    p.add_argument("--stats", metavar="FILE", help="write what the controller saw as JSON at exit")
    p.add_argument("--verbose", action="store_true", help="print state changes on stderr")


def set_realtime_priority(priority: int) -> str:
    """Ask for SCHED_FIFO ``priority`` for the calling thread; return what happened."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, ValueError) as e:
        return f"real-time priority {priority} not granted ({e}); running at normal priority"
    return f"running with SCHED_FIFO priority {priority}"


def register(subparsers) -> None:
    """Add the ``sim-robot`` sub-command."""
    p = subparsers.add_parser(
        "sim-robot",
        help="simulated KUKA controller speaking FRI (for tests and benches)",
        description="Play the KUKA Sunrise side of FRI over UDP: monitoring messages every send "
        "period, the session states, quality from the replies, a plant for the commands.",
    )
    add_arguments(p)
    p.set_defaults(func=cmd_sim_robot)


def cmd_sim_robot(args) -> int:
    """Run the simulated controller until ``--duration``, the client leaves, or SIGTERM/SIGINT."""
    sim = SimController(args)
    return sim.run()


class SimController:
    """The simulated controller (see the module docstring); ``args`` are the parsed options."""

    def __init__(self, args):
        from .cell import load_cell
        from .kinematics import RobotModel

        self.args = args
        self.cell = load_cell(args.cell)
        robot = RobotModel.load(self.cell)
        self.q_lower, self.q_upper, self.v_max = robot.q_lower, robot.q_upper, robot.v_max
        self.n = robot.nq
        self.version = args.fri_version
        self.period = args.send_period_ms * 1e-3
        self.multiplier = args.receive_multiplier
        self.delay = args.delay_ms * 1e-3
        self.jitter = args.jitter_ms * 1e-3
        window = self.period + self.delay + self.jitter
        if args.reply_window_ms:
            window = args.reply_window_ms * 1e-3
        self.window_s = window * self.multiplier
        self.rng = random.Random(args.seed)
        self.plant = None
        if args.plant == "mujoco":
            from .drivers.mujoco_plant import MujocoPlant
            from .tool import load_tool

            self.plant = MujocoPlant(self.cell, load_tool(self.cell.tool))
            self.plant.start(self.cell.home)
        self.q_ipo = np.array(self.cell.home, dtype=float)
        self.q_meas = self.q_ipo.copy()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((args.bind, 0))
        self.sock.setblocking(False)
        self.client = args.client
        self.buf = bytearray(2048)
        self.view = memoryview(self.buf)
        self.msg = MonitoringMessage(self.n)
        self.cmd = CommandMessage(self.n)
        self.out_queue: list = []  # (deliver_at, seq, bytes) for delayed messages
        self.state = SessionState.IDLE
        self.safety = SafetyState.NORMAL
        self.quality = Quality.POOR
        self.t_state = 0.0
        self.session_ended = False
        self.low_quality_cycles = 0
        self.stop_k = -1
        self.wait_ok = 0
        self.sent_at: dict[int, float] = {}
        self.to_judge: collections.deque = collections.deque()
        self.replied: set[int] = set()
        self.window_n = max(MIN_JUDGED, round(WINDOW_S / self.period))
        self.window: collections.deque = collections.deque(maxlen=self.window_n)
        self.window_ok = 0
        self.client_seq = 0
        self.newest_cmd_seq = -1
        self.pending = None  # newest on-time command: (has_q, q)
        self.k_applied = 0
        self.last_reply_t = None
        self.running = True
        self.t0 = 0.0
        self.stats = {
            "fri_version": self.version,
            "send_period_ms": args.send_period_ms,
            "messages": 0,
            "dropped_out": 0,
            "dropped_in": 0,
            "duplicated": 0,
            "replies": 0,
            "replies_on_time": 0,
            "replies_late": 0,
            "garbage_in": 0,
            "commands_applied": 0,
            "violations": [],
            "transitions": [],
            "quality_min_active": None,
            "max_step_ratio": 0.0,
            "min_limit_distance_rad": None,
            "q_cmd_min": None,
            "q_cmd_max": None,
        }
        self._q_min = np.full(self.n, np.inf)
        self._q_max = np.full(self.n, -np.inf)

    # -- main loop -------------------------------------------------------------------------

    def run(self) -> int:
        """Send, receive, judge, step until told to stop; return the exit code."""
        args = self.args

        def _term(signum, frame):
            self.running = False

        old = {s: signal.signal(s, _term) for s in (signal.SIGTERM, signal.SIGINT)}
        if args.rt_priority:
            sys.stderr.write(f"sim-robot: {set_realtime_priority(args.rt_priority)}\n")
        sys.stderr.write(
            f"sim-robot: FRI {self.version} every {args.send_period_ms} ms from "
            f"{self.sock.getsockname()[0]}:{self.sock.getsockname()[1]} to "
            f"{self.client[0]}:{self.client[1]}\n"
        )
        sys.stderr.flush()
        self.t0 = time.perf_counter()
        k = 0
        try:
            while self.running:
                t_k = self.t0 + k * self.period
                self._wait_until(t_k)
                if not self.running:
                    break
                now = time.perf_counter()
                elapsed = now - self.t0
                if args.duration is not None and elapsed >= args.duration:
                    break
                if (
                    args.client_timeout
                    and self.last_reply_t is not None
                    and now - self.last_reply_t > args.client_timeout
                ):
                    self._event(elapsed, "client gone")
                    break
                self._judge(now)
                self._step(k)
                self._advance(k, elapsed)
                self._send(k, now)
                k += 1
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.sock.close()
            self._write_stats(k)
        return 0

    def _event(self, elapsed: float, text: str) -> None:
        self.stats["transitions"].append([round(elapsed, 4), text])
        if self.args.verbose:
            sys.stderr.write(f"sim-robot: {elapsed:8.3f} s  {text}\n")

    def _set_state(self, state: SessionState, elapsed: float, why: str = "") -> None:
        self.state = state
        self.t_state = elapsed
        self._event(elapsed, state.name + (f" ({why})" if why else ""))

    def _wait_until(self, t: float) -> None:
        """Receive replies and deliver delayed messages until ``t`` (sleep, then spin)."""
        sock = self.sock
        while self.running:
            now = time.perf_counter()
            q = self.out_queue
            while q and q[0][0] <= now:
                _, _, data = heapq.heappop(q)
                self._sendto(data)
            if now >= t:
                self._drain()
                return
            nxt = min(t, q[0][0]) if q else t
            timeout = nxt - now - SPIN_S
            if timeout > 0:
                r, _, _ = select.select([sock], [], [], timeout)
                if r:
                    self._drain()
            else:
                self._drain()

    def _drain(self) -> None:
        while True:
            try:
                n, addr = self.sock.recvfrom_into(self.buf, 2048, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self._reply(n, addr, time.perf_counter())

    def _reply(self, n: int, addr, t: float) -> None:
        """Handle one datagram from the client."""
        if self.args.loss and self.rng.random() < self.args.loss:
            self.stats["dropped_in"] += 1
            return
        try:
            cmd = decode_command(self.view[:n], self.cmd)
        except FriDecodeError:
            self.stats["garbage_in"] += 1
            return
        self.stats["replies"] += 1
        self.last_reply_t = t
        self.client_seq = cmd.sequence_counter
        seq = cmd.reflected_sequence_counter
        sent = self.sent_at.get(seq)
        if sent is None or seq in self.replied or t - sent > self.window_s:
            self.stats["replies_late"] += 1
            return
        self.replied.add(seq)
        # A reply to a newer message inside an older one's window answers that one too (the
        # client skipped it to answer the newest, as it should).
        for older, t_sent in self.to_judge:
            if older >= seq:
                break
            if t - t_sent <= self.window_s:
                self.replied.add(older)
        self.stats["replies_on_time"] += 1
        if seq > self.newest_cmd_seq:
            self.newest_cmd_seq = seq
            self.pending = (cmd.has_joint_position, cmd.joint_position.copy())

    def _judge(self, now: float) -> None:
        """Judge the messages whose reply window has passed; update the quality."""
        while self.to_judge and self.to_judge[0][1] + self.window_s <= now:
            seq, _ = self.to_judge.popleft()
            self.sent_at.pop(seq, None)
            ok = seq in self.replied
            self.replied.discard(seq)
            if len(self.window) == self.window_n:
                self.window_ok -= self.window[0]
            self.window.append(ok)
            self.window_ok += ok
        judged = len(self.window)
        if judged < MIN_JUDGED:
            self.quality = Quality.POOR
            return
        f = min(1.0, self.window_ok * self.multiplier / judged)
        if f >= 0.95:
            self.quality = Quality.EXCELLENT
        elif f >= 0.75:
            self.quality = Quality.GOOD
        elif f >= 0.5:
            self.quality = Quality.FAIR
        else:
            self.quality = Quality.POOR

    def _reset_quality(self) -> None:
        self.window.clear()
        self.window_ok = 0
        self.quality = Quality.POOR

    def _violation(self, k: int, text: str) -> None:
        elapsed = k * self.period
        self.stats["violations"].append([round(elapsed, 4), text])
        self.session_ended = True
        self._set_state(SessionState.MONITORING_READY, elapsed, text)

    def _step(self, k: int) -> None:
        """Apply the newest on-time command (after checking it), step the plant by a period."""
        pending, self.pending = self.pending, None
        if pending is not None and pending[0] and self.safety == SafetyState.NORMAL:
            q = pending[1]
            if self.state == SessionState.COMMANDING_ACTIVE:
                self._apply(k, q)
            elif self.state == SessionState.COMMANDING_WAIT:
                if np.max(np.abs(q - self.q_ipo)) > 1e-9 or not np.all(np.isfinite(q)):
                    self._violation(
                        k, "command differs from the interpolator position in COMMANDING_WAIT"
                    )
                else:
                    self.wait_ok += 1
        if self.plant is not None:
            self.plant.command(self.q_ipo, self.period)
            self.plant.measured(self.q_meas)
        else:
            self.q_meas[:] = self.q_ipo

    def _apply(self, k: int, q: np.ndarray) -> None:
        if not np.all(np.isfinite(q)):
            self._violation(k, f"non-finite command {q.tolist()}")
            return
        dist = np.minimum(q - self.q_lower, self.q_upper - q)
        if np.any(dist < 0.0):
            j = int(np.argmin(dist))
            self._violation(
                k, f"joint A{j + 1} command {np.rad2deg(q[j]):.3f} deg beyond its limit"
            )
            return
        cycles = max(1, k - self.k_applied)
        ratio = float(np.max(np.abs(q - self.q_ipo) / (self.v_max * self.period * cycles)))
        if ratio > 1.0 + 1e-9:
            self._violation(k, f"joint step {ratio:.2f} x the velocity limit")
            return
        st = self.stats
        st["commands_applied"] += 1
        st["max_step_ratio"] = max(st["max_step_ratio"], ratio)
        d = float(dist.min())
        if st["min_limit_distance_rad"] is None or d < st["min_limit_distance_rad"]:
            st["min_limit_distance_rad"] = d
        np.minimum(self._q_min, q, out=self._q_min)
        np.maximum(self._q_max, q, out=self._q_max)
        self.q_ipo[:] = q
        self.k_applied = k

    def _advance(self, k: int, elapsed: float) -> None:
        """Session state machine, once per message."""
        args = self.args
        S = SessionState
        if (
            args.safety_stop_at is not None
            and elapsed >= args.safety_stop_at
            and self.safety == SafetyState.NORMAL
        ):
            self.safety = SafetyState.STOP1
            self.stop_k = k
            self._event(elapsed, "safety STOP1")
        commanding = self.state in (S.COMMANDING_WAIT, S.COMMANDING_ACTIVE)
        if commanding and self.safety != SafetyState.NORMAL and k - self.stop_k >= STOP_CYCLES:
            self.session_ended = True
            self._set_state(S.MONITORING_READY, elapsed, "safety stop")
            return
        if (
            args.fallback_at is not None
            and elapsed >= args.fallback_at
            and self.state == S.COMMANDING_ACTIVE
        ):
            self.session_ended = True
            self._set_state(S.MONITORING_READY, elapsed, "session fallback")
            return
        good = self.quality >= Quality.GOOD
        if self.state == S.COMMANDING_ACTIVE:
            q = int(self.quality)
            qmin = self.stats["quality_min_active"]
            self.stats["quality_min_active"] = q if qmin is None else min(qmin, q)
        if self.state == S.IDLE:
            if k >= IDLE_CYCLES:
                self._reset_quality()
                self._set_state(S.MONITORING_WAIT, elapsed)
        elif self.state == S.MONITORING_WAIT:
            if good:
                self._set_state(S.MONITORING_READY, elapsed)
        elif self.state == S.MONITORING_READY:
            if not good:
                self._set_state(S.MONITORING_WAIT, elapsed, f"quality {self.quality.name}")
            elif not self.session_ended and elapsed - self.t_state >= READY_S:
                self.wait_ok = 0
                self._set_state(S.COMMANDING_WAIT, elapsed)
        elif self.state == S.COMMANDING_WAIT:
            if not good:  # the application retries the overlay from MONITORING_READY
                self._set_state(S.MONITORING_READY, elapsed, f"quality {self.quality.name}")
            elif elapsed - self.t_state >= WAIT_S and self.wait_ok >= 3:
                self.k_applied = k
                self._set_state(S.COMMANDING_ACTIVE, elapsed)
        elif self.state == S.COMMANDING_ACTIVE:
            if good:
                self.low_quality_cycles = 0
            else:
                self.low_quality_cycles += 1
                if self.low_quality_cycles > QUALITY_GRACE:
                    self.session_ended = True
                    self._set_state(S.MONITORING_READY, elapsed, f"quality {self.quality.name}")

    def _send(self, k: int, now: float) -> None:
        """Build monitoring message ``k`` and send it (or lose / delay / duplicate it)."""
        m = self.msg
        m.sequence_counter = k & 0xFFFFFFFF
        m.reflected_sequence_counter = self.client_seq
        m.has_robot_info = True
        m.number_of_joints = self.n
        m.safety_state = self.safety
        m.drive_states[:] = [DriveState.ACTIVE] * self.n
        m.operation_mode = OperationMode.AUT
        m.control_mode = ControlMode.POSITION
        m.has_measured_joint_position = True
        m.measured_joint_position[:] = self.q_meas
        m.has_measured_torque = True
        m.measured_torque[:] = 0.0
        m.has_commanded_joint_position = True
        m.commanded_joint_position[:] = self.q_ipo
        m.has_commanded_torque = True
        m.commanded_torque[:] = 0.0
        m.has_external_torque = True
        m.external_torque[:] = 0.0
        m.has_timestamp = True
        wall = time.time()
        m.timestamp_sec = int(wall)
        m.timestamp_nanosec = int((wall % 1.0) * 1e9) % 1_000_000_000
        m.session_state = self.state
        m.quality = self.quality
        m.send_period_ms = self.args.send_period_ms
        m.receive_multiplier = self.multiplier
        m.has_ipo_joint_position = True
        m.ipo_joint_position[:] = self.q_ipo
        m.client_command_mode = ClientCommandMode.POSITION
        m.overlay_type = OverlayType.JOINT
        m.tracking_performance = 1.0
        data = encode_monitoring(m, self.version)
        self.stats["messages"] += 1
        if self.state != SessionState.IDLE:
            self.sent_at[k] = now
            self.to_judge.append((k, now))
        copies = 1
        if self.args.duplicate and self.rng.random() < self.args.duplicate:
            copies = 2
            self.stats["duplicated"] += 1
        for _ in range(copies):
            if self.args.loss and self.rng.random() < self.args.loss:
                self.stats["dropped_out"] += 1
                continue
            if self.delay or self.jitter:
                at = now + self.delay + self.rng.uniform(0.0, self.jitter)
                heapq.heappush(self.out_queue, (at, k, data))
            else:
                self._sendto(data)

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.client)
        except OSError:
            pass  # nobody listening yet (ICMP port unreachable): keep sending

    def _write_stats(self, k: int) -> None:
        st = self.stats
        st["cycles"] = k
        st["final_state"] = self.state.name
        st["final_safety"] = self.safety.name
        if np.all(np.isfinite(self._q_min)):
            st["q_cmd_min"] = self._q_min.tolist()
            st["q_cmd_max"] = self._q_max.tolist()
        st["q_lower"] = self.q_lower.tolist()
        st["q_upper"] = self.q_upper.tolist()
        st["q_final"] = self.q_ipo.tolist()
        if self.args.stats:
            Path(self.args.stats).write_text(json.dumps(st, indent=1))


def _child_env() -> dict:
    """Environment for the child: the repo root on PYTHONPATH only if usoctl is not installed."""
    import os
    from importlib import metadata

    env = dict(os.environ)
    try:
        metadata.distribution("usoctl")
    except metadata.PackageNotFoundError:
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class SimRobotProcess:
    """``python -m usoctl.simrobot`` in a subprocess (tests, benches); a context manager that
    always ends the process.

    Args:
        client_port: UDP port of the FRI client on ``host``.
        options: Further sim-robot options, e.g. ``["--send-period-ms", "1"]``.
        stats_path: Where the child writes its ``--stats`` JSON (``None``: no stats).
        host: The client's address (loopback).
    """

    def __init__(self, client_port: int, options=(), stats_path=None, host: str = "127.0.0.1"):
        import subprocess

        cmd = [sys.executable, "-m", "usoctl.simrobot", "--client", f"{host}:{client_port}"]
        self.stats_path = Path(stats_path) if stats_path is not None else None
        if self.stats_path is not None:
            cmd += ["--stats", str(self.stats_path)]
        cmd += [str(o) for o in options]
        self.stderr = ""
        self._log = None
        err = subprocess.DEVNULL
        if self.stats_path is not None:
            self._log = err = open(self.stats_path.with_suffix(".log"), "w+b")
        try:
            self.proc = subprocess.Popen(
                cmd, env=_child_env(), stdout=subprocess.DEVNULL, stderr=err
            )
        except BaseException:
            if self._log is not None:
                self._log.close()
            raise

    def kill(self) -> None:
        """Kill the process at once (no stats): the controller "dies"."""
        self.proc.kill()

    def close(self, timeout_s: float = 5.0) -> int | None:
        """Ask the process to stop (SIGTERM), wait, kill it if it does not; return its code."""
        import subprocess

        try:
            if self.proc.poll() is None:
                self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            if self._log is not None:
                self._log.seek(0)
                self.stderr = self._log.read().decode(errors="replace")
                self._log.close()
                self._log = None
        return self.proc.returncode

    def stats(self) -> dict:
        """The child's ``--stats`` JSON (after :meth:`close`)."""
        if self.stats_path is None or not self.stats_path.is_file():
            return {}
        return json.loads(self.stats_path.read_text())

    def __enter__(self) -> SimRobotProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m usoctl.simrobot [options]``."""
    parser = argparse.ArgumentParser(prog="python -m usoctl.simrobot", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    return cmd_sim_robot(args)


if __name__ == "__main__":
    sys.exit(main())
