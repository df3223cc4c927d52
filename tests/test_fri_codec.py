"""FRI codec: round trips, hand-built golden datagrams, strict rejection, decoder fuzzing."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from usoctl.drivers.fri.messages import (
    COMMAND_ID,
    MONITORING_ID,
    CommandEncoder,
    CommandMessage,
    FriIdentifierError,
    IoDirection,
    IoType,
    IoValue,
    MonitoringMessage,
    decode_command,
    decode_monitoring,
    encode_command,
    encode_monitoring,
    encode_write_io,
)
from usoctl.drivers.fri.wire import (
    FriDecodeError,
    decode_varint,
    encode_varint,
    read_length,
    skip_field,
)

Q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7])


# -- hand-built protobuf pieces (independent of the encoder under test) -----------------------


def _d(x: float) -> bytes:
    return struct.pack("<d", x)


def _jv(values) -> bytes:
    """JointValues body: unpacked repeated double, tag 0x09 before every element."""
    return b"".join(b"\x09" + _d(v) for v in values)


def _ld(tag: int, body: bytes) -> bytes:
    assert len(body) < 128
    return bytes((tag, len(body))) + body


def full_monitoring(version: str) -> MonitoringMessage:
    m = MonitoringMessage()
    m.sequence_counter = 123456
    m.reflected_sequence_counter = 42
    m.has_robot_info = True
    m.safety_state = 0
    m.drive_states[:] = [2] * 7
    m.operation_mode = 2
    m.control_mode = 0
    for name, k in (
        ("measured_joint_position", 1.0),
        ("measured_torque", 10.0),
        ("commanded_joint_position", 1.01),
        ("commanded_torque", 11.0),
        ("external_torque", -3.0),
        ("ipo_joint_position", 0.99),
    ):
        getattr(m, name)[:] = Q * k
        setattr(m, "has_" + name, True)
    m.has_commanded_joint_position = version == "1.15"
    m.has_timestamp = True
    m.timestamp_sec = 1_700_000_000
    m.timestamp_nanosec = 999_999_999
    m.session_state = 4
    m.quality = 3
    m.send_period_ms = 5
    m.receive_multiplier = 2
    m.client_command_mode = 1
    m.overlay_type = 1
    m.tracking_performance = 0.75
    return m


SCALARS = [
    "sequence_counter",
    "reflected_sequence_counter",
    "identifier",
    "number_of_joints",
    "safety_state",
    "operation_mode",
    "control_mode",
    "timestamp_sec",
    "timestamp_nanosec",
    "session_state",
    "quality",
    "send_period_ms",
    "receive_multiplier",
    "client_command_mode",
    "overlay_type",
    "tracking_performance",
]


@pytest.mark.parametrize("version", ["1.15", "2.5"])
@pytest.mark.parametrize("with_length", [False, True])
def test_monitoring_round_trip(version, with_length):
    m = full_monitoring(version)
    data = encode_monitoring(m, version, with_length=with_length)
    assert len(data) <= 1500
    d = decode_monitoring(data, version=version)
    for name in SCALARS:
        assert getattr(d, name) == getattr(m, name), name
    assert d.drive_states == m.drive_states
    for name in (
        "measured_joint_position",
        "measured_torque",
        "commanded_joint_position",
        "commanded_torque",
        "external_torque",
        "ipo_joint_position",
    ):
        assert getattr(d, "has_" + name) == getattr(m, "has_" + name), name
        if getattr(m, "has_" + name):
            np.testing.assert_array_equal(getattr(d, name), getattr(m, name))
    assert d.message_length == (len(data) if with_length else -1)


def test_minimal_monitoring_round_trip_and_reuse():
    m = MonitoringMessage()
    m.session_state = 1
    data = encode_monitoring(m, "2.5", with_length=False)
    out = decode_monitoring(encode_monitoring(full_monitoring("2.5")), version="2.5")
    decode_monitoring(data, out)  # the preallocated message is reset, not merged
    assert out.session_state == 1 and out.quality == 0
    assert not out.has_measured_joint_position and not out.has_robot_info


@pytest.mark.parametrize("with_length", [False, True])
def test_command_round_trips(with_length):
    c = CommandMessage()
    c.sequence_counter, c.reflected_sequence_counter = 7, 2**32 - 1
    d = decode_command(encode_command(c, with_length))
    assert (d.sequence_counter, d.reflected_sequence_counter) == (7, 2**32 - 1)
    assert not d.has_joint_position
    c.has_joint_position = c.has_joint_torque = c.has_wrench = True
    c.joint_position[:] = Q
    c.joint_torque[:] = -Q
    c.wrench[:] = np.arange(6.0)
    d = decode_command(encode_command(c, with_length))
    np.testing.assert_array_equal(d.joint_position, Q)
    np.testing.assert_array_equal(d.joint_torque, -Q)
    np.testing.assert_array_equal(d.wrench, np.arange(6.0))


@settings(max_examples=200, deadline=None)
@given(
    seq=st.integers(0, 2**32 - 1),
    refl=st.integers(0, 2**32 - 1),
    q=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=7, max_size=7),
)
def test_command_encoder_matches_the_generic_encoder(seq, refl, q):
    enc = CommandEncoder()
    c = CommandMessage()
    c.sequence_counter, c.reflected_sequence_counter = seq, refl
    assert enc.header_only(seq, refl) == encode_command(c)
    c.has_joint_position = True
    c.joint_position[:] = q
    data = enc.joint_position(seq, refl, q)
    assert data == encode_command(c)
    d = decode_command(data)
    np.testing.assert_array_equal(d.joint_position, np.asarray(q))


# -- golden datagrams, built by hand from the protocol facts -----------------------------------

# 0x34001 = 212993 = 1 + 0 * 2^7 + 13 * 2^14 -> varint 81 80 0D
CMD_ID_VARINT = b"\x81\x80\x0d"
# 0x245142 = 2380098 = 0x42 + 0x22 * 2^7 + 0x11 * 2^14 + 1 * 2^21 -> varint C2 A2 91 01
MON_ID_VARINT = b"\xc2\xa2\x91\x01"


def golden_command() -> bytes:
    header = b"\x08" + CMD_ID_VARINT + b"\x10\x05" + b"\x18\x96\x01"  # seq 5, reflected 150
    command_data = _ld(0x0A, _jv(Q))  # field 1 jointPosition
    return _ld(0x0A, header) + _ld(0x12, command_data)


def golden_monitoring() -> bytes:
    header = b"\x08" + MON_ID_VARINT + b"\x10\xac\x02" + b"\x18\x04"  # seq 300, reflected 4
    robot_info = b"\x08\x07" + b"\x10\x00" + b"\x28\x02" * 7 + b"\x30\x02" + b"\x38\x00"
    monitor_data = _ld(0x0A, _jv(Q)) + _ld(0x2A, _jv(-Q))  # measured position, external torque
    connection = b"\x08\x04" + b"\x10\x03" + b"\x18\x05" + b"\x20\x01"  # ACTIVE, EXCELLENT, 5, 1
    ipo = _ld(0x0A, _jv(Q * 0.5)) + b"\x50\x01" + b"\x58\x01"  # POSITION, JOINT overlay
    return (
        _ld(0x0A, header)
        + _ld(0x12, robot_info)
        + b"\x1a\x82\x01" + monitor_data  # 2 x 65 = 130 bytes: varint 82 01
        + _ld(0x22, connection)
        + _ld(0x2A, ipo)
    )  # fmt: skip


def test_golden_command_decodes_and_encodes_identically():
    data = golden_command()
    d = decode_command(data)
    assert d.identifier == COMMAND_ID
    assert (d.sequence_counter, d.reflected_sequence_counter) == (5, 150)
    np.testing.assert_array_equal(d.joint_position, Q)
    assert CommandEncoder().joint_position(5, 150, Q) == data
    assert CommandEncoder().header_only(5, 150) == _ld(
        0x0A, b"\x08" + CMD_ID_VARINT + b"\x10\x05\x18\x96\x01"
    )


def test_golden_monitoring_decodes_and_encodes_identically():
    data = golden_monitoring()
    d = decode_monitoring(data, version="2.5")
    assert d.identifier == MONITORING_ID
    assert (d.sequence_counter, d.reflected_sequence_counter) == (300, 4)
    assert d.number_of_joints == 7 and d.drive_states == [2] * 7 and d.operation_mode == 2
    assert (d.session_state, d.quality, d.send_period_ms, d.receive_multiplier) == (4, 3, 5, 1)
    np.testing.assert_array_equal(d.measured_joint_position, Q)
    np.testing.assert_array_equal(d.external_torque, -Q)
    np.testing.assert_array_equal(d.ipo_joint_position, Q * 0.5)
    assert not d.has_measured_torque and not d.has_commanded_joint_position
    assert d.client_command_mode == 1 and d.overlay_type == 1
    assert math.isnan(d.tracking_performance)
    assert encode_monitoring(d, "2.5", with_length=False) == data
    assert decode_monitoring(data, version="1.15").session_state == 4


# -- rejection -------------------------------------------------------------------------------


def _top_level_boundaries(data: bytes) -> set[int]:
    pos, out = 0, {0}
    while pos < len(data):
        tag, pos = decode_varint(data, pos, len(data))
        pos = skip_field(data, pos, len(data), tag & 7)
        out.add(pos)
    return out


@pytest.mark.parametrize("kind", ["monitoring", "command"])
def test_every_truncation_is_rejected(kind):
    if kind == "monitoring":
        data = encode_monitoring(full_monitoring("2.5"), "2.5", with_length=True)
        decode = decode_monitoring
    else:
        data = golden_command() + b"\x7a\x02\x08" + bytes((len(golden_command()) + 4,))
        decode = decode_command
        assert decode(data).message_length == len(data)
    # With endOfMessageData.messageLength even a cut at a field boundary is detected; the only
    # prefixes that may decode are those ending on a top-level boundary before field 15.
    boundaries = _top_level_boundaries(data)
    for n in range(len(data)):
        try:
            decode(data[:n])
        except FriDecodeError:
            continue
        assert n in boundaries and n < len(data)


def _mutate(data: bytes, old: bytes, new: bytes) -> bytes:
    assert data.count(old) >= 1
    return data.replace(old, new, 1)


def test_wrong_identifier_is_rejected_with_its_own_type():
    with pytest.raises(FriIdentifierError):
        decode_monitoring(golden_command())
    with pytest.raises(FriIdentifierError):
        decode_command(golden_monitoring())
    # A well-formed monitoring message with a third identifier.
    bad = _mutate(golden_monitoring(), MON_ID_VARINT, b"\xc3\xa2\x91\x01")
    with pytest.raises(FriIdentifierError, match="0x245143"):
        decode_monitoring(bad)


def test_oversized_and_empty_are_rejected():
    data = golden_monitoring()
    padded = data + b"\x82\x01" + encode_varint(1500) + bytes(1500)  # unknown field 16
    with pytest.raises(FriDecodeError, match="exceeds 1500"):
        decode_monitoring(padded)
    with pytest.raises(FriDecodeError, match="empty"):
        decode_monitoring(b"")
    # An unknown field within the size limit is skipped (proto2).
    ok = data + b"\x82\x01\x03abc"
    assert decode_monitoring(ok).sequence_counter == 300


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        (b"\x22\x08\x08\x04", b"\x22\x08\x08\x07", "sessionState 7"),
        (b"\x08\x04\x10\x03", b"\x08\x04\x10\x09", "quality 9"),
        (b"\x18\x05\x20\x01", b"\x18\x00\x20\x01", "sendPeriod 0 ms out of range 1..100"),
        (b"\x18\x05\x20\x01", b"\x18\x65\x20\x01", "sendPeriod 101 ms"),
        (b"\x18\x05\x20\x01", b"\x18\x05\x20\x65", "receiveMultiplier 101 out of range"),
        (b"\x12\x16\x08\x07", b"\x12\x16\x08\x06", "numberOfJoints 6"),
        (b"\x10\x00\x28\x02", b"\x10\x05\x28\x02", "safetyState 5"),
        (b"\x28\x02\x30\x02", b"\x28\x03\x30\x02", "driveState 3"),
        (b"\x50\x01", b"\x50\x07", "clientCommandMode 7"),
        (b"\x58\x01", b"\x58\x03", "overlayType 3"),
        (b"\x09" + _d(Q[0]), b"\x09" + _d(math.nan), "out of range"),
        (b"\x09" + _d(Q[0]), b"\x09" + _d(7.0), "out of range"),
        (b"\x1a\x82\x01\x0a\x3f", b"\x1a\x82\x01\x0a\xff", "runs past"),
    ],
)
def test_out_of_range_values_are_rejected(old, new, match):
    with pytest.raises(FriDecodeError, match=match):
        decode_monitoring(_mutate(golden_monitoring(), old, new))


# -- every value the schema allows and no command depends on is accepted ----------------------


def test_receive_multiplier_0_means_1():
    data = _mutate(golden_monitoring(), b"\x18\x05\x20\x01", b"\x18\x05\x20\x00")
    assert decode_monitoring(data).receive_multiplier == 1
    absent = _mutate(golden_monitoring(), b"\x18\x05\x20\x01", b"\x18\x05")
    absent = absent.replace(b"\x22\x08\x08\x04", b"\x22\x06\x08\x04", 1)
    assert decode_monitoring(absent).receive_multiplier == 0  # absent: the client takes 1


@pytest.mark.parametrize(("period", "multiplier"), [(1, 1), (100, 1), (5, 100), (10, 0)])
def test_the_whole_range_of_send_period_and_receive_multiplier_is_accepted(period, multiplier):
    m = full_monitoring("2.5")
    m.send_period_ms, m.receive_multiplier = period, multiplier
    d = decode_monitoring(encode_monitoring(m))
    assert (d.send_period_ms, d.receive_multiplier) == (period, multiplier or 0)


@pytest.mark.parametrize("value", [math.nan, math.inf, -0.5, 2.0])
def test_any_tracking_performance_is_accepted(value):
    m = full_monitoring("2.5")
    m.tracking_performance = value
    d = decode_monitoring(encode_monitoring(m))
    assert d.tracking_performance == value or (
        math.isnan(value) and math.isnan(d.tracking_performance)
    )


@pytest.mark.parametrize("nanosec", [999_999_999, 1_000_000_000, 2**32 - 1])
def test_any_timestamp_is_accepted(nanosec):
    m = full_monitoring("2.5")
    m.timestamp_sec, m.timestamp_nanosec = 2**32 - 1, nanosec
    d = decode_monitoring(encode_monitoring(m))
    assert (d.timestamp_sec, d.timestamp_nanosec) == (2**32 - 1, nanosec)


# -- digital IO: monitorData.readIORequest, commandData.writeIORequest -------------------------

IOS = [
    IoValue("USGenerator.On", IoType.BOOLEAN, IoDirection.OUTPUT, 1),
    IoValue("USGenerator.Ready", IoType.BOOLEAN, IoDirection.INPUT, 0),
    IoValue("Cell.Mask", IoType.DIGITAL, IoDirection.OUTPUT, 2**64 - 1),
    IoValue("Cell.Pressure", IoType.ANALOG, IoDirection.INPUT, None, -1.5),
]


def test_io_values_round_trip_in_monitoring_and_command():
    m = full_monitoring("2.5")
    m.io_values[:] = IOS
    d = decode_monitoring(encode_monitoring(m))
    assert d.io_values == IOS
    assert decode_monitoring(encode_monitoring(full_monitoring("2.5"))).io_values == []
    c = CommandMessage()
    c.has_joint_position = True
    c.joint_position[:] = Q
    c.io_values[:] = IOS[:1]
    data = encode_command(c)
    assert CommandEncoder().joint_position(0, 0, Q, encode_write_io(IOS[:1])) == data
    d = decode_command(data)
    np.testing.assert_array_equal(d.joint_position, Q)
    assert d.io_values == IOS[:1]
    decode_command(CommandEncoder().joint_position(0, 0, Q), d)  # reset, not merged
    assert d.io_values == []


def test_golden_io_value():
    # FriIOValue {name "A.B", type BOOLEAN 0, direction OUTPUT 1, digitalValue 1}
    io = _ld(0x0A, b"A.B") + b"\x10\x00" + b"\x18\x01" + b"\x20\x01"
    data = golden_command().replace(
        _ld(0x12, _ld(0x0A, _jv(Q))), _ld(0x12, _ld(0x0A, _jv(Q)) + _ld(0x2A, io)), 1
    )
    d = decode_command(data)
    assert d.io_values == [IoValue("A.B", IoType.BOOLEAN, IoDirection.OUTPUT, 1)]
    assert encode_command(d) == data
    # The optional type and direction default to BOOLEAN, INPUT; the name is required.
    bare = data.replace(_ld(0x2A, io), _ld(0x2A, _ld(0x0A, b"A.B")), 1)
    bare = bare.replace(bytes((0x12, 0x41 + len(io) + 2)), bytes((0x12, 0x41 + 7)), 1)
    assert decode_command(bare).io_values == [IoValue("A.B")]
    for bad, match in (
        (io.replace(_ld(0x0A, b"A.B"), b""), "lacks its required name"),
        (io.replace(b"\x10\x00", b"\x10\x03"), "writeIORequest.type 3"),
        (io.replace(b"\x18\x01", b"\x18\x02"), "writeIORequest.direction 2"),
    ):
        msg = golden_command().replace(
            _ld(0x12, _ld(0x0A, _jv(Q))), _ld(0x12, _ld(0x0A, _jv(Q)) + _ld(0x2A, bad)), 1
        )
        with pytest.raises(FriDecodeError, match=match):
            decode_command(msg)


def test_wrong_joint_count_and_missing_required_fields():
    six = golden_monitoring().replace(_ld(0x0A, _jv(Q)), _ld(0x0A, _jv(Q[:6])), 1)
    with pytest.raises(FriDecodeError):
        decode_monitoring(six)
    header_only = _ld(0x0A, b"\x08" + MON_ID_VARINT + b"\x10\x01\x18\x00")
    with pytest.raises(FriDecodeError, match="connectionInfo"):
        decode_monitoring(header_only)
    no_seq = _ld(0x0A, b"\x08" + MON_ID_VARINT + b"\x18\x00") + _ld(0x22, b"\x08\x00\x10\x00")
    with pytest.raises(FriDecodeError, match="required"):
        decode_monitoring(no_seq)
    with pytest.raises(FriDecodeError, match="without header"):
        decode_monitoring(_ld(0x22, b"\x08\x00\x10\x00"))
    with pytest.raises(FriDecodeError, match="wire type"):
        decode_monitoring(b"\x0b\x0c")  # field 1 as a group


def test_version_mismatch_is_named():
    v1 = encode_monitoring(full_monitoring("1.15"), "1.15")
    with pytest.raises(FriDecodeError, match=r"1\.x"):
        decode_monitoring(v1, version="2.5")
    v2 = (
        golden_monitoring()
        .replace(b"\x1a\x82\x01", b"\x1a\x86\x01", 1)
        .replace(_ld(0x2A, _jv(-Q)), _ld(0x2A, _jv(-Q)) + b"\x4a\x02\x08\x00", 1)
    )
    assert decode_monitoring(v2, version="2.5").sequence_counter == 300
    with pytest.raises(FriDecodeError, match=r"2\.x"):
        decode_monitoring(v2, version="1.15")


# -- fuzzing: only the typed error escapes ----------------------------------------------------


def _with_io(m: MonitoringMessage) -> MonitoringMessage:
    m.io_values[:] = IOS
    return m


VALID = [
    golden_monitoring(),
    golden_command(),
    encode_monitoring(full_monitoring("1.15"), "1.15"),
    encode_monitoring(_with_io(full_monitoring("2.5")), "2.5"),
    CommandEncoder().joint_position(1, 2, Q, encode_write_io(IOS)),
]


def _decode_all(data: bytes) -> None:
    for decode in (
        lambda b: decode_monitoring(b, version="2.5"),
        lambda b: decode_monitoring(b, version="1.15"),
        decode_command,
    ):
        try:
            decode(data)
        except FriDecodeError:
            pass


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=1600))
def test_fuzz_arbitrary_bytes(data):
    _decode_all(data)


@settings(max_examples=600, deadline=None)
@given(
    base=st.sampled_from(VALID),
    edits=st.lists(
        st.tuples(st.sampled_from(["flip", "insert", "delete", "set"]), st.integers(0, 2000),
                  st.integers(0, 255)),
        min_size=1,
        max_size=6,
    ),
)  # fmt: skip
def test_fuzz_mutated_messages(base, edits):
    data = bytearray(base)
    for op, at, value in edits:
        i = at % (len(data) + 1)
        if op == "insert":
            data[i:i] = bytes((value,))
        elif data and i < len(data):
            if op == "flip":
                data[i] ^= 1 << (value % 8)
            elif op == "delete":
                del data[i]
            else:
                data[i] = value
    _decode_all(bytes(data))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**64 - 1))
def test_varint_round_trip(v):
    data = encode_varint(v) + b"\xff"
    assert decode_varint(data, 0, len(data)) == (v, len(data) - 1)


def test_length_prefix_past_the_end():
    with pytest.raises(FriDecodeError):
        read_length(b"\x05ab", 0, 3)
