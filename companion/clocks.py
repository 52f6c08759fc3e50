"""Which clock a stream's timestamps are on, and whether a recording's streams share one.

A LiDAR's column timestamps are on one of three clocks (recording.yaml's streams.lidar.clock.kind):
`host` (the recording computer's, as the simulator and `companion record` write them), `sensor`
(seconds since the LiDAR's power-up: the internal oscillator, or PTP mode with no grandmaster; what
Ouster's own tools record by default) or `ptp` (an epoch clock other than the host's: PTP, GPS).
A pcap also carries each packet's capture time on the recording computer's clock, so comparing the
two tells them apart. Times past EPOCH_MIN_S count from 1970; below it, from a power-up (a sensor's,
or a computer's boot for a host-monotonic clock).

`lidar_times`, `imu_span` and `truth_span` give a recording's LiDAR, IMU and truth time spans in host
seconds (each stream's clock map applied), `span_warning` and `lidar_clock_warning` what is wrong
with them; `companion inspect` prints those warnings and `companion replay` refuses an IMU replay
whose streams do not overlap.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from drivers.ouster import PacketTimes

EPOCH_MIN_S = 1e9  # 2001-09-09 UTC: no power-up is 31 years old, so a clock past this counts from 1970
ON_CAPTURE_CLOCK_S = 1.0  # column timestamps this close to the capture times are on the capture clock
MIN_COVER = 0.9  # an IMU or truth covering less than this fraction of the LiDAR's span is warned about
FIX_HINT = "make the recording with companion import, or set streams.lidar.clock (kind, offset_s) in recording.yaml"


@dataclass(frozen=True)
class Span:
    """A stream's first and last time [s] and its sample count."""

    first_s: float
    last_s: float
    count: int = 0

    @property
    def duration_s(self) -> float:
        return self.last_s - self.first_s

    def overlap_s(self, other: Span) -> float:
        """Seconds both spans cover; negative: the gap between them."""
        return min(self.last_s, other.last_s) - max(self.first_s, other.first_s)

    def __str__(self) -> str:
        return f"{self.first_s:.3f}..{self.last_s:.3f} s ({describe_time_s(self.first_s)})"


def describe_time_s(t_s: float) -> str:
    """'since power-up' or the UTC date of an epoch time [s]."""
    if not np.isfinite(t_s) or t_s < EPOCH_MIN_S:
        return "since power-up"
    return datetime.datetime.fromtimestamp(t_s, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def classify_lidar_clock(first_column_s: float, capture_lag_s: float | None = None) -> str:
    """'host', 'sensor' or 'ptp' for column timestamps starting at first_column_s [s].

    capture_lag_s: min (capture time - column time) [s] over a pcap's packets (None without
    capture times, e.g. an OSF file). Within ON_CAPTURE_CLOCK_S: the host's clock."""
    if capture_lag_s is not None and abs(capture_lag_s) < ON_CAPTURE_CLOCK_S:
        return "host"
    return "ptp" if first_column_s >= EPOCH_MIN_S else "sensor"


def capture_is_wall_clock(first_capture_s: float) -> bool:
    """Capture times on a calendar clock (a logger with no real-time clock stamps from 1970)."""
    return first_capture_s >= EPOCH_MIN_S


# ----- a recording's streams ----------------------------------------------------------------------


@dataclass(frozen=True)
class LidarTimes:
    """A recording's LiDAR span in host seconds, the declared clock kind and, for a pcap, the raw
    column/capture facts (drivers.ouster.PacketTimes) that say which clock its timestamps are on."""

    span: Span | None
    kind: str
    packets: PacketTimes | None = None


def lidar_times(rec) -> LidarTimes:
    """The LiDAR stream's span in host seconds: a pcap's from its packet headers (quick), an OSF's
    from its scans."""
    from drivers.ouster import ScanReader, packet_times

    lidar = rec.meta.streams.lidar
    if lidar is None:
        return LidarTimes(None, "host")
    path = rec.dir / lidar.file
    offset_s = lidar.clock.offset_s
    if lidar.format == "pcap":
        times = packet_times(path, rec.dir / lidar.metadata if lidar.metadata else None)
        if times is None:
            return LidarTimes(None, lidar.clock.kind)
        span = Span(times.first_column_s + offset_s, times.last_column_s + offset_s, times.packets)
        return LidarTimes(span, lidar.clock.kind, times)
    t_s = [scan.t_s for scan in ScanReader(path, offset_s=offset_s)]
    return LidarTimes(Span(t_s[0], t_s[-1], len(t_s)) if t_s else None, lidar.clock.kind)


def imu_span(rec) -> Span | None:
    """First and last ImuSample time of the IMU stream in host seconds (its clock map applied)."""
    from companion.types import ImuSample

    first_s, last_s, n = np.inf, -np.inf, 0
    for m in rec.imu_samples():
        if isinstance(m, ImuSample):
            first_s, last_s, n = min(first_s, m.t_s), max(last_s, m.t_s), n + 1
    return Span(first_s, last_s, n) if n else None


def truth_span(rec) -> Span | None:
    """The reference trajectory's span (None when there is none or it does not read)."""
    path = rec.dir / rec.meta.truth if rec.meta.truth else None
    if path is None or not Path(path).is_file():
        return None
    try:
        t_s, _ = rec.truth()
    except (OSError, ValueError):
        return None
    return Span(float(t_s[0]), float(t_s[-1]), len(t_s)) if len(t_s) else None


def lidar_clock_warning(
    kind: str | None, first_column_s: float, capture_lag_s: float, first_capture_s: float
) -> str | None:
    """The warning for a pcap whose column timestamps are not where its declared clock `kind` says:
    declared host (or a bare file, kind None) but not on the capture clock. Times in seconds."""
    looks_like = classify_lidar_clock(first_column_s, capture_lag_s)
    if kind not in (None, "host") or looks_like == "host" or not capture_is_wall_clock(first_capture_s):
        return None
    said = "recording.yaml says the LiDAR clock is host, but its" if kind == "host" else "the LiDAR's"
    fix = FIX_HINT if kind == "host" else "companion import makes a recording of it on the host clock"
    return (
        f"{said} column timestamps start at {first_column_s:.3f} s ({describe_time_s(first_column_s)}), "
        f"{capture_lag_s:.3f} s behind the pcap's capture times: they are on the {looks_like} clock, not the "
        f"recording computer's; {fix}"
    )


def span_warning(name: str, span: Span | None, lidar: Span | None, hint: str = FIX_HINT) -> str | None:
    """A stream (IMU, truth) that does not overlap the LiDAR, or covers under MIN_COVER of it."""
    if span is None or lidar is None:
        return None
    overlap_s = span.overlap_s(lidar)
    if overlap_s <= 0:
        return f"the LiDAR spans {lidar} and the {name} {span}: their clocks do not overlap; {hint}"
    if lidar.duration_s > 0 and overlap_s < MIN_COVER * lidar.duration_s:
        return (
            f"the {name} covers only {overlap_s:.1f} s of the LiDAR's {lidar.duration_s:.1f} s: it spans {span}, "
            f"the LiDAR {lidar}"
        )
    return None
