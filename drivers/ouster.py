"""Ouster LiDAR: pcap/OSF replay, live UDP, and the simulator's writer, all through ouster-sdk.

Scans leave this module as `companion.types.LidarScan`: destaggered range [m] (0 = no return),
xyz in the Ouster *sensor* frame (x forward, y left, z up) from the SDK's XYZLut, and per-column
timestamps. `column_t_s[j]` is the timestamp of measurement block j (the column header); pixel
(i, j) of the destaggered image was measured in block (j - pixel_shift_by_row[i]) mod W, at most a
few blocks (a few ms) away.

Partial scans (missing columns from dropped packets, or a capture that ends mid-sweep) are
detected from the column status, counted, and passed on with complete=False, never as whole.
Bad input (missing file, truncated capture, metadata that does not match the packets) ends the
stream with a log line and a counter; nothing here raises on bad data.

Two ouster-sdk 1.0.1 binding modules are used directly: the pcap record handle (pcap.record only
takes a finite iterable, the writer streams scan by scan) and the sensor client's Sensor and
ClientEventType (no public alias).
"""

from __future__ import annotations

import asyncio
import atexit
import collections
import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from ouster.sdk import core, osf, pcap
from ouster.sdk._bindings import pcap as _pcap_io
from ouster.sdk._bindings.client import ClientEventType, Sensor, SensorPacketSource

from companion.types import LidarScan

log = logging.getLogger(__name__)

SIM_PROFILE = "RNG19_RFL8_SIG16_NIR16"
OS1_BEAM_AZIMUTH_DEG = (4.22, 1.41, -1.41, -4.22)  # the OS1's four-column firing pattern
OS1_LIDAR_ORIGIN_TO_BEAM_ORIGIN_MM = 15.806
OS1_LIDAR_TO_SENSOR_Z_MM = 36.18
_COLUMN_VALID = 0x1
_FIRST_FW_WITH_CRC = 3  # packet footers of firmware 2.x hold no CRC
CLOCK_RESTART_S = 1.0  # a scan this much later on the sensor->host map than the recent ones: a new clock
HOST_STAMP_MAX_AGE_S = 2.0  # a live packet's SDK stamp older than this (or in the future) is a clock step


# ----- metadata -----------------------------------------------------------------------------------


def load_sensor_info(path: str | Path) -> core.SensorInfo:
    """Parse an Ouster metadata JSON (any firmware's format); raises OSError/RuntimeError."""
    return core.SensorInfo(Path(path).read_text())


def write_metadata(info: core.SensorInfo, path: str | Path) -> None:
    """Write `info` as the metadata JSON that sits beside a pcap."""
    Path(path).write_text(info.to_json_string())


def simulated_sensor_info(
    columns: int = 1024, fps: int = 10, beams: int = 128, vfov_deg: float = 45.0, profile: str = SIM_PROFILE
) -> core.SensorInfo:
    """An OS1-128-like SensorInfo: `beams` uniform over +vfov/2..-vfov/2, RNG19_RFL8_SIG16_NIR16.

    `profile="RNG15_RFL8_NIR8"` (low bandwidth, 8 mm range steps) gives a third of the pcap size.

    Beam azimuth offsets, the lidar-origin-to-beam-origin offset (15.806 mm) and the
    lidar-to-sensor transform (180 deg about z, 36.18 mm up) are the OS1's design values.
    """
    meta = json.loads(core.SensorInfo.from_default(core.LidarMode(columns, fps)).to_json_string())
    azimuth_deg = [OS1_BEAM_AZIMUTH_DEG[i % 4] for i in range(beams)]
    altitude_deg = np.linspace(vfov_deg / 2, -vfov_deg / 2, beams).round(4).tolist()
    shift = [round((az - min(azimuth_deg)) / 360.0 * columns) for az in azimuth_deg]
    meta["beam_intrinsics"].update(
        beam_altitude_angles=altitude_deg,
        beam_azimuth_angles=azimuth_deg,
        lidar_origin_to_beam_origin_mm=OS1_LIDAR_ORIGIN_TO_BEAM_ORIGIN_MM,
    )
    meta["beam_intrinsics"]["beam_to_lidar_transform"][3] = OS1_LIDAR_ORIGIN_TO_BEAM_ORIGIN_MM
    meta["lidar_intrinsics"]["lidar_to_sensor_transform"] = [
        -1,
        0,
        0,
        0,
        0,
        -1,
        0,
        0,
        0,
        0,
        1,
        OS1_LIDAR_TO_SENSOR_Z_MM,
        0,
        0,
        0,
        1,
    ]
    meta["lidar_data_format"].update(
        pixels_per_column=beams, pixel_shift_by_row=shift, udp_profile_lidar=profile, columns_per_packet=16
    )
    meta["config_params"].update(
        lidar_mode=f"{columns}x{fps}",
        udp_port_lidar=7502,
        udp_port_imu=7503,
        timestamp_mode="TIME_FROM_PTP_1588",
        udp_profile_lidar=profile,
    )
    meta["sensor_info"].update(
        prod_line=f"OS-1-{beams}", prod_sn="992400000001", initialization_id=1, build_rev="v3.1.0", status="RUNNING"
    )
    return core.SensorInfo(json.dumps(meta))


def ray_lut(info: core.SensorInfo) -> tuple[np.ndarray, np.ndarray]:
    """Destaggered per-pixel ray (origins_m (H,W,3), unit directions (H,W,3)) in the sensor frame.

    xyz of a pixel with range r [m] = origin + r * direction, as the reader's xyz.
    """
    lut = core.XYZLut(info)
    shape = (info.h, info.w, 3)
    origin_m = core.destagger(info, np.ascontiguousarray(lut.offset.reshape(shape)))
    direction = core.destagger(info, np.ascontiguousarray(lut.direction.reshape(shape)))
    return origin_m, direction / np.linalg.norm(direction, axis=2, keepdims=True)


# ----- packets -> frames -> scans -----------------------------------------------------------------


class _ClockMap:
    """Sensor clock -> host clock: offset = the lowest (host - sensor) seen over recent scans. A scan
    whose offset is over CLOCK_RESTART_S above that (the sensor rebooted: its clock started again) starts
    the window anew, counted in `restarts`."""

    def __init__(self, window_scans: int = 50):
        self._offsets_s: collections.deque[float] = collections.deque(maxlen=window_scans)
        self._scan_min_s = math.inf
        self.restarts = 0
        self.lag_min_s = math.inf  # lowest (host - sensor) over everything observed
        self.first_host_s = math.nan

    def observe(self, host_s: float, sensor_s: float) -> None:
        self._scan_min_s = min(self._scan_min_s, host_s - sensor_s)
        self.lag_min_s = min(self.lag_min_s, self._scan_min_s)
        if math.isnan(self.first_host_s):
            self.first_host_s = host_s

    def end_scan(self) -> float:
        """Close the scan's observations and return the offset to add to sensor seconds."""
        if math.isfinite(self._scan_min_s):
            if self._offsets_s and self._scan_min_s - min(self._offsets_s) > CLOCK_RESTART_S:
                self._offsets_s.clear()
                self.restarts += 1
            self._offsets_s.append(self._scan_min_s)
        self._scan_min_s = math.inf
        return min(self._offsets_s) if self._offsets_s else 0.0


class FrameAssembler:
    """Lidar packets -> LidarFrames (ouster-sdk FrameBatcher), counting CRC errors and gaps.

    The SDK's batcher drops every frame whose id is below the last one, so a rebooted sensor (frame
    ids from 0 again) would stay unseen until its ids pass the old ones: a frame id more than one
    behind the last packet's (one behind is a late packet) starts a new batcher, counted in
    sensor_restarts; the frame in progress then is lost."""

    def __init__(self, info: core.SensorInfo, counters: collections.Counter, name: str = "ouster"):
        self.info, self.counters, self.name = info, counters, name
        self.packet_format = core.PacketFormat.from_info(info)
        self._batcher = core.FrameBatcher(info)
        self._frame = core.LidarFrame(info)
        self._pending = 0  # packets batched into self._frame
        self._last_frame_id: int | None = None  # of the last finished frame
        self._packet_frame_id: int | None = None  # of the last packet
        self._check_crc = core.Version.from_string(info.fw_rev).major >= _FIRST_FW_WITH_CRC

    def add(self, packet: core.LidarPacket) -> core.LidarFrame | None:
        """Feed one packet; returns a frame when one is finished (complete or not)."""
        self.counters["lidar_packets"] += 1
        if self._check_crc and packet.crc() not in (None, packet.calculate_crc()):
            self.counters["bad_packets"] += 1
            self.counters["crc_errors"] += 1
            _warn_every(
                self.counters["crc_errors"],
                "%s: lidar packet with a bad CRC dropped (%d so far)",
                self.name,
                self.counters["crc_errors"],
            )
            return None
        self._check_restart(self.packet_format.frame_id(packet.buf))
        self._pending += 1
        if not self._batcher.batch(packet, self._frame):
            return None
        return self._take()

    def _check_restart(self, frame_id: int) -> None:
        last, self._packet_frame_id = self._packet_frame_id, frame_id
        ids = self.packet_format.max_frame_id + 1
        if last is None or not 2 <= (last - frame_id) % ids < ids // 2:
            return
        self.counters["sensor_restarts"] += 1
        log.warning("%s: frame id back from %d to %d (a sensor restart?): batching anew", self.name, last, frame_id)
        self._batcher, self._frame, self._pending = core.FrameBatcher(self.info), core.LidarFrame(self.info), 0
        self._last_frame_id = None

    def flush(self) -> core.LidarFrame | None:
        """The frame in progress at the end of the stream, if it holds any column."""
        if self._pending and np.any(self._frame.status & _COLUMN_VALID):
            log.warning("%s: stream ended inside frame %d (capture cut off mid-sweep)", self.name, self._frame.frame_id)
            self.counters["cut_off_scans"] += 1
            return self._take()
        return None

    def _take(self) -> core.LidarFrame:
        frame, self._frame, self._pending = self._frame, core.LidarFrame(self.info), 0
        self._count_skipped_frames(frame.frame_id)
        return frame

    def _count_skipped_frames(self, frame_id: int) -> None:
        if self._last_frame_id is not None:
            skipped = (frame_id - self._last_frame_id - 1) % (self.packet_format.max_frame_id + 1)
            if 0 < skipped < 1000:
                packets_per_frame = self.info.w // self.packet_format.columns_per_packet
                self.counters["frame_gaps"] += 1
                self.counters["dropped_frames"] += skipped
                self.counters["dropped_packets"] += skipped * packets_per_frame
                _warn_every(
                    self.counters["frame_gaps"],
                    "%s: %d whole frames missing before frame %d (%d gaps so far)",
                    self.name,
                    skipped,
                    frame_id,
                    self.counters["frame_gaps"],
                )
        self._last_frame_id = frame_id


class ScanConverter:
    """LidarFrame (staggered, SDK) -> companion LidarScan (destaggered, metres, seconds)."""

    def __init__(self, info: core.SensorInfo, counters: collections.Counter, name: str = "ouster"):
        self.info, self.counters, self.name = info, counters, name
        self._xyz_lut = core.XYZLutFloat(info)
        first, last = info.format.column_window
        self._window = np.zeros(info.w, bool)
        self._window[np.arange(first, last + 1 if last >= first else last + 1 + info.w) % info.w] = True
        self._columns_per_packet = info.format.columns_per_packet
        self._beam_altitude_rad = np.radians(np.asarray(info.beam_altitude_angles, dtype=float))

    def convert(self, frame: core.LidarFrame, clock_offset_s: float = 0.0) -> LidarScan | None:
        """None for a frame without a valid column (counted as an empty frame)."""
        valid = (frame.status & _COLUMN_VALID).astype(bool) & self._window
        n_valid = int(valid.sum())
        if n_valid == 0:
            self.counters["empty_frames"] += 1
            return None
        complete = n_valid == int(self._window.sum())
        if not complete:
            self._count_partial(frame.frame_id, int(self._window.sum()) - n_valid)
        range_mm = frame.field(core.ChanField.RANGE)
        range_mm[:, ~valid] = 0
        column_t_ns = _fill_missing_times(frame.timestamp.astype(np.int64), valid)
        destagger = lambda img: core.destagger(self.info, np.ascontiguousarray(img))  # noqa: E731
        self.counters["scans"] += 1
        return LidarScan(
            t_s=column_t_ns[np.argmax(valid)] * 1e-9 + clock_offset_s,
            t_source_ns=int(column_t_ns[np.argmax(valid)]),
            range_m=(destagger(range_mm) * 1e-3).astype(np.float32),
            xyz_lidar_m=destagger(self._xyz_lut(frame)),
            column_t_s=column_t_ns * 1e-9 + clock_offset_s,
            reflectivity=(
                destagger(frame.field(core.ChanField.REFLECTIVITY))
                if frame.has_field(core.ChanField.REFLECTIVITY)
                else None
            ),
            beam_altitude_rad=self._beam_altitude_rad,
            frame_id=int(frame.frame_id),
            complete=complete,
        )

    def _count_partial(self, frame_id: int, missing_columns: int) -> None:
        self.counters["partial_scans"] += 1
        self.counters["dropped_packets"] += math.ceil(missing_columns / self._columns_per_packet)
        _warn_every(
            self.counters["partial_scans"],
            "%s: frame %d is partial, %d of %d columns missing (%d partial so far)",
            self.name,
            frame_id,
            missing_columns,
            int(self._window.sum()),
            self.counters["partial_scans"],
        )


def _warn_every(count: int, message: str, *args) -> None:
    """Log the 1st, 10th, 100th, ... occurrence of a recurring problem."""
    if count > 0 and math.log10(count).is_integer():
        log.warning(message, *args)


def _fill_missing_times(column_t_ns: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Interpolate (linearly in column index) the timestamps of columns that never arrived."""
    if valid.all():
        return column_t_ns
    cols = np.arange(column_t_ns.size)
    good = cols[valid]
    if good.size == 1:
        return np.full_like(column_t_ns, column_t_ns[good[0]])
    slope = (column_t_ns[good[-1]] - column_t_ns[good[0]]) / (good[-1] - good[0])
    filled = column_t_ns.copy()
    filled[~valid] = np.round(column_t_ns[good[0]] + slope * (cols[~valid] - good[0])).astype(np.int64)
    return filled


# ----- files --------------------------------------------------------------------------------------


class ScanReader:
    """Iterate the LidarScans of a pcap (+ metadata JSON) or an OSF file.

    `counters` (collections.Counter): scans, partial_scans, cut_off_scans, empty_frames,
    lidar_packets, dropped_packets, dropped_frames, frame_gaps, bad_packets, crc_errors, open_errors,
    read_errors, metadata_mismatch. `healthy` is False after a problem that lost data.
    `clock="sensor"` gives times from the column timestamps plus `offset_s` [s] (the simulator writes
    the recording's clock there, offset 0; a recording.yaml's streams.lidar.clock gives the offset of
    a sensor-clock capture); `clock="capture"` maps them onto the pcap capture (host) clock.
    After a pcap is read, `capture_lag_min_s` holds min (capture time - column time) [s] over its
    packets and `first_capture_s` the first capture time (NaN for an OSF file or before reading).
    """

    def __init__(
        self,
        path: str | Path,
        metadata_path: str | Path | None = None,
        clock: str = "sensor",
        offset_s: float = 0.0,
    ):
        self.path = Path(path)
        self.metadata_path = Path(metadata_path) if metadata_path else self.path.with_suffix(".json")
        if clock not in ("sensor", "capture"):
            raise ValueError(f"clock must be 'sensor' or 'capture', got {clock!r}")
        self.clock = clock
        self.offset_s = float(offset_s)
        self.capture_lag_min_s = self.first_capture_s = math.nan
        self.counters: collections.Counter = collections.Counter()
        self.info: core.SensorInfo | None = None
        self.healthy = True

    def __iter__(self) -> Iterator[LidarScan]:
        if not self.path.is_file():
            return self._fail("open_errors", "%s: no such file", self.path)
        if self.path.suffix.lower() == ".osf":
            yield from self._read_osf()
        else:
            yield from self._read_pcap()

    def _fail(self, counter: str, message: str, *args) -> None:
        self.counters[counter] += 1
        self.healthy = False
        log.error("ouster " + message, *args)

    def _read_pcap(self) -> Iterator[LidarScan]:
        try:
            source = pcap.PcapPacketSource(str(self.path), meta=[str(self.metadata_path)])
        except (RuntimeError, OSError, ValueError) as exc:
            return self._fail("open_errors", "%s: cannot open with metadata %s: %s", self.path, self.metadata_path, exc)
        self.info = source.sensor_info[0]
        assembler = FrameAssembler(self.info, self.counters, self.path.name)
        converter = ScanConverter(self.info, self.counters, self.path.name)
        clock = _ClockMap()
        try:
            for _, packet in source:
                if not isinstance(packet, core.LidarPacket):
                    self.counters["imu_packets"] += 1
                    continue
                clock.observe(packet.host_timestamp * 1e-9, _last_column_time_ns(packet) * 1e-9)
                frame = assembler.add(packet)
                if frame is not None:
                    yield from self._emit(converter, frame, clock)
        except RuntimeError as exc:
            self._fail(
                "read_errors", "%s: read error after %d packets: %s", self.path, self.counters["lidar_packets"], exc
            )
        frame = assembler.flush()
        if frame is not None:
            yield from self._emit(converter, frame, clock)
        self.capture_lag_min_s, self.first_capture_s = clock.lag_min_s, clock.first_host_s
        self._check_match(source)
        source.close()

    def _emit(self, converter: ScanConverter, frame: core.LidarFrame, clock: _ClockMap) -> Iterator[LidarScan]:
        offset_s = clock.end_scan() if self.clock == "capture" else self.offset_s
        scan = converter.convert(frame, offset_s)
        if scan is not None:
            yield scan

    def _check_match(self, source: pcap.PcapPacketSource) -> None:
        """Name the problem when the packets are not those the metadata describes."""
        bad = source.size_error_count + source.id_error_count
        self.counters["bad_packets"] += bad
        fmt = self.info.format
        expected = (
            f"{fmt.udp_profile_lidar} {self.info.h}x{self.info.w}, "
            f"{core.PacketFormat.from_info(self.info).lidar_packet_size} B lidar packets, "
            f"init_id {self.info.init_id}"
        )
        if bad or self.counters["lidar_packets"] == 0:
            self._fail(
                "metadata_mismatch",
                "%s: metadata %s does not match the packets (expects %s): %d of wrong size, "
                "%d with another init_id, %d lidar packets read",
                self.path,
                self.metadata_path,
                expected,
                source.size_error_count,
                source.id_error_count,
                self.counters["lidar_packets"],
            )

    def _read_osf(self) -> Iterator[LidarScan]:
        try:
            source = osf.OsfFrameSetSource(str(self.path))
        except (RuntimeError, OSError, ValueError) as exc:
            return self._fail("open_errors", "%s: cannot open OSF: %s", self.path, exc)
        self.info = source.sensor_info[0]
        converter = ScanConverter(self.info, self.counters, self.path.name)
        try:
            for frame_set in source:
                frame = frame_set[0]
                if frame is None:
                    self.counters["empty_frames"] += 1
                    continue
                scan = converter.convert(frame, self.offset_s)
                if scan is not None:
                    yield scan
        except RuntimeError as exc:
            self._fail("read_errors", "%s: OSF read error after %d scans: %s", self.path, self.counters["scans"], exc)
        source.close()


def read_scans(
    path: str | Path, metadata_path: str | Path | None = None, clock: str = "sensor", offset_s: float = 0.0
) -> Iterator[LidarScan]:
    """The LidarScans of a pcap (metadata defaults to PATH.json) or an OSF file; see ScanReader."""
    return iter(ScanReader(path, metadata_path, clock, offset_s))


def _last_column_time_ns(packet: core.LidarPacket) -> int:
    stamps = packet.format.packet_header(core.ColHeader.TIMESTAMP, packet.buf)
    return int(stamps.max())


@dataclass(frozen=True)
class PacketTimes:
    """The clocks of a pcap's lidar packets, in seconds: column timestamps as the sensor wrote them
    (columns that never fired, stamped 0, left out) and the capture times the recording computer gave.

    `capture_lag_min_s` = min over packets of (capture time - the packet's last column time): the
    offset that puts the column timestamps on the capture clock (the network latency floor).
    """

    packets: int
    first_column_s: float
    last_column_s: float
    first_capture_s: float
    last_capture_s: float
    capture_lag_min_s: float


def packet_times(path: str | Path, metadata_path: str | Path | None = None) -> PacketTimes | None:
    """PacketTimes of a pcap from its packet headers alone (no scan is decoded); None when it cannot
    be opened or holds no lidar packet with a column timestamp. Raises nothing on bad data."""
    path = Path(path)
    metadata_path = Path(metadata_path) if metadata_path else path.with_suffix(".json")
    try:
        source = pcap.PcapPacketSource(str(path), meta=[str(metadata_path)])
    except (RuntimeError, OSError, ValueError):
        return None
    n, first_col, last_col, first_cap, last_cap, lag = 0, math.inf, -math.inf, math.inf, -math.inf, math.inf
    try:
        for _, packet in source:
            if not isinstance(packet, core.LidarPacket):
                continue
            stamps_ns = packet.format.packet_header(core.ColHeader.TIMESTAMP, packet.buf)
            stamps_ns = stamps_ns[stamps_ns > 0]
            if not stamps_ns.size:
                continue
            capture_s, low_s, high_s = (
                packet.host_timestamp * 1e-9,
                int(stamps_ns.min()) * 1e-9,
                int(stamps_ns.max()) * 1e-9,
            )
            n += 1
            first_col, last_col = min(first_col, low_s), max(last_col, high_s)
            first_cap, last_cap = min(first_cap, capture_s), max(last_cap, capture_s)
            lag = min(lag, capture_s - high_s)
    except RuntimeError:
        pass  # a truncated capture: the packets before the damage count
    finally:
        source.close()
    return PacketTimes(n, first_col, last_col, first_cap, last_cap, lag) if n else None


# ----- writer (simulator) -------------------------------------------------------------------------


class ScanWriter:
    """Encode destaggered scans as real Ouster packets into a pcap, or as frames into an OSF.

    `write(range_m (H,W), column_t_ns (W,), reflectivity (H,W) | None, frame_id)`: ranges in metres
    (0 = no return), quantised to the profile's 1 mm; pcap capture times = each packet's last
    column time.
    """

    def __init__(self, path: str | Path, info: core.SensorInfo, fmt: str = "pcap"):
        if fmt not in ("pcap", "osf"):
            raise ValueError(f"ScanWriter format must be 'pcap' or 'osf', got {fmt!r}")
        self.path, self.info, self.fmt = Path(path), info, fmt
        self._packet_format = core.PacketFormat.from_info(info)
        self._next_frame_id = 0
        self._ports = info.config.udp_port_lidar or 7502
        if fmt == "pcap":
            self._pcap = _pcap_io.record_initialize(str(self.path), pcap.pcap.MTU_SIZE, False)
        else:
            fields = [core.ChanField.RANGE, core.ChanField.REFLECTIVITY]
            self._osf = osf.Writer(str(self.path), info, fields)

    def __enter__(self) -> ScanWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(
        self,
        range_m: np.ndarray,
        column_t_ns: np.ndarray,
        reflectivity: np.ndarray | None = None,
        frame_id: int | None = None,
    ) -> None:
        frame = self._frame(range_m, column_t_ns, reflectivity, frame_id)
        if self.fmt == "osf":
            self._osf.save(0, frame, int(column_t_ns[0]))
            return
        for packet in core.frame_to_packets(frame, self._packet_format, self.info.init_id, self.info.sn):
            _pcap_io.record_packet(
                self._pcap, "127.0.0.1", "127.0.0.1", self._ports, self._ports, packet.buf, packet.host_timestamp * 1e-9
            )

    def _frame(self, range_m, column_t_ns, reflectivity, frame_id) -> core.LidarFrame:
        info = self.info
        if range_m.shape != (info.h, info.w) or np.shape(column_t_ns) != (info.w,):
            raise ValueError(
                f"expected range ({info.h}, {info.w}) and column_t_ns ({info.w},), "
                f"got {range_m.shape} and {np.shape(column_t_ns)}"
            )
        frame = core.LidarFrame(info)
        frame.frame_id = self._next_frame_id if frame_id is None else frame_id
        self._next_frame_id = (frame.frame_id + 1) % (self._packet_format.max_frame_id + 1)
        mask = self._packet_format.field_value_mask("RANGE")
        lsb_mm = mask & -mask  # 1 mm, or 8 mm for the low-bandwidth RNG15 profile
        mm = np.clip(np.round(np.nan_to_num(range_m) * (1000.0 / lsb_mm)) * lsb_mm, 0, mask)
        frame.field(core.ChanField.RANGE)[:] = core.destagger(
            info, np.ascontiguousarray(mm.astype(np.uint32)), inverse=True
        )
        if reflectivity is not None:
            refl = np.ascontiguousarray(np.clip(reflectivity, 0, 255).astype(np.uint8))
            frame.field(core.ChanField.REFLECTIVITY)[:] = core.destagger(info, refl, inverse=True)
        frame.timestamp[:] = np.asarray(column_t_ns, dtype=np.uint64)
        frame.measurement_id[:] = np.arange(info.w, dtype=np.uint16)
        frame.status[:] = _COLUMN_VALID
        cpp = self._packet_format.columns_per_packet
        frame.packet_timestamp[:] = frame.timestamp.reshape(-1, cpp)[:, -1]
        return frame

    def close(self) -> None:
        if self.fmt == "pcap" and self._pcap is not None:
            _pcap_io.record_uninitialize(self._pcap)
            self._pcap = None
        elif self.fmt == "osf" and not self._osf.is_closed():
            self._osf.close()


# ----- live sensor --------------------------------------------------------------------------------


def arrival_monotonic_s(host_timestamp_ns: int, counters: collections.Counter, name: str) -> float:
    """A live packet's arrival on the host-monotonic clock [s]. The SDK stamps it on the wall clock,
    which can be stepped (NTP, an operator) between the stamp and now: a stamp more than
    HOST_STAMP_MAX_AGE_S old or in the future is counted in host_clock_steps and taken as now."""
    now_s = time.monotonic()
    arrival_s = host_timestamp_ns * 1e-9 + (now_s - time.time())  # wall -> monotonic
    if now_s - HOST_STAMP_MAX_AGE_S <= arrival_s <= now_s + 0.01:
        return arrival_s
    counters["host_clock_steps"] += 1
    if counters["host_clock_steps"] == 1:
        log.warning(
            "%s: a packet's host stamp is %.1f s off the monotonic clock (the wall clock was stepped?): "
            "arrival taken as now (counted in host_clock_steps)",
            name,
            arrival_s - now_s,
        )
    return now_s


class OusterUdpSource:
    """Async iterator of LidarScans from a live sensor over UDP, through ouster-sdk's sensor source.

    With `config.metadata` the sensor is not contacted: packets on the configured ports are read
    with that metadata (the sensor must already stream there). Without it the SDK configures the
    sensor (lidar mode, timestamp mode, UDP ports) and fetches its metadata over HTTP.
    Scan times are on the host-monotonic clock: the sensor clock plus the smallest
    (arrival - column time) offset seen over the last 50 scans. `latency_s` holds the
    packet-to-scan latency of the last scan (arrival of the completing packet to scan ready).
    """

    def __init__(self, config, silence_timeout_s: float = 1.0, config_timeout_s: float = 40.0):
        self.config = config
        self.name = f"ouster {config.hostname}"
        self.silence_timeout_s = silence_timeout_s
        self.config_timeout_s = config_timeout_s
        self.counters: collections.Counter = collections.Counter()
        self.healthy = False
        self.info: core.SensorInfo | None = None
        self.latency_s = float("nan")
        self.clock_offset_s = float("nan")  # host-monotonic minus sensor clock
        self._queue: asyncio.Queue | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _open(self) -> SensorPacketSource:
        cfg = self.config
        sensor_config = core.SensorConfig()
        sensor_config.udp_port_lidar, sensor_config.udp_port_imu = cfg.udp_port_lidar, cfg.udp_port_imu
        if cfg.metadata is not None:
            info = load_sensor_info(cfg.metadata)
            info.config.udp_port_lidar, info.config.udp_port_imu = cfg.udp_port_lidar, cfg.udp_port_imu
            return SensorPacketSource(
                [Sensor(cfg.hostname, sensor_config)], [info], config_timeout=self.config_timeout_s
            )
        sensor_config.lidar_mode = core.LidarMode(cfg.lidar_mode)
        sensor_config.timestamp_mode = getattr(core.TimestampMode, cfg.timestamp_mode)
        return SensorPacketSource([Sensor(cfg.hostname, sensor_config)], config_timeout=self.config_timeout_s)

    def __aiter__(self) -> AsyncIterator[LidarScan]:
        return self

    async def __anext__(self) -> LidarScan:
        if self._thread is None:
            self._start(asyncio.get_running_loop())
        scan = await self._queue.get()
        if scan is None:  # the reader thread has ended
            self._join()
            raise StopAsyncIteration
        return scan

    def _start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._queue = asyncio.Queue()
        emit = loop_emitter(loop, self._queue)
        self._thread = threading.Thread(target=self._run, args=(emit,), name=self.name, daemon=True)
        self._thread.start()
        atexit.register(self.close)  # a daemon thread still inside the SDK at exit aborts the process

    def _run(self, emit) -> None:
        try:
            source = self._open()
        except (RuntimeError, OSError, ValueError) as exc:
            self.counters["open_errors"] += 1
            log.error("%s: cannot open the sensor source: %s", self.name, exc)
            emit(None)
            return
        self.info = source.sensor_info[0]
        log.info(
            "%s: reading %s %dx%d on UDP port %d",
            self.name,
            self.info.format.udp_profile_lidar,
            self.info.h,
            self.info.w,
            self.config.udp_port_lidar,
        )
        try:
            self._read(source, emit)
        finally:
            source.close()
            emit(None)

    def _read(self, source: SensorPacketSource, emit) -> None:
        assembler = FrameAssembler(self.info, self.counters, self.name)
        converter = ScanConverter(self.info, self.counters, self.name)
        clock = _ClockMap()
        last_packet_s = time.monotonic()
        while not self._stop.is_set():
            event = source.get_packet(0.1)
            now_s = time.monotonic()
            packet = event.packet() if event.type == ClientEventType.Packet else None
            if isinstance(packet, core.LidarPacket):
                arrival_s = arrival_monotonic_s(packet.host_timestamp, self.counters, self.name)
                last_packet_s = now_s
                if not self.healthy:
                    log.info("%s: receiving lidar packets", self.name)
                    self.healthy = True
                clock.observe(arrival_s, _last_column_time_ns(packet) * 1e-9)
                frame = assembler.add(packet)
                if frame is not None:
                    self.clock_offset_s = clock.end_scan()
                    if clock.restarts > self.counters["sensor_clock_restarts"]:
                        self.counters["sensor_clock_restarts"] = clock.restarts
                        log.warning("%s: the sensor clock started again (a reboot?): host time map reset", self.name)
                scan = converter.convert(frame, self.clock_offset_s) if frame is not None else None
                if scan is not None:
                    self.latency_s = time.monotonic() - arrival_s
                    emit(scan)
            elif packet is not None:
                self.counters["imu_packets"] += 1
            elif event.type == ClientEventType.Error:
                self.counters["read_errors"] += 1
                log.error("%s: client error", self.name)
            if now_s - last_packet_s > self.silence_timeout_s and (self.healthy or not self.counters["silences"]):
                self.counters["silences"] += 1
                self.healthy = False
                log.warning("%s: no lidar packets for %.1f s", self.name, now_s - last_packet_s)
        self.counters["dropped_by_client"] = source.dropped_packets

    def close(self) -> None:
        """Stop reading; returns once the reader thread has closed the sensor source."""
        self._stop.set()
        self._join()
        atexit.unregister(self.close)

    def _join(self, timeout_s: float = 10.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("%s: reader thread did not stop within %.0f s", self.name, timeout_s)


def loop_emitter(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue) -> Callable[[object], None]:
    """put_nowait onto queue from another thread; nothing once the loop has closed (the daemon has
    stopped while the reader was still closing the sensor: no traceback at exit)."""

    def emit(item) -> None:
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(queue.put_nowait, item)

    return emit


def get_lidar_source(config) -> OusterUdpSource:
    """The live source for a `companion.config.LidarSensor` section."""
    return OusterUdpSource(config)
