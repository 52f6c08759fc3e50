"""The asyncio daemon end to end on loopback: a synthetic paced mission (IMU + scan markers), a stand-in
estimator that reports the truth after a compute delay, the MAVLink output and the emulated autopilot."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import Config
from companion.daemon import Daemon
from companion.health import SdNotify
from companion.inputs import Inputs, iterate_in_thread
from companion.frames import GeodeticOrigin, LocalFrame, ardupilot_ne_m
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules
from companion.sitl.synthetic import T_VEHICLE_IMU, Arc, TruthEstimator
from companion.tools.service import render_unit

ROOT = Path(__file__).resolve().parents[1]
HOME = GeodeticOrigin(21.5975, -158.104, 0.0)
ARC = Arc()


def inputs(duration_s: float) -> Inputs:
    return Inputs(
        measurements=lambda: _aiter(ARC.measurements(duration_s)),
        paced=True,
        finite=True,
        T_vehicle_imu=T_VEHICLE_IMU,
        truth=ARC.T_map_vehicle,
        origin=HOME,
    )


async def _aiter(it):
    for item in it:
        yield item


def run_daemon(
    duration_s,
    estimators,
    config_changes=None,
    gps=True,
    notify_address=None,
    ekf_init_s=0.5,
    sources=None,
    start_s=10.0,
):
    """The daemon on `sources` (Inputs; default: the arc's IMU and scan markers) against the emulator;
    start_s: time allowed to start the estimators (a process of its own: imports)."""
    config = Config()
    for section, changes in (config_changes or {}).items():
        for key, value in changes.items():
            setattr(getattr(config, section), key, value)
    holder = {}

    def data_time(now_s):
        d = holder.get("d")
        return now_s - d.clock_offset_s if d is not None and d.clock_offset_s is not None else 0.0

    rules = AutopilotRules(home=HOME, truth=ARC.gps(HOME, data_time), ekf_init_s=ekf_init_s, gps_enabled=gps)
    with AutopilotEmulator(rules) as emu:
        config.mavlink.endpoint = emu.endpoint
        config.mavlink.initial_pose.gps_settle_s = 0.0  # the emulator's heading is right from the first fix
        if not gps:
            config.mavlink.initial_pose.source = "config"
            lat, lon, _ = LocalFrame(HOME).enu_to_geodetic(ARC.T_map_vehicle(0.0)[:3, 3])
            config.mavlink.initial_pose.lat_deg, config.mavlink.initial_pose.lon_deg = lat, lon
            config.mavlink.initial_pose.heading_deg = 90.0
        config.daemon.status_interval_s = 1.0
        daemon = Daemon(
            config,
            sources or inputs(duration_s),
            estimator_factory=lambda name: estimators[name],
            notifier=SdNotify(notify_address or ""),
            record_output=True,
        )
        holder["d"] = daemon
        code = asyncio.run(asyncio.wait_for(daemon.run(), duration_s + start_s))
    return code, daemon, rules


def test_daemon_streams_truthful_odometry_at_a_steady_rate(tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(sock_path)
    listener.setblocking(False)
    est = TruthEstimator(ARC.T_map_vehicle)
    code, daemon, rules = run_daemon(5.0, {"coastal-kiss": est}, notify_address=sock_path)
    datagrams = []
    with contextlib.suppress(BlockingIOError):
        while True:
            datagrams.append(listener.recv(4096).decode())
    listener.close()
    assert code == 0 and rules.violations == {}
    # initialised from the autopilot's GPS fix and heading
    t0, T0 = est.initialized_at
    np.testing.assert_allclose(T0[:2, 3], ARC.T_map_vehicle(t0)[:2, 3], atol=0.5)
    assert est.imu_seen > 300  # the IMU reaches the estimator too
    # positions NED from the EKF origin (set by the emulated GPS, not our map origin)
    errs = []
    for s in rules.samples:
        t = s.usec * 1e-6 - daemon.clock_offset_s
        lat, lon, alt = LocalFrame(HOME).enu_to_geodetic(ARC.T_map_vehicle(t)[:3, 3])
        errs.append(np.linalg.norm(s.p_ned_m[:2] - ardupilot_ne_m(lat, lon, rules.origin)))
    assert len(errs) > 60 and max(errs) < 0.1  # IMU propagation between 10 Hz estimates keeps up
    usec = np.array([s.usec for s in rules.samples]) * 1e-6
    assert np.diff(usec).min() >= 0.02 and np.diff(usec).max() < 0.3
    assert np.median(np.diff(usec)) == pytest.approx(0.05, abs=0.004)
    stats = daemon.stats()
    # generous bounds: CI machines are shared; bench/bench_daemon.py measures the real figures
    assert stats["latency_input_to_write"]["median_ms"] < 20 and stats["latency_input_to_write"]["p99_ms"] < 300
    assert 30 <= stats["latency_estimate_capture_to_write"]["median_ms"] < 200  # includes 30 ms compute
    assert any("READY=1" in d for d in datagrams) and sum("WATCHDOG=1" in d for d in datagrams) >= 3
    assert datagrams.index(next(d for d in datagrams if "READY=1" in d)) < datagrams.index(
        next(d for d in datagrams if "WATCHDOG=1" in d)
    )
    assert daemon.output.gps_error_m is not None and daemon.output.gps_error_m < 0.5


def test_slow_estimator_never_blocks_the_output():
    slow = TruthEstimator(ARC.T_map_vehicle, compute_s=0.25)
    code, daemon, rules = run_daemon(4.0, {"coastal-kiss": slow}, gps=False)
    assert code == 0 and rules.violations == {}
    assert daemon.counters["scan_dropped_busy"] > 10
    arrivals = np.array([s.arrival_s for s in rules.samples])
    # a blocking estimator would stall the output 250 ms per scan; this one never reaches the 300 ms rule
    assert len(arrivals) > 40 and np.diff(arrivals).max() < 0.3
    assert np.median(np.diff(arrivals)) == pytest.approx(0.05, abs=0.005)
    assert daemon.stats()["latency_input_to_write"]["median_ms"] < 20


def test_lost_estimator_hands_over_to_the_running_fallback_with_one_reset():
    primary = TruthEstimator(ARC.T_map_vehicle, lost_from_s=2.0)
    fallback = TruthEstimator(ARC.T_map_vehicle, name="visual", jump_at_s=0.0, jump_m=5.0)  # frame 5 m off
    code, daemon, rules = run_daemon(
        6.0,
        {"coastal-kiss": primary, "visual": fallback},
        config_changes={"estimator": {"fallback": "visual"}},
        gps=False,
    )
    assert code == 0 and rules.violations == {}
    assert daemon.active == "visual" and daemon.counters["estimator_handovers"] == 1
    assert fallback.initialized_at[0] < 1.0  # it ran behind the primary from the start
    arrivals = np.array([s.arrival_s for s in rules.samples])
    assert np.diff(arrivals).max() < 0.3 and "CC estimator lost" not in [t for _, t in rules.statustexts]
    assert rules.resets_accepted == 1 and rules.samples[-1].reset_counter == 1  # the 5 m change: one reset
    t_switch = next(t for t, T, q in daemon.output_log if abs(T[0, 3] - ARC.T_map_vehicle(t)[0, 3]) > 2.5)
    assert 2.0 < t_switch <= 2.0 + daemon.config.estimator.handover_s + 0.3


def test_lost_estimator_stops_output_until_the_fallback_is_trusted():
    primary = TruthEstimator(ARC.T_map_vehicle, lost_from_s=2.0)
    fallback = TruthEstimator(ARC.T_map_vehicle, name="visual", lost_from_s=0.0, lost_to_s=4.0, jump_m=5.0)
    code, daemon, rules = run_daemon(
        7.0,
        {"coastal-kiss": primary, "visual": fallback},
        config_changes={"estimator": {"fallback": "visual"}},
        gps=False,
    )
    assert code == 0 and rules.violations == {}
    texts = [t for _, t in rules.statustexts]
    assert "CC estimator lost" in texts and "CC tracking" in texts[texts.index("CC estimator lost") :]
    gaps = [(a, b) for a, b in rules.close_gaps() if b is not None]
    assert gaps, "output must pause while no estimator is trusted"
    assert daemon.active == "visual" and rules.resets_accepted >= 1


def test_recovered_primary_is_taken_back_from_the_fallback():
    primary = TruthEstimator(ARC.T_map_vehicle, lost_from_s=2.0, lost_to_s=6.5)
    fallback = TruthEstimator(ARC.T_map_vehicle, name="visual", jump_at_s=0.0, jump_m=5.0)  # frame 5 m off
    code, daemon, rules = run_daemon(
        10.0,
        {"coastal-kiss": primary, "visual": fallback},
        config_changes={"estimator": {"fallback": "visual", "recover_s": 1.0}},
        gps=False,
    )
    assert code == 0 and rules.violations == {}
    assert daemon.active == "coastal-kiss" and daemon.counters["estimator_taken_back"] == 1
    assert primary.initialized_at[0] < 1.0  # it kept running behind the fallback: never re-initialised
    assert daemon.propagator.resets["estimator_change"] == 2  # to the fallback and back, each with a reset
    t_back = next(t for t, T, q in daemon.output_log if t > 6.0 and abs(T[0, 3] - ARC.T_map_vehicle(t)[0, 3]) < 1.0)
    assert 7.3 <= t_back <= 8.5  # after recover_s of good estimates from 6.5 s
    last = rules.samples[-1]
    t = last.usec * 1e-6 - daemon.clock_offset_s
    lat, lon, alt = LocalFrame(HOME).enu_to_geodetic(ARC.T_map_vehicle(t)[:3, 3])
    assert np.linalg.norm(last.p_ned_m[:2] - ardupilot_ne_m(lat, lon, rules.origin)) < 0.3


def test_estimator_crash_is_counted_and_output_degrades_to_lost():
    class Crashing(TruthEstimator):
        def add_scan(self, scan):
            if scan.t_s > 1.5:
                raise RuntimeError("boom")
            return super().add_scan(scan)

    code, daemon, rules = run_daemon(4.5, {"coastal-kiss": Crashing(ARC.T_map_vehicle)}, gps=False)
    assert daemon.counters["estimator_errors"] > 5
    assert daemon.output.state.value == "estimator lost"
    last = rules.samples[-1].arrival_s
    assert rules.close_gaps()[-1][1] is None and last < time.monotonic()  # stopped sending, for good


CHILD = textwrap.dedent("""
    import asyncio, sys
    sys.path.insert(0, {tests!r})
    import test_daemon as t
    from companion.config import Config
    from companion.daemon import Daemon, exit_now
    config = Config()
    config.mavlink.endpoint = "udpout:127.0.0.1:9"
    class Never:
        def initialize(self, *a): pass
        def add_scan(self, scan):
            import time; time.sleep(30)  # a scan stuck in the estimator must not hold up shutdown
    d = Daemon(config, t.inputs(3600.0), estimator_factory=lambda name: Never())
    print("started", flush=True)
    exit_now(asyncio.run(d.run()))
""")


def test_sigterm_shuts_down_within_two_seconds():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(tests=str(ROOT / "tests"))],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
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


def test_systemd_unit_is_the_installers_output():
    unit = (ROOT / "systemd" / "coastal-companion.service").read_text()
    assert unit == render_unit(Path("/opt/coastal-companion/.venv"))
    for line in (
        "Type=notify",
        "WatchdogSec=5",
        "Restart=on-failure",
        "SupplementaryGroups=dialout video",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "ReadWritePaths=/var/lib/coastal-companion/recordings",
        "StandardOutput=journal",
        "ExecStart=/opt/coastal-companion/.venv/bin/companion run --config /etc/coastal-companion/config.yaml",
    ):
        assert line in unit.splitlines()


def test_stopping_closes_a_replayed_source():
    closed = threading.Event()

    def recording():  # a blocking reader (as drivers.recording's) that must be closed on shutdown
        try:
            yield from ARC.measurements(3600.0)
        finally:
            closed.set()

    async def main():
        config = Config()
        config.mavlink.endpoint = "udpout:127.0.0.1:9"
        inp = Inputs(measurements=lambda: iterate_in_thread(recording()), paced=True, finite=True, origin=HOME)
        estimator = TruthEstimator(ARC.T_map_vehicle)
        daemon = Daemon(config, inp, estimator_factory=lambda name: estimator, notifier=SdNotify(""))
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(1.0, stop.set)
        t0 = time.monotonic()
        await daemon.run(stop)
        return time.monotonic() - t0, daemon

    elapsed, daemon = asyncio.run(main())
    assert closed.is_set() and elapsed < 3.0
    assert daemon.counters["ImuSample"] > 50  # it really was replaying at real time


def test_demo_synthetic_prints_the_table_and_writes_the_png(tmp_path, capsys):
    from companion.cli import main

    assert main(["demo", "--synthetic", "--duration", "5", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "demo (MAVLink output)" in out and "autopilot rule violations: none" in out
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000
    assert len((tmp_path / "companion.tum").read_text().splitlines()) > 40


def test_crashed_source_task_is_restarted():
    calls = {"n": 0}

    async def flaky():
        calls["n"] += 1
        for i, m in enumerate(ARC.measurements(2.0)):
            if calls["n"] == 1 and i == 50:
                raise OSError("device unplugged")
            yield m

    async def main():
        config = Config()
        config.mavlink.endpoint = "udpout:127.0.0.1:9"
        inp = Inputs(measurements=flaky, paced=True, finite=True, origin=HOME)
        daemon = Daemon(
            config, inp, estimator_factory=lambda name: TruthEstimator(ARC.T_map_vehicle), notifier=SdNotify("")
        )
        return await asyncio.wait_for(daemon.run(), 20), daemon

    code, daemon = asyncio.run(main())
    assert calls["n"] == 2 and daemon.restarts == {"source": 1} and code == 0
    assert daemon.counters["ImuSample"] > 200  # the second run delivered the data


class _AttitudeCounting(TruthEstimator):
    attitude_seen = 0

    def add_attitude(self, sample) -> None:
        self.attitude_seen += 1


def test_replays_a_simulated_recording_through_the_output(tmp_path):
    """drivers.recording -> daemon (the simulated IMU drives the propagation) -> ODOMETRY on the truth."""
    from companion.inputs import replay_inputs
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    write_recording(load_sim_config("kaneohe-short", duration_s=3.0, cameras=False), tmp_path / "rec")
    config = Config()
    inp = replay_inputs(tmp_path / "rec", config)
    assert inp.coastline_map is not None and inp.T_vehicle_imu is not None
    rules = AutopilotRules(home=inp.origin, truth=None, ekf_init_s=0.3, gps_enabled=False)
    with AutopilotEmulator(rules) as emu:
        config.mavlink.endpoint = emu.endpoint
        init = config.mavlink.initial_pose
        init.source, init.lat_deg, init.lon_deg = "config", inp.origin.lat_deg, inp.origin.lon_deg
        init.heading_deg = 0.0
        estimator = _AttitudeCounting(inp.truth)
        daemon = Daemon(
            config, inp, estimator_factory=lambda name: estimator, notifier=SdNotify(""), record_output=True
        )
        asyncio.run(asyncio.wait_for(daemon.run(), 30))
    assert rules.violations == {} and len(rules.samples) > 20
    assert daemon.counters["ImuSample"] > 400 and daemon.counters["LidarScan"] >= 25
    assert estimator.attitude_seen > 100  # the EKF's own attitude reaches the estimator (50 Hz)
    errs = [np.linalg.norm(T[:2, 3] - inp.truth(t)[:2, 3]) for t, T, q in daemon.output_log if inp.truth(t) is not None]
    assert len(errs) > 20 and max(errs) < 0.3  # simulated IMU between exact 10 Hz estimates


# ----- both estimators: the LiDAR goes silent, the cameras take over (issue 21) -------------------

SILENT_S = (3.0, 7.0)  # the LiDAR delivers nothing in this window


def camera_rig():
    """One forward camera, 240 x 150 px, on a 1.9 m mast, and the label image it sees on open water
    (sky over the sea horizon; made by companion.vision.synthetic, not by the camera simulator)."""
    from companion.vision.camera_model import R_FLU_OPTICAL
    from companion.vision.synthetic import render_scene
    from drivers.camera import CameraModel

    model = CameraModel("cam0", np.array([[190.0, 0, 120], [0, 190.0, 75], [0, 0, 1]]), np.zeros(4), (240, 150))
    T_vehicle_optical = np.eye(4)
    T_vehicle_optical[:3, :3], T_vehicle_optical[:3, 3] = R_FLU_OPTICAL, (1.2, 0.0, 1.9)
    _, labels = render_scene(model, 0.0, 0.0, 1.9)
    return {"cam0": (model, T_vehicle_optical)}, labels


def silenced_lidar_with_cameras(duration_s: float, labels: np.ndarray, cameras: dict) -> Inputs:
    """The arc's IMU and scans, no scan in SILENT_S, and 15 Hz label frames of the one camera."""
    from companion.types import CameraFrame, LidarScan

    def measurements():
        k = 0
        for m in ARC.measurements(duration_s):
            if isinstance(m, LidarScan) and SILENT_S[0] <= m.t_s < SILENT_S[1]:
                continue
            while k / 15.0 <= m.t_s:
                yield CameraFrame(k / 15.0, k / 15.0, "cam0", np.zeros((1, 1, 3), np.uint8), k, labels)
                k += 1
            yield m

    return Inputs(
        measurements=lambda: _aiter(measurements()),
        paced=True,
        finite=True,
        T_vehicle_imu=T_VEHICLE_IMU,
        cameras=cameras,
        truth=ARC.T_map_vehicle,
        origin=HOME,
    )


def test_a_silenced_lidar_hands_over_to_the_cameras_and_back():
    """The real visual estimator in its own process (hierarchy mode; fed ground-truth label images,
    no segmenter; no map here, so it runs on the IMU and the horizon) behind a Coastal-KISS stand-in:
    the default choice on a boat with both sensors."""
    cameras, labels = camera_rig()
    lidar = TruthEstimator(ARC.T_map_vehicle)
    code, daemon, rules = run_daemon(
        10.0,
        {"coastal-kiss": lidar, "visual": None},  # None: the daemon's own, as `companion run` makes it
        config_changes={"estimator": {"recover_s": 1.0}},
        gps=False,
        sources=silenced_lidar_with_cameras(10.0, labels, cameras),
        start_s=60.0,
    )
    assert (daemon.primary, daemon.fallback) == ("coastal-kiss", "visual")
    assert code == 0 and rules.violations == {}  # no EKF failsafe, no rule broken
    arrivals = np.array([s.arrival_s for s in rules.samples])
    resets = [(s.usec * 1e-6 - daemon.clock_offset_s, s.reset_counter) for s in rules.samples]
    gap = int(np.argmax(np.diff(arrivals)))
    assert len(arrivals) > 100 and np.diff(arrivals).max() < 0.3, (
        resets[gap],
        np.diff(arrivals)[gap],
    )  # no gap over 300 ms
    steps = [t for (t, r), (_, r0) in zip(resets[1:], resets) if r != r0]
    assert resets[-1][1] == 2 and len(steps) == 2  # one reset to the cameras, one back
    assert SILENT_S[0] < steps[0] <= SILENT_S[0] + 1.0  # handed over within 1 s of the last scan
    assert SILENT_S[1] + 1.0 <= steps[1] <= SILENT_S[1] + 2.0  # back after recover_s of good scans
    assert daemon.counters["estimator_handovers"] == 1 and daemon.counters["estimator_taken_back"] == 1
    assert daemon.active == "coastal-kiss" and daemon.propagator.resets == {"estimator_change": 2}
    assert lidar.initialized_at[0] >= SILENT_S[1] and daemon.counters["reinit_after_silence"] == 1  # not resumed
    cameras_sigma_m = np.sqrt(np.diag(lidar.initialized_cov)[:2])  # restarted as uncertain as the cameras' output
    assert np.all(cameras_sigma_m > 0.5), cameras_sigma_m  # (Coastal-KISS's own start prior: 0.5 m)
    assert daemon.counters["CameraFrame"] > 140  # 15 Hz, thinned to 3.75 Hz for the estimator ...
    assert daemon.stats()["estimator_compute"]["visual"]["n"] > 60  # ... with the IMU batches, in its process
    on_cameras = [(t, T) for t, T, q in daemon.output_log if steps[0] < t < steps[1] - 0.2]
    err_m = [np.linalg.norm(T[:2, 3] - ARC.T_map_vehicle(t)[:2, 3]) for t, T in on_cameras]
    assert len(err_m) > 50 and max(err_m) < 1.0, max(err_m)  # the visual estimate, from the same start


def test_demo_lidar_dropout_silences_only_the_scans_in_its_window():
    import argparse

    from companion.demo import _window, silence_lidar
    from companion.types import LidarScan

    assert _window("0.6:0.85") == (0.6, 0.85)
    for bad in ("0.8:0.6", "half", "0.2:1.5"):
        with pytest.raises(argparse.ArgumentTypeError):
            _window(bad)

    async def collect():
        return [m async for m in silence_lidar(inputs(3.0), 1.0, 2.0).measurements()]

    kept = asyncio.run(collect())
    scans = [m.t_s for m in kept if isinstance(m, LidarScan)]
    assert len(scans) == 20 and not any(1.0 <= t < 2.0 for t in scans)  # 30 scans, 10 silenced
    assert sum(not isinstance(m, LidarScan) for m in kept) == 300  # every IMU sample is kept


def test_run_refuses_an_estimator_whose_sensor_the_recording_lacks():
    from companion.daemon import sensor_problems

    no_cameras = inputs(1.0)
    visual = Config()
    visual.estimator.primary = "visual"
    assert sensor_problems(visual, no_cameras) == ["estimator.primary = 'visual': the inputs have no camera stream"]
    assert sensor_problems(Config(), no_cameras) == []  # auto: Coastal-KISS alone
    cameras_only = Inputs(measurements=lambda: None, paced=True, finite=True, lidar=False, cameras={"cam0": None})
    assert sensor_problems(Config(), cameras_only) == []  # auto: the visual estimator alone
    kiss = Config()
    kiss.estimator.primary = "coastal-kiss"
    assert sensor_problems(kiss, cameras_only) == [
        "estimator.primary = 'coastal-kiss': the inputs have no LiDAR stream"
    ]


class SlowFrames(TruthEstimator):
    """A camera-driven stand-in: 120 ms per frame, the truth at each 10th IMU sample (10 Hz)."""

    sensor = "CameraFrame"

    def __init__(self):
        super().__init__(ARC.T_map_vehicle, name="visual")
        self.frames: collections.Counter = collections.Counter()

    def add_imu(self, sample):
        self.imu_seen += 1
        return self.add_scan(sample) if self.imu_seen % 10 == 0 else []

    def add_scan(self, scan):
        self.compute_s, compute_s = 0.0, self.compute_s
        try:
            return super().add_scan(scan)
        finally:
            self.compute_s = compute_s

    def add_frame(self, frame):
        time.sleep(0.12)
        self.frames[frame.camera] += 1
        return []


def test_every_camera_of_a_synchronised_rig_gets_its_turn():
    """Three cameras' frames arrive together at 3.75 Hz; the estimator takes 120 ms a frame, so
    two of each three arrive while it is busy: they wait their turn rather than being dropped."""
    from companion.types import CameraFrame

    def measurements():
        k = 0
        for m in ARC.measurements(6.0):
            while k / 3.75 <= m.t_s:
                for cam in ("cam0", "cam1", "cam2"):
                    yield CameraFrame(k / 3.75, k / 3.75, cam, np.zeros((1, 1, 3), np.uint8), k, np.zeros((2, 2)))
                k += 1
            yield m

    sources = Inputs(
        measurements=lambda: _aiter(measurements()),
        paced=True,
        finite=True,
        lidar=False,
        cameras=dict.fromkeys(("cam0", "cam1", "cam2")),
        truth=ARC.T_map_vehicle,
        origin=HOME,
    )
    visual = SlowFrames()
    code, daemon, rules = run_daemon(6.0, {"visual": visual}, sources=sources)
    assert code == 0 and daemon.primary == "visual" and daemon.fallback == "none"  # cameras only: visual alone
    assert all(visual.frames[cam] >= 5 for cam in ("cam0", "cam1", "cam2")), visual.frames  # >= 1 / s each
    assert len(rules.samples) > 60 and rules.violations == {}  # its IMU-rate estimates reach the output
