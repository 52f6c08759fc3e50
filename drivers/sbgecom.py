"""sbgECom binary protocol (SBG Systems Ellipse): CRC, framing and the output logs the companion uses.

Facts from ../shared/docs/sbgecom-protocol.md (sbgECom 5.2.590). A standard frame is

    FF 5A | MSG | CLASS | LEN (u16 LE) | DATA (LEN bytes) | CRC (u16 LE) | 33

with CRC-16/KERMIT over MSG..DATA. Frames whose CLASS has bit 7 set are paged ("large") command
frames; they are validated and skipped. Logs accept any payload at least as long as the oldest
firmware's layout and read appended fields only when present; an absent field takes the protocol's
own "not available" value (NaN for floats, 0 for uptime, 0xFF for CPU usage).

Decoding never raises on bad bytes: `FrameDecoder` / `LogDecoder` count what they drop in
`counters` (frames, bad_crc, bad_etx, bad_length, skipped_bytes, skipped_ascii_bytes,
large_frames, logs, short_payload, unknown_logs, truncated_bytes). Every byte fed ends up in exactly
one of: a good frame (`frame_bytes`), `skipped_bytes`, or `pending` (and `truncated_bytes` after
`finish()`).
"""

from __future__ import annotations

import binascii
import calendar
import collections
import struct
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterator

SYNC = b"\xff\x5a"
ETX = 0x33
MAX_PAYLOAD = 4086
FRAME_OVERHEAD = 9  # sync 2, msg 1, class 1, len 2, crc 2, etx 1
LARGE_FRAME_BIT = 0x80
LARGE_HEADER = 5  # tx id u8, page index u16, page count u16

CLASS_LOG_ECOM_0 = 0x00
CLASS_LOG_ECOM_1 = 0x01
CLASS_CMD_0 = 0x10
CMD_INFO = 0x04

NAN = float("nan")

# ----- CRC-16/KERMIT ------------------------------------------------------------------------------


def _kermit_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_KERMIT_TABLE = _kermit_table()
_REVERSE8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def crc16_kermit_table(data: bytes) -> int:
    """CRC-16/KERMIT (reflected poly 0x8408, init 0, no final XOR), table-driven as in SBG's sbgCrc.c."""
    crc = 0
    table = _KERMIT_TABLE
    for byte in data:
        crc = table[(byte ^ crc) & 0xFF] ^ (crc >> 8)
    return crc


def crc16_kermit(data: bytes | bytearray) -> int:
    """CRC-16/KERMIT, computed in C: KERMIT is bit-reflected XMODEM, and binascii.crc_hqx is XMODEM.

    Reflecting every input byte, running the MSB-first CRC and reflecting the 16-bit result gives the
    LSB-first CRC; about 15x faster than the Python loop in `crc16_kermit_table` (bench_sbg_decoder).
    """
    crc = binascii.crc_hqx(data.translate(_REVERSE8), 0)
    return (_REVERSE8[crc & 0xFF] << 8) | _REVERSE8[crc >> 8]


# ----- frames -------------------------------------------------------------------------------------

_HEADER = struct.Struct("<BBH")  # msg, class, len
_U16 = struct.Struct("<H")


@dataclass(frozen=True, slots=True)
class Frame:
    msg_class: int
    msg_id: int
    payload: bytes


def encode_frame(msg_id: int, msg_class: int, payload: bytes) -> bytes:
    """A complete standard frame: FF 5A msg class len payload crc 33."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"sbgECom payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = _HEADER.pack(msg_id, msg_class, len(payload)) + payload
    return SYNC + body + _U16.pack(crc16_kermit(body)) + bytes((ETX,))


class FrameDecoder:
    """Streaming frame parser: resynchronises on the FF 5A pair, never raises on bad bytes."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.counters: collections.Counter = collections.Counter()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        buf = self._buf
        buf += data
        counters = self.counters
        frames: list[Frame] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                keep = n - 1 if n > pos and buf[n - 1] == 0xFF else n  # a trailing FF may start a frame
                self._skip(buf, pos, keep)
                pos = keep
                break
            self._skip(buf, pos, start)
            pos = start
            end = self._frame_end(buf, start, n)
            if end == 0:  # incomplete
                if not self._blocked_by_bad_length(buf, start, n):
                    break
                end = -1
            if end < 0:  # rejected: resync from the byte after FF
                counters["skipped_bytes"] += 1
                pos = start + 1
                continue
            msg_id, msg_class, length = _HEADER.unpack_from(buf, start + 2)
            counters["frame_bytes"] += end - start
            pos = end
            if msg_class & LARGE_FRAME_BIT:
                counters["large_frames"] += 1
                continue
            counters["frames"] += 1
            frames.append(Frame(msg_class, msg_id, bytes(buf[start + 6 : end - 3])))
        del buf[:pos]
        return frames

    def finish(self) -> None:
        """End of stream: count what is still held back as truncated."""
        self.counters["truncated_bytes"] += len(self._buf)
        self._buf.clear()

    def _skip(self, buf: bytearray, start: int, end: int) -> None:
        if end > start:
            self.counters["skipped_bytes"] += end - start
            if buf[start:end].isascii():  # NMEA / third-party text on the same port
                self.counters["skipped_ascii_bytes"] += end - start

    def _frame_end(self, buf: bytearray, start: int, n: int, count: bool = True) -> int:
        """End index of a valid frame at `start`; 0 when incomplete, -1 when invalid (counted)."""
        if n - start < 6:
            return 0
        msg_id, msg_class, length = _HEADER.unpack_from(buf, start + 2)
        if length > MAX_PAYLOAD or (msg_class & LARGE_FRAME_BIT and length < LARGE_HEADER):
            return self._reject("bad_length", count)
        end = start + length + FRAME_OVERHEAD
        if end > n:
            return 0
        if buf[end - 1] != ETX:
            return self._reject("bad_etx", count)
        if crc16_kermit(buf[start + 2 : end - 3]) != _U16.unpack_from(buf, end - 3)[0]:
            return self._reject("bad_crc", count)
        return end

    def _reject(self, reason: str, count: bool) -> int:
        if count:
            self.counters[reason] += 1
        return -1

    def _blocked_by_bad_length(self, buf: bytearray, start: int, n: int) -> bool:
        """An incomplete frame whose LEN is wrong would stall a live stream for up to 4 KB.

        If a complete, valid frame starts inside the span it claims, its LEN is taken to be corrupt.
        """
        nxt = buf.find(SYNC, start + 2)
        while nxt >= 0:
            if self._frame_end(buf, nxt, n, count=False) > 0:
                self.counters["bad_length"] += 1
                return True
            nxt = buf.find(SYNC, nxt + 1)
        return False


# ----- logs ---------------------------------------------------------------------------------------

Vec3 = tuple[float, float, float]

IMU_STATUS_GYRO_HIGH_SCALE = 1 << 10
_ACCEL_SCALE = 1048576.0  # 2^20 LSB per m/s^2
_GYRO_SCALE = 67108864.0  # 2^26 LSB per rad/s
_GYRO_SCALE_HIGH = 12304174.0
_INT32_MAX = 2**31 - 1


def _fixed_i32(value: float, scale: float) -> int:
    return max(-_INT32_MAX - 1, min(_INT32_MAX, round(value * scale)))


def _tail(fmt: struct.Struct, payload: bytes, offset: int, absent: tuple) -> tuple:
    """Optional appended fields: read when the payload holds them, else the 'not available' values."""
    return fmt.unpack_from(payload, offset) if len(payload) >= offset + fmt.size else absent


@dataclass(frozen=True, slots=True)
class ImuShort:
    """SBG_ECOM_LOG_IMU_SHORT (class 0, id 44): fixed-point IMU in body FRD axes."""

    MSG_CLASS = CLASS_LOG_ECOM_0
    MSG_ID = 44
    MIN_LEN = 32
    _S = struct.Struct("<IH3i3ih")

    time_stamp_us: int
    status: int
    accel_mps2: Vec3
    gyro_radps: Vec3
    temperature_c: float

    @classmethod
    def from_payload(cls, p: bytes) -> ImuShort:
        t, st, ax, ay, az, gx, gy, gz, temp = cls._S.unpack_from(p)
        g = _GYRO_SCALE_HIGH if st & IMU_STATUS_GYRO_HIGH_SCALE else _GYRO_SCALE
        a = _ACCEL_SCALE
        return cls(t, st, (ax / a, ay / a, az / a), (gx / g, gy / g, gz / g), temp / 256.0)

    def to_payload(self) -> bytes:
        status = self.status
        if max(abs(w) for w in self.gyro_radps) * _GYRO_SCALE > _INT32_MAX:
            status |= IMU_STATUS_GYRO_HIGH_SCALE  # the unit switches scale itself above ~1833 deg/s
        g = _GYRO_SCALE_HIGH if status & IMU_STATUS_GYRO_HIGH_SCALE else _GYRO_SCALE
        temp = max(-32768, min(32767, round(self.temperature_c * 256.0)))
        return self._S.pack(
            self.time_stamp_us,
            status,
            *(_fixed_i32(v, _ACCEL_SCALE) for v in self.accel_mps2),
            *(_fixed_i32(w, g) for w in self.gyro_radps),
            temp,
        )


@dataclass(frozen=True, slots=True)
class ImuData:
    """SBG_ECOM_LOG_IMU_DATA (class 0, id 3, deprecated): float IMU in body FRD axes.

    The trailing "delta" vectors on the wire repeat accel and gyro (sbgECom doc) and are not kept.
    """

    MSG_CLASS = CLASS_LOG_ECOM_0
    MSG_ID = 3
    MIN_LEN = 58
    _S = struct.Struct("<IH3f3ff3f3f")

    time_stamp_us: int
    status: int
    accel_mps2: Vec3
    gyro_radps: Vec3
    temperature_c: float

    @classmethod
    def from_payload(cls, p: bytes) -> ImuData:
        v = cls._S.unpack_from(p)
        return cls(v[0], v[1], v[2:5], v[5:8], v[8])

    def to_payload(self) -> bytes:
        return self._S.pack(
            self.time_stamp_us,
            self.status,
            *self.accel_mps2,
            *self.gyro_radps,
            self.temperature_c,
            *self.accel_mps2,
            *self.gyro_radps,
        )


@dataclass(frozen=True, slots=True)
class FastImuData:
    """SBG_ECOM_LOG_FAST_IMU_DATA (class 1, id 0, deprecated): 0.01 m/s^2 and 0.001 rad/s steps."""

    MSG_CLASS = CLASS_LOG_ECOM_1
    MSG_ID = 0
    MIN_LEN = 18
    _S = struct.Struct("<IH3h3h")

    time_stamp_us: int
    status: int
    accel_mps2: Vec3
    gyro_radps: Vec3

    @classmethod
    def from_payload(cls, p: bytes) -> FastImuData:
        t, st, ax, ay, az, gx, gy, gz = cls._S.unpack_from(p)
        return cls(t, st, (ax * 0.01, ay * 0.01, az * 0.01), (gx * 0.001, gy * 0.001, gz * 0.001))

    def to_payload(self) -> bytes:
        def i16(x: float) -> int:
            return max(-32768, min(32767, round(x)))

        return self._S.pack(
            self.time_stamp_us,
            self.status,
            *(i16(a * 100.0) for a in self.accel_mps2),
            *(i16(w * 1000.0) for w in self.gyro_radps),
        )


SOLUTION_MODE_MASK = 0x0F


@dataclass(frozen=True, slots=True)
class EkfEuler:
    """SBG_ECOM_LOG_EKF_EULER (class 0, id 6): roll, pitch, yaw (true heading) NED/FRD [rad]."""

    MSG_CLASS = CLASS_LOG_ECOM_0
    MSG_ID = 6
    MIN_LEN = 32  # 40 from sbgECom 5.0 (magnetic declination, inclination)
    _S = struct.Struct("<I3f3fI")
    _MAG = struct.Struct("<2f")

    time_stamp_us: int
    euler_rad: Vec3
    euler_std_rad: Vec3
    solution_status: int
    mag_declination_rad: float = NAN
    mag_inclination_rad: float = NAN

    @property
    def solution_mode(self) -> int:
        return self.solution_status & SOLUTION_MODE_MASK

    @classmethod
    def from_payload(cls, p: bytes) -> EkfEuler:
        v = cls._S.unpack_from(p)
        return cls(v[0], v[1:4], v[4:7], v[7], *_tail(cls._MAG, p, cls._S.size, (NAN, NAN)))

    def to_payload(self) -> bytes:
        return self._S.pack(self.time_stamp_us, *self.euler_rad, *self.euler_std_rad, self.solution_status) + (
            self._MAG.pack(self.mag_declination_rad, self.mag_inclination_rad)
        )


@dataclass(frozen=True, slots=True)
class EkfQuat:
    """SBG_ECOM_LOG_EKF_QUAT (class 0, id 7): attitude quaternion (w, x, y, z), body FRD to NED."""

    MSG_CLASS = CLASS_LOG_ECOM_0
    MSG_ID = 7
    MIN_LEN = 36  # 44 from sbgECom 5.0
    _S = struct.Struct("<I4f3fI")
    _MAG = struct.Struct("<2f")

    time_stamp_us: int
    quat_wxyz: tuple[float, float, float, float]
    euler_std_rad: Vec3
    solution_status: int
    mag_declination_rad: float = NAN
    mag_inclination_rad: float = NAN

    @classmethod
    def from_payload(cls, p: bytes) -> EkfQuat:
        v = cls._S.unpack_from(p)
        return cls(v[0], v[1:5], v[5:8], v[8], *_tail(cls._MAG, p, cls._S.size, (NAN, NAN)))

    def to_payload(self) -> bytes:
        return self._S.pack(self.time_stamp_us, *self.quat_wxyz, *self.euler_std_rad, self.solution_status) + (
            self._MAG.pack(self.mag_declination_rad, self.mag_inclination_rad)
        )


@dataclass(frozen=True, slots=True)
class Mag:
    """SBG_ECOM_LOG_MAG (class 0, id 4): calibrated field (arbitrary units, |B| ~ 1) and accel, body FRD."""

    MSG_CLASS = CLASS_LOG_ECOM_0
    MSG_ID = 4
    MIN_LEN = 30
    _S = struct.Struct("<IH3f3f")

    time_stamp_us: int
    status: int
    mag: Vec3
    accel_mps2: Vec3

    @classmethod
    def from_payload(cls, p: bytes) -> Mag:
        v = cls._S.unpack_from(p)
        return cls(v[0], v[1], v[2:5], v[5:8])

    def to_payload(self) -> bytes:
        return self._S.pack(self.time_stamp_us, self.status, *self.mag, *self.accel_mps2)


CLOCK_STATE_VALID = 3
UTC_STATUS_VALID = 2  # initialised, leap seconds known


@dataclass(frozen=True, slots=True)
class UtcTime:
    """SBG_ECOM_LOG_UTC_TIME (class 0, id 2): the unit's UTC date/time at time_stamp_us.

    clock_status bits: 0 PPS present, 1-4 clock state (0 error, 1 free-running, 2 steering, 3 valid),
    5 UTC accurate, 6-9 UTC status (0 invalid, 1 no leap seconds, 2 valid).
    """

    MSG_CLASS = CLASS_LOG_ECOM_0
    MSG_ID = 2
    MIN_LEN = 21  # 33 from sbgECom 4.0 (three clock-quality floats)
    _S = struct.Struct("<IHHBBBBBiI")
    _CLOCK = struct.Struct("<3f")

    time_stamp_us: int
    clock_status: int
    year: int
    month: int
    day: int
    hour: int
    minute: int
    second: int
    nanosecond: int
    gps_tow_ms: int
    clock_bias_std_s: float = NAN
    clock_sf_error_std: float = NAN
    clock_residual_s: float = NAN

    @property
    def clock_state(self) -> int:
        return (self.clock_status >> 1) & 0x0F

    @property
    def utc_status(self) -> int:
        return (self.clock_status >> 6) & 0x0F

    @property
    def is_valid(self) -> bool:
        """Clock valid and UTC valid: the condition ArduPilot's SBG driver uses."""
        return self.clock_state == CLOCK_STATE_VALID and self.utc_status == UTC_STATUS_VALID

    def unix_time_s(self) -> float:
        """UTC as POSIX seconds (a leap second 60 maps onto the next second's start)."""
        days = calendar.timegm((self.year, self.month, self.day, 0, 0, 0))
        return days + self.hour * 3600 + self.minute * 60 + self.second + self.nanosecond * 1e-9

    @classmethod
    def from_payload(cls, p: bytes) -> UtcTime:
        return cls(*cls._S.unpack_from(p), *_tail(cls._CLOCK, p, cls._S.size, (NAN, NAN, NAN)))

    def to_payload(self) -> bytes:
        return self._S.pack(
            self.time_stamp_us,
            self.clock_status,
            self.year,
            self.month,
            self.day,
            self.hour,
            self.minute,
            self.second,
            self.nanosecond,
            self.gps_tow_ms,
        ) + self._CLOCK.pack(self.clock_bias_std_s, self.clock_sf_error_std, self.clock_residual_s)


@dataclass(frozen=True, slots=True)
class Status:
    """SBG_ECOM_LOG_STATUS (class 0, id 1). Wire order: general u16, comStatus2 u16, comStatus u32, ...

    uptime_s is 0 and cpu_usage 0xFF when the unit does not report them (payloads of 22 or 26 bytes).
    """

    MSG_CLASS = CLASS_LOG_ECOM_0
    MSG_ID = 1
    MIN_LEN = 22  # 26 with uptime (sbgECom 1.7), 27 with cpuUsage at offset 26 (5.0)
    _S = struct.Struct("<IHHIIIH")
    _UPTIME = struct.Struct("<I")
    _CPU = struct.Struct("<B")

    time_stamp_us: int
    general_status: int
    com_status2: int
    com_status: int
    aiding_status: int
    uptime_s: int = 0
    cpu_usage: int = 0xFF

    @classmethod
    def from_payload(cls, p: bytes) -> Status:
        t, general, com2, com, aiding, _reserved2, _reserved3 = cls._S.unpack_from(p)
        (uptime,) = _tail(cls._UPTIME, p, 22, (0,))
        (cpu,) = _tail(cls._CPU, p, 26, (0xFF,))
        return cls(t, general, com2, com, aiding, uptime, cpu)

    def to_payload(self) -> bytes:
        return (
            self._S.pack(
                self.time_stamp_us, self.general_status, self.com_status2, self.com_status, self.aiding_status, 0, 0
            )
            + self._UPTIME.pack(self.uptime_s)
            + self._CPU.pack(self.cpu_usage)
        )


Log = ImuShort | ImuData | FastImuData | EkfEuler | EkfQuat | Mag | UtcTime | Status
LOG_TYPES: tuple[type, ...] = (ImuShort, ImuData, FastImuData, EkfEuler, EkfQuat, Mag, UtcTime, Status)
_BY_KEY = {(t.MSG_CLASS, t.MSG_ID): t for t in LOG_TYPES}


def encode_log(log: Log) -> bytes:
    """A complete frame carrying `log`."""
    return encode_frame(log.MSG_ID, log.MSG_CLASS, log.to_payload())


def decode_log(frame: Frame, counters: collections.Counter | None = None) -> Log | None:
    """The log in `frame`; None for an unknown (class, id) or a payload shorter than the oldest layout."""
    log_type = _BY_KEY.get((frame.msg_class, frame.msg_id))
    reason = "unknown_logs" if log_type is None else "short_payload" if len(frame.payload) < log_type.MIN_LEN else ""
    if reason:
        if counters is not None:
            counters[reason] += 1
        return None
    return log_type.from_payload(frame.payload)


class LogDecoder:
    """Bytes in, decoded logs out; shares one `counters` with its FrameDecoder."""

    def __init__(self) -> None:
        self.frames = FrameDecoder()
        self.counters = self.frames.counters

    def feed(self, data: bytes) -> list[Log]:
        logs = []
        for frame in self.frames.feed(data):
            log = decode_log(frame, self.counters)
            if log is not None:
                logs.append(log)
        self.counters["logs"] += len(logs)
        return logs

    def finish(self) -> None:
        self.frames.finish()


def read_sbg_file(path: str | Path, chunk_bytes: int = 1 << 16, decoder: LogDecoder | None = None) -> Iterator[Log]:
    """Stream the logs of an sbgECom byte file; garbage is skipped and a truncated tail counted.

    Pass `decoder` to read its counters afterwards.
    """
    decoder = decoder or LogDecoder()
    with open(path, "rb") as f:
        while chunk := f.read(chunk_bytes):
            yield from decoder.feed(chunk)
    decoder.finish()
