"""sbgECom codec. No real SBG capture exists: every frame here is SYNTHETIC, built from the protocol
facts in ../shared/docs/sbgecom-protocol.md (by the encoder or, for layout checks, by hand with struct).
"""

from __future__ import annotations

import collections
import math
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import sbgecom as s

F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
VEC3 = st.tuples(F32, F32, F32)
U32 = st.integers(0, 2**32 - 1)
U16 = st.integers(0, 2**16 - 1)


def synthetic_logs() -> list:
    """SYNTHETIC: one log of every type with values exact in their wire types."""
    return [
        s.ImuShort(1000, 0x3FF, (0.5, -9.8125, 1 / 1024), (0.015625, -0.25, 2**-20), 31.25),
        s.ImuData(2000, 0x1FF, (0.5, -9.75, 0.125), (0.25, -0.5, 1.5), 30.5),
        s.FastImuData(2500, 0x0FF, (0.25, -9.81, 1.5), (0.125, -0.002, 0.3)),
        s.EkfEuler(3000, (0.25, -0.125, 3.0), (0.0625, 0.0625, 0.5), 0x37, 0.125, 1.0),
        s.EkfQuat(4000, (0.5, 0.5, -0.5, 0.5), (0.0625, 0.0625, 0.5), 0x32, -0.25, 0.75),
        s.Mag(5000, 0x1FF, (0.25, -0.5, 0.75), (0.0, 0.5, -9.75)),
        s.UtcTime(6000, (2 << 6) | (3 << 1) | 1, 2025, 2, 17, 23, 59, 60, 999_999_999, 604_799_999, 0.5, 0.25, 0.125),
        s.Status(7000, 0x7F, 0x3FF, 0x7FFF_FFFF, 0x1FFFF, 4_000_000_000, 42),
    ]


def stream(logs) -> bytes:
    return b"".join(s.encode_log(log) for log in logs)


def check_byte_accounting(dec: s.FrameDecoder, fed: int) -> None:
    c = dec.counters
    assert c["frame_bytes"] + c["skipped_bytes"] + dec.pending + c["truncated_bytes"] == fed


# ----- CRC and framing ----------------------------------------------------------------------------


def test_crc_check_values():
    assert s.crc16_kermit(b"123456789") == 0x2189
    assert s.crc16_kermit_table(b"123456789") == 0x2189
    assert s.encode_frame(s.CMD_INFO, s.CLASS_CMD_0, b"") == bytes.fromhex("FF5A0410000079F733")


@settings(deadline=None)
@given(st.binary(max_size=300))
def test_fast_crc_equals_table_crc(data):
    assert s.crc16_kermit(data) == s.crc16_kermit_table(data)
    assert s.crc16_kermit(bytearray(data)) == s.crc16_kermit_table(data)


def test_frame_layout_by_hand():
    """SYNTHETIC: FF 5A msg class len(LE) payload crc(LE over msg..payload) 33."""
    frame = s.encode_frame(0x2C, 0x00, b"\x01\x02\x03")
    assert frame[:6] == b"\xff\x5a\x2c\x00\x03\x00" and frame[6:9] == b"\x01\x02\x03" and frame[-1] == 0x33
    assert struct.unpack("<H", frame[9:11])[0] == s.crc16_kermit_table(frame[2:9])
    assert s.FrameDecoder().feed(frame) == [s.Frame(0x00, 0x2C, b"\x01\x02\x03")]


def test_encode_rejects_oversized_payload():
    with pytest.raises(ValueError, match="4086"):
        s.encode_frame(1, 0, bytes(4087))
    assert len(s.encode_frame(1, 0, bytes(4086))) == 4095


# ----- logs ---------------------------------------------------------------------------------------


def test_round_trip_every_log():
    """SYNTHETIC frames of every log type decode to exactly what was encoded."""
    logs = synthetic_logs()
    assert {type(log) for log in logs} == set(s.LOG_TYPES)
    dec = s.LogDecoder()
    assert dec.feed(stream(logs)) == logs
    assert dec.counters["logs"] == len(logs) and dec.counters["skipped_bytes"] == 0


@settings(deadline=None)
@given(U32, U16, VEC3, VEC3, F32)
def test_round_trip_float_imu(t, status, accel, gyro, temp):
    """SYNTHETIC IMU_DATA: float32 fields survive exactly."""
    log = s.ImuData(t, status, accel, gyro, temp)
    assert s.LogDecoder().feed(s.encode_log(log)) == [log]


@settings(deadline=None)
@given(U32, st.tuples(F32, F32, F32, F32), VEC3, U32, F32, F32)
def test_round_trip_ekf_quat(t, q, std, sol, decl, incl):
    log = s.EkfQuat(t, q, std, sol, decl, incl)
    assert s.LogDecoder().feed(s.encode_log(log)) == [log]


@settings(deadline=None)
@given(
    U32,
    st.integers(0, 2**10 - 1),
    st.tuples(*[st.floats(-2000, 2000)] * 3),
    st.tuples(*[st.floats(-30, 30)] * 3),
    st.floats(-100, 100),
)
def test_imu_short_quantisation(t, status, accel, gyro, temp):
    """SYNTHETIC IMU_SHORT: fixed point 2^-20 m/s^2, 2^-26 rad/s, 1/256 degC."""
    (log,) = s.LogDecoder().feed(s.encode_log(s.ImuShort(t, status, accel, gyro, temp)))
    assert log.time_stamp_us == t and log.status == status
    assert all(abs(a - b) <= 0.5 / 2**20 for a, b in zip(log.accel_mps2, accel))
    assert all(abs(a - b) <= 0.5 / 2**26 for a, b in zip(log.gyro_radps, gyro))
    assert abs(log.temperature_c - temp) <= 0.5 / 256


def test_imu_short_layout_and_high_gyro_scale_by_hand():
    """SYNTHETIC payload built with struct: raw 2^20 -> 1 m/s^2, 2^26 -> 1 rad/s, bit 10 -> 12304174."""
    raw = struct.pack("<IH3i3ih", 77, 0, 2**20, -(2**21), 0, 2**26, 0, -(2**25), 25 * 256)
    log = s.decode_log(s.Frame(0, 44, raw))
    assert log == s.ImuShort(77, 0, (1.0, -2.0, 0.0), (1.0, 0.0, -0.5), 25.0)
    raw_high = struct.pack("<IH3i3ih", 77, 1 << 10, 0, 0, 0, 12304174, 0, 0, 0)
    assert s.decode_log(s.Frame(0, 44, raw_high)).gyro_radps == (1.0, 0.0, 0.0)
    fast = s.decode_log(s.Frame(0, 44, s.ImuShort(1, 0, (0, 0, 0), (40.0, 0, 0), 0).to_payload()))
    assert fast.status & s.IMU_STATUS_GYRO_HIGH_SCALE and abs(fast.gyro_radps[0] - 40.0) < 1e-6


def test_status_wire_order_and_cpu_offset_by_hand():
    """SYNTHETIC STATUS: comStatus2 (u16) precedes comStatus (u32); cpuUsage is the byte at offset 26."""
    raw = struct.pack("<IHHIIIHIB", 123, 0x0011, 0x2233, 0x44556677, 0x000F0001, 0, 0, 3600, 0x42)
    assert len(raw) == 27 and raw[26] == 0x42
    log = s.decode_log(s.Frame(0, 1, raw))
    assert (log.general_status, log.com_status2, log.com_status, log.aiding_status) == (
        0x0011,
        0x2233,
        0x44556677,
        0x000F0001,
    )
    assert (log.uptime_s, log.cpu_usage) == (3600, 0x42)


def test_old_minimum_length_payloads():
    """SYNTHETIC old-firmware payloads: missing appended fields take the 'not available' values."""
    euler, quat, utc, status = (synthetic_logs()[i] for i in (3, 4, 6, 7))
    e32 = s.decode_log(s.Frame(0, 6, euler.to_payload()[:32]))
    assert e32.euler_rad == euler.euler_rad and e32.solution_status == euler.solution_status
    assert math.isnan(e32.mag_declination_rad) and math.isnan(e32.mag_inclination_rad)
    q36 = s.decode_log(s.Frame(0, 7, quat.to_payload()[:36]))
    assert q36.quat_wxyz == quat.quat_wxyz and math.isnan(q36.mag_inclination_rad)
    u21 = s.decode_log(s.Frame(0, 2, utc.to_payload()[:21]))
    assert (u21.year, u21.second, u21.nanosecond, u21.gps_tow_ms) == (2025, 60, 999_999_999, 604_799_999)
    assert math.isnan(u21.clock_bias_std_s) and math.isnan(u21.clock_residual_s)
    st22 = s.decode_log(s.Frame(0, 1, status.to_payload()[:22]))
    assert (st22.com_status, st22.uptime_s, st22.cpu_usage) == (status.com_status, 0, 0xFF)
    st26 = s.decode_log(s.Frame(0, 1, status.to_payload()[:26]))
    assert (st26.uptime_s, st26.cpu_usage) == (4_000_000_000, 0xFF)


def test_longer_future_payload_is_accepted():
    """SYNTHETIC: fields appended by a newer firmware are ignored, the known ones still decode."""
    mag = synthetic_logs()[5]
    assert s.decode_log(s.Frame(0, 4, mag.to_payload() + b"\x01\x02\x03\x04")) == mag


def test_short_and_unknown_payloads_are_counted():
    counters = collections.Counter()
    assert s.decode_log(s.Frame(0, 6, bytes(31)), counters) is None
    assert s.decode_log(s.Frame(0, 44, bytes(31)), counters) is None
    assert s.decode_log(s.Frame(0, 8, bytes(72)), counters) is None  # EKF_NAV: not decoded here
    assert s.decode_log(s.Frame(0x10, 4, b""), counters) is None
    assert counters == {"short_payload": 2, "unknown_logs": 2}


def test_utc_time_fields():
    """SYNTHETIC UTC_TIME: status bit fields and POSIX time."""
    utc = s.UtcTime(0, (2 << 6) | (3 << 1), 2025, 2, 17, 12, 0, 1, 250_000_000, 0)
    assert utc.clock_state == 3 and utc.utc_status == 2 and utc.is_valid
    assert utc.unix_time_s() == pytest.approx(1739793601.25, abs=1e-6)
    free = s.UtcTime(0, (0 << 6) | (1 << 1), 2025, 2, 17, 12, 0, 1, 0, 0)
    assert free.clock_state == 1 and not free.is_valid


# ----- resynchronisation --------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.lists(st.binary(max_size=80), min_size=9, max_size=9), st.integers(1, 97))
def test_resync_through_random_garbage(garbage, chunk):
    """SYNTHETIC frames interleaved with random garbage, fed in arbitrary chunks: every frame recovered."""
    logs = synthetic_logs()
    data = garbage[0] + b"".join(s.encode_log(log) + g for log, g in zip(logs, garbage[1:]))
    dec = s.LogDecoder()
    out = [log for i in range(0, len(data), chunk) for log in dec.feed(data[i : i + chunk])]
    dec.finish()
    assert out == logs
    check_byte_accounting(dec.frames, len(data))
    assert dec.counters["frame_bytes"] == len(stream(logs))


def test_nmea_between_frames_is_skipped_and_counted_as_text():
    """SYNTHETIC binary frames with NMEA sentences between them."""
    nmea = b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n"
    logs = synthetic_logs()[:3]
    dec = s.LogDecoder()
    assert dec.feed(nmea + s.encode_log(logs[0]) + nmea + s.encode_log(logs[1]) + nmea + s.encode_log(logs[2])) == logs
    assert dec.counters["skipped_bytes"] == dec.counters["skipped_ascii_bytes"] == 3 * len(nmea)


def test_trailing_ff_is_kept_across_feeds():
    frame = s.encode_log(synthetic_logs()[0])
    dec = s.FrameDecoder()
    assert dec.feed(b"\x00\x01" + frame[:1]) == [] and dec.pending == 1
    assert len(dec.feed(frame[1:])) == 1 and dec.counters["skipped_bytes"] == 2


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 10**9), st.integers(1, 64))
def test_flipped_bit_costs_only_the_frame_it_touches(seed, chunk):
    """SYNTHETIC stream of 24 frames with one bit flipped anywhere: exactly that frame is lost, counted."""
    rng = random.Random(seed)
    logs = [log for _ in range(3) for log in synthetic_logs()]
    frames = [s.encode_log(log) for log in logs]
    data = bytearray(b"".join(frames))
    bit = rng.randrange(len(data) * 8)
    data[bit // 8] ^= 1 << (bit % 8)
    starts = [0]
    for f in frames:
        starts.append(starts[-1] + len(f))
    hit = max(i for i in range(len(frames)) if starts[i] <= bit // 8)
    dec = s.LogDecoder()
    out = [log for i in range(0, len(data), chunk) for log in dec.feed(bytes(data[i : i + chunk]))]
    dec.finish()
    assert out == logs[:hit] + logs[hit + 1 :]
    c = dec.counters
    assert c["skipped_bytes"] + c["truncated_bytes"] == len(frames[hit])
    if bit // 8 - starts[hit] >= 2:  # past the sync pair, the frame is rejected for a reason
        assert c["bad_crc"] + c["bad_etx"] + c["bad_length"] + (c["truncated_bytes"] > 0) >= 1
    check_byte_accounting(dec.frames, len(data))


def test_corrupt_length_does_not_stall_the_stream():
    """SYNTHETIC: a LEN corrupted to 4000 must not hold back the frames behind it until 4 KB arrive."""
    logs = synthetic_logs()
    bad = bytearray(s.encode_log(logs[0]))
    bad[5] = 0x0F  # LEN high byte: 32 -> 3872
    dec = s.LogDecoder()
    assert dec.feed(bytes(bad)) == []
    assert dec.feed(s.encode_log(logs[1])) == [logs[1]]
    assert dec.counters["bad_length"] == 1


def test_length_over_4086_is_rejected():
    """SYNTHETIC header claiming LEN 0xFFFF, followed by a good frame."""
    log = synthetic_logs()[5]
    dec = s.LogDecoder()
    assert dec.feed(b"\xff\x5a\x04\x00\xff\xff" + s.encode_log(log)) == [log]
    assert dec.counters["bad_length"] == 1 and dec.counters["skipped_bytes"] == 6


def test_large_frames_are_skipped_whole():
    """SYNTHETIC paged command frame (CLASS bit 7) whose data embeds a valid log frame: neither is emitted."""
    inner = s.encode_log(synthetic_logs()[0])
    large = s.encode_frame(0x2A, s.CLASS_CMD_0 | s.LARGE_FRAME_BIT, struct.pack("<BHH", 1, 0, 1) + inner)
    after = synthetic_logs()[1]
    dec = s.LogDecoder()
    assert dec.feed(large + s.encode_log(after)) == [after]
    assert dec.counters["large_frames"] == 1 and dec.counters["frames"] == 1
    runt = s.encode_frame(0x2A, 0x90, b"\x00\x00")  # a large frame must carry its 5-byte page header
    assert s.LogDecoder().feed(runt) == []


def test_truncated_stream(tmp_path):
    """SYNTHETIC file cut in the middle of the 6th frame: 5 logs, the rest counted as truncated."""
    logs = synthetic_logs()
    data = stream(logs)
    cut = len(stream(logs[:5])) + 7
    path = tmp_path / "imu.sbg"
    path.write_bytes(b"junk" + data[:cut])
    dec = s.LogDecoder()
    assert list(s.read_sbg_file(path, chunk_bytes=16, decoder=dec)) == logs[:5]
    assert dec.counters["truncated_bytes"] == 7 and dec.counters["skipped_bytes"] == 4
    check_byte_accounting(dec.frames, cut + 4)


# ----- fuzz ---------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=64),
            st.sampled_from([s.encode_log(x) for x in synthetic_logs()]),
            st.just(b"\xff\x5a"),
            st.just(b"\xff"),
        ),
        max_size=20,
    ),
    st.integers(1, 50),
)
def test_fuzz_never_raises_and_counts_consistently(pieces, chunk):
    """SYNTHETIC: random bytes, sync fragments and valid frames in any order, in any chunking."""
    data = b"".join(pieces)
    dec = s.LogDecoder()
    n_logs = sum(len(dec.feed(data[i : i + chunk])) for i in range(0, len(data), chunk))
    dec.finish()
    c = dec.counters
    assert n_logs == c["logs"] == c["frames"] - c["unknown_logs"] - c["short_payload"]
    check_byte_accounting(dec.frames, len(data))
