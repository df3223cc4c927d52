"""An FRI client with the semantics of KUKA's client SDK, to test ``usoctl sim-robot`` against.

Written from the SDK's documented behaviour (not from its code): each cycle the client
receives a monitoring message and, by session state, answers with a header only (MONITORING_WAIT
and _READY), the interpolator position ``ipoData.jointPosition`` (COMMANDING_WAIT), or in
COMMANDING_ACTIVE the interpolator position plus an offset -- here the SDK joint sine overlay
example's: one joint, ``amplitude sin(phase)``, the phase advancing by
``2 pi sendPeriod / period`` per answered message. IDLE is "the session is closed": the client
stops, as the SDK example application does. It keeps figures of what it saw, so that a test can
say whether the robot stayed within the overlay of its interpolator (no drift) and whether the
session held.
"""

from __future__ import annotations

import math
import socket
from dataclasses import dataclass, field

import numpy as np

from ..drivers.fri.messages import (
    CommandEncoder,
    MonitoringMessage,
    SessionState,
    check_version,
    decode_monitoring,
)
from ..drivers.fri.wire import FriDecodeError


@dataclass
class OverlayReport:
    """What :class:`SdkOverlayClient` saw.

    Attributes:
        messages: Valid monitoring messages received.
        decode_errors: Datagrams that did not decode.
        replies: Messages answered.
        commanded: Messages answered in COMMANDING_ACTIVE (with ipo + offset).
        active_s: Controller time spent in COMMANDING_ACTIVE (commanded x cycle) [s].
        drops: Times the session fell back from COMMANDING_ACTIVE (not counting its close).
        transitions: The session states seen, in order.
        max_deviation_rad: (n,) largest |measured - ipo| per joint in COMMANDING_ACTIVE [rad].
        max_commanded_deviation_rad: (n,) largest |commandedJointPosition - ipo| (1.15) [rad].
        ipo_min, ipo_max: (n,) range of the interpolator position while active [rad].
        ended: Why :meth:`SdkOverlayClient.run` returned: "idle", "timeout" or "limit".
    """

    messages: int = 0
    decode_errors: int = 0
    replies: int = 0
    commanded: int = 0
    active_s: float = 0.0
    drops: int = 0
    transitions: list[str] = field(default_factory=list)
    max_deviation_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    max_commanded_deviation_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ipo_min: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ipo_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ended: str = ""


class SdkOverlayClient:
    """A joint sine overlay client with KUKA's client SDK semantics (module docstring).

    Args:
        joint: Joint of the overlay (0 for A1).
        amplitude_rad: Amplitude of the offset [rad].
        period_s: Period of the offset's sine [s].
        version: FRI version the controller speaks, "1.15" or "2.5".
        host: Local address to bind.
        port: Local UDP port (0: a free one, see :attr:`port`).
        n_joints: Joints of the robot.
    """

    def __init__(
        self,
        joint: int = 3,
        amplitude_rad: float = 0.04,
        period_s: float = 1.0,
        version: str = "2.5",
        host: str = "127.0.0.1",
        port: int = 0,
        n_joints: int = 7,
    ):
        self.joint = joint
        self.amplitude_rad = float(amplitude_rad)
        self.period_s = float(period_s)
        self.version = check_version(version)
        self.n = n_joints
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self.host, self.port = self._sock.getsockname()[:2]
        self._buf = bytearray(2048)
        self._msg = MonitoringMessage(n_joints)
        self._encoder = CommandEncoder(n_joints)
        self._q = np.zeros(n_joints)
        self.report = OverlayReport(
            max_deviation_rad=np.zeros(n_joints),
            max_commanded_deviation_rad=np.zeros(n_joints),
            ipo_min=np.full(n_joints, np.inf),
            ipo_max=np.full(n_joints, -np.inf),
        )

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()

    def __enter__(self) -> SdkOverlayClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def run(self, timeout_s: float = 5.0, max_messages: int | None = None) -> OverlayReport:
        """Answer the controller until it closes the session (IDLE), is silent for
        ``timeout_s`` [s] (wall), or ``max_messages`` were received.

        Returns:
            :attr:`report`.
        """
        r = self.report
        msg = self._msg
        sock = self._sock
        sock.settimeout(timeout_s)
        seq = 0
        rx = 0
        state: int | None = None
        phase = 0.0
        dev = r.max_deviation_rad
        cdev = r.max_commanded_deviation_rad
        scratch = np.zeros(self.n)
        while max_messages is None or r.messages < max_messages:
            try:
                n, addr = sock.recvfrom_into(self._buf)
            except TimeoutError:
                r.ended = "timeout"
                return r
            try:
                decode_monitoring(memoryview(self._buf)[:n], msg, self.version)
            except FriDecodeError:
                r.decode_errors += 1
                continue
            r.messages += 1
            rx += 1
            if msg.session_state != state:  # onStateChange
                if state == SessionState.COMMANDING_ACTIVE and msg.session_state:
                    r.drops += 1  # fell back (IDLE: closed)
                state = msg.session_state
                r.transitions.append(SessionState(state).name)
                phase = 0.0
            if state == SessionState.IDLE:
                r.ended = "idle"  # the session is closed: the SDK example's application ends
                return r
            multiplier = msg.receive_multiplier or 1
            if (rx - 1) % multiplier:
                continue
            if state == SessionState.COMMANDING_ACTIVE:  # command(): ipo + offset
                ipo = msg.ipo_joint_position
                np.subtract(msg.measured_joint_position, ipo, out=scratch)
                np.maximum(dev, np.abs(scratch, out=scratch), out=dev)
                if msg.has_commanded_joint_position:
                    np.subtract(msg.commanded_joint_position, ipo, out=scratch)
                    np.maximum(cdev, np.abs(scratch, out=scratch), out=cdev)
                np.minimum(r.ipo_min, ipo, out=r.ipo_min)
                np.maximum(r.ipo_max, ipo, out=r.ipo_max)
                cycle = msg.send_period_ms * 1e-3 * multiplier
                self._q[:] = ipo
                self._q[self.joint] += self.amplitude_rad * math.sin(phase)
                phase += 2.0 * math.pi * cycle / self.period_s
                data = self._encoder.joint_position(seq, msg.sequence_counter, self._q)
                r.commanded += 1
                r.active_s += cycle
            elif state == SessionState.COMMANDING_WAIT:  # waitForCommand(): ipo
                data = self._encoder.joint_position(
                    seq, msg.sequence_counter, msg.ipo_joint_position
                )
            else:  # monitor(): the header only
                data = self._encoder.header_only(seq, msg.sequence_counter)
            sock.sendto(data, addr)
            seq = (seq + 1) & 0xFFFFFFFF
            r.replies += 1
        r.ended = "limit"
        return r
