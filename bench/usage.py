"""The benches' process figures: RSS now, and a run's CPU and memory from periodic samples."""

from __future__ import annotations

import resource
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def usage_summary(usage: list[tuple[float, float, float]], warm_after_s: float) -> dict:
    """From (wall s, CPU s, RSS MB) samples: CPU share of one core, RSS at start and end, and the RSS
    slope [MB/h] over the samples after warm_after_s (None with fewer than 3)."""
    u = np.array(usage) if usage else np.zeros((0, 3))
    warm = u[u[:, 0] > warm_after_s]
    growth = float(np.polyfit(warm[:, 0] / 3600.0, warm[:, 2], 1)[0]) if len(warm) >= 3 else None
    return {
        "cpu_percent_of_one_core": float(100 * u[-1, 1] / u[-1, 0]) if len(u) else None,
        "rss_mb_start": float(u[0, 2]) if len(u) else None,
        "rss_mb_end": float(u[-1, 2]) if len(u) else None,
        "rss_growth_mb_per_h": growth,
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
