"""A simulated KUKA Sunrise controller speaking FRI over UDP (``usoctl sim-robot``).

It plays the robot side of FRI: it sends a monitoring message every send period, walks the
session states IDLE -> MONITORING_WAIT -> MONITORING_READY -> COMMANDING_WAIT ->
COMMANDING_ACTIVE, judges the connection quality from the replies' timing and reflected
counters, applies the commanded joint positions to a plant (kinematic: measured = commanded; or
the MuJoCo servo plant), and ends the session (back to MONITORING_READY) on a limit or velocity
violation, a quality drop or a safety stop, as a real controller would. Packet loss, delay,
jitter, duplicates, a safety stop and a session fallback can be injected; ``stats`` names a
JSON file for what it saw, written at exit.

Two clocks (:attr:`SimRobotOptions.clock`):

- ``"wall"`` (default; a real controller): message k leaves at ``t0 + k * period`` of the wall
  clock, and a reply is on time when it comes within the reply window.
- ``"virtual"`` (tests): time is ``k * period`` of a virtual clock that waits for the client.
  After sending message k the controller waits (wall time, up to ``virtual_timeout_s``) for the
  reply to the newest message the client has received and must answer, then advances one
  period; a reply that comes is stamped with the virtual time it came in, so it is on time
  however slow the machine is, and a reply that does not come within the timeout is missing.
  Delay and jitter act on the virtual clock. So correctness tests over FRI run as fast as the
  client can answer and cannot be failed by CPU load; the wall clock's timing judgement is the
  FRI timing bench's job. Needs a receive multiplier of 1 (which messages a client answers is
  then known).

Quality heuristic (ours; KUKA's is not public): the fraction f of the monitoring messages of
the last 0.5 s (at least 50) that got a reply reflecting their sequence counter within one send
period plus the configured network delay and jitter (times receiveMultiplier; or
``reply_window_ms``): f >= 0.95 EXCELLENT, >= 0.75 GOOD, >= 0.5 FAIR, else POOR (POOR until 50
messages were judged).
"""

from __future__ import annotations

import collections
import heapq
import json
import random
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..drivers.fri.messages import (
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
from ..drivers.fri.wire import FriDecodeError
from ..errors import ConfigError
from ..model.cell import load_cell
from ..model.kinematics import RobotModel
from ..realtime import request_realtime

SPIN_S = 3e-4  # busy-wait the last part of every period [s]
WINDOW_S = 0.5  # the quality is judged over the messages of the last WINDOW_S [s]
MIN_JUDGED = 50  # messages judged before the quality can rise above POOR
IDLE_CYCLES = 10  # messages sent in IDLE before monitoring starts
WAIT_S = 0.1  # COMMANDING_WAIT -> COMMANDING_ACTIVE after this long [s]
QUALITY_GRACE = 3  # messages in COMMANDING_ACTIVE reporting a low quality before the fallback
STOP_CYCLES = 10  # messages with a safety stop before the session ends
VIRTUAL_POLL_S = 0.05  # a virtual-clock wait checks for SIGTERM this often [s]
_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)
SEND_PERIODS_MS = (1, 2, 5, 10)
CLOCKS = ("wall", "virtual")


@dataclass(frozen=True)
class SimRobotOptions:
    """What the simulated controller does (the ``usoctl sim-robot`` options).

    Attributes:
        client: (host, port) of the FRI client to send to.
        send_period_ms: FRI send period [ms]: 1, 2, 5 or 10.
        receive_multiplier: The client answers every N-th message (1..10).
        fri_version: "1.15" or "2.5".
        plant: "kinematic" (measured = commanded) or "mujoco" (servo dynamics).
        clock: "wall" or "virtual" (see the module docstring).
        virtual_timeout_s: Virtual clock: longest wall-clock wait for a reply [s].
        loss: Probability that a packet (either direction) is dropped.
        duplicate: Probability that a monitoring message is sent twice.
        delay_ms: Delay of every monitoring message [ms].
        jitter_ms: Plus a uniform random delay in [0, jitter] [ms] (reorders if > period).
        safety_stop_at_s: Switch the safety state to STOP1 at this time [s] (None: never).
        fallback_at_s: End an active session (-> MONITORING_READY) at this time [s].
        reply_window_ms: A reply is on time within this window [ms] (None: one send period
            plus delay and jitter).
        overlay_after_s: The application starts the motion overlay (MONITORING_READY ->
            COMMANDING_WAIT) this long after the session is ready [s].
        cell: Cell file (None: the shipped one).
        duration_s: Exit after this long [s] (virtual time with the virtual clock).
        client_timeout_s: Exit when a client that answered is silent this long (wall) [s];
            0: never.
        bind: Local address to send from.
        seed: Seed of the fault injection.
        rt_priority: SCHED_FIFO priority to ask for (0: do not ask).
        stats: JSON file for what the controller saw, written at exit (None: none).
        verbose: Print state changes on stderr.
    """

    client: tuple[str, int] = ("127.0.0.1", 30200)
    send_period_ms: int = 5
    receive_multiplier: int = 1
    fri_version: str = "2.5"
    plant: str = "kinematic"
    clock: str = "wall"
    virtual_timeout_s: float = 2.0
    loss: float = 0.0
    duplicate: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    safety_stop_at_s: float | None = None
    fallback_at_s: float | None = None
    reply_window_ms: float | None = None
    overlay_after_s: float = 0.1
    cell: str | None = None
    duration_s: float | None = None
    client_timeout_s: float = 3.0
    bind: str = "127.0.0.1"
    seed: int = 0
    rt_priority: int = 0
    stats: str | None = None
    verbose: bool = False

    def __post_init__(self) -> None:
        if self.send_period_ms not in SEND_PERIODS_MS:
            raise ConfigError(
                f"send period {self.send_period_ms!r} ms not allowed; allowed: {SEND_PERIODS_MS}"
            )
        if self.clock not in CLOCKS:
            raise ConfigError(f"clock {self.clock!r} not allowed; allowed: {CLOCKS}")
        if self.clock == "virtual" and self.receive_multiplier != 1:
            raise ConfigError(
                f"the virtual clock needs receive multiplier 1, got {self.receive_multiplier}"
            )
        if not self.virtual_timeout_s > 0.0:
            raise ConfigError(f"virtual timeout {self.virtual_timeout_s!r} s must be > 0 s")


class SimController:
    """The simulated controller (see the module docstring).

    Args:
        options: What to simulate.
    """

    def __init__(self, options: SimRobotOptions):
        o = self.options = options
        self.cell = load_cell(o.cell)
        robot = RobotModel.load(self.cell)
        self.q_lower, self.q_upper, self.v_max = robot.q_lower, robot.q_upper, robot.v_max
        self.n = robot.nq
        self.version = o.fri_version
        self.period = o.send_period_ms * 1e-3
        self.multiplier = o.receive_multiplier
        self.virtual = o.clock == "virtual"
        self.delay = o.delay_ms * 1e-3
        self.jitter = o.jitter_ms * 1e-3
        window = self.period + self.delay + self.jitter
        if o.reply_window_ms:
            window = o.reply_window_ms * 1e-3
        self.window_s = window * self.multiplier
        self.rng = random.Random(o.seed)
        self.plant = None
        if o.plant == "mujoco":
            from ..drivers.mujoco_plant import MujocoPlant
            from ..model.tool import load_tool

            self.plant = MujocoPlant(self.cell, load_tool(self.cell.tool))
            self.plant.start(self.cell.home)
        self.q_ipo = np.array(self.cell.home, dtype=float)
        self.q_meas = self.q_ipo.copy()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((o.bind, 0))
        self.sock.setblocking(False)
        self.client = o.client
        self.buf = bytearray(2048)
        self.view = memoryview(self.buf)
        self.msg = MonitoringMessage(self.n)
        self.cmd = CommandMessage(self.n)
        # (deliver_at, seq, bytes, needs_reply) for delayed messages
        self.out_queue: list[tuple[float, int, bytes, bool]] = []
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
        self.pending: tuple[bool, np.ndarray] | None = None  # newest on-time command
        self.k_applied = 0
        self.last_reply_wall: float | None = None
        self.running = True
        self.t0 = 0.0
        # Virtual clock: the newest message delivered to the client, and the newest message
        # a reply of the client reflected (heard even when the loss injection drops it).
        self.delivered_max = -1
        self.expect_reply: int | None = None
        self.heard_max = -1
        self.stats: dict = {
            "fri_version": self.version,
            "send_period_ms": o.send_period_ms,
            "clock": o.clock,
            "messages": 0,
            "dropped_out": 0,
            "dropped_in": 0,
            "duplicated": 0,
            "replies": 0,
            "replies_on_time": 0,
            "replies_late": 0,
            "garbage_in": 0,
            "virtual_timeouts": 0,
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
        o = self.options

        def _term(signum, frame):
            self.running = False

        old = {s: signal.signal(s, _term) for s in (signal.SIGTERM, signal.SIGINT)}
        if o.rt_priority:
            for note in request_realtime(o.rt_priority).notes:
                sys.stderr.write(f"sim-robot: {note}\n")
        sys.stderr.write(
            f"sim-robot: FRI {self.version} every {o.send_period_ms} ms ({o.clock} clock) from "
            f"{self.sock.getsockname()[0]}:{self.sock.getsockname()[1]} to "
            f"{self.client[0]}:{self.client[1]}\n"
        )
        sys.stderr.flush()
        self.t0 = time.perf_counter()
        k = 0
        try:
            while self.running:
                if self.virtual:
                    now = elapsed = k * self.period
                    self._deliver_due(now)
                else:
                    self._wait_until(self.t0 + k * self.period)
                    if not self.running:
                        break
                    now = time.perf_counter()
                    elapsed = now - self.t0
                if o.duration_s is not None and elapsed >= o.duration_s:
                    break
                if (
                    o.client_timeout_s
                    and self.last_reply_wall is not None
                    and time.perf_counter() - self.last_reply_wall > o.client_timeout_s
                ):
                    self._event(elapsed, "client gone")
                    break
                self._judge(now)
                self._step(k)
                self._advance(k, elapsed)
                self._send(k, now)
                if self.virtual:
                    self._await_reply(now)
                k += 1
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.sock.close()
            self._write_stats(k)
        return 0

    def _event(self, elapsed: float, text: str) -> None:
        self.stats["transitions"].append([round(elapsed, 4), text])
        if self.options.verbose:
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
            self._deliver_due(now)
            q = self.out_queue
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

    def _deliver_due(self, now: float) -> None:
        """Send the delayed messages due at ``now`` (wall or virtual time)."""
        q = self.out_queue
        while q and q[0][0] <= now:
            _, seq, data, needs_reply = heapq.heappop(q)
            self._deliver(seq, data, needs_reply)

    def _deliver(self, seq: int, data: bytes, needs_reply: bool) -> None:
        """Send one monitoring message; note which reply the virtual clock must wait for."""
        self._sendto(data)
        if seq > self.delivered_max:
            self.delivered_max = seq
            self.expect_reply = seq if needs_reply else None

    def _await_reply(self, now: float) -> None:
        """Virtual clock: wait (wall time) for the reply to the newest delivered message."""
        expect, self.expect_reply = self.expect_reply, None
        deadline = time.perf_counter() + self.options.virtual_timeout_s
        while self.running:
            self._drain(now)
            if expect is None or self.heard_max >= expect:
                return
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0:
                self.stats["virtual_timeouts"] += 1
                return
            select.select([self.sock], [], [], min(remaining, VIRTUAL_POLL_S))

    def _drain(self, virtual_now: float | None = None) -> None:
        """Handle every datagram waiting, stamped with the wall or the virtual time."""
        while True:
            try:
                n, addr = self.sock.recvfrom_into(self.buf, 2048, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self._reply(n, addr, time.perf_counter() if virtual_now is None else virtual_now)

    def _reply(self, n: int, addr, t: float) -> None:
        """Handle one datagram from the client, received at ``t`` [s] (wall or virtual)."""
        try:
            cmd = decode_command(self.view[:n], self.cmd)
        except FriDecodeError:
            self.stats["garbage_in"] += 1
            return
        self.heard_max = max(self.heard_max, cmd.reflected_sequence_counter)
        if self.options.loss and self.rng.random() < self.options.loss:
            self.stats["dropped_in"] += 1
            return
        self.stats["replies"] += 1
        self.last_reply_wall = time.perf_counter()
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
        o = self.options
        S = SessionState
        if (
            o.safety_stop_at_s is not None
            and elapsed >= o.safety_stop_at_s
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
            o.fallback_at_s is not None
            and elapsed >= o.fallback_at_s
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
            elif not self.session_ended and elapsed - self.t_state >= o.overlay_after_s:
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
        m.send_period_ms = self.options.send_period_ms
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
        needs_reply = self.state != SessionState.IDLE
        o = self.options
        copies = 1
        if o.duplicate and self.rng.random() < o.duplicate:
            copies = 2
            self.stats["duplicated"] += 1
        for _ in range(copies):
            if o.loss and self.rng.random() < o.loss:
                self.stats["dropped_out"] += 1
                continue
            if self.delay or self.jitter:
                at = now + self.delay + self.rng.uniform(0.0, self.jitter)
                heapq.heappush(self.out_queue, (at, k, data, needs_reply))
            else:
                self._deliver(k, data, needs_reply)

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
        if self.options.stats:
            Path(self.options.stats).write_text(json.dumps(st, indent=1))
