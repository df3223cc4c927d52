"""OpenIGTLink stream of a run: the blade tip as TRANSFORM messages and a STRING status.

An :class:`IgtlStreamer` listens on a TCP port (OpenIGTLink's default is 18944) from its own
thread. Every ``1 / rate_hz`` seconds it samples the latest tick row (:class:`~.handover.
LatestRow`, written by the control loop without waiting) and, when the row is new, sends every
connected client:

- ``TRANSFORM`` :data:`TIP_DEVICE`: the measured blade tip pose in the robot base frame
  (translation [mm], the tip axes as the rotation columns);
- ``TRANSFORM`` :data:`TIP_IMAGE_DEVICE` (with a registration): the same pose in the image
  frame (LPS [mm]): :math:`{}^{I}T_{tip} = ({}^{B}T_{I})^{-1}\\,{}^{B}T_{tip}`;
- ``STRING`` :data:`STATUS_DEVICE`: ``t_s=... phase=... pass=... depth_mm=... state=...
  generator=...``, and at the end of the run the outcome (``completed`` or ``fault=...``).

The messages are packed by pyigtl; the socket server is a small one of this module, not
pyigtl's ``OpenIGTLinkServer``, because that one replaces the process's SIGINT/SIGTERM
handlers (the operator's pause and abort, :mod:`usoctl.runtime.operator`) and binds only
127.0.0.1 or a named network interface. A client that does not take its data within
:data:`SEND_TIMEOUT_S` is dropped; nothing here ever waits on the control loop.
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pyigtl

from .handover import LatestRow

DEFAULT_PORT = 18944
DEFAULT_RATE_HZ = 30.0
TIP_DEVICE = "UsoctlTip"
TIP_IMAGE_DEVICE = "UsoctlTipImage"
STATUS_DEVICE = "UsoctlStatus"
SEND_TIMEOUT_S = 0.2
"""[s] A client whose socket does not take a batch of messages within this is dropped."""
MAX_CLIENTS = 8


class RowReader:
    """What the stream reads from a tick row (:func:`usoctl.runtime.runlog.tick_columns`).

    Args:
        columns: The tick log's column names.
        rotation_of_q: ``q (nq,) [rad] -> (3, 3)`` tip rotation in the base (its own
            kinematics instance: it runs in the streaming thread).
        plan_frame_m: (4, 4) plan frame in the base [m] (the depth is ``-z`` in it).
        phase_names: Phase number -> name.
        state_names: Procedure state number -> name.
    """

    def __init__(
        self,
        columns: list[str],
        rotation_of_q: Callable[[np.ndarray], np.ndarray],
        plan_frame_m: np.ndarray,
        phase_names: dict[int, str],
        state_names: dict[int, str],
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
        p = row[self._tip]
        depth = -float((p - self._frame[:3, 3]) @ self._frame[:3, 2]) * 1e3
        phase = self._phase_names.get(int(row[self._phase]), str(int(row[self._phase])))
        state = self._state_names.get(int(row[self._state]), str(int(row[self._state])))
        return (
            f"t_s={row[self._t]:.3f} phase={phase} pass={int(row[self._pass]) + 1} "
            f"depth_mm={depth:.3f} state={state} "
            f"generator={'on' if row[self._generator] else 'off'}"
        )


class IgtlStreamer:
    """The OpenIGTLink server thread (module docstring).

    Args:
        host: Address to listen on (``""`` or ``"0.0.0.0"``: every interface).
        port: TCP port (0: any free one; :attr:`port` tells which).
        source: The loop's latest-row buffer.
        reader: How to read a row.
        rate_hz: Sampling rate [Hz].
        image_in_base_mm: (4, 4) image (LPS) in base, translation [mm], or ``None``.

    Raises:
        OSError: the port cannot be listened on.

    Attributes:
        batches: Batches sent (one per new row sampled, to every client).
        clients: Number of connected clients.
    """

    def __init__(
        self,
        host: str,
        port: int,
        source: LatestRow,
        reader: RowReader,
        rate_hz: float = DEFAULT_RATE_HZ,
        image_in_base_mm: np.ndarray | None = None,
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
        self._clients: list[socket.socket] = []
        self._stop = threading.Event()
        self._final: str | None = None
        self.batches = 0
        self._thread = threading.Thread(target=self._run, name="usoctl-igtl", daemon=True)
        self._thread.start()

    @property
    def clients(self) -> int:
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

    def _accept(self, wait_s: float) -> None:
        ready, _, _ = select.select([self._listener], [], [], wait_s)
        if not ready:
            return
        with contextlib.suppress(BlockingIOError, OSError):
            conn, _ = self._listener.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(SEND_TIMEOUT_S)
            if len(self._clients) < MAX_CLIENTS:
                self._clients.append(conn)
            else:
                conn.close()

    def _send(self, data: bytes) -> None:
        for conn in list(self._clients):
            try:
                # Drain what the client sent (Slicer sends STATUS and GET_ queries): unread
                # input would fill its buffer; an empty read is a closed connection.
                while select.select([conn], [], [], 0.0)[0]:
                    if not conn.recv(65536):
                        raise ConnectionResetError("closed by the client")
                conn.sendall(data)
            except OSError:
                self._clients.remove(conn)
                conn.close()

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
            self._accept(wait)
        if self._final is not None and self._clients:
            msg = pyigtl.StringMessage(self._final, device_name=STATUS_DEVICE)
            self._send(msg.pack())

    def close(self, final_status: str | None = None) -> None:
        """Send ``final_status`` (the run's outcome) as the last STRING, stop, close."""
        self._final = final_status
        self._stop.set()
        self._thread.join()
        for conn in self._clients:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()
        self._clients.clear()
        self._listener.close()
