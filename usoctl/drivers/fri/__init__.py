"""KUKA Fast Robot Interface (FRI 1.15 / 2.5): our own codec and the client driver.

- :mod:`.wire`: proto2 wire primitives.
- :mod:`.messages`: FRIMonitoringMessage / FRICommandMessage, strict decoders, encoders (the
  full codec, the reference).
- :mod:`.fast_codec`: the per-cycle fast path: decode at the offsets learnt from the first
  message (the full decode as the fallback), the command patched into a template.
- :mod:`.client`: :class:`FriDriver`, the :class:`~usoctl.drivers.base.RobotDriver` that
  answers the controller.
"""

from ...errors import DriverFault
from .client import FriDriver
from .messages import (
    COMMAND_ID,
    MONITORING_ID,
    CommandEncoder,
    CommandMessage,
    FriIdentifierError,
    MonitoringMessage,
    Quality,
    SafetyState,
    SessionState,
    decode_command,
    decode_monitoring,
    encode_command,
    encode_monitoring,
)
from .wire import FriDecodeError, FriProtocolError

__all__ = [
    "COMMAND_ID",
    "MONITORING_ID",
    "CommandEncoder",
    "CommandMessage",
    "DriverFault",
    "FriDecodeError",
    "FriDriver",
    "FriIdentifierError",
    "FriProtocolError",
    "MonitoringMessage",
    "Quality",
    "SafetyState",
    "SessionState",
    "decode_command",
    "decode_monitoring",
    "encode_command",
    "encode_monitoring",
]
