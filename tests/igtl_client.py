"""A test client of OpenIGTLink built on pyigtl's messages: it keeps every message it receives
(pyigtl's own client keeps only the latest per device, and pyigtl 0.3.4 cannot decode
POLYDATA: its decoder raises), and sends messages as pyigtl packs them."""

from __future__ import annotations

import socket
import struct
import threading
import time
from types import SimpleNamespace

import numpy as np
import pyigtl

HEADER = 58


def decode_polydata(body: bytes) -> SimpleNamespace:
    """Points (N, 3) and triangles (F, 3) of a POLYDATA body (OpenIGTLink's layout)."""
    counts = struct.unpack(">10I", body[:40])
    n_points, size_vertices, size_lines, size_polygons = counts[0], counts[2], counts[4], counts[6]
    at = 40
    points = np.frombuffer(body[at : at + 12 * n_points], dtype=">f4").reshape(-1, 3)
    at += 12 * n_points + size_vertices + size_lines
    cells = np.frombuffer(body[at : at + size_polygons], dtype=">u4").astype(int)
    faces, i = [], 0
    while i < len(cells):
        n = cells[i]
        assert n == 3
        faces.append(cells[i + 1 : i + 1 + n])
        i += n + 1
    return SimpleNamespace(points=points.astype(float), faces=np.array(faces))


class RecordingClient:
    """Connect to ``127.0.0.1:port``; every message received lands in :attr:`messages`."""

    def __init__(self, port: int, timeout_s: float = 30.0):
        end = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)
        self.messages: list = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        buf = b""
        self.sock.settimeout(0.05)
        while not self._stop.is_set():
            try:
                data = self.sock.recv(1 << 16)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data
            while len(buf) >= HEADER:
                fields = pyigtl.MessageBase.parse_header(buf[:HEADER])
                size = fields["body_size"]
                if len(buf) < HEADER + size:
                    break
                body, buf = buf[HEADER : HEADER + size], buf[HEADER + size :]
                if fields["message_type"] == "POLYDATA":
                    m = decode_polydata(body)
                    m.device_name, m.message_type = fields["device_name"], "POLYDATA"
                else:
                    m = pyigtl.MessageBase.create_message(fields["message_type"])
                    m.unpack(fields, body)
                m.received = time.monotonic()
                with self._lock:
                    self.messages.append(m)

    def of(self, device: str) -> list:
        with self._lock:
            return [m for m in self.messages if m.device_name == device]

    def wait_for(self, device: str, test, timeout_s: float = 30.0, after: int = 0):
        """The first message of ``device`` (from index ``after`` on) for which ``test``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                for m in self.messages[after:]:
                    if m.device_name == device and test(m):
                        return m
            time.sleep(0.005)
        raise AssertionError(f"no {device} message as expected within {timeout_s} s")

    def count(self) -> int:
        with self._lock:
            return len(self.messages)

    def send(self, message) -> None:
        self.sock.sendall(message.pack())

    def send_bytes(self, data: bytes) -> None:
        self.sock.sendall(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()
