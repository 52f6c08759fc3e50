"""`companion record --config config.yaml --out DIR [--duration S]`: live sensors -> a recording directory.

Writes the simulator's format (drivers/recording.py) so `companion replay` reads field data unchanged:

- lidar.pcap + lidar.json: the Ouster's packets as received (every byte, IMU packets included), with
  one change: each column timestamp is moved onto the host-monotonic clock by the live source's
  sensor->host offset (the recording format keeps host time in the column timestamps); the CRC of a
  packet that had a valid one is recomputed. Pcap capture times are the host-monotonic arrivals.
- imu.sbg: the sbgECom byte stream exactly as read from the port, with the device->host clock map
  that the source's online DeviceClock has fitted at the end, in recording.yaml.
- camN.mp4 + camN_times.txt (host capture times) and camchain.yaml (each camera's Kalibr entry).
- recording.yaml: RecordingMeta with the streams that hold data, and in `stats` the per-stream
  counts and the inter-stream skew (drivers.clock.SkewMonitor), which is also logged every 10 s.

A write error (disk full, I/O error) or free space under --min-free-mb stops the recording: every
file is flushed and closed, recording.yaml lists what exists, and the message names the file and the
error (exit status 1). SIGINT/SIGTERM and --duration stop it cleanly (exit status 0).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import errno
import logging
import math
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO
from collections.abc import Callable

import cv2
import numpy as np
import yaml
from ouster.sdk import core
from ouster.sdk._bindings import pcap as _pcap_io
from ouster.sdk._bindings.client import ClientEventType

from companion.config import CameraSensor, Config, ConfigError, ImuSensor, LidarSensor, load_config
from drivers.camera import get_camera_source
from drivers.clock import SkewMonitor
from drivers.ouster import OusterUdpSource, arrival_monotonic_s, write_metadata
from drivers.recording import RecordingMeta
from drivers.sbg import DeviceClock, SbgSerialSource

log = logging.getLogger(__name__)
_PCAP_SNAPLEN = 65535
_FIRST_FW_WITH_CRC = 3


class RecordWriteError(Exception):
    """A recording file could not be written; str() names the file and the error."""

    def __init__(self, path: Path, error: BaseException):
        super().__init__(f"cannot write {path}: {error}")
        self.path, self.error = path, error


def open_output(path: Path) -> BinaryIO:
    """The binary file a stream is written to (tests replace it with one that fails)."""
    return open(path, "wb")


class ByteSink:
    """An append-only output file: every failure becomes a RecordWriteError naming the file."""

    def __init__(self, path: Path):
        self.path = path
        self.bytes_written = 0
        self._file = self._guard(open_output, path)

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except OSError as exc:
            raise RecordWriteError(self.path, exc) from None

    def write(self, data: bytes) -> None:
        self._guard(self._file.write, data)
        self.bytes_written += len(data)

    def flush(self) -> None:
        self._guard(self._file.flush)

    def close(self) -> None:
        """Flush and close; a failure here is logged (the data before it stays on disk)."""
        if self._file.closed:
            return
        try:
            self._file.close()
        except OSError as exc:
            log.error("%s: error while closing: %s", self.path, exc)


# ----- SBG: the raw byte stream -------------------------------------------------------------------


class SbgRecordingSource(SbgSerialSource):
    """SbgSerialSource that hands every chunk read from the port to `on_bytes` before decoding it,
    and each measurement's (source, host, arrival) times to `on_times`."""

    def __init__(
        self,
        config: ImuSensor,
        on_bytes: Callable[[bytes], None],
        on_times: Callable[[float, float, float], None],
        **kwargs,
    ):
        super().__init__(config, DeviceClock.online(), **kwargs)
        self._on_bytes, self._on_times = on_bytes, on_times

    def _convert(self, data: bytes, arrival_s: float):
        self._on_bytes(data)
        measurements = super()._convert(data, arrival_s)
        for m in measurements:
            self._on_times(m.t_source_us * 1e-6, m.t_s, arrival_s)
        return measurements


# ----- Ouster: raw packets into a pcap ------------------------------------------------------------


class LidarPcapWriter:
    """Packets -> pcap (ouster-sdk's record handle) with column timestamps on the host clock.

    Runs in the source's reader thread. The first error is kept in `error` (the writer then drops
    every packet) and reported through `on_error`.
    """

    def __init__(
        self, path: Path, metadata_path: Path, config: LidarSensor, on_error: Callable[[RecordWriteError], None]
    ):
        self.path, self.metadata_path, self.config = path, metadata_path, config
        self.on_error = on_error
        self.counters: collections.Counter = collections.Counter()
        self.error: RecordWriteError | None = None
        self._handle = None
        self._format: core.PacketFormat | None = None
        self._fixed_offset_ns: int | None = None
        self._crc = False

    def start(self, info: core.SensorInfo) -> None:
        self._format = core.PacketFormat.from_info(info)
        self._crc = core.Version.from_string(info.fw_rev).major >= _FIRST_FW_WITH_CRC
        for path, open_file in (
            (self.metadata_path, lambda: write_metadata(info, self.metadata_path)),
            (self.path, self._open_pcap),
        ):
            try:
                open_file()
            except (OSError, RuntimeError) as exc:
                return self._fail(path, exc)

    def _open_pcap(self) -> None:
        self._handle = _pcap_io.record_initialize(str(self.path), _PCAP_SNAPLEN, False)

    def write(self, packet: core.Packet, arrival_s: float, offset_s: float) -> None:
        """One packet that arrived at host-monotonic `arrival_s`; `offset_s` = host - sensor clock [s]."""
        if self._handle is None:
            return
        try:
            if isinstance(packet, core.LidarPacket):
                buf, port = self._on_host_clock(packet, arrival_s, offset_s), self.config.udp_port_lidar
                self.counters["lidar_packets"] += 1
            else:
                buf, port = packet.buf, self.config.udp_port_imu
                self.counters["imu_packets"] += 1
            self._record(buf, port, arrival_s)
            self.counters["bytes"] += buf.size
        except (OSError, RuntimeError) as exc:
            self._fail(self.path, exc)

    def _record(self, buf: np.ndarray, port: int, capture_s: float) -> None:
        _pcap_io.record_packet(self._handle, "127.0.0.1", "127.0.0.1", port, port, buf, capture_s)

    def _on_host_clock(self, packet: core.LidarPacket, arrival_s: float, offset_s: float) -> np.ndarray:
        fmt = self._format
        stamps_ns = fmt.packet_header(core.ColHeader.TIMESTAMP, packet.buf).astype(np.int64)
        if not math.isfinite(offset_s):  # before the source's first scan: the first packet's offset
            if self._fixed_offset_ns is None:
                self._fixed_offset_ns = round((arrival_s - stamps_ns.max() * 1e-9) * 1e9)
            offset_ns = self._fixed_offset_ns
        else:
            offset_ns = round(offset_s * 1e9)
        had_valid_crc = self._crc and packet.crc() == packet.calculate_crc()
        copy = core.LidarPacket(fmt)
        copy.buf[:] = packet.buf
        for j, stamp_ns in enumerate(stamps_ns):
            if stamp_ns:  # a column that never fired keeps its 0
                fmt.set_col_timestamp(copy, j, int(stamp_ns + offset_ns))
        if had_valid_crc:
            copy.buf[-8:] = np.frombuffer(copy.calculate_crc().to_bytes(8, "little"), np.uint8)
        return copy.buf

    def _fail(self, path: Path, exc: BaseException) -> None:
        self.error = RecordWriteError(path, exc)
        self.close()
        self.on_error(self.error)

    def close(self) -> None:
        if self._handle is not None:
            handle, self._handle = self._handle, None
            _pcap_io.record_uninitialize(handle)


class _PacketTap:
    """Wraps the SDK's SensorPacketSource: every packet also goes to the pcap writer."""

    def __init__(self, source, writer: LidarPcapWriter, offset_s: Callable[[], float]):
        self._source, self._writer, self._offset_s = source, writer, offset_s
        writer.start(source.sensor_info[0])

    def get_packet(self, timeout_s: float):
        event = self._source.get_packet(timeout_s)
        if event.type == ClientEventType.Packet:
            packet = event.packet()
            arrival_s = arrival_monotonic_s(packet.host_timestamp, self._writer.counters, "lidar recording")
            self._writer.write(packet, arrival_s, self._offset_s())
        return event

    def __getattr__(self, name: str):
        return getattr(self._source, name)


class OusterRecordingSource(OusterUdpSource):
    """OusterUdpSource whose packets are also written, raw, to a pcap by `writer`."""

    def __init__(self, config: LidarSensor, writer: LidarPcapWriter, **kwargs):
        super().__init__(config, **kwargs)
        self.writer = writer

    def _open(self):
        return _PacketTap(super()._open(), self.writer, lambda: self.clock_offset_s)


# ----- cameras ------------------------------------------------------------------------------------


class VideoSink:
    """Frames -> camN.mp4 (mp4v) + camN_times.txt (host capture time per frame, one a line)."""

    def __init__(self, out: Path, config: CameraSensor):
        self.name, self.fps = config.name, config.fps
        self.video_path = out / f"{config.name}.mp4"
        self.times = ByteSink(out / f"{config.name}_times.txt")
        self.frames = 0
        self._writer: cv2.VideoWriter | None = None

    def write(self, image_bgr: np.ndarray, t_s: float) -> None:
        if self._writer is None:
            height, width = image_bgr.shape[:2]
            self._writer = cv2.VideoWriter(
                str(self.video_path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (width, height)
            )
            if not self._writer.isOpened():
                raise RecordWriteError(self.video_path, OSError("OpenCV cannot open an mp4v video writer"))
        self._writer.write(image_bgr)
        self.times.write(f"{t_s:.6f}\n".encode())
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
        self.times.close()


def write_camchain(cameras: list[CameraSensor], path: Path) -> dict[str, str]:
    """One Kalibr camchain holding each calibrated camera's entry as camI; {camera name: key}."""
    chain, keys = {}, {}
    for i, cam in enumerate(cameras):
        if cam.camchain is None:
            log.warning("camera %s: no camchain configured; recorded without intrinsics", cam.name)
            continue
        chain[f"cam{i}"] = yaml.safe_load(Path(cam.camchain).read_text())[cam.camchain_key]
        keys[cam.name] = f"cam{i}"
    path.write_text(yaml.safe_dump(chain, sort_keys=False))
    return keys


# ----- the recorder -------------------------------------------------------------------------------


@dataclass
class _Span:
    """First and last host time [s] of a stream and its measurement count."""

    first_s: float = math.inf
    last_s: float = -math.inf
    n: int = 0

    def add(self, t_s: float) -> None:
        t_s = float(t_s)
        self.first_s, self.last_s, self.n = min(self.first_s, t_s), max(self.last_s, t_s), self.n + 1


@dataclass
class RecordResult:
    meta: RecordingMeta
    error: RecordWriteError | None = None
    stop_reason: str = ""
    counters: dict = field(default_factory=dict)


class Recorder:
    """Reads the configured live sensors and writes a recording directory; see the module docstring."""

    def __init__(
        self,
        config: Config,
        out: Path,
        *,
        min_free_mb: float = 200.0,
        skew_log_s: float = 10.0,
        sbg_options: dict | None = None,
        lidar_options: dict | None = None,
    ):
        self.config, self.out = config, Path(out)
        self.min_free_bytes = min_free_mb * 1e6
        self.skew_log_s = skew_log_s
        self.skew = SkewMonitor(every={"imu": 20})
        self.spans: dict[str, _Span] = collections.defaultdict(_Span)
        self._imu_device_span = _Span()  # device seconds; mapped with the final clock fit at the end
        self.error: RecordWriteError | None = None
        self._sbg_options, self._lidar_options = sbg_options or {}, lidar_options or {}
        self._stop: asyncio.Event | None = None
        self._stop_reason = ""
        self.imu: SbgRecordingSource | None = None
        self.imu_sink: ByteSink | None = None
        self.lidar: OusterRecordingSource | None = None
        self.videos: list[VideoSink] = []

    # -- control --
    def stop(self, reason: str) -> None:
        if not self._stop.is_set():
            self._stop_reason = reason
            log.info("recording: stopping (%s)", reason)
            self._stop.set()

    def _fail(self, error: RecordWriteError) -> None:
        if self.error is None:
            self.error = error
            log.error("recording: %s; stopping with what was written", error)
        self.stop("write error")

    async def run(self, duration_s: float | None = None) -> RecordResult:
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self.out.mkdir(parents=True, exist_ok=True)
        sensors = self.config.sensors
        streams: list[asyncio.Task] = []
        cameras: list[asyncio.Task] = []
        try:
            if sensors.imu.enabled:
                streams.append(asyncio.ensure_future(self._record_imu(sensors.imu)))
            if sensors.lidar.enabled:
                streams.append(asyncio.ensure_future(self._record_lidar(sensors.lidar, loop)))
            cameras = [asyncio.ensure_future(self._record_camera(c)) for c in sensors.cameras]
            if not streams and not cameras:
                self.stop("no sensor enabled")
            with _signals_stop(loop, self.stop):
                await self._wait(streams + cameras, duration_s)
        finally:
            await self._close(streams, cameras)
        meta = self._write_meta()
        return RecordResult(meta, self.error, self._stop_reason, self.counters())

    async def _wait(self, tasks: list[asyncio.Task], duration_s: float | None) -> None:
        stop = asyncio.ensure_future(self._stop.wait())
        watch = asyncio.ensure_future(self._watch(duration_s))
        ended = asyncio.ensure_future(asyncio.wait(tasks)) if tasks else stop
        await asyncio.wait([stop, watch, ended], return_when=asyncio.FIRST_COMPLETED)
        if ended.done() and not self._stop.is_set():
            self.stop("every stream ended")
        for task in (stop, watch, ended):
            task.cancel()

    async def _watch(self, duration_s: float | None) -> None:
        """Stop at the duration or when free space runs low; log the skew every skew_log_s."""
        start_s = last_log_s = time.monotonic()
        while True:
            await asyncio.sleep(0.2)
            now_s = time.monotonic()
            if duration_s is not None and now_s - start_s >= duration_s:
                return self.stop(f"duration {duration_s:g} s reached")
            free = shutil.disk_usage(self.out).free
            if free < self.min_free_bytes:
                return self._fail(
                    RecordWriteError(
                        self.out,
                        OSError(
                            errno.ENOSPC, f"only {free / 1e6:.0f} MB free (reserve {self.min_free_bytes / 1e6:.0f} MB)"
                        ),
                    )
                )
            if self.imu_sink is not None:
                try:
                    self.imu_sink.flush()  # at most 0.2 s of the byte stream lost if the process dies
                except RecordWriteError as exc:
                    return self._fail(exc)
            if now_s - last_log_s >= self.skew_log_s:
                log.info("clock skew: %s", self.skew.summary_line())
                last_log_s = now_s

    async def _close(self, streams: list[asyncio.Task], cameras: list[asyncio.Task]) -> None:
        for task in streams:
            task.cancel()
        await asyncio.gather(*streams, return_exceptions=True)
        if cameras:  # cameras stop at their next frame (a read in progress cannot be cancelled)
            await asyncio.wait(cameras, timeout=5.0)
        if self.lidar is not None:
            await asyncio.to_thread(self.lidar.close)
            self.lidar.writer.close()
        if self.imu_sink is not None:
            self.imu_sink.close()
        for video in self.videos:
            video.close()

    # -- streams --
    async def _record_imu(self, config: ImuSensor) -> None:
        try:
            self.imu_sink = ByteSink(self.out / "imu.sbg")
            self.imu = SbgRecordingSource(config, self.imu_sink.write, self._observe_imu, **self._sbg_options)
            async for measurement in self.imu:
                self.spans["imu"].add(measurement.t_s)
        except RecordWriteError as exc:
            self._fail(exc)

    def _observe_imu(self, source_s: float, t_s: float, arrival_s: float) -> None:
        self.skew.observe("imu", source_s, t_s, arrival_s)
        self._imu_device_span.add(source_s)

    async def _record_lidar(self, config: LidarSensor, loop: asyncio.AbstractEventLoop) -> None:
        writer = LidarPcapWriter(
            self.out / "lidar.pcap",
            self.out / "lidar.json",
            config,
            lambda exc: loop.call_soon_threadsafe(self._fail, exc),
        )
        self.lidar = OusterRecordingSource(config, writer, **self._lidar_options)
        async for scan in self.lidar:
            self.spans["lidar"].add(scan.t_s)
            last_col_s = float(scan.column_t_s[-1])
            self.skew.observe("lidar", scan.t_source_ns * 1e-9 + (last_col_s - scan.t_s), last_col_s, time.monotonic())

    async def _record_camera(self, config: CameraSensor) -> None:
        try:
            source = get_camera_source(config)
        except (OSError, ValueError, KeyError, yaml.YAMLError) as exc:
            log.error("camera %s: cannot load camchain %s: %s; not recorded", config.name, config.camchain, exc)
            return
        try:
            video = VideoSink(self.out, config)
            self.videos.append(video)
            while not self._stop.is_set():
                frame = await asyncio.to_thread(source.read)
                if frame is None:
                    return
                video.write(frame.image_bgr, frame.t_s)
                self.spans[config.name].add(frame.t_s)
                self.skew.observe(config.name, frame.t_source_s, frame.t_s, frame.t_s)
        except RecordWriteError as exc:
            self._fail(exc)
        finally:
            source.close()

    # -- metadata --
    def counters(self) -> dict:
        out = {name: span.n for name, span in self.spans.items()}
        if self.imu is not None:
            out["imu_bytes"] = self.imu_sink.bytes_written
            out["imu_decoder"] = dict(self.imu.counters)
        if self.lidar is not None:
            out["lidar_source"] = dict(self.lidar.counters)
            out["lidar_writer"] = dict(self.lidar.writer.counters)
        return out

    def _write_meta(self) -> RecordingMeta:
        streams = {"cameras": self._camera_streams()}
        if self.imu is not None and self.imu_sink.bytes_written and self.spans["imu"].n:
            streams["imu"] = self._imu_stream()
            device, clock = self._imu_device_span, self.imu.clock
            self.spans["imu"] = _Span(
                clock.host_s(round(device.first_s * 1e6)), clock.host_s(round(device.last_s * 1e6)), self.spans["imu"].n
            )
        lidar = self.lidar
        if lidar is not None and lidar.writer.counters["lidar_packets"] and lidar.writer.metadata_path.exists():
            streams["lidar"] = {
                "file": "lidar.pcap",
                "metadata": "lidar.json",
                "format": "pcap",
                "T_vehicle_sensor": self.config.sensors.lidar.T_vehicle_sensor.matrix().tolist(),
            }
        for name in ("imu", "lidar"):
            if getattr(self.config.sensors, name).enabled and name not in streams:
                log.warning("recording: %s enabled but nothing was recorded from it", name)
        used = [s for name, s in self.spans.items() if s.n]
        t0_s = min((s.first_s for s in used), default=0.0)
        stats = {k: float(v) for k, v in self.skew.summary().items() if math.isfinite(v)}
        stats.update({f"{name}_count": float(s.n) for name, s in self.spans.items()})
        meta = RecordingMeta(
            origin=self.config.origin.model_dump(),
            map=self._map_meta(),
            duration_s=max((s.last_s for s in used), default=t0_s) - t0_s,
            t0_s=t0_s,
            truth=None,
            streams=streams,
            stats=stats,
        )
        try:
            meta.save(self.out)
        except OSError as exc:
            self.error = self.error or RecordWriteError(self.out / "recording.yaml", exc)
            log.error("recording: cannot write %s: %s", self.out / "recording.yaml", exc)
        return meta

    def _imu_stream(self) -> dict:
        clock = self.imu.clock
        if clock.resets:
            log.warning(
                "recording: the SBG device clock restarted %d times (a reboot?); recording.yaml "
                "holds the clock map of the last segment only",
                clock.resets,
            )
        return {
            "file": "imu.sbg",
            "format": "sbgecom",
            "clock": {"offset_s": clock.offset_s, "scale": clock.scale},
            "T_vehicle_sensor": self.config.sensors.imu.T_vehicle_sensor.matrix().tolist(),
        }

    def _camera_streams(self) -> list[dict]:
        recorded = [v for v in self.videos if v.frames]
        if not recorded:
            return []
        configs = {c.name: c for c in self.config.sensors.cameras}
        try:
            keys = write_camchain([configs[v.name] for v in recorded], self.out / "camchain.yaml")
        except (OSError, KeyError, yaml.YAMLError) as exc:
            log.error("recording: cannot write camchain.yaml: %s", exc)
            keys = {}
        return [
            {
                "name": v.name,
                "file": v.video_path.name,
                "camchain": "camchain.yaml",
                "camchain_key": keys.get(v.name),
                "times": v.times.path.name,
                "T_vehicle_sensor": configs[v.name].T_vehicle_sensor.matrix().tolist(),
            }
            for v in recorded
        ]

    def _map_meta(self) -> dict:
        """The configured coastline map: a GeoTIFF is copied in as map.tif, other maps are referenced."""
        path = self.config.map.path
        if path is None:
            log.warning("recording: no map configured (map.path); replay needs one")
            return {"path": "none", "resolution_m": self.config.map.resolution_m}
        if Path(path).suffix.lower() in (".tif", ".tiff"):
            with contextlib.suppress(OSError):
                shutil.copyfile(path, self.out / "map.tif")
                return {"path": "map.tif", "resolution_m": self.config.map.resolution_m}
        return {"path": str(Path(path).resolve()), "resolution_m": self.config.map.resolution_m}


@contextlib.contextmanager
def _signals_stop(loop: asyncio.AbstractEventLoop, stop: Callable[[str], None]):
    """SIGINT and SIGTERM stop the recording (main thread only; elsewhere nothing is installed)."""
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop, signal.Signals(sig).name)
            installed.append(sig)
        except (RuntimeError, ValueError):
            pass
    try:
        yield
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def record(config: Config, out: str | Path, duration_s: float | None = None, **kwargs) -> RecordResult:
    """Record until the duration, a signal, a write error or the end of every stream."""
    return asyncio.run(Recorder(config, Path(out), **kwargs).run(duration_s))


# ----- CLI ----------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="config.yaml", help="config.yaml (sensors, origin, map)")
    parser.add_argument("--out", required=True, help="recording directory to write (created)")
    parser.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: Ctrl-C)")
    parser.add_argument(
        "--min-free-mb", type=float, default=200.0, help="stop when the disk has less free space than this [MB]"
    )


def run(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"companion record: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        print(f"companion record: {out} exists and is not empty; choose a new directory", file=sys.stderr)
        return 2
    result = record(config, out, args.duration, min_free_mb=args.min_free_mb)
    print(
        f"companion record: {out}: {result.stop_reason}; recorded "
        + (", ".join(f"{k} {v}" for k, v in result.counters.items() if isinstance(v, int)) or "nothing")
    )
    if result.error is not None:
        print(
            f"companion record: {result.error}; stopped. The files are closed and recording.yaml lists "
            f"what was written.",
            file=sys.stderr,
        )
        return 1
    return 0
