"""OpenIGTLink link of a run: the blade tip and a status out, pause/resume/abort in.

An :class:`IgtlStreamer` listens on a TCP port (OpenIGTLink's default is 18944) from its own
thread. Every ``1 / rate_hz`` seconds it samples the latest tick row (:class:`~.handover.
LatestRow`, written by the control loop without waiting) and, when the row is new, sends every
connected client:

- ``TRANSFORM`` :data:`TIP_DEVICE`: the measured blade tip pose in the robot base frame
  (translation [mm], the tip axes as the rotation columns);
- ``TRANSFORM`` :data:`TIP_IMAGE_DEVICE` (with a registration): the same pose in the image
  frame (LPS [mm]): :math:`{}^{I}T_{tip} = ({}^{B}T_{I})^{-1}\\,{}^{B}T_{tip}`;
- ``STRING`` :data:`STATUS_DEVICE`: ``t_s=... phase=... pass=... depth_mm=... state=...
  generator=...`` (the depth of the tip below the surface, positive into the bone and 0 above
  it; with obstacles also ``clearance_mm=...``, the arm's smallest clearance beyond an
  obstacle's margin), and at the end of the run the outcome (``completed`` or ``fault=...``).

Each client, when it connects, is first sent the messages given as ``on_connect`` (the command
line gives the plan: the kerf volume as ``POLYDATA``, the path as ``POINT`` messages, and the
blade and handpiece model in the tip frame; :mod:`usoctl.cli.live`).

**Commands.** A client may send a ``STRING`` message to device :data:`COMMAND_DEVICE` holding
one of :data:`COMMANDS`. It is acted on only when it comes from *the connected client*: the
first client that connected while no other held that role (it keeps it until it disconnects;
the clients connected meanwhile stay watchers). The command goes to ``on_command``, which
answers whether it was acted on; the answer is sent back to the sender as a ``STRING`` on
:data:`STATUS_DEVICE` (``command=pause accepted: ...`` or ``command=... refused: ...``).
Refused and logged (:data:`logger`, and :attr:`IgtlStreamer.events`), never acted on: a
command from another client, an unknown command, another message type to that device, a
message whose CRC does not match its body, or a body that does not decode. A stream that
cannot be framed (an unreadable header, a body larger than :data:`MAX_BODY_BYTES`) closes that
client's connection. Messages to other devices (Slicer's own ``STATUS`` and ``GET_`` queries)
are read and dropped.

The messages are packed by pyigtl; the socket server is a small one of this module, not
pyigtl's ``OpenIGTLinkServer``, because that one replaces the process's SIGINT/SIGTERM
handlers (the operator's pause and abort, :mod:`usoctl.engine.operator`) and binds only
127.0.0.1 or a named network interface. A client that does not take its data within
:data:`SEND_TIMEOUT_S` is dropped; nothing here ever waits on the control loop.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyigtl
import pyigtl.messages

from .handover import LatestRow

DEFAULT_PORT = 18944
DEFAULT_RATE_HZ = 30.0
TIP_DEVICE = "UsoctlTip"
TIP_IMAGE_DEVICE = "UsoctlTipImage"
STATUS_DEVICE = "UsoctlStatus"
COMMAND_DEVICE = "UsoctlCommand"
PLAN_KERF_DEVICE = "UsoctlPlanKerf"
PLAN_PATH_DEVICE = "UsoctlPlanPath"
TOOL_DEVICE = "UsoctlTool"
#: The commands a client may send (a STRING to :data:`COMMAND_DEVICE`).
COMMANDS = ("pause", "resume", "abort")
SEND_TIMEOUT_S = 0.2
"""[s] A client whose socket does not take a batch of messages within this is dropped."""
MAX_CLIENTS = 8
HEADER_BYTES = 58
"""An OpenIGTLink header: version, type, device name, time stamp, body size, CRC-64."""
MAX_BODY_BYTES = 1 << 20
"""A message body larger than this closes the connection (no command is that long)."""

logger = logging.getLogger(__name__)

#: ``command -> (acted on, what was done or why not)``: how a command reaches the run.
CommandHandler = Callable[[str], tuple[bool, str]]


@dataclass(frozen=True)
class CommandEvent:
    """One message to :data:`COMMAND_DEVICE` and what became of it.

    Attributes:
        time_s: Wall-clock time it was read (``time.time()``) [s].
        peer: The sender's ``host:port``.
        message_type: Its OpenIGTLink type (``STRING``, ...).
        command: The text (shortened), ``""`` when it did not decode.
        accepted: Whether it was acted on.
        detail: What was done, or why it was refused.
    """

    time_s: float
    peer: str
    message_type: str
    command: str
    accepted: bool
    detail: str


@dataclass
class _Client:
    sock: socket.socket
    peer: str
    buffer: bytearray


def polydata_message(vertices_mm: np.ndarray, faces: np.ndarray, device: str):
    """A ``POLYDATA`` message of a triangle mesh (vertices (N, 3) [mm], faces (F, 3))."""
    f = np.asarray(faces, dtype=np.uint32).reshape(-1, 3)
    cells = np.column_stack([np.full(len(f), 3, dtype=np.uint32), f]).ravel()
    points = np.asarray(vertices_mm, dtype=float).reshape(-1, 3)
    return pyigtl.PolyDataMessage(points=points, polygons=cells, device_name=device)


def points_message(points_mm: np.ndarray, device: str, name: str = "path"):
    """A ``POINT`` message of points (N, 3) [mm], named ``<name>-<i>``."""
    P = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    names = [f"{name}-{i + 1}" for i in range(len(P))]
    return pyigtl.PointMessage(positions=P, names=names, device_name=device)


class RowReader:
    """What the stream reads from a tick row (:func:`usoctl.records.runlog.tick_columns`).

    Args:
        columns: The tick log's column names.
        rotation_of_q: ``q (nq,) [rad] -> (3, 3)`` tip rotation in the base (its own
            kinematics instance: it runs in the streaming thread).
        plan_frame_m: (4, 4) plan frame in the base [m] (the depth is ``-z`` in it).
        phase_names: Phase number -> name.
        state_names: Procedure state number -> name.
        depth_of: ``tip (3,) [m] -> depth below the local surface [m]`` (a curved path's);
            ``None``: ``-z`` in the plan frame.
    """

    def __init__(
        self,
        columns: list[str],
        rotation_of_q: Callable[[np.ndarray], np.ndarray],
        plan_frame_m: np.ndarray,
        phase_names: dict[int, str],
        state_names: dict[int, str],
        depth_of: Callable[[np.ndarray], float] | None = None,
    ):
        index = {name: i for i, name in enumerate(columns)}
        self.width = len(columns)
        self._t = index["t_s"]
        self._phase, self._pass = index["phase"], index["pass"]
        self._state, self._generator = index["state"], index["generator"]
        self._tip = [index[f"tip_meas_{a}_m"] for a in "xyz"]
        nq = sum(1 for c in columns if c.startswith("q_meas_"))
        self._q = [index[f"q_meas_{i + 1}"] for i in range(nq)]
        self._rotation_of_q = rotation_of_q
        self._frame = np.asarray(plan_frame_m, dtype=float)
        self._phase_names, self._state_names = phase_names, state_names
        self._depth_of = depth_of
        #: The obstacle clearance columns (``margin_clearance_<name>``, [m]): their smallest
        #: goes into the status line as ``clearance_mm``.
        self._clearance = [i for name, i in index.items() if name.startswith("margin_clearance_")]

    def depth_mm(self, tip_m: np.ndarray) -> float:
        """Depth of the tip below the surface [mm]: positive into the bone, 0 above it."""
        if not np.all(np.isfinite(tip_m)):
            return float("nan")
        if self._depth_of is not None:
            depth = float(self._depth_of(tip_m))
        else:
            depth = -float((tip_m - self._frame[:3, 3]) @ self._frame[:3, 2])
        return max(0.0, depth * 1e3)

    def tip_pose_mm(self, row: np.ndarray) -> np.ndarray | None:
        """(4, 4) measured tip pose in the base, translation [mm]; ``None`` if not measured."""
        p = row[self._tip]
        q = row[self._q]
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            return None
        T = np.eye(4)
        T[:3, :3] = self._rotation_of_q(q)
        T[:3, 3] = p * 1e3
        return T

    def status(self, row: np.ndarray) -> str:
        """The status line of a row."""
        depth = self.depth_mm(row[self._tip])
        phase = self._phase_names.get(int(row[self._phase]), str(int(row[self._phase])))
        state = self._state_names.get(int(row[self._state]), str(int(row[self._state])))
        line = (
            f"t_s={row[self._t]:.3f} phase={phase} pass={int(row[self._pass]) + 1} "
            f"depth_mm={depth:.3f} state={state} "
            f"generator={'on' if row[self._generator] else 'off'}"
        )
        if self._clearance:  # the arm's smallest clearance beyond an obstacle's margin
            line += f" clearance_mm={float(np.min(row[self._clearance])) * 1e3:.3f}"
        return line


class IgtlStreamer:
    """The OpenIGTLink server thread (module docstring).

    Args:
        host: Address to listen on (``"127.0.0.1"``: this machine only; ``""`` or
            ``"0.0.0.0"``: every interface).
        port: TCP port (0: any free one; :attr:`port` tells which).
        source: The loop's latest-row buffer.
        reader: How to read a row.
        rate_hz: Sampling rate [Hz].
        image_in_base_mm: (4, 4) image (LPS) in base, translation [mm], or ``None``.
        on_connect: Messages sent to each client when it connects (the plan, the tool).
        on_command: Where the connected client's commands go (``None``: every command is
            refused).

    Raises:
        OSError: the port cannot be listened on.

    Attributes:
        batches: Batches sent (one per new row sampled, to every client).
        events: Every message to :data:`COMMAND_DEVICE` and its outcome, in order.
    """

    def __init__(
        self,
        host: str,
        port: int,
        source: LatestRow,
        reader: RowReader,
        rate_hz: float = DEFAULT_RATE_HZ,
        image_in_base_mm: np.ndarray | None = None,
        on_connect: list[pyigtl.MessageBase] | None = None,
        on_command: CommandHandler | None = None,
    ):
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
            self._listener.listen(MAX_CLIENTS)
        except OSError:
            self._listener.close()
            raise
        self._listener.setblocking(False)
        self.host, self.port = host, self._listener.getsockname()[1]
        self._source, self._reader = source, reader
        self._period = 1.0 / rate_hz
        self._base_in_image = None
        if image_in_base_mm is not None:
            T = np.asarray(image_in_base_mm, dtype=float)
            self._base_in_image = np.eye(4)
            self._base_in_image[:3, :3] = T[:3, :3].T
            self._base_in_image[:3, 3] = -T[:3, :3].T @ T[:3, 3]
        self._greeting = b"".join(m.pack() for m in (on_connect or []))
        self._on_command = on_command
        self._clients: list[_Client] = []
        self._commander: _Client | None = None
        self._stop = threading.Event()
        self._final: str | None = None
        self.batches = 0
        self.events: list[CommandEvent] = []
        self._thread = threading.Thread(target=self._run, name="usoctl-igtl", daemon=True)
        self._thread.start()

    @property
    def clients(self) -> int:
        """Number of connected clients."""
        return len(self._clients)

    def wait_for_client(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a first client (before a run that should be watched)."""
        end = time.monotonic() + timeout_s
        while not self._clients and time.monotonic() < end:
            time.sleep(0.005)  # the server thread accepts
        return bool(self._clients)

    def messages(self, row: np.ndarray) -> list[pyigtl.MessageBase]:
        """The messages of one row (empty if its tip was not measured)."""
        pose = self._reader.tip_pose_mm(row)
        if pose is None:
            return []
        now = time.time()
        out: list[pyigtl.MessageBase] = [
            pyigtl.TransformMessage(pose, timestamp=now, device_name=TIP_DEVICE)
        ]
        if self._base_in_image is not None:
            image = self._base_in_image @ pose
            out.append(pyigtl.TransformMessage(image, timestamp=now, device_name=TIP_IMAGE_DEVICE))
        out.append(
            pyigtl.StringMessage(self._reader.status(row), timestamp=now, device_name=STATUS_DEVICE)
        )
        return out

    # -- connections -------------------------------------------------------------------------

    def _accept(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            conn, address = self._listener.accept()
            if len(self._clients) >= MAX_CLIENTS:
                conn.close()
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(SEND_TIMEOUT_S)
            client = _Client(conn, f"{address[0]}:{address[1]}", bytearray())
            self._clients.append(client)
            if self._commander is None:
                self._commander = client
                logger.info("OpenIGTLink: %s connected: the connected client", client.peer)
            else:
                logger.info("OpenIGTLink: %s connected: a watcher", client.peer)
            if self._greeting:
                self._send_to(client, self._greeting)

    def _drop(self, client: _Client, why: str) -> None:
        if client in self._clients:
            self._clients.remove(client)
        with contextlib.suppress(OSError):
            client.sock.close()
        if client is self._commander:
            self._commander = None
            logger.info("OpenIGTLink: the connected client %s left (%s)", client.peer, why)

    def _send_to(self, client: _Client, data: bytes) -> None:
        try:
            client.sock.sendall(data)
        except OSError as e:
            self._drop(client, f"send failed: {e.strerror or type(e).__name__}")

    def _send(self, data: bytes) -> None:
        for client in list(self._clients):
            self._send_to(client, data)

    # -- what clients send -------------------------------------------------------------------

    def _poll(self, wait_s: float) -> None:
        """Accept clients and read what they send until ``wait_s`` has passed."""
        deadline = time.monotonic() + wait_s
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            socks = [self._listener, *(c.sock for c in self._clients)]
            try:
                ready, _, _ = select.select(socks, [], [], remaining)
            except (OSError, ValueError):  # a socket closed meanwhile
                ready = []
            for sock in ready:
                if sock is self._listener:
                    self._accept()
                    continue
                client = next((c for c in self._clients if c.sock is sock), None)
                if client is not None:
                    self._read(client)
            if remaining <= 0.0 or not ready:
                return

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except OSError as e:
            self._drop(client, f"receive failed: {e.strerror or type(e).__name__}")
            return
        if not data:
            self._drop(client, "closed by the client")
            return
        client.buffer += data
        while len(client.buffer) >= HEADER_BYTES:
            header = bytes(client.buffer[:HEADER_BYTES])
            try:
                fields = pyigtl.MessageBase.parse_header(header)
            except (struct.error, UnicodeDecodeError) as e:
                self._unframed(client, f"an unreadable header ({type(e).__name__})")
                return
            size = int(fields["body_size"])
            if size > MAX_BODY_BYTES:
                self._unframed(client, f"a body of {size} bytes (most {MAX_BODY_BYTES})")
                return
            if len(client.buffer) < HEADER_BYTES + size:
                return
            body = bytes(client.buffer[HEADER_BYTES : HEADER_BYTES + size])
            del client.buffer[: HEADER_BYTES + size]
            if fields["device_name"] == COMMAND_DEVICE:
                self._command(client, fields, header, body)

    def _unframed(self, client: _Client, what: str) -> None:
        self._record(client, "?", "", False, f"malformed: {what}; connection closed")
        self._drop(client, "malformed stream")

    def _command(self, client: _Client, fields: dict, header: bytes, body: bytes) -> None:
        kind = str(fields["message_type"])[:12]
        (crc,) = struct.unpack(">Q", header[50:58])
        if pyigtl.messages.CRC64(body) != crc:
            self._answer(client, kind, "", False, "malformed: the CRC does not match the body")
            return
        if kind != "STRING":
            self._answer(client, kind, "", False, f"message type {kind!r}; allowed: STRING")
            return
        try:
            message = pyigtl.StringMessage()
            message.unpack(fields, body)
            text = message.string
            if not isinstance(text, str):
                raise TypeError("not a string")
        except Exception as e:  # pyigtl's decoder raises whatever the bytes make it raise
            self._answer(client, kind, "", False, f"malformed STRING ({type(e).__name__})")
            return
        command = text.strip()
        shown_command = command[:40] + ("..." if len(command) > 40 else "")
        if client is not self._commander:
            holder = self._commander.peer if self._commander is not None else "none"
            self._answer(
                client,
                kind,
                shown_command,
                False,
                f"from a client other than the connected one ({holder}): only it may command",
            )
            return
        if command not in COMMANDS:
            self._answer(
                client, kind, shown_command, False, f"unknown command; allowed: {list(COMMANDS)}"
            )
            return
        if self._on_command is None:
            self._answer(client, kind, command, False, "this stream takes no commands")
            return
        try:
            accepted, detail = self._on_command(command)
        except Exception as e:  # the handler's failure is a refusal, not the stream's end
            accepted, detail = False, f"not delivered ({type(e).__name__}: {e})"
        self._answer(client, kind, command, accepted, detail)

    def _record(self, client: _Client, kind: str, command: str, ok: bool, detail: str) -> None:
        event = CommandEvent(time.time(), client.peer, kind, command, ok, detail)
        self.events.append(event)
        log = logger.info if ok else logger.warning
        log(
            "OpenIGTLink %s %s from %s: %s: %s",
            COMMAND_DEVICE,
            repr(command) if command else kind,
            client.peer,
            "accepted" if ok else "REFUSED",
            detail,
        )

    def _answer(self, client: _Client, kind: str, command: str, ok: bool, detail: str) -> None:
        """Record the outcome and acknowledge it to the sender on :data:`STATUS_DEVICE`."""
        self._record(client, kind, command, ok, detail)
        text = f"command={command or '?'} {'accepted' if ok else 'refused'}: {detail}"
        self._send_to(client, pyigtl.StringMessage(text, device_name=STATUS_DEVICE).pack())

    # -- the thread --------------------------------------------------------------------------

    def _run(self) -> None:
        row = np.full(self._reader.width, np.nan)
        last = 0
        next_t = time.monotonic()
        while True:
            stopping = self._stop.is_set()  # one more sample after the stop: the last row
            seq = self._source.latest(row)
            if seq != last:
                last = seq
                msgs = self.messages(row)
                if msgs and self._clients:
                    self._send(b"".join(m.pack() for m in msgs))
                    self.batches += 1
            if stopping:
                break
            next_t += self._period
            wait = next_t - time.monotonic()
            if wait < 0.0:  # late (a slow client): start the schedule again from now
                next_t, wait = time.monotonic(), 0.0
            self._poll(wait)
        if self._final is not None and self._clients:
            msg = pyigtl.StringMessage(self._final, device_name=STATUS_DEVICE)
            self._send(msg.pack())

    def close(self, final_status: str | None = None) -> None:
        """Send ``final_status`` (the run's outcome) as the last STRING, stop, close."""
        self._final = final_status
        self._stop.set()
        self._thread.join()
        for client in self._clients:
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_RDWR)
            client.sock.close()
        self._clients.clear()
        self._commander = None
        self._listener.close()
