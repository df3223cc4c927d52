"""FRI fast path: the learnt-layout decoder and the template encoder against the full codec.

Every datagram is decoded twice, by :class:`FastMonitoringDecoder` (one instance over a whole
stream, so that layouts are learnt, used and re-learnt) and by the reference
:func:`decode_monitoring`; the two must give the same fields or raise the same error type.
"""

from __future__ import annotations

import math
import re
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scenes import write_cell

from usoctl.drivers.fri import FriDriver
from usoctl.drivers.fri.fast_codec import FastCommandEncoder, FastMonitoringDecoder
from usoctl.drivers.fri.messages import (
    CommandEncoder,
    IoDirection,
    IoType,
    IoValue,
    MonitoringMessage,
    SessionState,
    decode_command,
    decode_monitoring,
    encode_monitoring,
    encode_write_io,
)
from usoctl.drivers.fri.wire import FriDecodeError
from usoctl.errors import ConfigError, DriverFault
from usoctl.model.cell import load_cell
from usoctl.model.kinematics import RobotModel
from usoctl.runtime.cut import joint_limits
from usoctl.sim.fri_process import SimRobotProcess

_ARRAYS = (
    ("measured_joint_position", "has_measured_joint_position"),
    ("measured_torque", "has_measured_torque"),
    ("commanded_joint_position", "has_commanded_joint_position"),
    ("commanded_torque", "has_commanded_torque"),
    ("external_torque", "has_external_torque"),
    ("ipo_joint_position", "has_ipo_joint_position"),
)
_SCALARS = [
    s
    for s in MonitoringMessage.__slots__
    if s not in {a for a, _ in _ARRAYS} | {"io_values", "drive_states", "tracking_performance"}
]


def assert_same(fast: MonitoringMessage, ref: MonitoringMessage) -> None:
    """Every field the reference decoded is in ``fast`` with the same value."""
    for name in _SCALARS:
        assert getattr(fast, name) == getattr(ref, name), name
    for attr, flag in _ARRAYS:
        if getattr(ref, flag):
            np.testing.assert_array_equal(getattr(fast, attr), getattr(ref, attr), err_msg=attr)
    a, b = fast.tracking_performance, ref.tracking_performance
    assert a == b or (math.isnan(a) and math.isnan(b))
    assert fast.drive_states == ref.drive_states
    assert fast.io_values == ref.io_values


def decode_both(fast: FastMonitoringDecoder, data: bytes, out: MonitoringMessage, version: str):
    """Decode ``data`` with both; assert the same outcome. Returns the error type or None."""
    try:
        ref = decode_monitoring(data, MonitoringMessage(), version)
    except FriDecodeError as e:
        with pytest.raises(type(e)):
            fast.decode_bytes(data, out)
        return type(e)
    assert_same(fast.decode_bytes(data, out), ref)
    return None


def cycle_message(version: str, k: int, rng: np.random.Generator) -> MonitoringMessage:
    """Message ``k`` of a commanding session, as ``usoctl sim-robot`` sends them."""
    m = MonitoringMessage()
    m.sequence_counter = k
    m.reflected_sequence_counter = max(k - 1, 0)
    m.has_robot_info = True
    m.drive_states[:] = [2] * 7
    m.operation_mode = 2
    for attr, flag in _ARRAYS:
        if attr == "commanded_joint_position" and version != "1.15":
            continue
        setattr(m, flag, True)
        getattr(m, attr)[:] = rng.uniform(-1.0, 1.0, 7)
    m.has_timestamp = True
    m.timestamp_sec = 1_760_000_000 + k // 1000
    m.timestamp_nanosec = int(rng.integers(0, 1_000_000_000))
    m.session_state = SessionState.COMMANDING_ACTIVE
    m.quality = 3
    m.send_period_ms = 1
    m.receive_multiplier = 1
    m.client_command_mode = 1
    m.overlay_type = 1
    m.tracking_performance = float(rng.uniform())
    m.io_values[:] = [IoValue("Cell.Us", IoType.BOOLEAN, IoDirection.OUTPUT, 0)]
    return m


@pytest.mark.parametrize("version", ["1.15", "2.5"])
def test_a_steady_stream_is_decoded_at_learnt_offsets_exactly(version):
    rng = np.random.default_rng(1)
    fast = FastMonitoringDecoder(version=version)
    outs = [MonitoringMessage(), MonitoringMessage()]  # the client's current and scratch
    for k in range(200, 400):
        data = encode_monitoring(cycle_message(version, k, rng), version)
        assert decode_both(fast, data, outs[k % 2], version) is None
    # the nanosecond varint has 4 or 5 bytes: two layouts, each learnt once
    assert fast.counts["learned"] <= 3
    assert fast.counts["fast"] >= 190


_value = st.one_of(st.floats(-7.0, 7.0), st.sampled_from([math.nan, math.inf, -math.inf]))


@settings(max_examples=150, deadline=None)
@given(
    version=st.sampled_from(["1.15", "2.5"]),
    steps=st.lists(
        st.tuples(
            st.integers(0, 2**32 - 1),  # sequence counter
            st.integers(0, 2**32 - 1),  # reflected
            st.integers(0, 2**32 - 1),  # timestamp nanosec (any uint32 accepted)
            st.integers(0, 6),  # session state (5, 6: out of range)
            st.integers(0, 4),  # quality (4: out of range)
            st.integers(0, 4),  # safety state
            st.lists(_value, min_size=7, max_size=7),  # measured position
            st.floats(allow_nan=True),  # tracking performance
            st.sampled_from(["same", "no_ipo", "io_on", "torque_big", "drive"]),
        ),
        min_size=2,
        max_size=12,
    ),
)
def test_fast_equals_full_over_field_values_and_layout_changes(version, steps):
    rng = np.random.default_rng(0)
    fast = FastMonitoringDecoder(version=version)
    out = MonitoringMessage()
    base = cycle_message(version, 5, rng)
    data = encode_monitoring(base, version)
    assert decode_both(fast, data, out, version) is None  # learnt
    for seq, refl, nsec, session, quality, safety, q, tp, change in steps:
        m = cycle_message(version, 5, rng)
        m.sequence_counter, m.reflected_sequence_counter = seq, refl
        m.timestamp_nanosec = nsec
        m.session_state, m.quality, m.safety_state = session, quality, safety
        m.measured_joint_position[:] = q
        m.tracking_performance = tp
        if change == "no_ipo":
            m.has_ipo_joint_position = False
        elif change == "io_on":
            m.io_values[0].digital = 1
        elif change == "torque_big":
            m.external_torque[3] = 2e4
        elif change == "drive":
            m.drive_states[2] = 1
        decode_both(fast, encode_monitoring(m, version), out, version)


def test_layout_changes_mid_stream_fall_back_and_re_learn():
    rng = np.random.default_rng(2)
    fast = FastMonitoringDecoder()
    out = MonitoringMessage()
    stream = []
    for k in range(120, 140):  # the sequence counter's varint grows from 1 to 2 bytes at 128
        m = cycle_message("2.5", k, rng)
        m.timestamp_nanosec = 500_000_000  # 5 bytes throughout: one layout per counter size
        m.reflected_sequence_counter = 7
        stream.append(m)
    for m in stream[10:15]:  # an output switched on: same length, a skeleton byte changed
        m.io_values[0].digital = 1
    for m in stream[15:]:  # output off again, and the session falls back meanwhile
        m.session_state = SessionState.MONITORING_READY
    stream[16].session_state = SessionState.COMMANDING_ACTIVE
    counts = []
    for m in stream:
        assert decode_both(fast, encode_monitoring(m), out, "2.5") is None
        counts.append(dict(fast.counts))
    full = [c["full"] for c in counts]
    # learnt at 120; at 128 (a 2-byte counter) re-learnt; the IO changes at 130 and 135
    # re-learnt; the session state is a per-cycle value (decoded at its offset: no re-learning)
    assert full == [1] * 8 + [2] * 2 + [3] * 5 + [4] * 5
    assert out.session_state == SessionState.MONITORING_READY and out.io_values[0].digital == 0
    assert counts[-1]["learned"] == 4


@settings(max_examples=400, deadline=None)
@given(
    edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=1, max_size=4),
    truncate=st.integers(0, 3),
)
def test_garbled_message_gives_the_full_decoders_result_or_its_error(edits, truncate):
    rng = np.random.default_rng(3)
    fast = FastMonitoringDecoder()
    out = MonitoringMessage()
    good = encode_monitoring(cycle_message("2.5", 300, rng))
    assert decode_both(fast, good, out, "2.5") is None
    bad = bytearray(good)
    for pos, value in edits:
        bad[pos % len(bad)] = value
    if truncate:
        bad = bad[: len(bad) - truncate]
    decode_both(fast, bytes(bad), out, "2.5")
    # and the next good message is decoded right again
    assert decode_both(fast, good, out, "2.5") is None


def test_out_of_range_value_at_a_learnt_offset_raises_the_typed_error():
    rng = np.random.default_rng(4)
    fast = FastMonitoringDecoder()
    out = MonitoringMessage()
    m = cycle_message("2.5", 300, rng)
    fast.decode_bytes(encode_monitoring(m), out)
    for attr, value in (("measured_joint_position", math.nan), ("ipo_joint_position", 7.0)):
        bad = cycle_message("2.5", 301, rng)
        bad.timestamp_nanosec = m.timestamp_nanosec
        getattr(bad, attr)[4] = value
        with pytest.raises(FriDecodeError, match=attr.split("_")[0]):
            fast.decode_bytes(encode_monitoring(bad), out)
    bad = cycle_message("2.5", 302, rng)
    bad.timestamp_nanosec = m.timestamp_nanosec
    bad.quality = 9  # still one byte: the fast path's range check defers to the full decoder
    with pytest.raises(FriDecodeError, match="quality 9"):
        fast.decode_bytes(encode_monitoring(bad), out)


@settings(max_examples=300, deadline=None)
@given(
    calls=st.lists(
        st.tuples(
            st.integers(0, 2**32 - 1),
            st.integers(0, 2**32 - 1),
            st.lists(st.floats(allow_nan=True), min_size=7, max_size=7),
            st.sampled_from([(), (("Cell.Us", 1),), (("Cell.Us", 0), ("Cell.Lamp", 1))]),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_fast_command_encoder_is_byte_identical_to_the_reference(calls):
    fast, ref = FastCommandEncoder(), CommandEncoder()
    for seq, refl, q, outputs in calls:
        io = encode_write_io(IoValue(n, IoType.BOOLEAN, IoDirection.OUTPUT, v) for n, v in outputs)
        q = np.array(q)
        data = bytes(fast.joint_position(seq, refl, q, io))
        assert data == ref.joint_position(seq, refl, q, io)
        cmd = decode_command(data)
        assert (cmd.sequence_counter, cmd.reflected_sequence_counter) == (seq, refl)
        np.testing.assert_array_equal(cmd.joint_position, q)


@pytest.mark.parametrize("j", [0, 4, 6])
def test_the_full_decoder_refuses_a_nan_joint_value_wherever_it_is(j):
    # (min()/max() skip a NaN that is not first: the reference once let those through)
    m = cycle_message("2.5", 300, np.random.default_rng(5))
    m.measured_joint_position[j] = math.nan
    with pytest.raises(FriDecodeError, match="measured_joint_position out of range"):
        decode_monitoring(encode_monitoring(m))


def _cell_with(path, value: str) -> None:
    """The shipped cell file with ``[timing] fri_fast_codec = value``."""
    write_cell(path)
    text = re.sub(r"^fri_fast_codec = .*\n", "", path.read_text(), flags=re.M)
    path.write_text(text.replace("[timing]\n", f"[timing]\nfri_fast_codec = {value}\n", 1))


def test_cell_timing_key_turns_the_fast_codec_off(tmp_path):
    assert load_cell().timing.fri_fast_codec is True
    path = tmp_path / "cell.toml"
    _cell_with(path, "false")
    assert load_cell(path).timing.fri_fast_codec is False
    _cell_with(path, "1")
    with pytest.raises(ConfigError, match=r"\[timing.fri_fast_codec\].*expected true or false"):
        load_cell(path)


def _sine_session(fast: bool, tmp_path, cycles: int = 300) -> tuple[np.ndarray, dict]:
    """The client against ``sim-robot`` on its virtual clock: measured positions per cycle."""
    cell = load_cell()
    limits = joint_limits(RobotModel.load(cell), cell)
    driver = FriDriver(limits, host="127.0.0.1", port=0, receive_timeout_ms=2000, fast_codec=fast)
    sim = SimRobotProcess(driver.port, ["--clock", "virtual", "--send-period-ms", 1])
    out = np.zeros((cycles, 7))
    try:
        q0 = driver.start(cell.home)
        for k in range(cycles):
            q = q0 + 0.01 * np.sin(0.05 * k) * np.array([1, 0.5, 1, 0.5, 1, 0.5, 1])
            driver.command(q, 1e-3)
            driver.measured(out[k])
        timing = driver.timing()
    finally:
        driver.stop()
        sim.close()
    return out, timing


def test_the_client_gives_the_same_measurements_with_either_codec(tmp_path):
    fast, t_fast = _sine_session(True, tmp_path)
    full, t_full = _sine_session(False, tmp_path)
    np.testing.assert_array_equal(fast, full)
    assert (t_fast["codec"], t_full["codec"]) == ("fast", "full")
    counts = t_fast["codec_counts"]
    assert counts["fast"] > 0.9 * counts["full"] + 250 and counts["unlearnable"] == 0


def test_blocking_receive_times_out_in_time_even_with_garbage_arriving():
    # The socket blocks in the kernel (SO_RCVTIMEO, no poll); garbage datagrams that wake it
    # must not extend the wait past its deadline.
    cell = load_cell()
    driver = FriDriver(joint_limits(RobotModel.load(cell), cell), host="127.0.0.1", port=0)
    assert driver._sock.gettimeout() is None  # blocking mode
    noise = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stop = threading.Event()

    def spam():
        while not stop.wait(0.01):
            noise.sendto(b"\x0a\x02garbage", ("127.0.0.1", driver.port))

    thread = threading.Thread(target=spam)
    thread.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(DriverFault, match=r"no message with a sendPeriod within 0\.2 s"):
            driver.wait_for_cycle(timeout_s=0.2)
    finally:
        stop.set()
        thread.join()
        noise.close()
        driver.stop()
    assert 0.2 <= time.perf_counter() - t0 < 1.0
    assert driver.counts["garbage"] >= 5


def test_sim_robot_moves_its_schedule_on_after_a_stall_instead_of_a_burst():
    from usoctl.sim.fri_controller import SimController, SimRobotOptions

    sim = SimController(SimRobotOptions(client=("127.0.0.1", 9), send_period_ms=1))
    try:
        sim.t0 = 100.0
        sim._rebase(10, 100.0105)  # half a period late: on schedule
        assert (sim.t0, sim.stats["rebased"]) == (100.0, 0)
        sim._rebase(10, 100.0350)  # 25 ms late: slot 10 is now, no backlog of 25 messages
        assert sim.t0 == pytest.approx(100.025) and sim.stats["rebased"] == 1
        assert sim.stats["rebased_s"] == pytest.approx(0.025)
    finally:
        sim.sock.close()


def test_a_layout_the_learner_does_not_take_is_decoded_fully_every_time():
    # measured joint values packed (one length-delimited run): valid, but not learnt
    m = cycle_message("2.5", 300, np.random.default_rng(6))
    for _, flag in _ARRAYS[1:]:
        setattr(m, flag, False)
    m.has_timestamp = False
    m.io_values.clear()
    data = encode_monitoring(m, with_length=False)
    values = m.measured_joint_position.astype("<f8")
    canonical = b"\x1a\x41\x0a\x3f" + b"".join(b"\x09" + v.tobytes() for v in values)
    packed = b"\x1a\x3c\x0a\x3a\x0a\x38" + values.tobytes()
    assert data.count(canonical) == 1
    data = data.replace(canonical, packed)
    fast = FastMonitoringDecoder()
    out = MonitoringMessage()
    for _ in range(3):
        assert decode_both(fast, data, out, "2.5") is None
    np.testing.assert_array_equal(out.measured_joint_position, m.measured_joint_position)
    assert fast.counts["fast"] == 0 and fast.counts["unlearnable"] == 3
    assert "canonical" in fast.last_unlearnable
