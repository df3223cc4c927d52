"""Marker sources of real trackers for the capture (:class:`.capture.MarkerSource`).

- :class:`NdiMarkerSource`: an NDI tracker (Polaris Vicra, Spectra, Vega) through
  scikit-surgerynditracker (``pip install scikit-surgerynditracker``; imported only when the
  source is made). The marker is the tool of the first ROM file.
- :class:`IgtlMarkerSource`: an OpenIGTLink TRANSFORM stream (PLUS Server, 3D Slicer's
  OpenIGTLinkIF, a vendor bridge) through pyigtl, one device name (e.g. ``MarkerToTracker``).

Both deliver marker poses in the tracker's frame in mm (NDI and PLUS report mm); a frame
without the marker is all NaN. Neither is tested against hardware here: the tests drive the
simulated cell only (:class:`.capture.SimulatedCell`).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from ..errors import DataError


class NdiMarkerSource:
    """One tool of an NDI tracker (scikit-surgerynditracker), read by a background thread.

    ``get_frame`` talks to the tracker and waits for its answer (milliseconds to tens of
    them), longer than a robot controller's cycle: a thread reads the frames and
    :meth:`poll` hands over the newest one without waiting.

    Args:
        rom: The marker's ROM file.
        tracker_type: ``"polaris"`` (Vicra, Spectra) or ``"vega"``.
        serial_port: Serial port (Polaris over USB/serial); ``None``: the library's search.
        ip_address: Address of a Vega (network); ``None`` for a serial tracker.

    Raises:
        DataError: scikit-surgerynditracker is not installed, or the tracker refuses the
            settings (the library's message).
    """

    name = "ndi"

    def __init__(
        self,
        rom: str,
        tracker_type: str = "polaris",
        serial_port: str | None = None,
        ip_address: str | None = None,
    ):
        try:
            from sksurgerynditracker.nditracker import NDITracker
        except ImportError as e:
            raise DataError(
                "the NDI tracker needs scikit-surgerynditracker: pip install "
                "scikit-surgerynditracker"
            ) from e
        settings: dict[str, Any] = {"tracker type": tracker_type, "romfiles": [rom]}
        if serial_port is not None:
            settings["serial port"] = serial_port
        if ip_address is not None:
            settings["ip address"] = ip_address
        try:
            self._tracker = NDITracker(settings)
            self._tracker.start_tracking()
        except Exception as e:  # the library raises plain exceptions (IOError, ValueError)
            raise DataError(f"NDI tracker ({tracker_type}, ROM {rom!r}): {e}") from e
        self._lock = threading.Lock()
        self._frame: tuple[Any, np.ndarray] | None = None  # (frame number, pose)
        self._taken: Any = None
        self._error: BaseException | None = None
        self._running = True
        self._thread = threading.Thread(target=self._read, name="ndi-tracker", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while self._running:
            try:
                _, _, numbers, tracking, _ = self._tracker.get_frame()
            except Exception as e:  # handed to the capture by the next poll
                self._error = e
                return
            if numbers:
                T = np.asarray(tracking[0], dtype=float)
                if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                    T = np.full((4, 4), np.nan)
                with self._lock:
                    self._frame = (numbers[0], T)

    def poll(self, out: np.ndarray) -> bool:
        if self._error is not None:
            raise DataError(f"NDI tracker: {self._error}") from self._error
        with self._lock:
            frame = self._frame
        if frame is None or frame[0] == self._taken:
            return False
        self._taken = frame[0]
        out[:] = frame[1]
        return True

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=1.0)
        self._tracker.stop_tracking()
        self._tracker.close()


class IgtlMarkerSource:
    """The marker as an OpenIGTLink TRANSFORM device (pyigtl client).

    Args:
        device: Device name of the marker's transform (PLUS: ``<Tool>To<Tracker>``).
        host: Server address.
        port: Server port (PLUS and Slicer default 18944).

    A message whose metadata says ``TransformStatus`` other than ``OK`` (PLUS's marking of a
    tool out of view) is a frame without the marker.
    """

    name = "igtl"

    def __init__(self, device: str, host: str = "127.0.0.1", port: int = 18944):
        import pyigtl

        self.device = device
        self._client = pyigtl.OpenIGTLinkClient(host=host, port=port)

    def poll(self, out: np.ndarray) -> bool:
        found = [
            m
            for m in self._client.get_latest_messages()
            if m.message_type == "TRANSFORM" and m.device_name == self.device
        ]
        if not found:
            return False
        msg = found[-1]
        status = str(getattr(msg, "metadata", {}).get("TransformStatus", "OK")).upper()
        T = np.asarray(msg.matrix, dtype=float)
        out[:] = T if status == "OK" and np.all(np.isfinite(T)) else np.nan
        return True

    def close(self) -> None:
        self._client.stop()
