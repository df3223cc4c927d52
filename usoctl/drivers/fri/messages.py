"""FRI 1.15 / 2.5 messages: FRIMonitoringMessage (controller -> client) and FRICommandMessage
(client -> controller), with their encoders and strict decoders.

Written from the wire facts in ``shared/fri-protocol.md`` (field numbers, enums, identifiers),
not from KUKA's SDK. The decoders fill preallocated :class:`MonitoringMessage` /
:class:`CommandMessage` objects and reject truncated, oversized (> 1500 B), wrong-identifier,
malformed and out-of-range messages with :class:`FriDecodeError` -- and never raise anything
else, whatever the bytes. The per-cycle command path is :class:`CommandEncoder`: a preallocated
body template into which the joint targets are packed.

What the decoder accepts (a value the robot may legally send is accepted; a value that would
make a command unsafe is refused, the field named):

- values the client forms or checks its commands with are bounded: ``sessionState``,
  ``quality``, ``safetyState``, ``driveState``, ``operationMode``, ``controlMode``,
  ``clientCommandMode``, ``overlayType`` and the IO ``type`` / ``direction`` within their
  enums; ``numberOfJoints`` the robot's; every joint array exactly ``numberOfJoints`` finite
  values, positions within +-2 pi [rad], torques within +-1e4 [Nm]; ``sendPeriod`` 1..100 [ms]
  and ``receiveMultiplier`` 1..100 (Sunrise's ranges: the velocity check of every command is
  v_max times their product). ``receiveMultiplier`` 0 means 1, as in KUKA's client.
- values no command depends on are accepted as the schema types them: the header counters,
  ``timestamp`` (any uint32 ``sec`` / ``nanosec``), ``trackingPerformance`` (any double), IO
  names (any bytes; invalid UTF-8 replaced), ``digitalValue`` (any uint64), ``analogValue`` (any
  double), unknown fields (skipped, proto2).
- structure: the required fields (header, connectionInfo's state and quality, an IO value's
  name), a ``messageLength`` equal to the datagram's, no joint array given twice.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import struct

import numpy as np

from ...errors import ConfigError
from .wire import (
    FIXED64,
    LENGTH,
    VARINT,
    FriDecodeError,
    as_int32,
    as_uint32,
    decode_varint,
    field_bytes,
    field_double,
    field_varint,
    read_length,
    repeated_doubles,
    skip_field,
)

MONITORING_ID = 0x245142
"""messageIdentifier of FRIMonitoringMessage."""
COMMAND_ID = 0x34001
"""messageIdentifier of FRICommandMessage."""
MAX_MESSAGE_BYTES = 1500
"""Largest FRI datagram [B]."""
N_JOINTS = 7
"""Joints of the LBR Med 14."""
MAX_JOINT_POSITION = 2.0 * math.pi
"""Largest plausible |joint position| [rad]; beyond it a message is out of range."""
MAX_TORQUE = 1.0e4
"""Largest plausible |joint torque| [Nm]."""
VERSIONS = ("1.15", "2.5")
"""FRI versions this codec speaks."""
MAX_SEND_PERIOD_MS = 100
"""Longest ``sendPeriod`` accepted [ms] (Sunrise's configuration allows 1 to 100 ms)."""
MAX_RECEIVE_MULTIPLIER = 100
"""Largest ``receiveMultiplier`` accepted."""


class FriIdentifierError(FriDecodeError):
    """A well-formed message carries the wrong messageIdentifier."""


class SessionState(enum.IntEnum):
    """FRI session state."""

    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class Quality(enum.IntEnum):
    """FRI connection quality (POOR is the initial value)."""

    POOR = 0
    FAIR = 1
    GOOD = 2
    EXCELLENT = 3


class SafetyState(enum.IntEnum):
    """Robot safety state."""

    NORMAL = 0
    STOP0 = 1
    STOP1 = 2
    STOP2 = 3


class OperationMode(enum.IntEnum):
    """Robot operation mode."""

    T1 = 0
    T2 = 1
    AUT = 2


class DriveState(enum.IntEnum):
    """Drive state of one joint."""

    OFF = 0
    TRANSITIONING = 1
    ACTIVE = 2


class ControlMode(enum.IntEnum):
    """Controller control mode."""

    POSITION = 0
    CART_IMP = 1
    JOINT_IMP = 2
    NONE = 3


class ClientCommandMode(enum.IntEnum):
    """What the client commands (``POSITION`` is named ``JOINT_POSITION`` in 2.x; CARTESIAN_POSE
    exists in 2.x only)."""

    NO_COMMAND_MODE = 0
    POSITION = 1
    WRENCH = 2
    TORQUE = 3
    CARTESIAN_POSE = 4


class OverlayType(enum.IntEnum):
    """The overlay the robot application configured."""

    NO_OVERLAY = 0
    JOINT = 1
    CARTESIAN = 2


class IoType(enum.IntEnum):
    """Type of an FRI IO value (``FriIOValue.type``)."""

    BOOLEAN = 0
    DIGITAL = 1
    ANALOG = 2


class IoDirection(enum.IntEnum):
    """Direction of an FRI IO value (``FriIOValue.direction``)."""

    INPUT = 0
    OUTPUT = 1


MAX_IO_VALUES = 10
"""IO values one message may carry towards KUKA's client library (its fixed arrays)."""
MAX_IO_NAME_BYTES = 63
"""Longest IO name KUKA's client library holds [B] (``"IOGroupName.IOName"``)."""


@dataclasses.dataclass(slots=True)
class IoValue:
    """One ``FriIOValue``: an IO of the robot controller configured for FRI.

    Attributes:
        name: Full name, ``"IOGroupName.IOName"``.
        type: :class:`IoType` value.
        direction: :class:`IoDirection` value.
        digital: ``digitalValue`` (BOOLEAN: 0 or 1; DIGITAL: the integer), None if absent.
        analog: ``analogValue`` (ANALOG), None if absent.
    """

    name: str
    type: int = IoType.BOOLEAN
    direction: int = IoDirection.INPUT
    digital: int | None = None
    analog: float | None = None


_IO_NAME = re.compile(r"^[^\s.]+\.[^\s.]+$")


def check_io_name(name: str, what: str = "IO name") -> str:
    """Return ``name`` if it is a valid FRI IO name: ``"IOGroupName.IOName"``, at most
    :data:`MAX_IO_NAME_BYTES` bytes of UTF-8, no white space.

    Raises:
        ConfigError: Naming ``what``, the name and what is allowed.
    """
    if not isinstance(name, str) or not _IO_NAME.match(name):
        raise ConfigError(
            f"{what} {name!r} not allowed; allowed: IOGroupName.IOName (one dot, no spaces)"
        )
    size = len(name.encode("utf-8"))
    if size > MAX_IO_NAME_BYTES:
        raise ConfigError(
            f"{what} {name!r} is {size} bytes; allowed: at most {MAX_IO_NAME_BYTES} bytes"
        )
    return name


def check_version(version: str) -> str:
    """Return ``version`` if this codec speaks it.

    Raises:
        ConfigError: Unknown version.
    """
    if version not in VERSIONS:
        raise ConfigError(f"FRI version {version!r} not supported; allowed: {', '.join(VERSIONS)}")
    return version


class MonitoringMessage:
    """A decoded FRIMonitoringMessage (preallocated; the decoder overwrites it in place).

    Joint arrays are (n,) float arrays [rad] / [Nm] with a ``has_*`` flag each. Integer fields
    hold the raw enum values (compare with :class:`SessionState` etc.).

    Args:
        n_joints: Number of joints of the robot.
    """

    __slots__ = (
        "client_command_mode",
        "commanded_joint_position",
        "commanded_torque",
        "control_mode",
        "drive_states",
        "external_torque",
        "has_commanded_joint_position",
        "has_commanded_torque",
        "has_external_torque",
        "has_ipo_joint_position",
        "has_measured_joint_position",
        "has_measured_torque",
        "has_robot_info",
        "has_timestamp",
        "identifier",
        "io_values",
        "ipo_joint_position",
        "measured_joint_position",
        "measured_torque",
        "message_length",
        "n_joints",
        "number_of_joints",
        "operation_mode",
        "overlay_type",
        "quality",
        "receive_multiplier",
        "reflected_sequence_counter",
        "safety_state",
        "send_period_ms",
        "sequence_counter",
        "session_state",
        "timestamp_nanosec",
        "timestamp_sec",
        "tracking_performance",
    )

    def __init__(self, n_joints: int = N_JOINTS):
        self.n_joints = n_joints
        self.measured_joint_position = np.zeros(n_joints)
        self.measured_torque = np.zeros(n_joints)
        self.commanded_joint_position = np.zeros(n_joints)
        self.commanded_torque = np.zeros(n_joints)
        self.external_torque = np.zeros(n_joints)
        self.ipo_joint_position = np.zeros(n_joints)
        self.drive_states: list[int] = []
        self.io_values: list[IoValue] = []  # monitorData.readIORequest
        self.clear()

    def clear(self) -> None:
        """Reset every scalar and presence flag (the arrays keep their memory)."""
        self.identifier = MONITORING_ID
        self.sequence_counter = 0
        self.reflected_sequence_counter = 0
        self.has_robot_info = False
        self.number_of_joints = self.n_joints
        self.safety_state: int = SafetyState.NORMAL
        self.drive_states.clear()
        self.operation_mode: int = OperationMode.AUT
        self.control_mode: int = ControlMode.POSITION
        self.has_measured_joint_position = False
        self.has_measured_torque = False
        self.has_commanded_joint_position = False
        self.has_commanded_torque = False
        self.has_external_torque = False
        self.has_timestamp = False
        self.timestamp_sec = 0
        self.timestamp_nanosec = 0
        self.session_state: int = SessionState.IDLE
        self.quality: int = Quality.POOR
        self.send_period_ms = 0
        self.receive_multiplier = 0
        self.has_ipo_joint_position = False
        self.client_command_mode: int = ClientCommandMode.NO_COMMAND_MODE
        self.overlay_type: int = OverlayType.NO_OVERLAY
        self.tracking_performance = math.nan
        self.io_values.clear()
        self.message_length = -1


class CommandMessage:
    """A decoded FRICommandMessage (preallocated).

    Args:
        n_joints: Number of joints of the robot.
    """

    __slots__ = (
        "has_joint_position",
        "has_joint_torque",
        "has_wrench",
        "identifier",
        "io_values",
        "joint_position",
        "joint_torque",
        "message_length",
        "n_joints",
        "reflected_sequence_counter",
        "sequence_counter",
        "wrench",
    )

    def __init__(self, n_joints: int = N_JOINTS):
        self.n_joints = n_joints
        self.joint_position = np.zeros(n_joints)
        self.joint_torque = np.zeros(n_joints)
        self.wrench = np.zeros(6)
        self.io_values: list[IoValue] = []  # commandData.writeIORequest
        self.clear()

    def clear(self) -> None:
        """Reset every scalar and presence flag."""
        self.identifier = COMMAND_ID
        self.sequence_counter = 0
        self.reflected_sequence_counter = 0
        self.has_joint_position = False
        self.has_joint_torque = False
        self.has_wrench = False
        self.io_values.clear()
        self.message_length = -1


# ---------------------------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------------------------

_JV_STRUCTS: dict[int, struct.Struct] = {}


def _jv_struct(n: int) -> struct.Struct:
    s = _JV_STRUCTS.get(n)
    if s is None:
        s = _JV_STRUCTS[n] = struct.Struct("<" + "Bd" * n)
    return s


def _enum(value: int, top: int, what: str) -> int:
    value = as_int32(value)
    if not 0 <= value <= top:
        raise FriDecodeError(f"{what} {value} out of range 0..{top}")
    return value


def _repeated_doubles(buf, pos: int, end: int, n: int, what: str) -> tuple | list:
    """Decode the body of a message whose field 1 is an unpacked repeated double; exactly ``n``
    values are required. Returns the values."""
    s = _jv_struct(n)
    if end - pos == s.size:  # fast path: the canonical layout 0x09 + 8 B, n times
        vals = s.unpack_from(buf, pos)
        if vals[0::2] == (0x09,) * n:
            return vals[1::2]
    out = []
    while pos < end:
        tag, pos = decode_varint(buf, pos, end)
        field, wt = tag >> 3, tag & 7
        if field == 1 and wt == FIXED64:
            if pos + 8 > end:
                raise FriDecodeError(f"{what}: truncated double")
            out.append(struct.unpack_from("<d", buf, pos)[0])
            pos += 8
        elif field == 1 and wt == LENGTH:  # tolerate a packed encoding
            stop, pos = read_length(buf, pos, end)
            if (stop - pos) % 8:
                raise FriDecodeError(f"{what}: packed doubles of {stop - pos} bytes")
            out.extend(struct.unpack_from(f"<{(stop - pos) // 8}d", buf, pos))
            pos = stop
        elif field == 0:
            raise FriDecodeError(f"{what}: field number 0")
        else:
            pos = skip_field(buf, pos, end, wt)
        if len(out) > n:
            raise FriDecodeError(f"{what}: more than {n} values")
    if len(out) != n:
        raise FriDecodeError(f"{what}: {len(out)} values, expected {n}")
    return out


def _check_range(vals, bound: float, what: str) -> None:
    # NaN fails the chained comparison, so non-finite values are rejected too (min()/max()
    # would not do: they skip a NaN that is not the first value).
    if not all(-bound <= v <= bound for v in vals):
        raise FriDecodeError(f"{what} out of range (|value| <= {bound:g}): {list(vals)}")


def _key(buf, pos: int, end: int) -> tuple[int, int, int]:
    tag, pos = decode_varint(buf, pos, end)
    field = tag >> 3
    if field == 0:
        raise FriDecodeError("field number 0")
    return field, tag & 7, pos


def _expect(wt: int, want: int, what: str) -> None:
    if wt != want:
        raise FriDecodeError(f"{what}: wire type {wt}, expected {want}")


def _decode_header(buf, pos: int, end: int, out) -> None:
    seen = 0
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if 1 <= field <= 3:
            _expect(wt, VARINT, "header")
            v, pos = decode_varint(buf, pos, end)
            v = as_uint32(v)
            if field == 1:
                out.identifier = v
            elif field == 2:
                out.sequence_counter = v
            else:
                out.reflected_sequence_counter = v
            seen |= 1 << field
        else:
            pos = skip_field(buf, pos, end, wt)
    if seen != 0b1110:
        raise FriDecodeError("header lacks a required field")


def _decode_robot_info(buf, pos: int, end: int, out: MonitoringMessage) -> None:
    out.has_robot_info = True
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if field in (1, 2, 6, 7):
            _expect(wt, VARINT, "robotInfo")
            v, pos = decode_varint(buf, pos, end)
            if field == 1:
                n = as_int32(v)
                if n != out.n_joints:
                    raise FriDecodeError(f"numberOfJoints {n}, expected {out.n_joints}")
                out.number_of_joints = n
            elif field == 2:
                out.safety_state = _enum(v, 3, "safetyState")
            elif field == 6:
                out.operation_mode = _enum(v, 2, "operationMode")
            else:
                out.control_mode = _enum(v, 3, "controlMode")
        elif field == 5:
            if wt == VARINT:
                v, pos = decode_varint(buf, pos, end)
                if len(out.drive_states) >= out.n_joints:
                    raise FriDecodeError("more driveState values than joints")
                out.drive_states.append(_enum(v, 2, "driveState"))
            else:
                _expect(wt, LENGTH, "robotInfo.driveState")
                stop, pos = read_length(buf, pos, end)
                while pos < stop:
                    v, pos = decode_varint(buf, pos, stop)
                    if len(out.drive_states) >= out.n_joints:
                        raise FriDecodeError("more driveState values than joints")
                    out.drive_states.append(_enum(v, 2, "driveState"))
        else:
            pos = skip_field(buf, pos, end, wt)


def _decode_timestamp(buf, pos: int, end: int, out: MonitoringMessage) -> None:
    out.has_timestamp = True
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if field in (1, 2):
            _expect(wt, VARINT, "timestamp")
            v, pos = decode_varint(buf, pos, end)
            v = as_uint32(v)
            if field == 1:
                out.timestamp_sec = v
            else:  # no command depends on it: any uint32 is taken as sent
                out.timestamp_nanosec = v
        else:
            pos = skip_field(buf, pos, end, wt)


def _decode_io_value(buf, pos: int, end: int, what: str) -> IoValue:
    """One FriIOValue (``what``: readIORequest / writeIORequest)."""
    io = IoValue("")
    named = False
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if field == 1:
            _expect(wt, LENGTH, f"{what}.name")
            stop, pos = read_length(buf, pos, end)
            io.name = bytes(buf[pos:stop]).decode("utf-8", errors="replace")
            named = True
            pos = stop
        elif field in (2, 3, 4):
            _expect(wt, VARINT, f"{what} field {field}")
            v, pos = decode_varint(buf, pos, end)
            if field == 2:
                io.type = _enum(v, 2, f"{what}.type")
            elif field == 3:
                io.direction = _enum(v, 1, f"{what}.direction")
            else:
                io.digital = v  # uint64
        elif field == 5:
            _expect(wt, FIXED64, f"{what}.analogValue")
            if pos + 8 > end:
                raise FriDecodeError(f"{what}: truncated analogValue")
            io.analog = struct.unpack_from("<d", buf, pos)[0]
            pos += 8
        else:
            pos = skip_field(buf, pos, end, wt)
    if not named:
        raise FriDecodeError(f"{what} lacks its required name")
    return io


# monitorData field -> (attribute, presence flag, range bound, 1.x only)
_MONITOR_ARRAYS = {
    1: ("measured_joint_position", "has_measured_joint_position", MAX_JOINT_POSITION),
    2: ("measured_torque", "has_measured_torque", MAX_TORQUE),
    3: ("commanded_joint_position", "has_commanded_joint_position", MAX_JOINT_POSITION),
    4: ("commanded_torque", "has_commanded_torque", MAX_TORQUE),
    5: ("external_torque", "has_external_torque", MAX_TORQUE),
}


def _decode_monitor_data(buf, pos: int, end: int, out: MonitoringMessage, v2: bool) -> None:
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        spec = _MONITOR_ARRAYS.get(field)
        if spec is not None:
            if field == 3 and v2:
                raise FriDecodeError(
                    "monitorData field 3 (commandedJointPosition) exists in FRI 1.x only: the "
                    "controller speaks 1.x, the client is set to 2.5"
                )
            _expect(wt, LENGTH, spec[0])
            if getattr(out, spec[1]):
                raise FriDecodeError(f"{spec[0]} given twice")
            stop, pos = read_length(buf, pos, end)
            vals = _repeated_doubles(buf, pos, stop, out.n_joints, spec[0])
            _check_range(vals, spec[2], spec[0])
            getattr(out, spec[0])[:] = vals
            setattr(out, spec[1], True)
            pos = stop
        elif field == 15:
            _expect(wt, LENGTH, "timestamp")
            stop, pos = read_length(buf, pos, end)
            _decode_timestamp(buf, pos, stop, out)
            pos = stop
        elif field == 8:
            _expect(wt, LENGTH, "readIORequest")
            stop, pos = read_length(buf, pos, end)
            out.io_values.append(_decode_io_value(buf, pos, stop, "readIORequest"))
            pos = stop
        elif field in (9, 10) and not v2:
            raise FriDecodeError(
                f"monitorData field {field} exists in FRI 2.x only: the controller speaks 2.x, "
                "the client is set to 1.15"
            )
        else:
            pos = skip_field(buf, pos, end, wt)


def _decode_connection_info(buf, pos: int, end: int, out: MonitoringMessage) -> None:
    seen = 0
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if 1 <= field <= 4:
            _expect(wt, VARINT, "connectionInfo")
            v, pos = decode_varint(buf, pos, end)
            if field == 1:
                out.session_state = _enum(v, 4, "sessionState")
            elif field == 2:
                out.quality = _enum(v, 3, "quality")
            elif field == 3:
                v = as_uint32(v)
                if not 1 <= v <= MAX_SEND_PERIOD_MS:
                    raise FriDecodeError(
                        f"sendPeriod {v} ms out of range 1..{MAX_SEND_PERIOD_MS} ms (the step "
                        "limit of every command is v_max x the cycle)"
                    )
                out.send_period_ms = v
            else:
                v = as_uint32(v) or 1  # 0 means 1, as in KUKA's client
                if v > MAX_RECEIVE_MULTIPLIER:
                    raise FriDecodeError(
                        f"receiveMultiplier {v} out of range 0..{MAX_RECEIVE_MULTIPLIER} (0 "
                        "means 1; the step limit of every command is v_max x the cycle)"
                    )
                out.receive_multiplier = v
            seen |= 1 << field
        else:
            pos = skip_field(buf, pos, end, wt)
    if seen & 0b110 != 0b110:
        raise FriDecodeError("connectionInfo lacks sessionState or quality")


def _decode_ipo(buf, pos: int, end: int, out: MonitoringMessage, v2: bool) -> None:
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if field == 1:
            _expect(wt, LENGTH, "ipoData.jointPosition")
            if out.has_ipo_joint_position:
                raise FriDecodeError("ipoData.jointPosition given twice")
            stop, pos = read_length(buf, pos, end)
            vals = _repeated_doubles(buf, pos, stop, out.n_joints, "ipoData.jointPosition")
            _check_range(vals, MAX_JOINT_POSITION, "ipoData.jointPosition")
            out.ipo_joint_position[:] = vals
            out.has_ipo_joint_position = True
            pos = stop
        elif field == 10:
            _expect(wt, VARINT, "clientCommandMode")
            v, pos = decode_varint(buf, pos, end)
            out.client_command_mode = _enum(v, 4 if v2 else 3, "clientCommandMode")
        elif field == 11:
            _expect(wt, VARINT, "overlayType")
            v, pos = decode_varint(buf, pos, end)
            out.overlay_type = _enum(v, 2, "overlayType")
        elif field == 12:
            _expect(wt, FIXED64, "trackingPerformance")
            if pos + 8 > end:
                raise FriDecodeError("truncated trackingPerformance")
            # No command depends on it: any double is taken as sent (NaN reads as absent).
            out.tracking_performance = struct.unpack_from("<d", buf, pos)[0]
            pos += 8
        elif field in (2, 3) and not v2:
            raise FriDecodeError(
                f"ipoData field {field} exists in FRI 2.x only: the controller speaks 2.x, the "
                "client is set to 1.15"
            )
        else:
            pos = skip_field(buf, pos, end, wt)


def _decode_end(buf, pos: int, end: int, out) -> None:
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if field == 1:
            _expect(wt, VARINT, "messageLength")
            v, pos = decode_varint(buf, pos, end)
            out.message_length = as_int32(v)
        else:
            pos = skip_field(buf, pos, end, wt)


def _check_identifier(identifier: int, expected: int, what: str) -> None:
    if identifier != expected:
        raise FriIdentifierError(
            f"messageIdentifier 0x{identifier:X}, expected 0x{expected:X} ({what})"
        )


def _check_size(data) -> int:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FriDecodeError(f"expected bytes, got {type(data).__name__}")
    n = len(data)
    if n > MAX_MESSAGE_BYTES:
        raise FriDecodeError(f"message of {n} bytes exceeds {MAX_MESSAGE_BYTES}")
    if n == 0:
        raise FriDecodeError("empty message")
    return n


def _decode_monitoring(data, out: MonitoringMessage, v2: bool) -> None:
    end = _check_size(data)
    out.clear()
    pos = 0
    seen = 0
    while pos < end:
        field, wt, pos = _key(data, pos, end)
        if field in (1, 2, 3, 4, 5, 15):
            _expect(wt, LENGTH, f"FRIMonitoringMessage field {field}")
            stop, pos = read_length(data, pos, end)
            if field == 1:
                _decode_header(data, pos, stop, out)
                _check_identifier(out.identifier, MONITORING_ID, "monitoring")
            elif field == 2:
                _decode_robot_info(data, pos, stop, out)
            elif field == 3:
                _decode_monitor_data(data, pos, stop, out, v2)
            elif field == 4:
                _decode_connection_info(data, pos, stop, out)
            elif field == 5:
                _decode_ipo(data, pos, stop, out, v2)
            else:
                _decode_end(data, pos, stop, out)
            seen |= 1 << field
            pos = stop
        else:
            pos = skip_field(data, pos, end, wt)
    if not seen & 0b10:
        raise FriDecodeError("monitoring message without header")
    if not seen & 0b10000:
        raise FriDecodeError("monitoring message without connectionInfo")
    if out.message_length >= 0 and out.message_length != end:
        raise FriDecodeError(f"messageLength {out.message_length} but {end} bytes received")
    if out.drive_states and len(out.drive_states) != out.n_joints:
        raise FriDecodeError(f"{len(out.drive_states)} driveState values, expected {out.n_joints}")


def decode_monitoring(
    data: bytes | bytearray | memoryview,
    out: MonitoringMessage | None = None,
    version: str = "2.5",
) -> MonitoringMessage:
    """Decode an FRIMonitoringMessage into ``out`` (allocated when ``None``).

    Args:
        data: The datagram.
        out: Preallocated message to overwrite.
        version: FRI version the controller is expected to speak ("1.15" or "2.5").

    Returns:
        ``out``.

    Raises:
        FriDecodeError: Malformed, truncated, oversized, out-of-range or wrong version;
            :class:`FriIdentifierError` for a wrong messageIdentifier. No other exception.
    """
    if out is None:
        out = MonitoringMessage()
    try:
        _decode_monitoring(data, out, version != "1.15")
    except FriDecodeError:
        raise
    except Exception as e:  # belt and braces: nothing else may escape a decoder
        raise FriDecodeError(f"malformed monitoring message: {type(e).__name__}: {e}") from e
    return out


def _decode_command_data(buf, pos: int, end: int, out: CommandMessage) -> None:
    while pos < end:
        field, wt, pos = _key(buf, pos, end)
        if field in (1, 3):
            _expect(wt, LENGTH, "commandData")
            stop, pos = read_length(buf, pos, end)
            if field == 1:
                if out.has_joint_position:
                    raise FriDecodeError("commandData.jointPosition given twice")
                # Range is the controller's business (it ends the session); NaN passes here.
                vals = _repeated_doubles(buf, pos, stop, out.n_joints, "jointPosition")
                out.joint_position[:] = vals
                out.has_joint_position = True
            else:
                if out.has_joint_torque:
                    raise FriDecodeError("commandData.jointTorque given twice")
                out.joint_torque[:] = _repeated_doubles(buf, pos, stop, out.n_joints, "jointTorque")
                out.has_joint_torque = True
            pos = stop
        elif field == 2:
            _expect(wt, LENGTH, "cartesianWrenchFeedForward")
            stop, pos = read_length(buf, pos, end)
            out.wrench[:] = _repeated_doubles(buf, pos, stop, 6, "cartesianWrenchFeedForward")
            out.has_wrench = True
            pos = stop
        elif field == 5:
            _expect(wt, LENGTH, "writeIORequest")
            stop, pos = read_length(buf, pos, end)
            out.io_values.append(_decode_io_value(buf, pos, stop, "writeIORequest"))
            pos = stop
        else:
            pos = skip_field(buf, pos, end, wt)


def _decode_command(data, out: CommandMessage) -> None:
    end = _check_size(data)
    out.clear()
    pos = 0
    seen = 0
    while pos < end:
        field, wt, pos = _key(data, pos, end)
        if field in (1, 2, 15):
            _expect(wt, LENGTH, f"FRICommandMessage field {field}")
            stop, pos = read_length(data, pos, end)
            if field == 1:
                _decode_header(data, pos, stop, out)
                _check_identifier(out.identifier, COMMAND_ID, "command")
            elif field == 2:
                _decode_command_data(data, pos, stop, out)
            else:
                _decode_end(data, pos, stop, out)
            seen |= 1 << field
            pos = stop
        else:
            pos = skip_field(data, pos, end, wt)
    if not seen & 0b10:
        raise FriDecodeError("command message without header")
    if out.message_length >= 0 and out.message_length != end:
        raise FriDecodeError(f"messageLength {out.message_length} but {end} bytes received")


def decode_command(
    data: bytes | bytearray | memoryview, out: CommandMessage | None = None
) -> CommandMessage:
    """Decode an FRICommandMessage into ``out`` (allocated when ``None``).

    Raises:
        FriDecodeError: Malformed, truncated, oversized or wrong identifier. No other exception.
    """
    if out is None:
        out = CommandMessage()
    try:
        _decode_command(data, out)
    except FriDecodeError:
        raise
    except Exception as e:
        raise FriDecodeError(f"malformed command message: {type(e).__name__}: {e}") from e
    return out


# ---------------------------------------------------------------------------------------------
# Encoding
# ---------------------------------------------------------------------------------------------


def encode_header(identifier: int, sequence: int, reflected: int) -> bytes:
    """The MessageHeader submessage field (field 1) of any FRI message."""
    body = (
        field_varint(1, identifier & 0xFFFFFFFF)
        + field_varint(2, sequence & 0xFFFFFFFF)
        + field_varint(3, reflected & 0xFFFFFFFF)
    )
    return field_bytes(1, body)


def _joint_values(field: int, values) -> bytes:
    """A JointValues field: the doubles packed by one struct (the per-message hot path)."""
    vals = values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]
    n = len(vals)
    args: list = [0x09, 0.0] * n
    args[1::2] = vals
    return field_bytes(field, _jv_struct(n).pack(*args))


def encode_io_value(field: int, io: IoValue) -> bytes:
    """One FriIOValue as field ``field`` (monitorData.readIORequest 8, commandData.
    writeIORequest 5)."""
    body = field_bytes(1, io.name.encode("utf-8"))
    body += field_varint(2, int(io.type)) + field_varint(3, int(io.direction))
    if io.digital is not None:
        body += field_varint(4, int(io.digital) & 0xFFFFFFFFFFFFFFFF)
    if io.analog is not None:
        body += field_double(5, float(io.analog))
    return field_bytes(field, body)


def encode_write_io(values) -> bytes:
    """The ``commandData.writeIORequest`` fields of ``values`` (IoValue), for
    :meth:`CommandEncoder.joint_position`."""
    return b"".join(encode_io_value(5, io) for io in values)


def _with_end(body: bytes, with_length: bool) -> bytes:
    """Append endOfMessageData (field 15) with messageLength = the total length."""
    if not with_length:
        return body
    n = len(body) + 4  # 0x7A len 0x08 <varint>: the varint's own size is found by iteration
    while True:
        end = field_bytes(15, field_varint(1, n))
        if len(body) + len(end) == n:
            return body + end
        n = len(body) + len(end)


def encode_monitoring(
    msg: MonitoringMessage, version: str = "2.5", with_length: bool = True
) -> bytes:
    """Encode an FRIMonitoringMessage (the simulated controller's side, once per cycle).

    Only present fields (``has_*``) are written; ``commandedJointPosition`` only for 1.15;
    ``msg.io_values`` as ``monitorData.readIORequest``.

    Args:
        msg: The message.
        version: "1.15" or "2.5".
        with_length: Append endOfMessageData.messageLength.

    Returns:
        The datagram.
    """
    check_version(version)
    out = [encode_header(msg.identifier, msg.sequence_counter, msg.reflected_sequence_counter)]
    if msg.has_robot_info:
        ri = [field_varint(1, msg.number_of_joints), field_varint(2, int(msg.safety_state))]
        ri += [field_varint(5, int(d)) for d in msg.drive_states]
        ri += [field_varint(6, int(msg.operation_mode)), field_varint(7, int(msg.control_mode))]
        out.append(field_bytes(2, b"".join(ri)))
    md = []
    for field, (attr, flag, _bound) in _MONITOR_ARRAYS.items():
        if field == 3 and version != "1.15":
            continue
        if getattr(msg, flag):
            md.append(_joint_values(field, getattr(msg, attr)))
    md.extend(encode_io_value(8, io) for io in msg.io_values)
    if msg.has_timestamp:
        ts = field_varint(1, msg.timestamp_sec) + field_varint(2, msg.timestamp_nanosec)
        md.append(field_bytes(15, ts))
    if md:
        out.append(field_bytes(3, b"".join(md)))
    ci = field_varint(1, int(msg.session_state)) + field_varint(2, int(msg.quality))
    if msg.send_period_ms:
        ci += field_varint(3, msg.send_period_ms)
    if msg.receive_multiplier:
        ci += field_varint(4, msg.receive_multiplier)
    out.append(field_bytes(4, ci))
    ipo = []
    if msg.has_ipo_joint_position:
        ipo.append(_joint_values(1, msg.ipo_joint_position))
    ipo.append(field_varint(10, int(msg.client_command_mode)))
    ipo.append(field_varint(11, int(msg.overlay_type)))
    if not math.isnan(msg.tracking_performance):
        ipo.append(field_double(12, msg.tracking_performance))
    out.append(field_bytes(5, b"".join(ipo)))
    return _with_end(b"".join(out), with_length)


def encode_command(msg: CommandMessage, with_length: bool = False) -> bytes:
    """Encode an FRICommandMessage generically (tests; the client uses :class:`CommandEncoder`).

    Args:
        msg: The message.
        with_length: Append endOfMessageData.messageLength.
    """
    out = [encode_header(msg.identifier, msg.sequence_counter, msg.reflected_sequence_counter)]
    cd = []
    if msg.has_joint_position:
        cd.append(_joint_values(1, msg.joint_position))
    if msg.has_wrench:
        cd.append(field_bytes(2, repeated_doubles(1, msg.wrench)))
    if msg.has_joint_torque:
        cd.append(_joint_values(3, msg.joint_torque))
    cd.extend(encode_io_value(5, io) for io in msg.io_values)
    if cd:
        out.append(field_bytes(2, b"".join(cd)))
    return _with_end(b"".join(out), with_length)


class CommandEncoder:
    """Per-cycle FRICommandMessage encoder: a preallocated body template for the joint targets.

    The message is ``header`` (three varints, encoded per call) followed by the fixed-size
    ``commandData { jointPosition { value x n } }`` template into which the doubles are packed
    (and, when given, the pre-encoded ``writeIORequest`` fields after it).

    Args:
        n_joints: Number of joints.
    """

    def __init__(self, n_joints: int = N_JOINTS):
        self.n_joints = n_joints
        self._jv = _jv_struct(n_joints)
        jv_len = self._jv.size
        cd_len = 2 + jv_len
        if cd_len >= 0x80:
            raise ConfigError(
                f"{n_joints} joints do not fit the one-byte length template (at most 13)"
            )
        self._body = bytearray(bytes((0x12, cd_len, 0x0A, jv_len)) + bytes(jv_len))
        self._args = [0x09, 0.0] * n_joints
        self._id = field_varint(1, COMMAND_ID)

    def header_only(self, sequence: int, reflected: int) -> bytes:
        """A command message with only the header (monitoring states)."""
        h = self._id + field_varint(2, sequence & 0xFFFFFFFF)
        h += field_varint(3, reflected & 0xFFFFFFFF)
        return b"\x0a" + bytes((len(h),)) + h

    def joint_position(self, sequence: int, reflected: int, q, io: bytes = b"") -> bytes:
        """A command message with joint position targets ``q`` (n,) [rad] (not validated here).

        Args:
            sequence: Our sequence counter.
            reflected: The sequence counter of the message answered.
            q: Joint targets (n,) [rad].
            io: Pre-encoded ``writeIORequest`` fields (:func:`encode_write_io`), or none.
        """
        args = self._args
        args[1::2] = q
        self._jv.pack_into(self._body, 4, *args)
        if not io:
            return self.header_only(sequence, reflected) + self._body
        return self.header_only(sequence, reflected) + field_bytes(2, bytes(self._body[2:]) + io)
