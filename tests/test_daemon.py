"""The asyncio daemon end to end on loopback: a synthetic paced mission (IMU + scan markers), a stand-in
estimator that reports the truth after a compute delay, the MAVLink output and the emulated autopilot."""
from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import Config
from companion.daemon import Daemon, Inputs, SdNotify
from companion.frames import GeodeticOrigin, LocalFrame, T_from_xyz_rpy, enu_to_ned, make_T, rot_from_rpy
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules, Truth
from companion.types import ImuSample, LidarScan, PoseEstimate

ROOT = Path(__file__).resolve().parents[1]
HOME = GeodeticOrigin(21.5975, -158.104, 0.0)
G = 9.80665
SPEED_MPS, YAW_RATE_RADPS = 2.0, 0.05  # a gentle left turn


def truth_T(t_s: float) -> np.ndarray:
    """Constant-speed circle arc starting at (50, -30) heading east."""
    yaw = YAW_RATE_RADPS * t_s
    r = SPEED_MPS / YAW_RATE_RADPS
    return make_T(rot_from_rpy(0, 0, yaw), np.array([50 + r * math.sin(yaw), -30 + r * (1 - math.cos(yaw)), 0.0]))


def truth_v(t_s: float) -> np.ndarray:
    yaw = YAW_RATE_RADPS * t_s
    return SPEED_MPS * np.array([math.cos(yaw), math.sin(yaw), 0.0])


def mission(duration_s: float):
    """IMU at 100 Hz in FRD (centripetal specific force, yaw rate), 10 Hz tiny scan markers."""
    for k in range(int(duration_s * 100)):
        t = k * 0.01
        a_flu = np.array([0.0, SPEED_MPS * YAW_RATE_RADPS, G])  # centripetal + gravity reaction, FLU
        yield ImuSample(t, k * 10_000, np.array([a_flu[0], -a_flu[1], -a_flu[2]]), np.array([0, 0, -YAW_RATE_RADPS]))
        if k % 10 == 0:
            z = np.zeros((2, 4), np.float32)
            yield LidarScan(t, int(t * 1e9), z, np.zeros((2, 4, 3), np.float32), np.full(4, t))


class TruthEstimator:
    """Stands in for an estimator: reports the true pose of each scan after `compute_s`; can get lost
    (quality 0 between lost_from_s and lost_to_s) or jump its frame by jump_m from jump_at_s."""

    def __init__(self, name="coastal-kiss", compute_s=0.03, lost_from_s=math.inf, lost_to_s=math.inf,
                 jump_at_s=math.inf, jump_m=0.0):
        self.name, self.compute_s = name, compute_s
        self.lost = (lost_from_s, lost_to_s)
        self.jump_at_s, self.jump_m = jump_at_s, jump_m
        self.initialized_at = None
        self.imu_seen = 0

    def initialize(self, t_s, T_map_vehicle):
        self.initialized_at = (t_s, T_map_vehicle)

    def add_imu(self, sample):
        self.imu_seen += 1

    def add_scan(self, scan):
        time.sleep(self.compute_s)
        T = truth_T(scan.t_s)
        if scan.t_s >= self.jump_at_s:
            T[0, 3] += self.jump_m
        quality = 0 if self.lost[0] <= scan.t_s < self.lost[1] else 70
        return [PoseEstimate(scan.t_s, T, truth_v(scan.t_s), np.diag([0.25, 0.25, 1.0, 1e-3, 1e-3, 1e-2]),
                             quality, 0, self.name)]


def inputs(duration_s: float) -> Inputs:
    return Inputs(measurements=lambda: _aiter(mission(duration_s)), paced=True, finite=True,
                  T_vehicle_imu=T_from_xyz_rpy(0, 0, 0, math.pi, 0, 0), truth=truth_T, origin=HOME)


async def _aiter(it):
    for item in it:
        yield item


def gps_truth(offset):
    lf = LocalFrame(HOME)

    def at(now_s: float) -> Truth:
        t = now_s - offset()
        T = truth_T(max(t, 0.0))
        lat, lon, _ = lf.enu_to_geodetic(T[:3, 3])
        return Truth(lat, lon, 0.0, heading_deg=math.degrees(math.pi / 2 - math.atan2(T[1, 0], T[0, 0])),
                     speed_mps=SPEED_MPS)

    return at


def run_daemon(duration_s, estimators, config_changes=None, gps=True, notify_address=None, ekf_init_s=0.5):
    config = Config()
    for section, changes in (config_changes or {}).items():
        for key, value in changes.items():
            setattr(getattr(config, section), key, value)
    holder = {}
    offset = lambda: holder["d"].clock_offset_s if holder.get("d") and holder["d"].clock_offset_s else time.monotonic()  # noqa: E731
    rules = AutopilotRules(home=HOME, truth=gps_truth(offset),
                           ekf_init_s=ekf_init_s, gps_enabled=gps)
    with AutopilotEmulator(rules) as emu:
        config.mavlink.endpoint = emu.endpoint
        if not gps:
            config.mavlink.initial_pose.source = "config"
            lat, lon, _ = LocalFrame(HOME).enu_to_geodetic(truth_T(0.0)[:3, 3])
            config.mavlink.initial_pose.lat_deg, config.mavlink.initial_pose.lon_deg = lat, lon
            config.mavlink.initial_pose.heading_deg = 90.0
        config.daemon.status_interval_s = 1.0
        daemon = Daemon(config, inputs(duration_s), estimator_factory=lambda name: estimators[name],
                        notifier=SdNotify(notify_address or ""), record_output=True)
        holder["d"] = daemon
        code = asyncio.run(asyncio.wait_for(daemon.run(), duration_s + 10))
    return code, daemon, rules


def test_daemon_streams_truthful_odometry_at_a_steady_rate(tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(sock_path)
    listener.setblocking(False)
    est = TruthEstimator()
    code, daemon, rules = run_daemon(5.0, {"coastal-kiss": est}, notify_address=sock_path)
    datagrams = []
    with contextlib_suppress():
        while True:
            datagrams.append(listener.recv(4096).decode())
    listener.close()
    assert code == 0 and rules.violations == {}
    # initialised from the autopilot's GPS fix and heading
    t0, T0 = est.initialized_at
    np.testing.assert_allclose(T0[:2, 3], truth_T(t0)[:2, 3], atol=0.5)
    assert est.imu_seen > 300  # the IMU reaches the estimator too
    # positions NED from the EKF origin (set by the emulated GPS, not our map origin)
    ekf_frame = LocalFrame(rules.origin)
    errs = []
    for s in rules.samples:
        t = s.usec * 1e-6 - daemon.clock_offset_s
        lat, lon, alt = LocalFrame(HOME).enu_to_geodetic(truth_T(t)[:3, 3])
        errs.append(np.linalg.norm((s.p_ned_m - ekf_frame.geodetic_to_ned(lat, lon, alt))[:2]))
    assert len(errs) > 60 and max(errs) < 0.1  # IMU propagation between 10 Hz estimates keeps up
    usec = np.array([s.usec for s in rules.samples]) * 1e-6
    assert np.diff(usec).min() >= 0.02 and np.diff(usec).max() < 0.3
    assert np.median(np.diff(usec)) == pytest.approx(0.05, abs=0.004)
    stats = daemon.stats()
    # generous bounds: CI machines are shared; bench/bench_daemon.py measures the real figures
    assert stats["latency_input_to_write"]["median_ms"] < 20 and stats["latency_input_to_write"]["p99_ms"] < 150
    assert 30 <= stats["latency_estimate_capture_to_write"]["median_ms"] < 200  # includes 30 ms compute
    assert any("READY=1" in d for d in datagrams) and sum("WATCHDOG=1" in d for d in datagrams) >= 3
    assert datagrams.index(next(d for d in datagrams if "READY=1" in d)) < \
        datagrams.index(next(d for d in datagrams if "WATCHDOG=1" in d))
    assert daemon.output.gps_error_m is not None and daemon.output.gps_error_m < 0.5


class contextlib_suppress:
    def __enter__(self):
        return self

    def __exit__(self, exc_type, *rest):
        return exc_type is not None and issubclass(exc_type, (BlockingIOError, OSError))


def test_slow_estimator_never_blocks_the_output():
    code, daemon, rules = run_daemon(4.0, {"coastal-kiss": TruthEstimator(compute_s=0.25)}, gps=False)
    assert code == 0 and rules.violations == {}
    assert daemon.counters["scan_dropped_busy"] > 10
    arrivals = np.array([s.arrival_s for s in rules.samples])
    assert len(arrivals) > 40 and np.diff(arrivals).max() < 0.12
    assert daemon.stats()["latency_input_to_write"]["median_ms"] < 20


def test_lost_estimator_stops_output_and_fallback_resets():
    primary = TruthEstimator(lost_from_s=2.0)
    fallback = TruthEstimator(name="visual", jump_at_s=0.0, jump_m=5.0)  # its frame is 5 m off
    code, daemon, rules = run_daemon(6.0, {"coastal-kiss": primary, "visual": fallback},
                                     config_changes={"estimator": {"fallback": "visual"}}, gps=False)
    assert code == 0
    texts = [t for _, t in rules.statustexts]
    assert "CC estimator lost" in texts and texts[-1] == "CC tracking"
    gaps = [(a, b) for a, b in rules.close_gaps() if b is not None]
    assert gaps, "output must pause while no estimator is trusted"
    assert daemon.active == "visual" and fallback.initialized_at is not None
    assert rules.resets_accepted >= 1 and rules.violations == {}  # the 5 m change came with a reset
    assert rules.samples[-1].reset_counter >= 1


def test_estimator_crash_is_counted_and_output_degrades_to_lost():
    class Crashing(TruthEstimator):
        def add_scan(self, scan):
            if scan.t_s > 1.5:
                raise RuntimeError("boom")
            return super().add_scan(scan)

    code, daemon, rules = run_daemon(4.5, {"coastal-kiss": Crashing()}, gps=False)
    assert daemon.counters["estimator_errors"] > 5
    assert daemon.output.state.value == "estimator lost"
    last = rules.samples[-1].arrival_s
    assert rules.close_gaps()[-1][1] is None and last < time.monotonic()  # stopped sending, for good


CHILD = textwrap.dedent("""
    import asyncio, sys
    sys.path.insert(0, {tests!r})
    import test_daemon as t
    from companion.config import Config
    from companion.daemon import Daemon, Inputs
    config = Config()
    config.mavlink.endpoint = "udpout:127.0.0.1:9"
    class Never:
        def initialize(self, *a): pass
        def add_scan(self, scan):
            import time; time.sleep(30)  # a scan stuck in the estimator must not hold up shutdown
    d = Daemon(config, t.inputs(3600.0), estimator_factory=lambda name: Never())
    print("started", flush=True)
    sys.exit(asyncio.run(d.run()))
""")


def test_sigterm_shuts_down_within_two_seconds():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(tests=str(ROOT / "tests"))], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(1.5)
        assert proc.poll() is None
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=5)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0, proc.stderr.read()
    assert elapsed < 2.0
