"""The FRI client driver: usoctl answers a KUKA Sunrise controller's monitoring messages.

Event driven by the robot: :meth:`FriDriver.measured` blocks until the next monitoring message
that needs an answer, the control loop computes the next command, :meth:`FriDriver.command`
sends it as the reply to that message. Before anything leaves, the target is checked (finite,
inside the joint limits minus margin, step within the velocity limit times the FRI cycle); a
refused target is replaced by the hold position and a :class:`DriverFault` is raised, so that
the loop's supervisor ends the run in its safe state. Nothing is clamped silently.

The session may start either way a controller starts it: with IDLE messages before
MONITORING_WAIT, or (as on a cell) directly with MONITORING_WAIT; IDLE is never answered. The
targets are absolute joint positions over the robot program's position hold: commanding starts
from ``ipoData.jointPosition`` when the session goes active, and an interpolator that moves
under the overlay is refused (the plan assumes the robot goes where it is commanded). Digital
outputs set with :meth:`FriDriver.set_digital_output` ride on every following joint command
(``writeIORequest``); :meth:`FriDriver.digital_inputs` reads the newest ``readIORequest``.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import numpy as np

from ...errors import ConfigError, DriverFault
from ...model.joint_limits import JointLimits
from ...realtime import RealtimeGrant, request_realtime
from ..base import LinkStatus, ReplyTiming, RobotDriver
from .messages import (
    MAX_IO_VALUES,
    CommandEncoder,
    FriIdentifierError,
    IoDirection,
    IoType,
    IoValue,
    MonitoringMessage,
    Quality,
    SafetyState,
    SessionState,
    check_io_name,
    check_version,
    decode_monitoring,
    encode_write_io,
)
from .wire import FriDecodeError

_RECV_BYTES = 2048  # > 1500, so that an oversized datagram is seen as such
_LATENCY_CAPACITY = 1 << 18  # reply latencies kept (a ring) [cycles]
#: How far ``ipoData.jointPosition`` may move from where the session went active [rad]: the
#: targets are absolute, over a position hold of the robot program.
IPO_HOLD_TOLERANCE_RAD = 1e-4


class FriDriver(RobotDriver):
    """KUKA LBR Med over FRI (UDP): the robot controller sends, we answer.

    Args:
        limits: Joint limits (margined positions, scaled velocities) every target is checked
            against before it is sent.
        host: Local address to bind [IPv4] (``0.0.0.0``: all interfaces).
        port: Local UDP port (30200 is KUKA's default; 0 picks a free port, see :attr:`port`).
        version: FRI version the controller speaks, "1.15" or "2.5".
        controller_host: Accept messages only from this IPv4 address (``None``: latch onto the
            first sender of a valid monitoring message).
        start_timeout_s: Longest wait in :meth:`start` for COMMANDING_ACTIVE [s].
        receive_timeout_ms: Longest wait for a monitoring message while commanding [ms].
        stop_hold_s: How long :meth:`stop` keeps answering with the hold position [s].
        n_joints: Joints of the robot.
        rt_priority: SCHED_FIFO priority asked for the calling thread from :meth:`start` to
            :meth:`stop` (0: do not ask). When the OS refuses, :attr:`events` says so and the
            driver runs at normal priority.
    """

    name = "fri"
    networked = True
    link: LinkStatus

    def __init__(
        self,
        limits: JointLimits,
        host: str = "0.0.0.0",
        port: int = 30200,
        version: str = "2.5",
        controller_host: str | None = None,
        start_timeout_s: float = 10.0,
        receive_timeout_ms: float = 100.0,
        stop_hold_s: float = 0.5,
        n_joints: int = 7,
        rt_priority: int = 0,
    ):
        self.limits = limits
        self.version = check_version(version)
        self.controller_host = controller_host
        self.start_timeout_s = float(start_timeout_s)
        self.receive_timeout_ms = float(receive_timeout_ms)
        self.stop_hold_s = float(stop_hold_s)
        self.n_joints = n_joints
        self.rt_priority = int(rt_priority)
        self._grant: RealtimeGrant | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            raise DriverFault(f"cannot bind UDP {host}:{port}: {e}") from e
        self.host, self.port = self._sock.getsockname()[:2]
        self._buf = bytearray(_RECV_BYTES)
        self._view = memoryview(self._buf)
        self._msg = MonitoringMessage(n_joints)
        self._scratch = MonitoringMessage(n_joints)
        self._encoder = CommandEncoder(n_joints)
        self._peer: tuple[str, int] | None = None
        self._seq = 0  # our own sequence counter
        self._last_rx_seq: int | None = None
        self._rx_count = 0  # valid new messages (for receiveMultiplier)
        self._pending = False  # the last received message awaits a reply
        self._pending_seq = 0
        self._t_rx_ns = 0
        self._q_hold = np.zeros(n_joints)  # last target sent (the hold position) [rad]
        self._ipo_start = np.zeros(n_joints)  # ipoData.jointPosition when it went active [rad]
        self._outputs: dict[str, bool] = {}  # digital outputs set, sent with every command
        self._io_bytes = b""  # their writeIORequest fields
        self._q_meas = np.zeros(n_joints)
        self._ext_torque = np.zeros(n_joints)
        self._has_ext_torque = False
        self._commanding = False
        self._closed = False
        #: The controller's view of the session, updated with every measurement.
        self.link = LinkStatus()
        self._period_s = 0.0  # sendPeriod x receiveMultiplier [s]
        self._multiplier = 1
        self._latency_ns = np.zeros(_LATENCY_CAPACITY, dtype=np.int64)
        self._n_latency = 0
        self.counts = {
            "messages": 0,
            "replies": 0,
            "missed": 0,
            "late": 0,
            "lost": 0,
            "duplicate": 0,
            "out_of_order": 0,
            "garbage": 0,
            "wrong_identifier": 0,
            "foreign": 0,
            "refused": 0,
        }
        #: What happened, for the run log: (monotonic time [s], text).
        self.events: list[tuple[float, str]] = []
        self.last_decode_error = ""

    # -- public interface --------------------------------------------------------------------

    def monitor(self, cycles: int, work: Callable[[], None]) -> ReplyTiming:
        """Answer ``cycles`` messages, calling ``work()`` before each answer, moving nothing.

        The timing preflight: each answer is what the protocol asks in its session state (a
        header while monitoring, the interpolator position in COMMANDING_WAIT, in
        COMMANDING_ACTIVE the hold position: the interpolator position when the session went
        active), sent after ``work()`` (a rehearsed control tick), so that the measured reply
        latency is the one the cut will have. IDLE messages are not answered nor counted.

        Args:
            cycles: Messages to answer.
            work: Called before each answer.

        Returns:
            The reply latencies and the qualities the controller reported.

        Raises:
            DriverFault: no message for ``start_timeout_s``.
        """
        self._ensure_realtime()
        first = self._n_latency
        state: int | None = None
        lowest = lowest_after_good = None
        answered = 0
        while answered < cycles:
            if not self._receive(self.start_timeout_s, drain=True):
                raise self._silent(state)
            msg = self._msg
            state = self._note_state(state)
            if not self._needs_reply() or state == SessionState.IDLE:
                continue
            quality = msg.quality
            lowest = quality if lowest is None else min(lowest, quality)
            if lowest_after_good is not None:
                lowest_after_good = min(lowest_after_good, quality)
            elif quality >= Quality.GOOD:
                lowest_after_good = quality
            work()
            if state == SessionState.COMMANDING_ACTIVE:
                if not self._commanding:
                    self._q_hold[:] = self._ipo_position(msg)
                    self._ipo_start[:] = self._q_hold
                    self._commanding = True
                self._send_joint(self._q_hold)
            else:  # (again) not active: the hold position is taken anew when it is
                self._commanding = False
                self._answer_by_state()
            answered += 1
        idx = np.arange(first, self._n_latency) % _LATENCY_CAPACITY
        worst = lowest_after_good if lowest_after_good is not None else lowest
        return ReplyTiming(
            period_s=self._period_s,
            latency_ns=self._latency_ns[idx].copy(),
            quality_min=Quality(worst if worst is not None else Quality.POOR).name,
            quality_last=Quality(self._msg.quality).name,
            session_state=SessionState(self._msg.session_state).name,
            notes=tuple(self._grant.notes) if self._grant is not None else (),
        )

    def start(self, q0: np.ndarray) -> np.ndarray:
        """Follow the session to COMMANDING_ACTIVE and return ``ipoData.jointPosition`` [rad].

        Answers every message meanwhile as the protocol asks (nothing in IDLE, header only while
        monitoring, the interpolator position in COMMANDING_WAIT). ``q0`` is not commanded: the
        robot is where it is, and commanding starts from its interpolator position.

        Raises:
            DriverFault: COMMANDING_ACTIVE not reached within ``start_timeout_s``.
        """
        self._ensure_realtime()
        deadline = time.perf_counter() + self.start_timeout_s
        state = None
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0 or not self._receive(remaining, drain=True):
                raise self._silent(state, "COMMANDING_ACTIVE not reached")
            msg = self._msg
            state = self._note_state(state)
            if not self._needs_reply():
                continue
            if state == SessionState.COMMANDING_ACTIVE:
                self._q_hold[:] = self._ipo_position(msg)
                self._ipo_start[:] = self._q_hold
                self._q_meas[:] = self._measured_position(msg)
                self._commanding = True
                self._note_link(True)
                self._pending = True
                return self._q_hold.copy()
            self._answer_by_state()

    def wait_for_cycle(self, timeout_s: float | None = None) -> float:
        """The controller's FRI cycle, ``sendPeriod x receiveMultiplier`` [s].

        Waits for the first monitoring message that tells its ``sendPeriod`` (answering the
        messages meanwhile as their session state asks, except COMMANDING_ACTIVE, which is
        :meth:`start`'s), so that the control tick can be chosen before the cut is built.

        Args:
            timeout_s: Longest wait [s] (``None``: ``start_timeout_s``).

        Raises:
            DriverFault: No message telling the send period in time (the socket is closed).
        """
        if self._period_s > 0.0:
            return self._period_s
        wait = self.start_timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.perf_counter() + wait
        state = None
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0 or not self._receive(remaining, drain=True):
                raise self._silent(state, "no message with a sendPeriod", wait)
            state = self._note_state(state)
            if self._needs_reply() and state != SessionState.COMMANDING_ACTIVE:
                self._answer_by_state()
            if self._period_s > 0.0:
                return self._period_s

    def set_digital_output(self, name: str, value: bool) -> None:
        """Set the controller's boolean output ``name`` with the following joint commands.

        The value rides on every joint command from now on (``commandData.writeIORequest``,
        COMMANDING_WAIT and COMMANDING_ACTIVE; a monitoring reply is a header only); the
        controller reports the output in its next messages (:meth:`digital_outputs`).

        Args:
            name: ``"IOGroupName.IOName"``, a BOOLEAN output the controller reports.
            value: The output's value.

        Raises:
            ConfigError: ``name`` is not an IO name, or more than 10 outputs would be set.
            DriverFault: The controller has not reported ``name`` as a boolean output (or has
                sent no message yet).
        """
        check_io_name(name, "digital output")
        if not self.counts["messages"]:
            raise DriverFault(
                f"digital output {name!r}: no monitoring message yet, the controller's IO are "
                "unknown"
            )
        outputs = {
            io.name
            for io in self._msg.io_values
            if io.direction == IoDirection.OUTPUT and io.type == IoType.BOOLEAN
        }
        if name not in outputs:
            allowed = ", ".join(sorted(outputs)) or "none"
            raise DriverFault(
                f"digital output {name!r} is not a boolean output the controller reports; "
                f"allowed: {allowed}"
            )
        if name not in self._outputs and len(self._outputs) >= MAX_IO_VALUES:
            raise ConfigError(
                f"digital output {name!r}: at most {MAX_IO_VALUES} outputs can be set over FRI"
            )
        self._outputs[name] = bool(value)
        self._io_bytes = encode_write_io(
            IoValue(n, IoType.BOOLEAN, IoDirection.OUTPUT, int(v)) for n, v in self._outputs.items()
        )
        self._event(f"digital output {name} = {bool(value)}")

    def digital_inputs(self) -> dict:
        """The controller's inputs in its newest message: ``{name: value}`` (BOOLEAN: bool,
        DIGITAL: int, ANALOG: float); empty before the first message."""
        return self._io_dict(IoDirection.INPUT)

    def digital_outputs(self) -> dict:
        """The controller's outputs as its newest message reports them: ``{name: value}``."""
        return self._io_dict(IoDirection.OUTPUT)

    def command(self, q_cmd: np.ndarray, dt: float) -> None:
        """Send ``q_cmd`` (n,) [rad] as the reply to the last monitoring message.

        Raises:
            DriverFault: No message to answer, or the target is refused (a safety state other
                than NORMAL or a POOR quality in the message answered, NaN, beyond the joint
                limits minus margin, a step above v_max times the FRI cycle, or ``dt`` not the
                FRI cycle); the hold position is sent instead.
        """
        if not self._pending:
            raise DriverFault("no monitoring message to answer (session not commanding)")
        why = self._refuse(q_cmd, dt)
        if why:
            self.counts["refused"] += 1
            self._send_joint(self._q_hold)
            self._event(f"refused command: {why}; holding")
            raise DriverFault(f"refused command: {why}; holding the last position")
        self._send_joint(q_cmd)
        self._q_hold[:] = q_cmd

    def measured(self, out: np.ndarray) -> np.ndarray:
        """Block until the next monitoring message to answer; fill ``out`` (n,) [rad].

        Raises:
            DriverFault: No message for ``receive_timeout_ms``; the session left
                COMMANDING_ACTIVE; a message without ``measuredJointPosition``, an
                interpolator that moved from its hold (``ipoData.jointPosition``) (the hold
                position is sent first). A quality below GOOD or a safety state other than
                NORMAL is not raised here: :attr:`link` reports it to the supervisor, which
                reacts before the next command (:meth:`command` refuses a POOR quality or a
                safety stop).
        """
        timeout = self.receive_timeout_ms * 1e-3
        while True:
            if not self._receive(timeout, drain=True):
                self._commanding = self.link.commanding = False
                self._event(f"no message for {self.receive_timeout_ms:g} ms")
                raise DriverFault(f"no message for {self.receive_timeout_ms:g} ms from the robot")
            msg = self._msg
            if self._needs_reply():
                break
            out[:] = msg.measured_joint_position  # an intermediate message (receiveMultiplier)
        state = msg.session_state
        if state == SessionState.COMMANDING_ACTIVE and not msg.has_measured_joint_position:
            self._pending = True
            self._send_joint(self._q_hold)
            text = "monitoring message without monitorData.measuredJointPosition: holding"
            self._event(text)
            raise DriverFault(text)
        self._note_link(state == SessionState.COMMANDING_ACTIVE)
        self._q_meas[:] = msg.measured_joint_position
        self._has_ext_torque = msg.has_external_torque
        if msg.has_external_torque:
            self._ext_torque[:] = msg.external_torque
        out[:] = msg.measured_joint_position
        if state != SessionState.COMMANDING_ACTIVE:
            self._commanding = False
            self._answer_by_state()
            text = f"the controller left COMMANDING_ACTIVE: session {SessionState(state).name}"
            self._event(text)
            raise DriverFault(text)
        self._pending = True
        if msg.has_ipo_joint_position:
            moved = np.abs(msg.ipo_joint_position - self._ipo_start)
            if moved.max() > IPO_HOLD_TOLERANCE_RAD:
                j = int(np.argmax(moved))
                self._send_joint(self._q_hold)
                text = (
                    f"ipoData.jointPosition A{j + 1} moved {np.rad2deg(moved[j]):.4f} deg "
                    "since the session went active; allowed: a position hold (at most "
                    f"{np.rad2deg(IPO_HOLD_TOLERANCE_RAD):.4f} deg): holding"
                )
                self._event(text)
                raise DriverFault(text)
        # Quality and safety state are the supervisor's to react to (a FAIR quality still
        # takes a retract); :meth:`command` refuses what the controller would not take.
        return out

    def external_torque(self, out: np.ndarray) -> bool:
        """Fill ``out`` (n,) with ``monitorData.externalTorque`` [Nm]; False if not reported."""
        if not self._has_ext_torque:
            return False
        out[:] = self._ext_torque
        return True

    @property
    def last_receive_ns(self) -> int:  # type: ignore[override]
        return self._t_rx_ns

    def event_texts(self) -> list[str]:
        return [text for _, text in self.events]

    def stop(self) -> None:
        """Answer with the hold position until the controller leaves COMMANDING_ACTIVE or
        ``stop_hold_s`` passed, then close the socket."""
        if self._closed:
            return
        try:
            if self._pending:
                self._send_joint(self._q_hold)
            deadline = time.perf_counter() + self.stop_hold_s
            while self._commanding:
                remaining = deadline - time.perf_counter()
                if remaining <= 0 or not self._receive(remaining):
                    break
                msg = self._msg
                if not self._needs_reply():
                    continue
                if msg.session_state == SessionState.COMMANDING_ACTIVE:
                    self._pending = True
                    self._send_joint(self._q_hold)
                else:
                    self._answer_by_state()
                    self._event(f"session {SessionState(msg.session_state).name} after stop")
                    break
        except (OSError, DriverFault):
            pass
        finally:
            self._close()

    def timing(self) -> dict:
        """Reply latency (receive to send) median / p99 / max [us] and packet counts."""
        n = min(self._n_latency, _LATENCY_CAPACITY)
        lat = self._latency_ns[:n] * 1e-3
        period_us = self._period_s * 1e6
        out = {
            "period_ms": self._period_s * 1e3,
            "latency_us": {
                "median": float(np.median(lat)) if n else None,
                "p99": float(np.percentile(lat, 99)) if n else None,
                "max": float(lat.max()) if n else None,
            },
            "within_period_pct": float(np.mean(lat <= period_us) * 100)
            if n and period_us
            else None,
        }
        out.update(self.counts)
        return out

    # -- internals ---------------------------------------------------------------------------

    def _event(self, text: str) -> None:
        self.events.append((time.monotonic(), text))

    def _ensure_realtime(self) -> None:
        """Ask for the real-time priority once (monitor or start, whichever comes first)."""
        if self.rt_priority and self._grant is None:
            self._grant = request_realtime(self.rt_priority)
            for note in self._grant.notes:
                self._event(note)

    def _silent(
        self, state: int | None, what: str = "no message", wait_s: float | None = None
    ) -> DriverFault:
        """The fault for a controller that sent nothing usable in time (socket closed)."""
        why = f"; last decode error: {self.last_decode_error}" if self.last_decode_error else ""
        seen = f"last state {SessionState(state).name}" if state is not None else "no message"
        wait = self.start_timeout_s if wait_s is None else wait_s
        self._close()
        return DriverFault(
            f"FRI session: {what} within {wait:g} s "
            f"({seen}, {self.counts['messages']} messages){why}"
        )

    def _io_dict(self, direction: int) -> dict:
        out: dict = {}
        for io in self._msg.io_values if self.counts["messages"] else ():
            if io.direction != direction:
                continue
            if io.type == IoType.BOOLEAN:
                out[io.name] = bool(io.digital)
            elif io.type == IoType.DIGITAL:
                out[io.name] = int(io.digital or 0)
            else:
                out[io.name] = io.analog
        return out

    def _note_link(self, commanding: bool) -> None:
        """Copy the current message's quality, safety state and the packet counts to
        :attr:`link` (no allocation: the supervisor reads it every tick)."""
        link, msg, counts = self.link, self._msg, self.counts
        link.quality = msg.quality
        link.safety_state = msg.safety_state
        link.lost = counts["lost"]
        link.missed = counts["missed"]
        link.commanding = commanding

    def _note_state(self, state: int | None) -> int:
        """The current message's session state, noted as an event when it changed."""
        msg = self._msg
        if msg.session_state != state:
            self._event(
                f"session {SessionState(msg.session_state).name}, "
                f"quality {Quality(msg.quality).name}"
            )
        return msg.session_state

    @staticmethod
    def _ipo_position(msg: MonitoringMessage) -> np.ndarray:
        """The interpolator position (the measured one if the controller does not send it).

        Raises:
            DriverFault: The message has neither: there is no position to hold.
        """
        if msg.has_ipo_joint_position:
            return msg.ipo_joint_position
        return FriDriver._measured_position(msg)

    @staticmethod
    def _measured_position(msg: MonitoringMessage) -> np.ndarray:
        """``monitorData.measuredJointPosition``.

        Raises:
            DriverFault: The message has none.
        """
        if not msg.has_measured_joint_position:
            raise DriverFault(
                f"monitoring message in {SessionState(msg.session_state).name} has neither "
                "ipoData.jointPosition nor monitorData.measuredJointPosition: no position to "
                "command"
            )
        return msg.measured_joint_position

    def _close(self) -> None:
        if self._grant is not None:
            self._grant.restore()
            self._grant = None
        if not self._closed:
            self._closed = True
            self._pending = False
            self._commanding = False
            self.link.commanding = False
            self._sock.close()

    def _refuse(self, q: np.ndarray, dt: float) -> str:
        """Why ``q`` must not be sent ("" if it may)."""
        link = self.link
        if link.safety_state != SafetyState.NORMAL:
            return f"safety state {SafetyState(link.safety_state).name}"
        if link.quality < Quality.FAIR:
            return f"connection quality {Quality(link.quality).name} (at least FAIR to command)"
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            return f"target of shape {q.shape}, expected ({self.n_joints},)"
        if not np.all(np.isfinite(q)):
            return f"non-finite target {q.tolist()}"
        lim = self.limits
        if np.any(q < lim.lower - 1e-12) or np.any(q > lim.upper + 1e-12):
            j = int(np.argmax(np.maximum(lim.lower - q, q - lim.upper)))
            return (
                f"joint A{j + 1} target {np.rad2deg(q[j]):.3f} deg outside "
                f"[{np.rad2deg(lim.lower[j]):.3f}, {np.rad2deg(lim.upper[j]):.3f}] deg "
                "(limits minus margin)"
            )
        if self._period_s > 0 and abs(dt - self._period_s) > 1e-6:
            return (
                f"controller tick {dt * 1e3:g} ms differs from the FRI cycle "
                f"{self._period_s * 1e3:g} ms (sendPeriod x receiveMultiplier)"
            )
        step = np.abs(q - self._q_hold)
        allowed = lim.v_max * self._period_s * (1.0 + 1e-9) + 1e-12
        if np.any(step > allowed):
            j = int(np.argmax(step - allowed))
            return (
                f"joint A{j + 1} step {np.rad2deg(step[j]):.4f} deg exceeds "
                f"{np.rad2deg(allowed[j]):.4f} deg (v_max x {self._period_s * 1e3:g} ms)"
            )
        return ""

    def _needs_reply(self) -> bool:
        """Whether the message just received is one we answer (every receiveMultiplier-th)."""
        return (self._rx_count - 1) % self._multiplier == 0

    def _answer_by_state(self) -> None:
        """Answer the current message as its session state asks (not for COMMANDING_ACTIVE)."""
        msg = self._msg
        state = msg.session_state
        if state == SessionState.IDLE:
            self._pending = False
            return
        if state == SessionState.COMMANDING_WAIT:
            self._q_hold[:] = self._ipo_position(msg)
            self._pending = True
            self._send_joint(self._q_hold)
            return
        self._send(self._encoder.header_only(self._seq, msg.sequence_counter))

    def _send_joint(self, q: np.ndarray) -> None:
        self._send(self._encoder.joint_position(self._seq, self._pending_seq, q, self._io_bytes))

    def _send(self, data: bytes) -> None:
        if self._peer is None:  # only answers are sent: a message came from the peer first
            raise DriverFault("no controller to answer: no monitoring message received yet")
        try:
            self._sock.sendto(data, self._peer)
        except OSError as e:
            self._pending = False
            raise DriverFault(f"cannot send to the robot {self._peer}: {e}") from e
        t = time.perf_counter_ns()
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._pending = False
        self.counts["replies"] += 1
        lat = t - self._t_rx_ns
        self._latency_ns[self._n_latency % _LATENCY_CAPACITY] = lat
        self._n_latency += 1
        if self._period_s and lat > self._period_s * 1e9:
            self.counts["late"] += 1

    def _receive(self, timeout_s: float, drain: bool = False) -> bool:
        """Wait for the next valid, new monitoring message from the controller (in ``_msg``).

        With ``drain``, a message that is already superseded by a newer one waiting in the
        socket is skipped (counted as missed): we always answer the newest.

        Returns:
            False on timeout.
        """
        sock = self._sock
        deadline = time.perf_counter() + timeout_s
        got = False
        while True:
            if got:
                # Something newer already queued? Then the current one is stale.
                try:
                    sock.settimeout(0.0)  # a timeout-mode socket would poll before MSG_DONTWAIT
                    n, addr = sock.recvfrom_into(self._buf, _RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    return True
                except OSError:
                    return True
                t_rx = time.perf_counter_ns()
            else:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    return False
                try:
                    sock.settimeout(remaining)
                    n, addr = sock.recvfrom_into(self._buf, _RECV_BYTES)
                except TimeoutError:
                    return False
                except OSError as e:
                    if self._closed:
                        return False
                    self._event(f"receive error: {e}")
                    continue
                t_rx = time.perf_counter_ns()
            if self._accept(n, addr, t_rx, superseding=got):
                got = True
                if not drain:
                    return True

    def _accept(self, n: int, addr, t_rx: int, superseding: bool) -> bool:
        """Decode and classify one datagram; True if it is the new current message.

        The datagram is decoded into a scratch message that replaces the current one only when
        it is accepted, so that garbage never clobbers the message being answered.
        """
        counts = self.counts
        msg = self._scratch
        try:
            decode_monitoring(self._view[:n], msg, self.version)
        except FriIdentifierError as e:
            counts["wrong_identifier"] += 1
            self.last_decode_error = str(e)
            return False
        except FriDecodeError as e:
            counts["garbage"] += 1
            self.last_decode_error = str(e)
            return False
        if (self._peer is not None and addr != self._peer) or (
            self.controller_host is not None and addr[0] != self.controller_host
        ):
            counts["foreign"] += 1  # a valid message, but not from our controller
            return False
        seq = msg.sequence_counter
        if self._last_rx_seq is not None:
            diff = (seq - self._last_rx_seq) & 0xFFFFFFFF
            if diff == 0:
                counts["duplicate"] += 1
                return False
            if diff >= 1 << 31:
                counts["out_of_order"] += 1
                return False
            counts["lost"] += diff - 1
        if self._peer is None:
            self._peer = addr
            self._event(f"controller at {addr[0]}:{addr[1]}")
        if superseding:
            counts["missed"] += 1
        self._scratch, self._msg = self._msg, msg
        self._last_rx_seq = seq
        counts["messages"] += 1
        self._rx_count += 1
        if msg.send_period_ms:
            self._multiplier = msg.receive_multiplier or 1
            self._period_s = msg.send_period_ms * self._multiplier * 1e-3
        self._pending = False
        self._pending_seq = seq
        self._t_rx_ns = t_rx
        return True
