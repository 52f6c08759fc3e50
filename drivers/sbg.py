"""SBG Ellipse: sbgECom logs -> companion.types, the device clock, a serial source and a file reader.

SBG body axes are FRD; the measurements keep FRD in their field names. Every measurement's
`t_source_us` is the UNWRAPPED device time (microseconds since power-up; the wire's u32 wraps every
2^32 us, about 71.6 min) and `t_s` the host time from `DeviceClock`.

Output-rate configuration is not sent: the layout of the sbgECom output-configuration command is not
among the protocol facts this driver was written from (../shared/docs/sbgecom-protocol.md), so rates
are set with SBG's own tools; `ImuSensor.configure_outputs: true` logs a warning.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import os
import time
from pathlib import Path
from collections.abc import AsyncIterator, Callable, Iterator

import gtsam
import numpy as np
import serial

from companion.config import ImuSensor
from companion.frames import rpy_from_rot
from companion.types import AttitudeSample, ImuSample, MagSample
from drivers import sbgecom
from drivers.sbgecom import EkfEuler, EkfQuat, FastImuData, ImuData, ImuShort, LogDecoder, Mag, Status, UtcTime

log = logging.getLogger(__name__)

Measurement = ImuSample | MagSample | AttitudeSample
WRAP_US = 1 << 32
DROP_COUNTERS = ("bad_crc", "bad_etx", "bad_length", "skipped_bytes", "short_payload", "truncated_bytes")


# ----- device clock -------------------------------------------------------------------------------


class DeviceClock:
    """Device microseconds -> host seconds: host_s = offset_s + scale * unwrapped_us * 1e-6.

    `DeviceClock.fixed(offset_s, scale)` is the recording's map. `DeviceClock.online()` estimates
    offset and drift from (device time, host arrival time) pairs: arrival = true time + latency with
    latency >= 0, so it keeps the minimum of (arrival - device) in each `bin_s` of device time (the
    minimum-latency envelope) and least-squares fits a line to the minima of the last `history_bins`
    closed bins, refitted when a bin closes (before `min_span_s` of closed bins: offset only, scale 1).
    A device time that steps back by more than `reset_s`, or arrives more than `reset_s` before the line
    predicts (a reboot that looks like a wrap), restarts the estimate (counted as `resets`).
    """

    def __init__(
        self,
        offset_s: float = 0.0,
        scale: float = 1.0,
        *,
        estimate: bool = False,
        bin_s: float = 1.0,
        history_bins: int = 300,
        min_span_s: float = 5.0,
        reset_s: float = 1.0,
    ):
        self.offset_s = offset_s
        self.scale = scale
        self.estimate = estimate
        self._bin_us = int(bin_s * 1e6)
        self._bins: collections.deque = collections.deque(maxlen=history_bins)  # (bin, device_s, host-device)
        self._min_span_s = min_span_s
        self._reset_s = reset_s
        self._wraps = 0
        self._last_raw_us: int | None = None
        self._utc_minus_device_s: float | None = None
        self._fitted = False
        self.resets = 0

    @classmethod
    def fixed(cls, offset_s: float = 0.0, scale: float = 1.0) -> DeviceClock:
        return cls(offset_s, scale)

    @classmethod
    def online(cls, **kwargs) -> DeviceClock:
        return cls(estimate=True, **kwargs)

    @property
    def drift_ppm(self) -> float:
        return (self.scale - 1.0) * 1e6

    def unwrap(self, raw_us: int) -> int:
        """Unwrapped device time [us]; the first sample defines wrap 0."""
        last = self._last_raw_us
        if last is not None:
            if raw_us < last - (WRAP_US >> 1):
                self._wraps += 1
            elif raw_us > last + (WRAP_US >> 1) and self._wraps:  # a late sample from before a wrap
                return raw_us + (self._wraps - 1) * WRAP_US
            elif self.estimate and raw_us < last - self._reset_s * 1e6:
                self._restart("device time stepped back %.3f s" % ((last - raw_us) * 1e-6))
        self._last_raw_us = raw_us
        return raw_us + self._wraps * WRAP_US

    def host_s(self, device_us: int) -> float:
        return self.offset_s + self.scale * device_us * 1e-6

    def device_us(self, host_s: float) -> int:
        """Inverse of host_s: the unwrapped device time [us] (the wire carries it modulo 2^32)."""
        return round((host_s - self.offset_s) / self.scale * 1e6)

    def update(self, raw_us: int, host_arrival_s: float | None = None) -> tuple[int, float]:
        """(unwrapped device us, host s) of a device timestamp, learning from its arrival time if online."""
        device_us = self.unwrap(raw_us)
        if self.estimate and host_arrival_s is not None:
            self.observe(device_us, host_arrival_s)
        return device_us, self.host_s(device_us)

    def observe(self, device_us: int, host_arrival_s: float) -> None:
        device_s = device_us * 1e-6
        lag_s = host_arrival_s - device_s
        if self._bins and host_arrival_s < self.host_s(device_us) - self._reset_s:
            self._restart("device time jumped %.3f s ahead of the host" % (self.host_s(device_us) - host_arrival_s))
        b = device_us // self._bin_us
        if self._bins and self._bins[-1][0] == b:
            if lag_s >= self._bins[-1][2]:
                return
            self._bins[-1] = (b, device_s, lag_s)
            if self._fitted:  # the line uses closed bins only; the open one changes nothing yet
                return
        else:
            self._bins.append((b, device_s, lag_s))
        self._fit()

    def _fit(self) -> None:
        closed = list(self._bins)[:-1]
        self._fitted = len(closed) >= 3 and closed[-1][1] - closed[0][1] >= self._min_span_s
        if not self._fitted:  # warm-up: offset only, from every sample so far
            self.scale, self.offset_s = 1.0, min(x[2] for x in self._bins)
            return
        t = np.array([x[1] for x in closed])
        lag = np.array([x[2] for x in closed])
        slope, intercept = np.polyfit(t - t[0], lag, 1)
        self.scale = 1.0 + float(slope)
        self.offset_s = float(intercept - slope * t[0])

    def _restart(self, why: str) -> None:
        log.warning("SBG device clock: %s; restarting the offset/drift estimate", why)
        self._bins.clear()
        self._fitted = False
        self.resets += 1

    def observe_utc(self, utc: UtcTime, device_us: int) -> bool:
        """Align device time with UTC when the unit's clock and UTC are valid; True if used."""
        if not utc.is_valid:
            return False
        self._utc_minus_device_s = utc.unix_time_s() - device_us * 1e-6
        return True

    def utc_s(self, device_us: int) -> float | None:
        """UTC POSIX seconds of a device time, or None until a valid UTC_TIME arrived."""
        if self._utc_minus_device_s is None:
            return None
        return self._utc_minus_device_s + device_us * 1e-6


# ----- logs -> measurements -----------------------------------------------------------------------


class SbgConverter:
    """Logs to companion.types. STATUS and UTC_TIME produce no measurement; they update `last_status`
    and the clock's UTC alignment."""

    def __init__(self, clock: DeviceClock):
        self.clock = clock
        self.last_status: Status | None = None

    def convert(self, entry: sbgecom.Log, host_arrival_s: float | None = None) -> Measurement | None:
        device_us, t_s = self.clock.update(entry.time_stamp_us, host_arrival_s)
        if isinstance(entry, (ImuShort, ImuData)):
            return ImuSample(
                t_s,
                device_us,
                np.array(entry.accel_mps2),
                np.array(entry.gyro_radps),
                entry.temperature_c,
                entry.status,
            )
        if isinstance(entry, FastImuData):
            return ImuSample(
                t_s, device_us, np.array(entry.accel_mps2), np.array(entry.gyro_radps), status=entry.status
            )
        if isinstance(entry, Mag):
            return MagSample(t_s, device_us, np.array(entry.mag), entry.status)
        if isinstance(entry, EkfEuler):
            roll, pitch, yaw = entry.euler_rad
            return AttitudeSample(
                t_s, device_us, roll, pitch, yaw, np.array(entry.euler_std_rad), entry.solution_status
            )
        if isinstance(entry, EkfQuat):
            roll, pitch, yaw = rpy_from_rot(gtsam.Rot3.Quaternion(*entry.quat_wxyz).matrix())
            return AttitudeSample(
                t_s,
                device_us,
                float(roll),
                float(pitch),
                float(yaw),
                np.array(entry.euler_std_rad),
                entry.solution_status,
            )
        if isinstance(entry, UtcTime):
            self.clock.observe_utc(entry, device_us)
        elif isinstance(entry, Status):
            self.last_status = entry
        return None


def read_sbg_measurements(
    path: str | Path, clock: DeviceClock, decoder: LogDecoder | None = None
) -> Iterator[Measurement]:
    """The measurements of an sbgECom file in host time (`clock` is usually the recording's fixed map)."""
    converter = SbgConverter(clock)
    for entry in sbgecom.read_sbg_file(path, decoder=decoder):
        measurement = converter.convert(entry)
        if measurement is not None:
            yield measurement


# ----- serial source ------------------------------------------------------------------------------


class SbgSerialSource:
    """Async source of measurements from an SBG Ellipse on a serial port.

    `async for m in SbgSerialSource(config.sensors.imu): ...` opens the port (retrying every
    `reconnect_s` while it does not exist), reads it without blocking through the event loop, and
    reopens it when it disappears. `healthy` is False before the first log and after `silence_s`
    without one. Dropped bytes are counted in `counters` (shared with the decoder) and logged at most
    every `log_every_s`.
    """

    def __init__(
        self,
        config: ImuSensor,
        clock: DeviceClock | None = None,
        *,
        reconnect_s: float = 1.0,
        silence_s: float = 1.0,
        log_every_s: float = 5.0,
        monotonic: Callable[[], float] = time.monotonic,
    ):
        self.config = config
        self.clock = clock or DeviceClock.online()
        self.decoder = LogDecoder()
        self.counters = self.decoder.counters
        self.converter = SbgConverter(self.clock)
        self.healthy = False
        self._reconnect_s = reconnect_s
        self._silence_s = silence_s
        self._log_every_s = log_every_s
        self._monotonic = monotonic
        self._dropped_logged = 0
        self._last_drop_log_s = -float("inf")
        if config.configure_outputs:
            log.warning("%s: configure_outputs is not supported; set the SBG output rates with sbgCenter", config.port)

    def __aiter__(self) -> AsyncIterator[Measurement]:
        return self.measurements()

    async def measurements(self) -> AsyncIterator[Measurement]:
        while True:
            port = await self._open()
            try:
                async with contextlib.aclosing(self._read(port)) as reader:
                    async for measurement in reader:
                        yield measurement
            finally:
                port.close()
                self.decoder.finish()  # a frame cut by the disconnect is counted, not glued to the next
                self.healthy = False

    async def _open(self) -> serial.Serial:
        for attempt in itertools.count():
            try:
                port = serial.Serial(self.config.port, self.config.baud, timeout=0)
            except (serial.SerialException, OSError, ValueError) as exc:
                self.counters["open_failures"] += 1
                (log.debug if attempt else log.warning)(
                    "%s: cannot open (%s); retrying every %g s", self.config.port, exc, self._reconnect_s
                )
                await asyncio.sleep(self._reconnect_s)
                continue
            self.counters["opens"] += 1
            log.info("%s: opened at %d baud", self.config.port, self.config.baud)
            return port

    async def _read(self, port: serial.Serial) -> AsyncIterator[Measurement]:
        loop = asyncio.get_running_loop()
        chunks: asyncio.Queue = asyncio.Queue()
        fd = port.fileno()

        def on_readable() -> None:
            try:
                data = os.read(fd, 65536)
            except OSError as exc:
                data, reason = b"", str(exc)
            else:
                reason = "end of file"
            if not data:
                loop.remove_reader(fd)
                chunks.put_nowait((None, reason))
            else:
                self.counters["reads"] += 1
                self.counters["read_bytes"] += len(data)
                chunks.put_nowait((self._monotonic(), data))

        loop.add_reader(fd, on_readable)
        self._last_log_s = self._monotonic()
        self._watchdog = loop.call_later(self._silence_s, self._check_silence)
        try:
            while True:
                arrival_s, data = await chunks.get()
                if arrival_s is None:
                    self.counters["disconnects"] += 1
                    log.warning("%s: port lost (%s); reconnecting", self.config.port, data)
                    return
                for measurement in self._convert(data, arrival_s):
                    yield measurement
        finally:
            self._watchdog.cancel()
            loop.remove_reader(fd)

    def _convert(self, data: bytes, arrival_s: float) -> list[Measurement]:
        logs = self.decoder.feed(data)
        self._log_drops()
        if logs:
            self._last_log_s = arrival_s
            if not self.healthy:
                log.info("%s: receiving sbgECom logs", self.config.port)
                self.healthy = True
        out = [self.converter.convert(entry, arrival_s) for entry in logs]
        return [m for m in out if m is not None]

    def _check_silence(self) -> None:
        """Timer callback: mark the stream unhealthy after silence_s without a log, then re-arm."""
        remaining_s = self._last_log_s + self._silence_s - self._monotonic()
        if remaining_s <= 0:
            if self.healthy:
                self.counters["silences"] += 1
                log.warning("%s: no sbgECom log for %.1f s; stream unhealthy", self.config.port, self._silence_s)
            self.healthy = False
            remaining_s = self._silence_s
        self._watchdog = asyncio.get_running_loop().call_later(remaining_s, self._check_silence)

    def _log_drops(self) -> None:
        dropped = sum(self.counters[k] for k in DROP_COUNTERS)
        now = self._monotonic()
        if dropped > self._dropped_logged and now - self._last_drop_log_s >= self._log_every_s:
            log.warning(
                "%s: dropped input so far: %s",
                self.config.port,
                ", ".join(f"{k}={self.counters[k]}" for k in DROP_COUNTERS if self.counters[k]),
            )
            self._dropped_logged, self._last_drop_log_s = dropped, now


def get_sbg_source(config: ImuSensor, clock: DeviceClock | None = None) -> SbgSerialSource:
    """The live SBG source for the `sensors.imu` config section (online clock unless given)."""
    return SbgSerialSource(config, clock)
