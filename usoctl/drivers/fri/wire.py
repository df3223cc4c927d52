"""Protocol Buffers (proto2) wire primitives, as far as FRI needs them.

Varints, field keys, fixed64 doubles, length-delimited fields, unpacked repeated doubles. The
decoding helpers raise :class:`FriDecodeError` (and only that) on malformed input; the callers in
:mod:`.messages` additionally wrap everything, so that no other exception can escape a decoder.
"""

from __future__ import annotations

import struct

from ...errors import UsoctlError

#: Wire types.
VARINT, FIXED64, LENGTH, FIXED32 = 0, 1, 2, 5

_DOUBLE = struct.Struct("<d")
_FIXED32 = struct.Struct("<I")


class FriProtocolError(UsoctlError):
    """The FRI peer violated the protocol (bad message, wrong session state, bad sender)."""


class FriDecodeError(FriProtocolError):
    """A received datagram is not a valid FRI message (truncated, oversized, wrong identifier,
    out-of-range value, malformed protobuf)."""


def encode_varint(value: int) -> bytes:
    """The base-128 varint of a non-negative ``value`` (negative int32: 10-byte two's complement).

    Args:
        value: Integer; negative values are encoded as 64-bit two's complement (proto int32).

    Returns:
        The varint bytes.
    """
    if value < 0:
        value += 1 << 64
    if value < 0x80:
        return bytes((value,))
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def decode_varint(buf: bytes | bytearray | memoryview, pos: int, end: int) -> tuple[int, int]:
    """Read a varint at ``pos``; return ``(value, new_pos)``.

    Raises:
        FriDecodeError: The varint runs past ``end`` or is longer than 10 bytes.
    """
    if pos >= end:
        raise FriDecodeError("truncated varint")
    b = buf[pos]
    if b < 0x80:
        return b, pos + 1
    result = b & 0x7F
    shift = 7
    pos += 1
    while True:
        if pos >= end:
            raise FriDecodeError("truncated varint")
        if shift > 63:
            raise FriDecodeError("varint longer than 10 bytes")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result & 0xFFFFFFFFFFFFFFFF, pos
        shift += 7


def as_int32(value: int) -> int:
    """A decoded varint as a proto int32 (the low 32 bits, signed)."""
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= 1 << 31 else value


def as_uint32(value: int) -> int:
    """A decoded varint as a proto uint32 (the low 32 bits)."""
    return value & 0xFFFFFFFF


_KEYS: dict[int, bytes] = {}  # encoded keys, by tag (FRI uses a few dozen)


def key(field: int, wire_type: int) -> bytes:
    """The encoded key (tag) of ``field`` with ``wire_type``."""
    tag = (field << 3) | wire_type
    k = _KEYS.get(tag)
    if k is None:
        k = _KEYS[tag] = encode_varint(tag)
    return k


def field_varint(field: int, value: int) -> bytes:
    """A varint field (uint32, int32, enum)."""
    return key(field, VARINT) + encode_varint(value)


def field_double(field: int, value: float) -> bytes:
    """A fixed64 double field."""
    return key(field, FIXED64) + _DOUBLE.pack(value)


def field_bytes(field: int, payload: bytes) -> bytes:
    """A length-delimited field (nested message, string, bytes)."""
    return key(field, LENGTH) + encode_varint(len(payload)) + payload


def repeated_doubles(field: int, values) -> bytes:
    """An unpacked repeated double field: every element with its own key."""
    k = key(field, FIXED64)
    return b"".join(k + _DOUBLE.pack(float(v)) for v in values)


def read_double(buf: bytes | memoryview, pos: int, end: int) -> tuple[float, int]:
    """Read a little-endian double at ``pos``; return ``(value, new_pos)``."""
    if pos + 8 > end:
        raise FriDecodeError("truncated double")
    return _DOUBLE.unpack_from(buf, pos)[0], pos + 8


def read_length(buf: bytes | memoryview, pos: int, end: int) -> tuple[int, int]:
    """Read the length prefix of a length-delimited field; return ``(payload_end, payload_pos)``.

    Raises:
        FriDecodeError: The payload runs past ``end``.
    """
    n, pos = decode_varint(buf, pos, end)
    stop = pos + n
    if stop > end:
        raise FriDecodeError(f"length-delimited field of {n} bytes runs past the end")
    return stop, pos


def skip_field(buf: bytes | memoryview, pos: int, end: int, wire_type: int) -> int:
    """Skip the value of an unknown field; return the position after it.

    Raises:
        FriDecodeError: Truncated value or a wire type FRI never uses (groups, 6, 7).
    """
    if wire_type == VARINT:
        return decode_varint(buf, pos, end)[1]
    if wire_type == FIXED64:
        if pos + 8 > end:
            raise FriDecodeError("truncated fixed64")
        return pos + 8
    if wire_type == LENGTH:
        return read_length(buf, pos, end)[0]
    if wire_type == FIXED32:
        if pos + 4 > end:
            raise FriDecodeError("truncated fixed32")
        return pos + 4
    raise FriDecodeError(f"unsupported wire type {wire_type}")
