"""SBG driver: the serial source on a pseudo-terminal, the device clock, and log conversion.

No real SBG capture exists: every byte stream here is SYNTHETIC, written by drivers.sbgecom's encoder.
"""

from __future__ import annotations

import asyncio
import os
import random

import gtsam
import numpy as np
import pytest

from companion.config import ImuSensor
from companion.sitl.fake_sensors import SerialPty
from companion.types import AttitudeSample, ImuSample, MagSample
from drivers import sbgecom as s
from drivers.sbg import DeviceClock, SbgConverter, SbgSerialSource, read_sbg_measurements

WRAP = 1 << 32


@pytest.fixture
def port(tmp_path):
    fake = SerialPty(tmp_path / "ttySBG")
    yield fake
    if os.path.lexists(fake.link):
        fake.unplug()


def make_source(port: SerialPty, clock: DeviceClock | None = None, **kwargs) -> SbgSerialSource:
    return SbgSerialSource(
        ImuSensor(port=str(port.link), baud=921600), clock or DeviceClock.fixed(), reconnect_s=0.02, **kwargs
    )


async def until(condition, timeout_s: float = 5.0) -> None:
    async def poll():
        while not condition():
            await asyncio.sleep(0.005)

    await asyncio.wait_for(poll(), timeout_s)


async def collect(source: SbgSerialSource, out: list) -> None:
    async for measurement in source:
        out.append(measurement)


def imu(t_us: int, i: int = 0) -> s.ImuShort:
    """SYNTHETIC IMU_SHORT with values exact in its fixed point."""
    return s.ImuShort(t_us % WRAP, 0x3FF, (i / 64, -9.8125, 0.5), (0.001953125 * i, -0.25, 0.125), 21.5)


def run(coro, timeout_s: float = 15.0):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


# ----- the serial source on a pty -----------------------------------------------------------------


def test_samples_come_through_in_order_with_values(port):
    """SYNTHETIC 200 Hz IMU_SHORT + 50 Hz MAG and EKF_EULER + STATUS and UTC_TIME, written in bursts."""
    logs = [s.Status(0, 0x7F, 0, 0x1F, 0, 12, 7), s.UtcTime(0, 1 << 1, 2025, 2, 17, 0, 0, 0, 0, 0)]
    for i in range(200):
        t = 1_000_000 + 5000 * i
        logs.append(imu(t, i))
        if i % 4 == 0:
            logs.append(s.Mag(t, 0x1FF, (0.25, -0.5, 0.75 + i / 1024), (0.0, 0.0, -9.75)))
            logs.append(s.EkfEuler(t, (0.125, -0.0625, i / 256), (0.01, 0.01, 0.05), 0x32, 0.1, 1.1))
    source = make_source(port, DeviceClock.fixed(offset_s=100.0, scale=1.0))

    async def scenario():
        out: list = []
        task = asyncio.create_task(collect(source, out))
        await until(lambda: source.counters["opens"] == 1)
        for k in range(0, len(logs), 10):
            port.write(b"".join(s.encode_log(x) for x in logs[k : k + 10]))
            await asyncio.sleep(0.002)
        await until(lambda: len(out) == 300)
        assert source.healthy
        task.cancel()
        return out

    out = run(scenario())
    expected = [x for x in logs if not isinstance(x, (s.Status, s.UtcTime))]
    assert [type(m) for m in out] == [
        {s.ImuShort: ImuSample, s.Mag: MagSample, s.EkfEuler: AttitudeSample}[type(x)] for x in expected
    ]
    for m, x in zip(out, expected):
        assert m.t_source_us == x.time_stamp_us and m.t_s == pytest.approx(100.0 + x.time_stamp_us * 1e-6, abs=1e-9)
        if isinstance(x, s.ImuShort):
            np.testing.assert_array_equal(m.accel_frd_mps2, x.accel_mps2)
            np.testing.assert_array_equal(m.gyro_frd_radps, x.gyro_radps)
            assert m.temperature_c == 21.5 and m.status == 0x3FF
        elif isinstance(x, s.Mag):
            np.testing.assert_array_equal(m.field_frd, x.mag)
        else:
            assert (m.roll_rad, m.pitch_rad, m.yaw_ned_rad) == x.euler_rad and m.solution_status == 0x32
    assert source.converter.last_status == logs[0]
    assert source.counters["frames"] == len(logs) and source.counters["skipped_bytes"] == 0


def test_unplug_and_replug_resumes(port):
    """SYNTHETIC: 10 samples, the port vanishes (open fails meanwhile), a new pty appears at the same path."""
    source = make_source(port)

    async def scenario():
        out: list = []
        task = asyncio.create_task(collect(source, out))
        await until(lambda: source.counters["opens"] == 1)
        port.write(b"".join(s.encode_log(imu(5000 * i, i)) for i in range(10)) + s.encode_log(imu(50_000))[:20])
        await until(lambda: len(out) == 10)
        port.unplug()
        await until(lambda: source.counters["disconnects"] == 1 and source.counters["open_failures"] >= 2)
        assert not source.healthy
        port.plug()
        await until(lambda: source.counters["opens"] == 2)
        port.write(b"".join(s.encode_log(imu(5000 * i, i)) for i in range(10, 20)))
        await until(lambda: len(out) == 20)
        assert source.healthy
        task.cancel()
        return out

    out = run(scenario())
    assert [m.t_source_us for m in out] == [5000 * i for i in range(20)]
    assert source.counters["truncated_bytes"] == 20  # the half frame cut by the unplug, not glued on


def test_device_timestamp_wrap_is_unwrapped(port):
    """SYNTHETIC: device time runs through 2^32 us; source times keep rising by 5 ms."""
    start = WRAP - 40_000
    source = make_source(port, DeviceClock.fixed(offset_s=5.0))

    async def scenario():
        out: list = []
        task = asyncio.create_task(collect(source, out))
        await until(lambda: source.counters["opens"] == 1)
        port.write(b"".join(s.encode_log(imu(start + 5000 * i)) for i in range(20)))
        await until(lambda: len(out) == 20)
        task.cancel()
        return out

    out = run(scenario())
    assert [m.t_source_us for m in out] == [start + 5000 * i for i in range(20)]
    assert out[-1].t_source_us > WRAP
    np.testing.assert_allclose(np.diff([m.t_s for m in out]), 0.005, atol=1e-9)


def test_bursts_of_corrupt_bytes_are_counted_and_do_not_stop_the_stream(port):
    """SYNTHETIC: between 60 good frames, bursts of random bytes, NMEA, cut frames and bit-flipped frames."""
    rng = random.Random(7)
    source = make_source(port)
    good = [s.encode_log(imu(5000 * i, i)) for i in range(60)]
    bursts = []
    for i in range(60):
        kind = i % 4
        if kind == 0:
            bursts.append(rng.randbytes(rng.randrange(50, 300)))
        elif kind == 1:
            bursts.append(b"$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A\r\n")
        elif kind == 2:
            bursts.append(good[i][: rng.randrange(3, len(good[i]))])
        else:
            flipped = bytearray(good[i])
            flipped[rng.randrange(6, len(flipped) - 3)] ^= 1 << rng.randrange(8)
            bursts.append(bytes(flipped))

    async def scenario():
        out: list = []
        task = asyncio.create_task(collect(source, out))
        await until(lambda: source.counters["opens"] == 1)
        for frame, burst in zip(good, bursts):
            port.write(frame + burst)
            await asyncio.sleep(0.001)
        await until(lambda: len(out) == 60)
        assert source.healthy
        task.cancel()
        return out

    out = run(scenario())
    assert [m.t_source_us for m in out] == [5000 * i for i in range(60)]
    c = source.counters
    assert c["frame_bytes"] == sum(map(len, good))
    assert c["skipped_bytes"] == sum(map(len, bursts))
    assert c["bad_crc"] >= 15 and c["skipped_ascii_bytes"] >= 15 * len(bursts[1])


def test_silence_marks_the_stream_unhealthy_and_data_revives_it(port):
    source = make_source(port, silence_s=0.1)

    async def scenario():
        out: list = []
        task = asyncio.create_task(collect(source, out))
        await until(lambda: source.counters["opens"] == 1)
        assert not source.healthy
        port.write(s.encode_log(imu(0)))
        await until(lambda: source.healthy)
        await until(lambda: not source.healthy)
        assert source.counters["silences"] == 1
        port.write(s.encode_log(imu(5000)))
        await until(lambda: source.healthy and len(out) == 2)
        task.cancel()

    run(scenario())


# ----- device clock -------------------------------------------------------------------------------


def simulated_arrivals(
    rng: np.random.Generator, dev_s: np.ndarray, offset_s: float, drift_ppm: float, min_latency_s: float = 0.0005
) -> tuple[np.ndarray, np.ndarray]:
    """True host times and SYNTHETIC arrival times: min latency + exponential jitter + 2 % 50 ms stalls."""
    true_s = offset_s + (1 + drift_ppm * 1e-6) * dev_s
    jitter = rng.exponential(0.002, dev_s.size) + (rng.random(dev_s.size) < 0.02) * 0.05
    return true_s, true_s + min_latency_s + jitter


def test_online_clock_tracks_offset_and_drift_through_a_wrap():
    rng = np.random.default_rng(1)
    start_us = WRAP - 20_000_000  # the device counter wraps 20 s in
    dev_us = start_us + np.arange(0, 60_000_000, 5000)  # 60 s at 200 Hz
    true_s, arrival_s = simulated_arrivals(rng, dev_us * 1e-6, offset_s=1234.5, drift_ppm=40.0)
    clock = DeviceClock.online()
    mapped = np.array([clock.update(int(u) % WRAP, a)[1] for u, a in zip(dev_us, arrival_s)])
    err_s = mapped - true_s
    assert abs(clock.drift_ppm - 40.0) < 5.0
    late = slice(len(err_s) // 4, None)  # after 15 s of learning
    assert np.all(np.abs(err_s[late] - 0.0005) < 1e-4)  # true time + the unobservable minimum latency
    assert np.max(np.abs(np.diff(err_s[late]))) < 5e-5  # no jump at the wrap or at refits
    assert clock.resets == 0


def test_online_clock_restarts_after_a_device_reboot():
    rng = np.random.default_rng(2)
    clock = DeviceClock.online()
    before = np.arange(600_000_000, 620_000_000, 5000)  # 20 s, then the unit restarts at 0
    after = np.arange(0, 20_000_000, 5000)
    true1, arr1 = simulated_arrivals(rng, before * 1e-6, 100.0, 20.0)
    true2, arr2 = simulated_arrivals(rng, after * 1e-6, true1[-1] + 1.0, 20.0)
    for u, a in zip(before, arr1):
        clock.update(int(u), a)
    mapped = np.array([clock.update(int(u), a)[1] for u, a in zip(after, arr2)])
    assert clock.resets == 1
    assert np.all(np.abs(mapped[len(mapped) // 2 :] - true2[len(mapped) // 2 :] - 0.0005) < 2e-4)


def test_utc_alignment_only_when_valid():
    clock = DeviceClock.fixed()
    free = s.UtcTime(2_000_000, 1 << 1, 2025, 2, 17, 12, 0, 0, 0, 0)
    assert not clock.observe_utc(free, 2_000_000) and clock.utc_s(2_500_000) is None
    valid = s.UtcTime(2_000_000, (2 << 6) | (3 << 1) | 1, 2025, 2, 17, 12, 0, 1, 250_000_000, 0)
    assert clock.observe_utc(valid, 2_000_000)
    assert clock.utc_s(2_500_000) == pytest.approx(1739793601.75, abs=1e-6)


# ----- conversion and file reading ----------------------------------------------------------------


def test_quaternion_attitude_matches_euler():
    """SYNTHETIC EKF_QUAT built from known roll, pitch, yaw (NED/FRD, z-y-x)."""
    roll, pitch, yaw = 0.2, -0.3, 2.5
    q = gtsam.Rot3.Ypr(yaw, pitch, roll).toQuaternion()
    converter = SbgConverter(DeviceClock.fixed())
    att = converter.convert(s.EkfQuat(10, (q.w(), q.x(), q.y(), q.z()), (0.01, 0.02, 0.03), 0x34))
    assert isinstance(att, AttitudeSample)
    assert (att.roll_rad, att.pitch_rad, att.yaw_ned_rad) == pytest.approx((roll, pitch, yaw), abs=1e-9)
    np.testing.assert_array_equal(att.std_rad, (0.01, 0.02, 0.03))


def test_read_sbg_measurements_uses_the_recording_clock(tmp_path):
    """SYNTHETIC imu.sbg with garbage, a wrap and a truncated tail; host_s = offset + scale * us * 1e-6."""
    start = WRAP - 10_000
    data = b"\x00\xff\x12" + b"".join(s.encode_log(imu(start + 5000 * i)) for i in range(6))
    (tmp_path / "imu.sbg").write_bytes(data + s.encode_log(imu(0))[:30])
    decoder = s.LogDecoder()
    out = list(read_sbg_measurements(tmp_path / "imu.sbg", DeviceClock.fixed(10.0, 1.0001), decoder))
    assert [m.t_source_us for m in out] == [start + 5000 * i for i in range(6)]
    assert [m.t_s for m in out] == pytest.approx([10.0 + 1.0001 * (start + 5000 * i) * 1e-6 for i in range(6)])
    assert decoder.counters["skipped_bytes"] == 3 and decoder.counters["truncated_bytes"] == 30


def test_fixed_clock_inverse_for_writers():
    """The simulator's direction: host time -> device us on the wire, read back to the same host time."""
    clock = DeviceClock.fixed(offset_s=-3.0, scale=1.00002)
    host = list(np.arange(0.0, 9000.0, 100.0))  # crosses the 2^32 us wrap twice
    raw = [clock.device_us(t) % WRAP for t in host]
    reader = DeviceClock.fixed(offset_s=-3.0, scale=1.00002)
    assert [reader.update(r)[1] for r in raw] == pytest.approx(host, abs=1e-6)
