"""A simulated KUKA Sunrise controller speaking FRI over UDP (``usoctl sim-robot``).

It plays the robot side of FRI: it sends a monitoring message every send period, walks the
session states as a cell does, judges the connection quality from the replies' timing and
reflected counters, forms the commanded position from its interpolator and the client's
overlay, moves a plant (kinematic: measured = commanded; or the MuJoCo servo plant), and ends
the session (back to MONITORING_READY) on a limit or velocity violation, a quality drop or a
safety stop, as a real controller would. Packet loss, delay, jitter, duplicates, a safety stop
and a session fallback can be injected; ``stats`` names a JSON file for what it saw, written
at exit.

Session states (KUKA's FRI state machine): the controller sends nothing until the robot
application opens the session; its first message is MONITORING_WAIT (with
``idle_preamble`` N: N IDLE messages first, as older versions of this simulator did).
MONITORING_WAIT -> MONITORING_READY once the quality is GOOD or better; -> COMMANDING_WAIT
when the application starts its motion with the overlay (``overlay_after_s``); ->
COMMANDING_ACTIVE after ``WAIT_S`` with the client commanding the interpolator position; back
to MONITORING_READY (or MONITORING_WAIT on a low quality) when the session ends; at exit one
IDLE message: the session is closed.

Interpolator and overlay (joint position mode): ``ipoData.jointPosition`` is the position
commanded by the robot program's interpolator -- a position hold, or the scripted
``ipo_motion`` (one joint on a slow sine while COMMANDING_ACTIVE) -- never the client's
command. A client's joint position answering message k is an overlay on the interpolator
position k reported: overlay = command - ipo(k); the commanded position is the current
interpolator position + the newest overlay (so over a hold, exactly the client's command; an
SDK-style client commanding "ipo + offset" gets ipo + offset). It is reported in 1.15 as
``monitorData.commandedJointPosition``; 2.5 has no such field (the stats have it). The measured
position follows the commanded one through the plant. When the session ends, the robot stops
where it is commanded: the interpolator holds there.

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

Tracking performance (ours): 0 outside COMMANDING_ACTIVE (as KUKA documents it); inside,
``1 / (1 + e)`` with e the largest |commanded - measured| of a joint in units of its velocity
limit times the send period (1.0 on the kinematic plant).

Digital IO: the boolean outputs and inputs configured (``digital_outputs``,
``digital_inputs``) are reported in every message (``monitorData.readIORequest``); a
``writeIORequest`` in an on-time reply while commanding (COMMANDING_WAIT or _ACTIVE, also
during a safety stop) sets an output, reported from the next message on. Writes to an unknown
IO, an input or with a wrong type are ignored and counted. Outputs keep their value when the
session ends, as on a real controller, except the ``session_off_outputs``: those the controller
switches off itself when the session leaves COMMANDING_WAIT / COMMANDING_ACTIVE (ends, falls
back, a safety stop or a quality drop ends it), as a cell configures the output of its
ultrasonic generator; the stats record it (``io_changes``, reason ``"session ended"``).

Injected quality (``degrade_at_s``, ``degrade_quality``, ``degrade_s``): from that time on, for
that long, the reported quality is at most the given one (a degraded network the heuristic
would judge the same way); ``quality_grace`` messages at a quality below GOOD in
COMMANDING_ACTIVE end the session (3 by default: ours, KUKA's is not public).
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
    MAX_IO_VALUES,
    ClientCommandMode,
    CommandMessage,
    ControlMode,
    DriveState,
    IoDirection,
    IoType,
    IoValue,
    MonitoringMessage,
    OperationMode,
    OverlayType,
    Quality,
    SafetyState,
    SessionState,
    check_io_name,
    decode_command,
    encode_monitoring,
)
from ..drivers.fri.wire import FriDecodeError
from ..errors import ConfigError
from ..model.cell import load_cell
from ..model.kinematics import RobotModel
from ..realtime import request_realtime
from .ipo_motion import SineMotion, parse_ipo_motion

SPIN_S = 3e-4  # busy-wait the last part of every period [s]
WINDOW_S = 0.5  # the quality is judged over the messages of the last WINDOW_S [s]
MIN_JUDGED = 50  # messages judged before the quality can rise above POOR
WAIT_S = 0.1  # COMMANDING_WAIT -> COMMANDING_ACTIVE after this long [s]
QUALITY_GRACE = 3  # messages in COMMANDING_ACTIVE reporting a low quality before the fallback
STOP_CYCLES = 10  # messages with a safety stop before the session ends
VIRTUAL_POLL_S = 0.05  # a virtual-clock wait checks for SIGTERM this often [s]
REPLY_LATENCY_CAPACITY = 1 << 18  # send-to-reply latencies kept for the stats [replies]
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
        idle_preamble: IDLE messages sent before the session opens (0: the first message is
            MONITORING_WAIT, as on a cell).
        ipo_motion: The robot program's motion, ``"sine:A4:0.05rad:10s"``
            (:func:`~usoctl.sim.ipo_motion.parse_ipo_motion`; None: a position hold).
        digital_outputs: Boolean outputs ``"Group.Name"`` the client may set (start: false).
        digital_inputs: Boolean inputs ``("Group.Name", value)`` reported with a fixed value.
        session_off_outputs: Outputs (among ``digital_outputs``) the controller switches off
            when the session stops commanding.
        degrade_at_s: Report at most ``degrade_quality`` from this time on [s] (None: never)
            ...
        degrade_quality: ... "POOR" or "FAIR" ...
        degrade_s: ... for this long [s].
        quality_grace: Messages at a quality below GOOD in COMMANDING_ACTIVE before the
            session ends (>= 1).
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
    idle_preamble: int = 0
    ipo_motion: str | None = None
    digital_outputs: tuple[str, ...] = ()
    digital_inputs: tuple[tuple[str, bool], ...] = ()
    session_off_outputs: tuple[str, ...] = ()
    degrade_at_s: float | None = None
    degrade_quality: str = "FAIR"
    degrade_s: float = float("inf")
    quality_grace: int = QUALITY_GRACE

    def __post_init__(self) -> None:
        unknown = sorted(set(self.session_off_outputs) - set(self.digital_outputs))
        if unknown:
            raise ConfigError(
                f"--session-off-output {', '.join(unknown)}: not a --digital-output; allowed: "
                f"{', '.join(self.digital_outputs) or 'none configured'}"
            )
        if self.degrade_quality not in ("POOR", "FAIR"):
            raise ConfigError(
                f"degraded quality {self.degrade_quality!r} not allowed; allowed: POOR, FAIR"
            )
        if not (isinstance(self.quality_grace, int) and self.quality_grace >= 1):
            raise ConfigError(
                f"quality grace {self.quality_grace!r} messages not allowed; allowed: 1 or more"
            )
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
        if not (isinstance(self.idle_preamble, int) and self.idle_preamble >= 0):
            raise ConfigError(
                f"IDLE preamble {self.idle_preamble!r} messages not allowed; allowed: 0 or more"
            )
        if self.ipo_motion is not None:
            parse_ipo_motion(self.ipo_motion)
        names = [check_io_name(n, "--digital-output") for n in self.digital_outputs]
        names += [check_io_name(n, "--digital-input") for n, _ in self.digital_inputs]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ConfigError(f"IO {', '.join(dup)} configured twice; allowed: unique names")
        if len(names) > MAX_IO_VALUES:
            raise ConfigError(
                f"{len(names)} IO configured; allowed: at most {MAX_IO_VALUES} (what KUKA's "
                "client library holds)"
            )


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
        self._start_plant()
        self._open_link()
        self._init_session()
        self.stats: dict = self._initial_stats()
        self._init_recorders()

    def _start_plant(self) -> None:
        """The plant (MuJoCo or none: the kinematic one), the joint positions and the robot
        program's motion under the overlay."""
        o = self.options
        self.plant = None
        if o.plant == "mujoco":
            from ..drivers.mujoco_plant import MujocoPlant
            from ..model.tool import load_tool

            self.plant = MujocoPlant(self.cell, load_tool(self.cell.tool))
            self.plant.start(self.cell.home)
        self.q_ipo = np.array(self.cell.home, dtype=float)  # the robot program's [rad]
        self.q_cmd = self.q_ipo.copy()  # interpolator + the client's overlay [rad]
        self.q_meas = self.q_ipo.copy()
        self.overlay = np.zeros(self.n)  # newest applied command - ipo it answered [rad]
        self.motion: SineMotion | None = None
        if o.ipo_motion is not None:
            self.motion = self._check_motion(parse_ipo_motion(o.ipo_motion, self.n))
        self.ipo_start = self.q_ipo.copy()  # where the motion started [rad]
        self.t_motion = 0.0  # time of the motion [s]
        # ipoData.jointPosition of the recent messages, by sequence counter (overlays answer
        # one of them; older replies are late anyway)
        self.ipo_hist = np.zeros((max(256, 2 * round(self.window_s / self.period) + 8), self.n))

    def _open_link(self) -> None:
        """The IO values, the UDP socket towards the client and the message buffers."""
        o = self.options
        self.io: dict[str, IoValue] = {}
        for name in o.digital_outputs:
            self.io[name] = IoValue(name, IoType.BOOLEAN, IoDirection.OUTPUT, 0)
        for name, value in o.digital_inputs:
            self.io[name] = IoValue(name, IoType.BOOLEAN, IoDirection.INPUT, int(bool(value)))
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

    def _init_session(self) -> None:
        """The session at its start: its states, the reply judging, the client's counters."""
        o = self.options
        self.state = SessionState.IDLE if o.idle_preamble else SessionState.MONITORING_WAIT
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
        # newest on-time command: (has joint position, position, reflected counter, IO writes)
        self.pending: tuple[bool, np.ndarray, int, list[IoValue]] | None = None
        self.k_applied = 0
        self.last_reply_wall: float | None = None
        self.running = True
        self.t0 = 0.0
        # Virtual clock: the newest message delivered to the client, and the newest message
        # a reply of the client reflected (heard even when the loss injection drops it).
        self.delivered_max = -1
        self.expect_reply: int | None = None
        self.heard_max = -1

    def _initial_stats(self) -> dict:
        """What the controller saw (written with ``--stats``), all counters at zero."""
        o = self.options
        return {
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
            "idle_preamble": o.idle_preamble,
            "ipo_motion": o.ipo_motion,
            "max_overlay_rad": 0.0,
            "tracking_min_active": None,
            "io_changes": [],
            "io_refused": [],
            "judged": 0,
            "judged_answered": 0,
            "judged_active": 0,
            "judged_active_answered": 0,
            "quality_below_good_active": 0,
            "send_lag_max_us": 0.0,
            "sends_late": 0,
            "rebased": 0,
            "rebased_s": 0.0,
        }

    def _init_recorders(self) -> None:
        """The rings of the reply latency and the commanded joint range."""
        # Send-to-reply latency of the first reply to each message, wall clock [s] (a ring).
        self._reply_latency = np.zeros(REPLY_LATENCY_CAPACITY)
        self._n_reply_latency = 0
        self._sent_wall = np.zeros(REPLY_LATENCY_CAPACITY)
        self._sent_wall_seq = np.full(REPLY_LATENCY_CAPACITY, -1, dtype=np.int64)
        self._sent_active = np.zeros(REPLY_LATENCY_CAPACITY, dtype=bool)  # by sequence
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
        if self.state == SessionState.MONITORING_WAIT:
            self._event(0.0, "MONITORING_WAIT (session opened)")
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
                    self._rebase(k, now)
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
            self._send_closed(k)
        finally:
            self.sock.close()
            self._write_stats(k)  # before SIGTERM may kill again: a client may stop us now
            for s, h in old.items():
                signal.signal(s, h)
        return 0

    def _event(self, elapsed: float, text: str) -> None:
        self.stats["transitions"].append([round(elapsed, 4), text])
        if self.options.verbose:
            sys.stderr.write(f"sim-robot: {elapsed:8.3f} s  {text}\n")

    def _check_motion(self, motion: SineMotion) -> SineMotion:
        """The scripted interpolator motion, if the robot can run it from home.

        Raises:
            ConfigError: It leaves the joint's limits or exceeds its velocity limit.
        """
        j, a = motion.joint, motion.amplitude_rad
        home = self.q_ipo[j]
        if home - a < self.q_lower[j] or home + a > self.q_upper[j]:
            raise ConfigError(
                f"--ipo-motion {motion.text!r}: A{j + 1} would reach "
                f"[{np.rad2deg(home - a):.2f}, {np.rad2deg(home + a):.2f}] deg; allowed: within "
                f"[{np.rad2deg(self.q_lower[j]):.2f}, {np.rad2deg(self.q_upper[j]):.2f}] deg"
            )
        if motion.peak_velocity > self.v_max[j]:
            raise ConfigError(
                f"--ipo-motion {motion.text!r}: A{j + 1} peak velocity "
                f"{motion.peak_velocity:.3g} rad/s; allowed: at most {self.v_max[j]:.3g} rad/s"
            )
        return motion

    def _set_state(self, state: SessionState, elapsed: float, why: str = "") -> None:
        S = SessionState
        commanding = (S.COMMANDING_WAIT, S.COMMANDING_ACTIVE)
        if self.state in commanding and state not in commanding:
            # The overlay ends: the robot stops where it is commanded; the program holds there.
            self.q_ipo[:] = self.q_cmd
            self.overlay[:] = 0.0
            for name in self.options.session_off_outputs:  # the cell's configuration
                io = self.io[name]
                if io.digital:
                    io.digital = 0
                    self.stats["io_changes"].append([round(elapsed, 4), name, 0, "session ended"])
        if state == S.COMMANDING_ACTIVE:
            self.ipo_start[:] = self.q_ipo
            self.t_motion = 0.0
            self.overlay[:] = 0.0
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

    def _rebase(self, k: int, now: float) -> None:
        """Wall clock: when this process was not running for more than a period (the OS did not
        schedule it), move the schedule on instead of sending the missed slots' messages in a
        burst -- a real-time controller never sends a backlog, and a burst would be judged as
        unanswered messages the client never had the chance to answer."""
        lag = now - (self.t0 + k * self.period)
        if lag > self.period:
            self.t0 += lag
            self.stats["rebased"] += 1
            self.stats["rebased_s"] += lag

    def _deliver_due(self, now: float) -> None:
        """Send the delayed messages due at ``now`` (wall or virtual time)."""
        q = self.out_queue
        while q and q[0][0] <= now:
            _, seq, data, needs_reply = heapq.heappop(q)
            self._deliver(seq, data, needs_reply)

    def _deliver(self, seq: int, data: bytes, needs_reply: bool) -> None:
        """Send one monitoring message; note which reply the virtual clock must wait for."""
        self._sendto(data)
        if not self.virtual:
            i = seq % REPLY_LATENCY_CAPACITY
            self._sent_wall[i] = time.perf_counter()
            self._sent_wall_seq[i] = seq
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
        i = seq % REPLY_LATENCY_CAPACITY
        if not self.virtual and self._sent_wall_seq[i] == seq:  # its first reply, late or not
            self._sent_wall_seq[i] = -1
            self._reply_latency[self._n_reply_latency % REPLY_LATENCY_CAPACITY] = (
                t - self._sent_wall[i]
            )
            self._n_reply_latency += 1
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
            self.pending = (
                cmd.has_joint_position,
                cmd.joint_position.copy(),
                seq,
                list(cmd.io_values),
            )

    def _judge(self, now: float) -> None:
        """Judge the messages whose reply window has passed; update the quality."""
        while self.to_judge and self.to_judge[0][1] + self.window_s <= now:
            seq, _ = self.to_judge.popleft()
            self.sent_at.pop(seq, None)
            ok = seq in self.replied
            self.replied.discard(seq)
            self.stats["judged"] += 1
            self.stats["judged_answered"] += ok
            if self._sent_active[seq % REPLY_LATENCY_CAPACITY]:
                self.stats["judged_active"] += 1
                self.stats["judged_active_answered"] += ok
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
        o = self.options
        if o.degrade_at_s is not None:
            since = now - (0.0 if self.virtual else self.t0) - o.degrade_at_s
            if 0.0 <= since < o.degrade_s:
                self.quality = min(self.quality, Quality[o.degrade_quality])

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
        """Advance the interpolator, apply the newest on-time command (after checking it) as an
        overlay, step the plant by a period."""
        S = SessionState
        pending, self.pending = self.pending, None
        normal = self.safety == SafetyState.NORMAL
        active = self.state == S.COMMANDING_ACTIVE
        if active and normal and self.motion is not None:
            self.t_motion += self.period
            j = self.motion.joint
            self.q_ipo[j] = self.ipo_start[j] + self.motion.offset(self.t_motion)
        if pending is not None:
            has_q, q, reflected, writes = pending
            if writes:
                self._write_io(k, writes)
            ipo_then = self.ipo_hist[reflected % len(self.ipo_hist)]
            if has_q and normal and active:
                self._apply(k, q, ipo_then)
            elif has_q and normal and self.state == S.COMMANDING_WAIT:
                if np.max(np.abs(q - ipo_then)) > 1e-9 or not np.all(np.isfinite(q)):
                    self._violation(
                        k, "command differs from the interpolator position in COMMANDING_WAIT"
                    )
                else:
                    self.wait_ok += 1
        if self.state == S.COMMANDING_ACTIVE:
            if normal:  # a safety stop brakes: the commanded position stays
                np.add(self.q_ipo, self.overlay, out=self.q_cmd)
        else:
            self.q_cmd[:] = self.q_ipo
        if self.plant is not None:
            self.plant.command(self.q_cmd, self.period)
            self.plant.measured(self.q_meas)
        else:
            self.q_meas[:] = self.q_cmd

    def _apply(self, k: int, q: np.ndarray, ipo_then: np.ndarray) -> None:
        """Check the client's command ``q``, the answer to a message that reported the
        interpolator at ``ipo_then``; take its overlay (or end the session)."""
        if not np.all(np.isfinite(q)):
            self._violation(k, f"non-finite command {q.tolist()}")
            return
        overlay = q - ipo_then
        target = self.q_ipo + overlay
        dist = np.minimum(target - self.q_lower, self.q_upper - target)
        if np.any(dist < 0.0):
            j = int(np.argmin(dist))
            self._violation(
                k, f"joint A{j + 1} command {np.rad2deg(target[j]):.3f} deg beyond its limit"
            )
            return
        cycles = max(1, k - self.k_applied)
        ratio = float(np.max(np.abs(target - self.q_cmd) / (self.v_max * self.period * cycles)))
        if ratio > 1.0 + 1e-9:
            self._violation(k, f"joint step {ratio:.2f} x the velocity limit")
            return
        st = self.stats
        st["commands_applied"] += 1
        st["max_step_ratio"] = max(st["max_step_ratio"], ratio)
        st["max_overlay_rad"] = max(st["max_overlay_rad"], float(np.max(np.abs(overlay))))
        d = float(dist.min())
        if st["min_limit_distance_rad"] is None or d < st["min_limit_distance_rad"]:
            st["min_limit_distance_rad"] = d
        np.minimum(self._q_min, target, out=self._q_min)
        np.maximum(self._q_max, target, out=self._q_max)
        self.overlay[:] = overlay
        self.k_applied = k

    def _write_io(self, k: int, writes: list[IoValue]) -> None:
        """Set the outputs a reply writes (while commanding); refuse the others (counted)."""
        S = SessionState
        commanding = self.state in (S.COMMANDING_WAIT, S.COMMANDING_ACTIVE)
        for w in writes:
            io = self.io.get(w.name)
            why = ""
            if not commanding:
                why = f"written in {self.state.name} (outputs are written while commanding)"
            elif io is None:
                why = "unknown IO"
            elif io.direction != IoDirection.OUTPUT:
                why = "an input"
            elif w.type != io.type or w.digital not in (0, 1):
                why = f"type {w.type} value {w.digital} (a BOOLEAN output takes 0 or 1)"
            if why:
                refused = self.stats["io_refused"]
                if len(refused) < 100:
                    refused.append([round(k * self.period, 4), w.name, why])
                continue
            assert io is not None
            if io.digital != w.digital:
                io.digital = w.digital
                self.stats["io_changes"].append([round(k * self.period, 4), w.name, w.digital])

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
            self.stats["quality_below_good_active"] += q < Quality.GOOD
        if self.state == S.IDLE:
            if k >= o.idle_preamble:
                self._reset_quality()
                self._set_state(S.MONITORING_WAIT, elapsed, "session opened")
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
                if self.low_quality_cycles > o.quality_grace:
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
        m.has_commanded_joint_position = self.version == "1.15"  # 1.x only
        m.commanded_joint_position[:] = self.q_cmd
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
        self.ipo_hist[k % len(self.ipo_hist)] = self.q_ipo
        m.client_command_mode = ClientCommandMode.POSITION
        m.overlay_type = OverlayType.JOINT
        m.tracking_performance = self._tracking_performance()
        m.io_values[:] = self.io.values()
        data = encode_monitoring(m, self.version)
        self.stats["messages"] += 1
        if not self.virtual:  # the reply window opens when the message leaves, not before
            now = time.perf_counter()  # building and encoding it
            # how late the message leaves its slot t0 + k period (the controller's own lag)
            lag = now - self.t0 - k * self.period
            st = self.stats
            st["send_lag_max_us"] = max(st["send_lag_max_us"], lag * 1e6)
            st["sends_late"] += lag > 0.5 * self.period
        self._sent_active[k % REPLY_LATENCY_CAPACITY] = self.state == SessionState.COMMANDING_ACTIVE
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

    def _tracking_performance(self) -> float:
        """Our heuristic (module docstring): 0 unless COMMANDING_ACTIVE, 1 tracking exactly."""
        if self.state != SessionState.COMMANDING_ACTIVE:
            return 0.0
        lag = float(np.max(np.abs(self.q_cmd - self.q_meas) / (self.v_max * self.period)))
        tp = 1.0 / (1.0 + lag)
        tmin = self.stats["tracking_min_active"]
        self.stats["tracking_min_active"] = tp if tmin is None else min(tmin, tp)
        return tp

    def _send_closed(self, k: int) -> None:
        """The last message: IDLE, the session is closed (needs no reply)."""
        m = self.msg
        m.sequence_counter = k & 0xFFFFFFFF
        state = m.session_state
        m.session_state = SessionState.IDLE
        m.tracking_performance = 0.0
        data = encode_monitoring(m, self.version)
        m.session_state = state
        self._sendto(data)
        self.stats["messages"] += 1
        self._event(k * self.period, "IDLE (session closed)")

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
        st["q_final"] = self.q_cmd.tolist()  # the commanded position at the end
        st["q_ipo_final"] = self.q_ipo.tolist()
        st["q_meas_final"] = self.q_meas.tolist()
        st["io_final"] = {name: io.digital for name, io in self.io.items()}
        n = min(self._n_reply_latency, REPLY_LATENCY_CAPACITY)
        lat = self._reply_latency[:n] * 1e6
        st["reply_latency_us"] = {
            "n": n,
            "median": float(np.median(lat)) if n else None,
            "p99": float(np.percentile(lat, 99)) if n else None,
            "max": float(lat.max()) if n else None,
        }
        if self.options.stats:
            Path(self.options.stats).write_text(json.dumps(st, indent=1))
