"""`companion import PCAP [--metadata JSON] [--imu LOG.sbg] [--ref REF.tum] --out DIR`: a recording
directory (drivers/recording.py) from files other tools recorded (Ouster's tools, sbgCenter, a
reference trajectory from elsewhere), every stream's clock placed on one timeline.

The LiDAR (host_s = column timestamp + streams.lidar.clock.offset_s), first that applies:
1. --lidar-clock-offset S: there;
2. column timestamps on the pcap's capture clock (the project's recorder and simulator write them
   so): kind host, offset 0;
3. column timestamps counting from 1970 (PTP or GPS-synchronised; kind ptp): as they are, offset 0
   (PTP counts TAI, 37 s ahead of UTC: --lidar-clock-offset -37 for a reference in UTC);
4. column timestamps since the sensor's power-up (kind sensor, what Ouster's tools record by default)
   in a pcap whose capture times are a calendar clock: onto the capture clock, offset = min over
   packets of (capture time - column time), the network latency floor; a warning says so;
5. otherwise (an OSF file, a logger whose capture clock starts at 1970): with an IMU log, onto the
   IMU's timeline by the rotation correlation; without one, refused (give --lidar-clock-offset).
The IMU (host_s = device time + streams.imu.clock.offset_s, scale 1): --imu-clock-offset S; else
the LiDAR's timeline plus the LiDAR-to-IMU offset companion.clock_sync estimates from the rotation
both sensors see (refused when its correlation peak is not distinct); in case 5 without
--imu-clock-offset, the IMU's own device clock (offset 0; a warning says so).
The reference (--ref, TUM) is copied as truth.tum as it is, so it must be on that timeline already;
a warning says when it does not overlap the LiDAR. The pcap and the IMU log are symlinked (--copy:
copied); origin, map and the sensors' T_vehicle_sensor come from --config (built-in defaults without).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from companion.clocks import EPOCH_MIN_S, Span, capture_is_wall_clock, classify_lidar_clock, span_warning
from companion.config import Config, InputError, load_config, user_file

if TYPE_CHECKING:
    from companion.clock_sync import OffsetEstimate
    from companion.eval.trajectory import Trajectory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LidarSource:
    """The LiDAR file's raw times [s]: column timestamps as written, capture times (pcap only)."""

    path: Path
    metadata: Path | None
    fmt: str  # pcap | osf
    first_column_s: float
    last_column_s: float
    capture_lag_s: float | None = None  # min (capture - column time) over the packets (None: an OSF file)
    first_capture_s: float = math.nan

    @property
    def looks_like(self) -> str:
        return classify_lidar_clock(self.first_column_s, self.capture_lag_s)


@dataclass(frozen=True)
class Placement:
    """A stream's clock on the recording's timeline: host_s = its time + offset_s [s] (None: not yet)."""

    offset_s: float | None
    kind: str
    how: str

    @property
    def seconds(self) -> float:
        """offset_s of a placed stream."""
        if self.offset_s is None:
            raise ValueError(f"a {self.kind} clock not placed yet")
        return self.offset_s


@dataclass
class ImportResult:
    out: Path
    lidar: Placement
    lidar_span: Span  # host seconds
    imu: Placement | None = None
    estimate: OffsetEstimate | None = None
    lines: list[str] = field(default_factory=list)  # the summary `companion import` prints


def import_recording(
    pcap: str | Path,
    out: str | Path,
    metadata: str | Path | None = None,
    imu: str | Path | None = None,
    ref: str | Path | None = None,
    lidar_clock_offset_s: float | None = None,
    imu_clock_offset_s: float | None = None,
    config: Config | None = None,
    copy: bool = False,
) -> ImportResult:
    """Write the recording directory `out`; InputError for anything it cannot use (see the module doc)."""
    config = config or Config()
    out = Path(out)
    source = read_lidar_source(Path(pcap), Path(metadata) if metadata else None)
    _check_out(out)
    imu_path, ref_path = (Path(p) if p else None for p in (imu, ref))
    for path, purpose in ((imu_path, "the IMU log to import"), (ref_path, "the reference trajectory to import")):
        if path is not None and not path.is_file():
            raise InputError(f"{path}: no such file ({purpose})")
    lidar = place_lidar(source, lidar_clock_offset_s)
    imu_place, estimate = None, None
    if imu_path is not None:
        lidar, imu_place, estimate = place_imu(source, lidar, imu_path, imu_clock_offset_s, config)
    if lidar.offset_s is None:
        raise InputError(
            f"{source.path}: cannot place the LiDAR's clock: its column timestamps count from its power-up "
            f"({source.first_column_s:.3f} s) and {_why_no_capture(source)}; give --lidar-clock-offset S "
            "(host_s = column timestamp + S), or --imu LOG.sbg to place it by the IMU"
        )
    span = Span(source.first_column_s + lidar.offset_s, source.last_column_s + lidar.offset_s)
    result = ImportResult(out, lidar, span, imu_place, estimate)
    truth = _check_ref(ref_path, span)
    _write(result, source, imu_path, ref_path, config, copy, truth)
    return result


# ----- inputs -------------------------------------------------------------------------------------


def read_lidar_source(path: Path, metadata: Path | None) -> LidarSource:
    """The capture's raw times; InputError when it is missing or yields no packet / scan."""
    from drivers.ouster import ScanReader, load_sensor_info, packet_times

    if not path.is_file():
        raise InputError(f"{path}: no such file (the Ouster capture to import)")
    if path.suffix.lower() == ".osf":
        t_s = [scan.t_source_ns * 1e-9 for scan in ScanReader(path)]
        if not t_s:
            raise InputError(f"{path}: no readable scan (run companion inspect on it)")
        return LidarSource(path, None, "osf", t_s[0], t_s[-1])
    metadata = metadata or path.with_suffix(".json")
    with user_file(metadata, "the Ouster metadata JSON of the capture; name it with --metadata"):
        if not metadata.is_file():
            raise FileNotFoundError(2, "No such file or directory")
        load_sensor_info(metadata)
    times = packet_times(path, metadata)
    if times is None:
        raise InputError(f"{path}: no lidar packet readable with metadata {metadata} (run companion inspect on it)")
    return LidarSource(
        path,
        metadata,
        "pcap",
        times.first_column_s,
        times.last_column_s,
        times.capture_lag_min_s,
        times.first_capture_s,
    )


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: exists and is not an empty directory; choose a new --out")


def _why_no_capture(source: LidarSource) -> str:
    if source.fmt == "osf":
        return "an OSF file has no capture times"
    return f"the pcap's capture times start at {source.first_capture_s:.3f} s, not on a calendar clock"


def _check_ref(ref: Path | None, lidar: Span) -> Trajectory | None:
    """The reference trajectory (read, so a bad file is refused before anything is written)."""
    if ref is None:
        return None
    from companion.eval.trajectory import read_tum

    with user_file(ref, "the reference trajectory to import"):
        truth = read_tum(ref)
    if not len(truth):
        raise InputError(f"{ref}: no valid 't x y z qx qy qz qw' pose (the reference trajectory to import)")
    hint = "the reference is copied as it is: it must be on the recording's timeline (replay starts from it)"
    warning = span_warning("reference", Span(float(truth.t_s[0]), float(truth.t_s[-1]), len(truth)), lidar, hint)
    if warning:
        log.warning("%s: %s", ref, warning)
    return truth


# ----- clocks -------------------------------------------------------------------------------------


def place_lidar(source: LidarSource, offset_s: float | None) -> Placement:
    """Cases 1-5 of the module doc; offset None in case 5 (the IMU places it)."""
    kind = source.looks_like
    if offset_s is not None:
        if kind == "host" and offset_s != 0.0:
            kind = "ptp" if source.first_column_s >= EPOCH_MIN_S else "sensor"
        return Placement(offset_s, kind, "--lidar-clock-offset")
    if kind == "host":
        return Placement(0.0, "host", f"on the pcap's capture clock already (lag {source.capture_lag_s:.6f} s)")
    if kind == "ptp":
        if source.capture_lag_s is not None and capture_is_wall_clock(source.first_capture_s):
            log.warning(
                "%s: the pcap's capture times are %+.3f s from the column timestamps (an epoch clock: PTP or GPS; "
                "PTP's TAI runs 37 s ahead of UTC): kept as they are; --lidar-clock-offset %.3f puts them on the "
                "recording computer's clock",
                source.path,
                source.capture_lag_s,
                source.capture_lag_s,
            )
        return Placement(0.0, "ptp", "an epoch clock (PTP or GPS): used as it is")
    if source.capture_lag_s is not None and capture_is_wall_clock(source.first_capture_s):
        log.warning(
            "%s: the column timestamps count from the LiDAR's power-up (%.3f s): placed on the pcap's capture "
            "clock (the recording computer's), offset %.6f s = the least capture lag; give --lidar-clock-offset "
            "if that computer's clock was wrong",
            source.path,
            source.first_column_s,
            source.capture_lag_s,
        )
        return Placement(source.capture_lag_s, "sensor", "onto the pcap's capture clock (the least capture lag)")
    return Placement(None, "sensor", "")


def place_imu(
    source: LidarSource, lidar: Placement, imu: Path, imu_offset_s: float | None, config: Config
) -> tuple[Placement, Placement, OffsetEstimate | None]:
    """(LiDAR, IMU placements, the OffsetEstimate or None): by the options where given, the rest by
    the rotation correlation."""
    if lidar.offset_s is not None and imu_offset_s is not None:
        return lidar, Placement(imu_offset_s, "clock map", "--imu-clock-offset"), None
    estimate = estimate_lidar_minus_imu(source, imu, config)
    if lidar.offset_s is not None:
        how = f"LiDAR timeline + (LiDAR - IMU device time) {estimate.delta_s:.6f} s from the rotation correlation"
        return lidar, Placement(lidar.offset_s + estimate.delta_s, "clock map", how), estimate
    if imu_offset_s is None:
        log.warning(
            "%s: nothing places the LiDAR or the IMU on a calendar clock: the recording is on the IMU's device "
            "clock (seconds since its power-up); a reference must be on it too (--imu-clock-offset S moves it)",
            imu,
        )
    given = imu_offset_s is not None
    imu_place = Placement(
        imu_offset_s if given else 0.0, "clock map", "--imu-clock-offset" if given else "device clock"
    )
    how = f"IMU timeline - (LiDAR - IMU device time) {estimate.delta_s:.6f} s from the rotation correlation"
    return Placement(imu_place.seconds - estimate.delta_s, "sensor", how), imu_place, estimate


def estimate_lidar_minus_imu(source: LidarSource, imu: Path, config: Config) -> OffsetEstimate:
    """companion.clock_sync's OffsetEstimate; InputError without IMU samples or a distinct peak."""
    from companion.clock_sync import estimate_offset, gyro_angles, scan_rotations, sync_windows
    from drivers.ouster import read_scans
    from drivers.sbg import DeviceClock, read_sbg_measurements

    with user_file(imu, "the IMU log to import"):
        gyro = gyro_angles(read_sbg_measurements(imu, DeviceClock.fixed(0.0, 1.0)))
    if len(gyro.t_s) < 2:
        raise InputError(f"{imu}: 0 usable IMU samples (an sbgECom log with IMU_SHORT or IMU_DATA logs)")
    params = config.estimator.coastal_kiss.odometry
    windows = sync_windows(source.first_column_s, source.last_column_s)
    rotations = scan_rotations(read_scans(source.path, source.metadata), params, windows)
    try:
        estimate = estimate_offset(rotations, gyro)
    except InputError as exc:
        raise InputError(f"{imu}: cannot estimate the LiDAR-to-IMU clock offset: {exc}; {_OFFSET_HINT}") from None
    if not estimate.distinct:
        raise InputError(
            f"{imu}: the LiDAR-to-IMU clock offset is not distinct: {estimate.describe()}; the boat must roll, "
            f"pitch or turn while both record; {_OFFSET_HINT}"
        )
    return estimate


_OFFSET_HINT = "give --imu-clock-offset S (host_s = IMU device time + S) if you know it"


# ----- writing ------------------------------------------------------------------------------------


def _write(
    result: ImportResult,
    source: LidarSource,
    imu: Path | None,
    ref: Path | None,
    config: Config,
    copy: bool,
    truth: Trajectory | None,
) -> None:
    from companion.eval.trajectory import write_tum
    from drivers.recording import RecordingMeta

    out = result.out
    out.mkdir(parents=True, exist_ok=True)
    lidar_file = f"lidar.{source.fmt}"
    _place_file(source.path, out / lidar_file, copy)
    streams: dict = {"lidar": _lidar_stream(result.lidar, lidar_file, source, out, config)}
    if imu is not None and result.imu is not None:
        _place_file(imu, out / "imu.sbg", copy)
        streams["imu"] = {
            "file": "imu.sbg",
            "format": "sbgecom",
            "T_vehicle_sensor": config.sensors.imu.T_vehicle_sensor.matrix().tolist(),
            "clock": {"offset_s": result.imu.seconds, "scale": 1.0},
        }
    if truth is not None:
        write_tum(out / "truth.tum", truth)
    span = result.lidar_span
    meta = RecordingMeta(
        origin=config.origin.model_dump(),
        map=_map_meta(config, out),
        duration_s=span.duration_s,
        t0_s=span.first_s,
        truth="truth.tum" if truth is not None else None,
        streams=streams,
        stats=_stats(result),
    )
    meta.save(out)
    result.lines = _summary(result, source, imu, ref)


def _lidar_stream(lidar: Placement, file: str, source: LidarSource, out: Path, config: Config) -> dict:
    stream = {
        "file": file,
        "metadata": None,
        "format": source.fmt,
        "T_vehicle_sensor": config.sensors.lidar.T_vehicle_sensor.matrix().tolist(),
        "clock": {"kind": lidar.kind, "offset_s": lidar.offset_s},
    }
    if source.metadata is not None:
        shutil.copyfile(source.metadata, out / "lidar.json")
        stream["metadata"] = "lidar.json"
    return stream


def _place_file(src: Path, dst: Path, copy: bool) -> None:
    """A symlink to src (a copy with `copy`, or where the filesystem has no symlinks)."""
    if not copy:
        try:
            os.symlink(src.resolve(), dst)
            return
        except OSError as exc:
            log.info("%s: cannot symlink (%s): copying", dst, exc)
    shutil.copyfile(src, dst)


def _map_meta(config: Config, out: Path) -> dict:
    """The configured coastline map: a GeoTIFF copied in as map.tif, another map referenced, none: 'none'."""
    path, resolution_m = config.map.path, config.map.resolution_m
    if path is None:
        log.warning("%s: no map configured (map.path in --config): replay --estimator coastal-kiss needs one", out)
        return {"path": "none", "resolution_m": resolution_m}
    if Path(path).suffix.lower() in (".tif", ".tiff"):
        with user_file(path, "the coastline map (map.path)"):
            shutil.copyfile(path, out / "map.tif")
        return {"path": "map.tif", "resolution_m": resolution_m}
    return {"path": str(Path(path).resolve()), "resolution_m": resolution_m}


def _stats(result: ImportResult) -> dict[str, float]:
    stats = {"lidar_clock_offset_s": result.lidar.seconds}
    if result.imu is not None:
        stats["imu_clock_offset_s"] = result.imu.seconds
    e = result.estimate
    if e is not None:
        stats.update(
            lidar_minus_imu_device_s=e.delta_s,
            clock_sync_fit=e.fit,
            clock_sync_peak=e.coarse_peak,
            clock_sync_second_peak=e.second_peak,
            clock_sync_pairs=float(e.pairs),
        )
    return {k: float(v) for k, v in stats.items() if math.isfinite(v)}


def _summary(result: ImportResult, source: LidarSource, imu: Path | None, ref: Path | None) -> list[str]:
    lidar = result.lidar
    lines = [
        f"lidar: {source.path}: column timestamps {source.first_column_s:.3f}..{source.last_column_s:.3f} s "
        f"({source.looks_like} clock); {lidar.how}: clock {{kind: {lidar.kind}, offset_s: {lidar.offset_s:.6f}}}"
    ]
    if imu is not None and result.imu is not None:
        lines.append(f"imu: {imu}: {result.imu.how}: clock {{offset_s: {result.imu.seconds:.6f}, scale: 1.0}}")
    if result.estimate is not None:
        lines.append(f"  LiDAR - IMU device time = {result.estimate.delta_s:.6f} s: {result.estimate.describe()}")
    if ref is not None:
        lines.append(f"ref: {ref} -> truth.tum")
    lines.append(f"wrote {result.out / 'recording.yaml'}: LiDAR {result.lidar_span}")
    return lines


# ----- CLI ----------------------------------------------------------------------------------------


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a finite number of seconds: {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pcap", type=Path, help="Ouster capture: .pcap (as Ouster's tools record it) or .osf")
    parser.add_argument("--metadata", type=Path, help="the capture's Ouster metadata JSON (default: PCAP.json)")
    parser.add_argument("--imu", type=Path, help="sbgECom log (.sbg) recorded alongside")
    parser.add_argument("--ref", type=Path, help="reference trajectory (TUM), on the recording's timeline")
    parser.add_argument("--out", type=Path, required=True, help="recording directory to write (new or empty)")
    parser.add_argument(
        "--lidar-clock-offset", type=_seconds, metavar="S", help="host_s = column timestamp + S (skips the clock cases)"
    )
    parser.add_argument(
        "--imu-clock-offset", type=_seconds, metavar="S", help="host_s = IMU device time + S (skips the correlation)"
    )
    parser.add_argument("--config", type=Path, help="config.yaml: origin, map, sensors' T_vehicle_sensor")
    parser.add_argument("--copy", action="store_true", help="copy the capture and the IMU log (default: symlink)")


def run(args: argparse.Namespace) -> int:
    result = import_recording(
        args.pcap,
        args.out,
        metadata=args.metadata,
        imu=args.imu,
        ref=args.ref,
        lidar_clock_offset_s=args.lidar_clock_offset,
        imu_clock_offset_s=args.imu_clock_offset,
        config=load_config(args.config),
        copy=args.copy,
    )
    print("\n".join(result.lines))
    return 0
