"""FRI fast path: the per-cycle decode and encode at offsets learned from the first message.

A controller sends the same message every cycle but for a few values: the sequence counters,
the timestamp, the session state / quality / safety state, the joint arrays and the tracking
performance. :class:`FastMonitoringDecoder` decodes a datagram fully once (the reference,
:func:`~.messages.decode_monitoring`), learns where those values sit (their byte offsets and
varint lengths) and takes every other byte as the *skeleton* of the layout: keys, lengths, the
identifier, robot info, send period, IO values, unknown fields. The next datagram of the same
length whose skeleton is byte-for-byte the same is decoded by one gather of its bytes into a
preallocated buffer: the skeleton compared, the doubles read as one float64 view and checked
as the full decoder checks them, the varints decoded at their offsets with their lengths
checked. Anything else (another length, a skeleton byte changed, a varint of another length, a
value out of range) falls back to the full decode, which raises its typed error or succeeds and
re-learns the layout. So the fast path gives exactly what the full decoder gives, or defers to
it; it never returns a value the full decoder would not.

Why that is exact: the full decoder's walk through a message depends only on its keys, lengths
and varint sizes, all in the skeleton or checked; what differs between two messages of one
layout is only the value bytes, decoded here with the full decoder's own semantics (uint32
counters, enum ranges, joint-value ranges with NaN refused, tracking performance as sent).

:class:`FastCommandEncoder` keeps the whole FRICommandMessage (header, commandData with the
joint positions, the ``writeIORequest`` fields) as one template and patches the two counters
and the seven doubles in place; byte-identical to :class:`~.messages.CommandEncoder` (a new
template when a counter's varint length or the IO fields change).

The layouts learnt are the canonical ones (each tracked field once, joint values unpacked with
a key per value, as KUKA's controller and ``usoctl sim-robot`` send them); a message the
learner does not take is decoded fully every cycle (counted in :attr:`FastMonitoringDecoder.
counts`).
"""

from __future__ import annotations

import struct

import numpy as np

from ...errors import ConfigError
from .messages import (
    COMMAND_ID,
    MAX_JOINT_POSITION,
    MAX_MESSAGE_BYTES,
    MAX_TORQUE,
    N_JOINTS,
    CommandEncoder,
    MonitoringMessage,
    check_version,
    decode_monitoring,
)
from .wire import FIXED64, LENGTH, VARINT, FriDecodeError, decode_varint

_RECV_BYTES = 2048  # > MAX_MESSAGE_BYTES, so that an oversized datagram is seen as such
_MAX_LAYOUTS = 8  # layouts kept (message lengths seen), oldest dropped first
_U64 = struct.Struct("<Q")  # a varint of up to 5 bytes is read as the low bytes of one uint64

# Scalar attributes copied from the learnt message into a message the fast path fills for
# the first time in a layout (all but the per-cycle values, which are decoded every cycle).
_SCALARS = (
    "identifier",
    "has_robot_info",
    "number_of_joints",
    "operation_mode",
    "control_mode",
    "has_measured_joint_position",
    "has_measured_torque",
    "has_commanded_joint_position",
    "has_commanded_torque",
    "has_external_torque",
    "has_timestamp",
    "timestamp_sec",
    "timestamp_nanosec",
    "send_period_ms",
    "receive_multiplier",
    "has_ipo_joint_position",
    "client_command_mode",
    "overlay_type",
    "tracking_performance",
    "message_length",
    "sequence_counter",
    "reflected_sequence_counter",
    "safety_state",
    "session_state",
    "quality",
)

# (submessage field, field) of the per-cycle joint arrays -> (attribute, range bound)
_ARRAYS = {
    (3, 1): ("measured_joint_position", MAX_JOINT_POSITION),
    (3, 2): ("measured_torque", MAX_TORQUE),
    (3, 3): ("commanded_joint_position", MAX_JOINT_POSITION),
    (3, 4): ("commanded_torque", MAX_TORQUE),
    (3, 5): ("external_torque", MAX_TORQUE),
    (5, 1): ("ipo_joint_position", MAX_JOINT_POSITION),
}
# (submessage field, field) of the per-cycle uint32 varints -> attribute
_COUNTERS = {
    (1, 2): "sequence_counter",
    (1, 3): "reflected_sequence_counter",
    (15, 1): "timestamp_sec",  # monitorData.timestamp (nested one level deeper)
    (15, 2): "timestamp_nanosec",
}
# (submessage field, field) of the per-cycle enums -> (attribute, largest value)
_ENUMS = {
    (2, 2): ("safety_state", 3),
    (4, 1): ("session_state", 4),
    (4, 2): ("quality", 3),
}
_TRACKING = (5, 12)  # ipoData.trackingPerformance: any double, as sent
_SUBMESSAGES = (1, 2, 3, 4, 5)  # the top-level fields whose insides are learnt


class _Unlearnable(Exception):
    """The message is valid but not of a layout the fast path takes (decoded fully)."""


class _Layout:
    """Where the per-cycle values of one message layout sit.

    Attributes:
        length: Datagram length [B].
        gather: (g,) byte indices into the receive buffer: first the bytes of the ``k``
            doubles (8 each: the joint values, then trackingPerformance), then the skeleton's.
        gathered: (g,) uint8 buffer the bytes are gathered into; ``values`` (k,) its doubles,
            ``values_checked`` (c,) those range-checked (the joint values), ``skeleton_part``
            (s,) its skeleton bytes; ``abs``, ``in_range`` (c,) scratch.
        skeleton: The skeleton's s bytes as learnt.
        all_in_range: ``in_range``'s bytes when every value is in range.
        bounds: (c,) range bound of each joint value [rad] / [Nm].
        arrays: (attribute, (n,) view of ``values``) of each joint array.
        tracking: (1,) view of ``values`` at trackingPerformance (None: absent).
        counters: (attribute, offset, byte mask, continuation-bit mask, continuation bits) of
            each uint32 varint (:func:`_counter`).
        enums: (attribute, offset, largest value) of each one-byte enum.
        template: The learnt message, from which a message new to the layout is filled.
    """

    __slots__ = (
        "abs",
        "all_in_range",
        "arrays",
        "bounds",
        "counters",
        "enums",
        "gather",
        "gathered",
        "generation",
        "in_range",
        "length",
        "skeleton",
        "skeleton_part",
        "template",
        "tracking",
        "values",
        "values_checked",
    )
    abs: np.ndarray
    all_in_range: bytes
    arrays: tuple[tuple[str, np.ndarray], ...]
    bounds: np.ndarray
    counters: tuple[tuple[str, int, int, int, int], ...]
    enums: tuple[tuple[str, int, int], ...]
    gather: np.ndarray
    gathered: np.ndarray
    generation: int
    in_range: np.ndarray
    length: int
    skeleton: bytes
    skeleton_part: np.ndarray
    template: MonitoringMessage
    tracking: np.ndarray | None
    values: np.ndarray
    values_checked: np.ndarray


def _learn(data: bytes, msg: MonitoringMessage, generation: int) -> _Layout:
    """The layout of ``data``, which the full decoder accepted into ``msg``.

    Raises:
        _Unlearnable: A tracked field given twice, joint values not in the canonical unpacked
            form, a non-canonical enum, or anything the learner does not expect.
    """
    walk = _LayoutWalk(data, msg.n_joints)
    walk.message()
    return _layout(walk, msg, generation)


class _LayoutWalk:
    """One walk through a message the full decoder accepted, noting where the per-cycle values
    sit: every byte of a value is *variable*, every other byte is the skeleton.

    Attributes:
        data: The datagram.
        n_joints: Joints of the message (values per joint array).
        variable: (len(data),) True at the bytes of a per-cycle value.
        doubles: (offset, range bound) of each joint value, in message order.
        arrays: (attribute, index of its first value in ``doubles``, count) of each joint array.
        tracking: Offset of trackingPerformance's double (-1: absent).
        counters: :func:`_counter` of each uint32 varint.
        enums: (attribute, offset, largest value) of each one-byte enum.
        seen: The tracked fields met so far (each may be given once).
    """

    def __init__(self, data: bytes, n_joints: int) -> None:
        self.data = data
        self.n_joints = n_joints
        self.variable = np.zeros(len(data), dtype=bool)
        self.doubles: list[tuple[int, float]] = []
        self.arrays: list[tuple[str, int, int]] = []
        self.tracking = -1
        self.counters: list[tuple[str, int, int, int, int]] = []
        self.enums: list[tuple[str, int, int]] = []
        self.seen: set = set()

    def once(self, where) -> None:
        """Note the tracked field ``where``; raise if it was given before."""
        if where in self.seen:
            raise _Unlearnable(f"{where} given twice")
        self.seen.add(where)

    def varint_at(self, pos: int, end: int) -> tuple[int, int]:
        """Mark the varint at ``pos`` variable; its (offset, length [B])."""
        start = pos
        _, pos = decode_varint(self.data, pos, end)
        self.variable[start:pos] = True
        return start, pos - start

    def skip(self, wt: int, pos: int, end: int) -> int:
        """Skip the value of wire type ``wt`` at ``pos`` (a field not tracked); the position
        after it."""
        if wt == VARINT:
            _, pos = decode_varint(self.data, pos, end)
        elif wt == FIXED64:
            pos += 8
        elif wt == LENGTH:
            size, pos = decode_varint(self.data, pos, end)
            pos += size
        elif wt == 5:
            pos += 4
        else:
            raise _Unlearnable(f"wire type {wt}")
        return pos

    def message(self) -> None:
        """Walk the top-level fields, into each submessage whose insides are learnt."""
        data, n = self.data, len(self.data)
        pos = 0
        while pos < n:
            tag, pos = decode_varint(data, pos, n)
            field, wt = tag >> 3, tag & 7
            if wt == LENGTH and field in _SUBMESSAGES:
                size, pos = decode_varint(data, pos, n)
                self.once(("top", field))
                self.submessage(field, pos, pos + size)
                pos += size
            else:
                pos = self.skip(wt, pos, n)
        if pos != n:
            raise _Unlearnable("a field runs past the message")
        if not any(a == "sequence_counter" for a, *_ in self.counters) or not any(
            a == "session_state" for a, _, _ in self.enums
        ):
            raise _Unlearnable("no sequence counter or session state at a known place")

    def submessage(self, sub: int, pos: int, end: int) -> None:
        """Walk the fields of top-level submessage ``sub`` in ``data[pos:end]``."""
        while pos < end:
            tag, pos = decode_varint(self.data, pos, end)
            field, wt = tag >> 3, tag & 7
            where = (sub, field)
            if where in _ARRAYS and wt == LENGTH:
                self.once(where)
                pos = self.joint_array(_ARRAYS[where], pos, end)
            elif where in _COUNTERS and wt == VARINT and sub == 1:
                self.once(where)
                off, size = self.varint_at(pos, end)
                self.counters.append(_counter(_COUNTERS[where], off, size))
                pos = off + size
            elif where in _ENUMS and wt == VARINT:
                self.once(where)
                off, size = self.varint_at(pos, end)
                if size != 1:
                    raise _Unlearnable(f"{_ENUMS[where][0]} in {size} bytes")
                attr, top = _ENUMS[where]
                self.enums.append((attr, off, top))
                pos = off + 1
            elif where == _TRACKING and wt == FIXED64:
                self.once(where)
                self.tracking = pos
                self.variable[pos : pos + 8] = True
                pos += 8
            elif where == (3, 15) and wt == LENGTH:
                self.once(where)
                pos = self.timestamp(pos, end)
            else:
                pos = self.skip(wt, pos, end)
        if pos != end:
            raise _Unlearnable("a field runs past its submessage")

    def joint_array(self, attr_bound: tuple[str, float], pos: int, end: int) -> int:
        """The joint array (attribute, range bound) whose length is at ``pos``, which must be in
        the canonical unpacked form (a key 0x09 before each double); the position after it."""
        attr, bound = attr_bound
        data, nj = self.data, self.n_joints
        size, pos = decode_varint(data, pos, end)
        if size != 9 * nj or any(data[pos + 9 * i] != 0x09 for i in range(nj)):
            raise _Unlearnable(f"{attr} not in the canonical unpacked form")
        self.arrays.append((attr, len(self.doubles), nj))
        for i in range(nj):
            off = pos + 9 * i + 1
            self.doubles.append((off, bound))
            self.variable[off : off + 8] = True
        return pos + size

    def timestamp(self, pos: int, end: int) -> int:
        """monitorData.timestamp, whose length is at ``pos``: its two uint32 varints (seconds,
        nanoseconds) are counters; the position after it."""
        size, pos = decode_varint(self.data, pos, end)
        stop = pos + size
        while pos < stop:
            tag, pos = decode_varint(self.data, pos, stop)
            ts = (15, tag >> 3)
            if ts in _COUNTERS and tag & 7 == VARINT:
                self.once(ts)
                off, size = self.varint_at(pos, stop)
                self.counters.append(_counter(_COUNTERS[ts], off, size))
                pos = off + size
            else:
                raise _Unlearnable(f"timestamp field {tag >> 3}")
        return pos


def _layout(walk: _LayoutWalk, msg: MonitoringMessage, generation: int) -> _Layout:
    """The :class:`_Layout` of the message ``walk`` went through (decoded into ``msg``): the
    gather indices, the preallocated buffers and views, the skeleton and the template."""
    data, doubles, tracking = walk.data, walk.doubles, walk.tracking
    lay = _Layout()
    lay.length = len(data)
    lay.generation = generation
    offsets = [off for off, _ in doubles] + ([tracking] if tracking >= 0 else [])
    k, kc = len(offsets), len(doubles)
    double_bytes = (np.array(offsets, dtype=np.intp)[:, None] + np.arange(8)).ravel()
    skeleton_pos = np.flatnonzero(~walk.variable)
    lay.gather = np.concatenate([double_bytes, skeleton_pos]).astype(np.intp)
    lay.skeleton = np.frombuffer(bytes(data), dtype=np.uint8)[skeleton_pos].tobytes()
    lay.gathered = g = np.zeros(lay.gather.size, dtype=np.uint8)
    lay.values = vals = g[: 8 * k].view(np.float64)
    lay.values_checked = vals[:kc]
    lay.skeleton_part = g[8 * k :]
    lay.bounds = np.array([b for _, b in doubles], dtype=float)
    lay.abs = np.zeros(kc)
    lay.in_range = np.zeros(kc, dtype=bool)
    lay.all_in_range = np.ones(kc, dtype=bool).tobytes()
    lay.arrays = tuple((attr, vals[start : start + count]) for attr, start, count in walk.arrays)
    lay.tracking = vals[k - 1 : k] if tracking >= 0 else None
    lay.counters = tuple(walk.counters)
    lay.enums = tuple(walk.enums)
    tmpl = MonitoringMessage(msg.n_joints)
    _copy_message(msg, tmpl)
    lay.template = tmpl
    return lay


def _counter(attr: str, off: int, size: int) -> tuple[str, int, int, int, int]:
    """How to read the uint32 varint of ``size`` bytes at ``off`` from one uint64 (its low
    ``size`` bytes): the byte mask, the continuation-bit mask and the bits expected (set in
    every byte but the last).

    Raises:
        _Unlearnable: A varint longer than 5 bytes (a uint32 needs at most 5).
    """
    if size > 5:
        raise _Unlearnable(f"{attr} in {size} bytes")
    keep = (1 << (8 * size)) - 1
    want = sum(0x80 << (8 * i) for i in range(size - 1))
    return attr, off, keep, 0x8080808080 & keep, want


def _copy_message(src: MonitoringMessage, dst: MonitoringMessage) -> None:
    """Every field of ``src`` into ``dst`` (arrays copied, IO values shared)."""
    for name in _SCALARS:
        setattr(dst, name, getattr(src, name))
    for attr, _ in _ARRAYS.values():
        getattr(dst, attr)[:] = getattr(src, attr)
    dst.drive_states[:] = src.drive_states
    dst.io_values[:] = src.io_values


class FastMonitoringDecoder:
    """FRIMonitoringMessage decoder over a receive buffer, with learnt layouts (module doc).

    Receive each datagram into :attr:`buffer` (``recvfrom_into``), then call
    :meth:`decode` with its length.

    Args:
        n_joints: Joints of the robot.
        version: FRI version the controller is expected to speak ("1.15" or "2.5").

    Attributes:
        buffer: The receive buffer (bytearray of 2048 B).
        counts: ``fast`` (decoded at learnt offsets), ``full`` (fully decoded), ``learned``
            (layouts learnt), ``unlearnable`` (valid messages of no fast layout; the last
            one's reason in ``last_unlearnable``).
    """

    def __init__(self, n_joints: int = N_JOINTS, version: str = "2.5"):
        self.n_joints = n_joints
        self.version = check_version(version)
        self.buffer = bytearray(_RECV_BYTES)
        self._view = memoryview(self.buffer)
        self._u8 = np.frombuffer(self.buffer, dtype=np.uint8)
        self._layouts: dict[int, _Layout] = {}
        self._filled: dict[int, tuple[MonitoringMessage, int]] = {}  # id -> (msg, generation)
        self._generation = 0
        self.counts = {"fast": 0, "full": 0, "learned": 0, "unlearnable": 0}
        self.last_unlearnable = ""  # why the last valid message was not learnt

    def decode_bytes(self, data, out: MonitoringMessage | None = None) -> MonitoringMessage:
        """Copy ``data`` into :attr:`buffer` and :meth:`decode` it (tests, benches).

        Raises:
            FriDecodeError: As :func:`~.messages.decode_monitoring`.
        """
        n = len(data)
        if n > _RECV_BYTES:
            raise FriDecodeError(f"message of {n} bytes exceeds {MAX_MESSAGE_BYTES}")
        self.buffer[:n] = data
        return self.decode(n, out if out is not None else MonitoringMessage(self.n_joints))

    def decode(self, n: int, out: MonitoringMessage) -> MonitoringMessage:
        """Decode the ``n`` bytes at the start of :attr:`buffer` into ``out``.

        Returns:
            ``out``, equal in every field to what :func:`~.messages.decode_monitoring` gives.

        Raises:
            FriDecodeError: Whatever :func:`~.messages.decode_monitoring` raises for these bytes
                (the fast path defers to it for anything it does not take).
        """
        lay = self._layouts.get(n)
        if lay is not None and self._fast(lay, out):
            self.counts["fast"] += 1
            return out
        return self._full(n, out)

    # -- internals ---------------------------------------------------------------------------

    def _fast(self, lay: _Layout, out: MonitoringMessage) -> bool:
        """Decode at the layout's offsets; False (``out`` undefined) if the bytes do not fit."""
        np.take(self._u8, lay.gather, out=lay.gathered, mode="clip")
        # (bytes comparisons: cheaper than a numpy reduction on arrays this small)
        if lay.skeleton_part.tobytes() != lay.skeleton:
            return False
        np.abs(lay.values_checked, out=lay.abs)
        # NaN fails the comparison: a non-finite joint value is refused, as in the full decode
        np.less_equal(lay.abs, lay.bounds, out=lay.in_range)
        if lay.in_range.tobytes() != lay.all_in_range:
            return False
        filled = self._filled.get(id(out))
        if filled is None or filled[0] is not out or filled[1] != lay.generation:
            _copy_message(lay.template, out)
            if len(self._filled) > 8:
                self._filled.clear()
            self._filled[id(out)] = (out, lay.generation)
        buf = self.buffer
        unpack = _U64.unpack_from  # (off + 8 <= 1508 < the buffer's 2048 B)
        for attr, off, keep, cont, want in lay.counters:
            r = unpack(buf, off)[0] & keep
            if r & cont != want:  # a varint of another length: another layout
                return False
            r &= 0x7F7F7F7F7F  # the 7-bit groups, byte i's at bit 8 i, moved to bit 7 i:
            v = r & 0x7F | r >> 1 & 0x3F80 | r >> 2 & 0x1FC000 | r >> 3 & 0xFE00000
            setattr(out, attr, (v | r >> 4 & 0x7F0000000) & 0xFFFFFFFF)
        for attr, off, top in lay.enums:
            v = buf[off]
            if v > top:  # also refuses a continuation byte (>= 0x80): another layout
                return False
            setattr(out, attr, v)
        for attr, view in lay.arrays:
            np.copyto(getattr(out, attr), view)
        if lay.tracking is not None:
            out.tracking_performance = float(lay.tracking[0])
        return True

    def _full(self, n: int, out: MonitoringMessage) -> MonitoringMessage:
        self.counts["full"] += 1
        self._filled.pop(id(out), None)
        self._layouts.pop(n, None)  # a layout that did not fit is learnt anew
        decode_monitoring(self._view[:n], out, self.version)
        data = bytes(self._view[:n])
        self._generation += 1
        try:
            lay = _learn(data, out, self._generation)
        except Exception as e:  # _Unlearnable; or a learner bug: it must not fail the message
            self.counts["unlearnable"] += 1
            self.last_unlearnable = f"{type(e).__name__}: {e}"
            return out
        if len(self._layouts) >= _MAX_LAYOUTS:
            self._layouts.pop(next(iter(self._layouts)))
        self._layouts[n] = lay
        self._filled[id(out)] = (out, lay.generation)
        self.counts["learned"] += 1
        return out


class FastCommandEncoder:
    """FRICommandMessage with joint positions, from a template patched in place (module doc).

    Byte-identical to :meth:`~.messages.CommandEncoder.joint_position`. The returned bytearray
    is the template itself: valid until the next call.

    Args:
        n_joints: Joints of the robot.
    """

    def __init__(self, n_joints: int = N_JOINTS):
        self.n_joints = n_joints
        self._reference = CommandEncoder(n_joints)  # builds the templates
        self._key: tuple[int, int, bytes] | None = None
        self._msg = bytearray()
        self._q: np.ndarray = np.zeros(n_joints)
        self._seq_off = self._refl_off = 0
        self._seq_len = self._refl_len = 0
        self._zeros = np.zeros(n_joints)

    def header_only(self, sequence: int, reflected: int) -> bytes:
        """A command message with only the header (monitoring states; not per cycle)."""
        return self._reference.header_only(sequence, reflected)

    def joint_position(self, sequence: int, reflected: int, q, io: bytes = b"") -> bytearray:
        """A command message with joint position targets ``q`` (n,) [rad] (not validated here).

        Args:
            sequence: Our sequence counter.
            reflected: The sequence counter of the message answered.
            q: Joint targets (n,) [rad].
            io: Pre-encoded ``writeIORequest`` fields (:func:`~.messages.encode_write_io`).
        """
        sequence &= 0xFFFFFFFF
        reflected &= 0xFFFFFFFF
        ls, lr = _varint_len(sequence), _varint_len(reflected)
        key = self._key
        if key is None or key[0] != ls or key[1] != lr or (key[2] is not io and key[2] != io):
            self._build(sequence, reflected, io)
        else:
            _patch_varint(self._msg, self._seq_off, ls, sequence)
            _patch_varint(self._msg, self._refl_off, lr, reflected)
        self._q[:] = q
        return self._msg

    def _build(self, sequence: int, reflected: int, io: bytes) -> None:
        """A new template from the reference encoder; the offsets of what is patched."""
        msg = bytearray(self._reference.joint_position(sequence, reflected, self._zeros, io))
        # header: 0x0A <len> 0x08 <identifier> 0x10 <sequence> 0x18 <reflected>
        pos = 2 + 1 + _varint_len(COMMAND_ID)
        self._seq_len, self._refl_len = _varint_len(sequence), _varint_len(reflected)
        self._seq_off = pos + 1
        self._refl_off = self._seq_off + self._seq_len + 1
        # commandData: 0x12 <len> 0x0A <len> (0x09 <double>) x n [writeIORequest ...]
        cd = self._refl_off + self._refl_len
        _, jv = decode_varint(msg, cd + 1, len(msg))
        first = jv + 2 + 1
        if (
            msg[0] != 0x0A
            or msg[pos] != 0x10
            or msg[self._refl_off - 1] != 0x18
            or msg[cd] != 0x12
            or msg[jv] != 0x0A
            or any(msg[first - 1 + 9 * i] != 0x09 for i in range(self.n_joints))
        ):  # pragma: no cover - the reference encoder's layout is fixed
            raise ConfigError("FRI command template: not the layout the fast encoder patches")
        self._msg = msg
        self._q = np.ndarray((self.n_joints,), dtype="<f8", buffer=msg, offset=first, strides=(9,))
        self._key = (self._seq_len, self._refl_len, io)


def _varint_len(v: int) -> int:
    """Bytes of the varint of a non-negative ``v``."""
    n = 1
    while v >= 0x80:
        v >>= 7
        n += 1
    return n


def _patch_varint(buf: bytearray, off: int, size: int, v: int) -> None:
    """Write ``v`` as a varint of exactly ``size`` bytes at ``off`` (``size`` its own)."""
    for i in range(off, off + size - 1):
        buf[i] = (v & 0x7F) | 0x80
        v >>= 7
    buf[off + size - 1] = v
