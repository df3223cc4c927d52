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

from typing import Any

import numpy as np

from ..errors import DataError


class NdiMarkerSource:
    """One tool of an NDI tracker (scikit-surgerynditracker).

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
                "--tracker ndi needs scikit-surgerynditracker: pip install scikit-surgerynditracker"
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
        self._last_frame: Any = None

    def poll(self, out: np.ndarray) -> bool:
        _, _, frames, tracking, _ = self._tracker.get_frame()
        if not frames or frames[0] == self._last_frame:
            return False
        self._last_frame = frames[0]
        T = np.asarray(tracking[0], dtype=float)
        out[:] = T if T.shape == (4, 4) and np.all(np.isfinite(T)) else np.nan
        return True

    def close(self) -> None:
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
