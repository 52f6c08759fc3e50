"""Skew between the streams on the companion's one clock (host-monotonic seconds).

Every measurement carries `t_s`, its time mapped onto the host clock by its driver (DeviceClock for
the SBG, the minimum-latency offset for the Ouster, capture time for cameras), and its source time.
`SkewMonitor` is fed, per measurement, (source time, mapped host time, host arrival time) and keeps,
per stream over a sliding window:

- latency = arrival - mapped time [s]: >= 0 when the map is right; its minimum is the transport
  latency floor, a negative minimum means the map puts measurements in the future;
- offset = mapped time - source time [s] and its drift [ppm] (line fit over the window);

and between two streams the skew = difference of their latency floors [s]: how far apart the two
maps place measurements that left their sensors at the same time (equal transport floors assumed).
Streams whose source clocks share an epoch (e.g. the LiDAR's PTP time and the IMU's UTC) can be
compared directly: `clock_disagreement_s` = difference of their offsets.

Pure: no clock reads, no I/O; the caller passes the arrival times and logs `summary_line()`.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StreamSkew:
    """One stream's timing over the window; latencies and offsets in seconds."""

    n: int
    latency_min_s: float
    latency_median_s: float
    latency_max_s: float
    offset_s: float  # mapped - source at the newest sample
    drift_ppm: float  # slope of the offset over the window (NaN under 2 samples or no time span)


class SkewMonitor:
    """Per-stream latency/offset statistics and inter-stream skew; see the module docstring.

    `window` samples per stream are kept (decimated by `every`: one sample in `every` is kept, so
    a 200 Hz IMU and a 10 Hz LiDAR can share a window length in seconds).
    """

    def __init__(self, window: int = 600, every: dict[str, int] | None = None):
        self._window = window
        self._every = every or {}
        self._samples: dict[str, collections.deque] = {}
        self._seen: collections.Counter = collections.Counter()
        self._epochs: dict[str, str] = {}

    def observe(self, stream: str, source_s: float, t_s: float, arrival_s: float, epoch: str | None = None) -> None:
        """One measurement: source time [s, its own clock], mapped host time t_s and host arrival [s].

        `epoch` names the source clock's epoch (e.g. "utc") when it is comparable across streams.
        Non-finite times are ignored.
        """
        if not (math.isfinite(source_s) and math.isfinite(t_s) and math.isfinite(arrival_s)):
            return
        self._seen[stream] += 1
        if (self._seen[stream] - 1) % self._every.get(stream, 1):
            return
        samples = self._samples.setdefault(stream, collections.deque(maxlen=self._window))
        samples.append((source_s, t_s, arrival_s))
        if epoch is not None:
            self._epochs[stream] = epoch

    def stream(self, name: str) -> StreamSkew | None:
        samples = self._samples.get(name)
        if not samples:
            return None
        source_s, t_s, arrival_s = np.array(samples).T
        latency_s = arrival_s - t_s
        offset_s = t_s - source_s
        drift_ppm = math.nan
        span_s = source_s[-1] - source_s[0]
        if len(samples) >= 2 and span_s > 0:
            drift_ppm = float(np.polyfit(source_s - source_s[0], offset_s - offset_s[0], 1)[0] * 1e6)
        return StreamSkew(
            self._seen[name],
            float(latency_s.min()),
            float(np.median(latency_s)),
            float(latency_s.max()),
            float(offset_s[-1]),
            drift_ppm,
        )

    def skew_s(self, a: str, b: str) -> float:
        """Latency floor of a minus that of b [s] (NaN until both streams have samples)."""
        sa, sb = self.stream(a), self.stream(b)
        return sa.latency_min_s - sb.latency_min_s if sa and sb else math.nan

    def clock_disagreement_s(self, a: str, b: str) -> float:
        """Offset of a minus offset of b [s] for streams whose source clocks share an epoch, else NaN."""
        sa, sb = self.stream(a), self.stream(b)
        if not (sa and sb) or self._epochs.get(a) is None or self._epochs.get(a) != self._epochs.get(b):
            return math.nan
        return sa.offset_s - sb.offset_s

    def summary(self) -> dict[str, float]:
        """Flat {key: value} (milliseconds, ppm, counts) for logs and recording.yaml stats."""
        out: dict[str, float] = {}
        names = sorted(self._samples)
        for name in names:
            s = self.stream(name)
            out.update(
                {
                    f"{name}_n": float(s.n),
                    f"{name}_latency_min_ms": s.latency_min_s * 1e3,
                    f"{name}_latency_median_ms": s.latency_median_s * 1e3,
                    f"{name}_latency_max_ms": s.latency_max_s * 1e3,
                    f"{name}_drift_ppm": s.drift_ppm,
                }
            )
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                out[f"skew_{a}_{b}_ms"] = self.skew_s(a, b) * 1e3
                if math.isfinite(d := self.clock_disagreement_s(a, b)):
                    out[f"clock_{a}_{b}_ms"] = d * 1e3
        return out

    def summary_line(self) -> str:
        """One log line: per stream the latency floor/median and drift, then the pairwise skews."""
        parts = []
        for name in sorted(self._samples):
            s = self.stream(name)
            parts.append(
                f"{name} n={s.n} latency min/med {s.latency_min_s * 1e3:.2f}/"
                f"{s.latency_median_s * 1e3:.2f} ms drift {s.drift_ppm:+.1f} ppm"
            )
        names = sorted(self._samples)
        parts += [
            f"skew {a}-{b} {self.skew_s(a, b) * 1e3:+.2f} ms" for i, a in enumerate(names) for b in names[i + 1 :]
        ]
        return "; ".join(parts) if parts else "no measurements yet"
