"""drivers.clock (inter-stream skew) and `companion record` on loopback sources.

The SBG byte stream is SYNTHETIC (drivers.sbgecom's encoder into a pty); the LiDAR stream is the
real OS-1-128 capture in ../shared/data/ouster replayed over UDP to 127.0.0.1.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.clock import SkewMonitor


# ----- drivers.clock ------------------------------------------------------------------------------

def test_skew_monitor_latency_offset_drift_and_pairwise_skew():
    rng = np.random.default_rng(1)
    monitor = SkewMonitor(window=5000)
    true_s = np.arange(0.0, 60.0, 0.005)  # 200 Hz for a minute
    # IMU: device clock 25 ppm fast, mapped 3 ms late-free; transport latency 1..4 ms
    for t in true_s:
        source_s = 100.0 + t * (1 + 25e-6)
        monitor.observe("imu", source_s, t, t + 0.001 + 0.003 * rng.random())
    # LiDAR: PTP epoch, mapped 2 ms too early (latency floor 2 ms larger), every 0.1 s
    for t in true_s[::20]:
        monitor.observe("lidar", 1.7e9 + t, t - 0.002, t + 0.0005 * rng.random(), epoch="utc")
    imu, lidar = monitor.stream("imu"), monitor.stream("lidar")
    assert imu.n == true_s.size and lidar.n == true_s[::20].size
    assert 1.0 <= imu.latency_min_s * 1e3 < 1.05 and 2.4 < imu.latency_median_s * 1e3 < 2.6
    assert imu.latency_max_s * 1e3 == pytest.approx(4.0, abs=0.05)
    assert imu.drift_ppm == pytest.approx(-25.0, abs=0.01)  # mapped - source loses 25 us per s
    assert lidar.drift_ppm == pytest.approx(0.0, abs=1e-3) and lidar.offset_s == pytest.approx(-1.7e9 - 0.002)
    assert monitor.skew_s("lidar", "imu") * 1e3 == pytest.approx(1.0, abs=0.06)  # 2 ms vs 1 ms floors
    assert math.isnan(monitor.clock_disagreement_s("lidar", "imu"))  # imu source clock has no epoch
    summary = monitor.summary()
    assert summary["skew_imu_lidar_ms"] == pytest.approx(-1.0, abs=0.06) and summary["imu_n"] == true_s.size
    assert "skew imu-lidar -1.0" in monitor.summary_line()


def test_skew_monitor_shared_epoch_disagreement_decimation_and_bad_input():
    monitor = SkewMonitor(window=100, every={"imu": 10})
    for i in range(1000):
        t = i * 0.005
        monitor.observe("imu", 1.7e9 + t + 0.0031, t, t + 0.001, epoch="utc")
        monitor.observe("lidar", 1.7e9 + t, t, t + 0.001, epoch="utc")
    monitor.observe("imu", math.nan, 1.0, 1.0)  # ignored
    assert monitor.stream("imu").n == 1000  # counted: every sample seen; kept: 1 in 10, last 100
    assert monitor.clock_disagreement_s("imu", "lidar") * 1e3 == pytest.approx(-3.1, abs=1e-3)
    assert monitor.summary()["clock_imu_lidar_ms"] == pytest.approx(-3.1, abs=1e-3)
    assert monitor.stream("cam0") is None and math.isnan(monitor.skew_s("imu", "cam0"))
    assert SkewMonitor().summary_line() == "no measurements yet"
