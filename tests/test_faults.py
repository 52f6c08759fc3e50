"""Faults a boat meets, injected into the daemon: each must be survived, said once and counted, and
never turn into a hang or a position the estimator does not trust (issue #19)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import time

import numpy as np
import pytest

import companion.inputs as inputs_module
from companion.config import Config, LidarSensor
from companion.daemon import Daemon
from companion.frames import GeodeticOrigin, LocalFrame
from companion.health import SdNotify
from companion.inputs import Inputs, retrying
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules
from companion.sitl.synthetic import T_VEHICLE_IMU, Arc, TruthEstimator
from companion.types import ImuSample, LidarScan
from drivers.ouster import OusterUdpSource
from pcap_files import PACKETS_PER_SWEEP
from companion.sitl.fake_sensors import capture_packets, free_udp_ports, send_packets, with_frame_ids_from

HOME = GeodeticOrigin(21.5975, -158.104, 0.0)
ARC = Arc()


async def _aiter(it):
    for item in it:
        yield item


def _arc_inputs(duration_s: float, keep=lambda m: True) -> Inputs:
    return Inputs(
        measurements=lambda: _aiter(m for m in ARC.measurements(duration_s) if keep(m)),
        paced=True,
        finite=True,
        T_vehicle_imu=T_VEHICLE_IMU,
        origin=HOME,
    )


def _config_without_gps(endpoint: str) -> Config:
    config = Config()
    config.mavlink.endpoint = endpoint
    init = config.mavlink.initial_pose
    init.source = "config"
    init.lat_deg, init.lon_deg, _ = LocalFrame(HOME).enu_to_geodetic(ARC.T_map_vehicle(0.0)[:3, 3])
    init.heading_deg = 90.0
    return config


class _Datagrams:
    """A NOTIFY_SOCKET stand-in: collects what the daemon tells systemd, with arrival times."""

    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.setblocking(False)
        self.items: list[tuple[float, str]] = []

    def drain(self) -> list[tuple[float, str]]:
        with contextlib.suppress(BlockingIOError):
            while True:
                self.items.append((time.monotonic(), self.sock.recv(4096).decode()))
        return self.items


# ----- sources ------------------------------------------------------------------------------------


def test_a_failing_live_source_is_retried_until_it_is_back_and_said_once(monkeypatch, caplog):
    monkeypatch.setattr(inputs_module, "SOURCE_RETRY_S", (0.01, 0.04))
    attempts = {"n": 0}

    async def lidar():
        attempts["n"] += 1
        if attempts["n"] <= 6:
            raise OSError("No route to host (os-122.local)")
        for k in range(3):
            yield k

    async def take(n):
        counters, got = __import__("collections").Counter(), []
        async with contextlib.aclosing(retrying("lidar", lidar, counters)) as items:
            async for item in items:
                got.append(item)
                if len(got) == n:
                    break
        return got, counters

    with caplog.at_level(logging.DEBUG, logger="companion.daemon"):
        got, counters = asyncio.run(asyncio.wait_for(take(5), 10))
    assert got == [0, 1, 2, 0, 1]  # back after 6 failures; when it ends it is made again too
    assert counters["lidar_retries"] == 7
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 4, warnings  # down, back, ended, back: one line each, not one per attempt
    assert "No route to host" in warnings[0] and "retrying every" in warnings[0] and "back after" in warnings[1]


def test_ready_waits_for_the_lidar_and_the_watchdog_starves_without_a_position(tmp_path, caplog):
    """The IMU alone arrives (the LiDAR is unreachable): no READY=1. Then with the LiDAR but an
    estimator that never trusts itself: READY=1, WATCHDOG=1 for watchdog_no_position_s, then none."""
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    with AutopilotEmulator(rules) as emu:
        results = {}
        for case, keep in (("imu only", lambda m: isinstance(m, ImuSample)), ("untrusted", None)):
            listener = _Datagrams(str(tmp_path / f"{case[:3]}.sock"))
            config = _config_without_gps(emu.endpoint)
            config.daemon.watchdog_no_position_s = 2.0
            estimator = TruthEstimator(ARC.T_map_vehicle, lost_from_s=0.0, lost_to_s=1e9)
            daemon = Daemon(
                config,
                _arc_inputs(6.0, keep or (lambda m: True)),
                estimator_factory=lambda name, e=estimator: e,
                notifier=SdNotify(listener.sock.getsockname()),
            )
            with caplog.at_level(logging.WARNING, logger="companion.daemon"):
                asyncio.run(asyncio.wait_for(daemon.run(), 20))
            results[case] = (listener.drain(), daemon)
    datagrams, _ = results["imu only"]
    assert not any("READY=1" in d or "WATCHDOG=1" in d for _, d in datagrams)
    datagrams, daemon = results["untrusted"]
    ready_s = next(t for t, d in datagrams if "READY=1" in d)
    fed = [t - ready_s for t, d in datagrams if "WATCHDOG=1" in d]
    assert fed and max(fed) < 2.6 and len(fed) >= 3  # fed for 2 s after READY (every 0.5 s), then starved
    assert daemon.counters["watchdog_starved"] == 1
    assert sum("no longer feeding the systemd watchdog" in r.getMessage() for r in caplog.records) == 1


# ----- the estimator process ----------------------------------------------------------------------


def test_a_killed_estimator_process_is_restarted_and_reinitialised(caplog):
    """SIGKILL the estimator's process mid-run: one error line, a restart with backoff, and the new
    process is initialised again (here from the config pose: no GPS) and gets the scans."""
    config = _config_without_gps("udpout:127.0.0.1:9")
    config.estimator.coastal_kiss.mode = "kiss-icp"  # no map needed: the process is what is tested
    config.daemon.estimator_process = True
    config.daemon.status_interval_s = 60.0

    async def main():
        daemon = Daemon(config, _arc_inputs(40.0), notifier=SdNotify(""))
        run = asyncio.create_task(daemon.run())
        deadline = time.monotonic() + 60
        while not (w := daemon.workers.get("coastal-kiss")) or not w.compute_s:
            assert time.monotonic() < deadline, "the estimator never ran"
            await asyncio.sleep(0.1)
        os.kill(w._process.pid, signal.SIGKILL)
        while daemon.workers.get("coastal-kiss") in (None, w) or len(daemon.workers["coastal-kiss"].compute_s) < 3:
            assert time.monotonic() < deadline + 60, f"not restarted: {daemon.restarts}"
            await asyncio.sleep(0.1)
        daemon._stop.set()
        await run
        return daemon, w

    with caplog.at_level(logging.WARNING, logger="companion.daemon"):
        daemon, dead = asyncio.run(asyncio.wait_for(main(), 150))
    assert daemon.restarts["estimator-coastal-kiss"] == 1
    new = daemon.workers["coastal-kiss"]
    assert new is not dead and new.initialized and len(new.compute_s) >= 3  # initialize + scans
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "died (exit code -9)" in errors[0], errors
    assert any("restarted" in r.getMessage() for r in caplog.records)


def test_a_fallback_estimator_process_yields_the_cpu_to_the_primary():
    """Both estimators on a 2-core boat: the fallback's process runs FALLBACK_NICENESS nicer, so the
    primary's scans are not the ones dropped when segmentation wants the CPU."""
    from companion.workers import FALLBACK_NICENESS, ProcessEstimatorWorker

    config = Config()
    config.estimator.coastal_kiss.mode = "kiss-icp"
    worker = ProcessEstimatorWorker("coastal-kiss", config, _arc_inputs(1.0), niceness=FALLBACK_NICENESS)
    try:
        niceness = os.getpriority(os.PRIO_PROCESS, worker._process.pid)
    finally:
        worker.stop()
    assert niceness == min(19, os.getpriority(os.PRIO_PROCESS, 0) + FALLBACK_NICENESS)


def test_the_watchdog_limit_can_be_switched_off():
    config = Config()
    config.daemon.watchdog_no_position_s = None
    daemon = Daemon(config, _arc_inputs(1.0), notifier=SdNotify(""))
    daemon._ready_s = time.monotonic() - 1e6
    assert daemon.navigating(time.monotonic())


def test_stop_during_the_estimator_process_start_up_returns_within_two_seconds():
    config = _config_without_gps("udpout:127.0.0.1:9")
    config.estimator.coastal_kiss.mode = "kiss-icp"
    config.daemon.estimator_process = True

    async def main():
        stop = asyncio.Event()
        daemon = Daemon(config, _arc_inputs(30.0), notifier=SdNotify(""))
        run = asyncio.create_task(daemon.run(stop))
        await asyncio.sleep(0.3)  # the spawned process is still importing kiss-icp and gtsam
        assert not daemon.workers
        t0 = time.monotonic()
        stop.set()
        code = await asyncio.wait_for(run, 5)
        return code, time.monotonic() - t0

    code, took_s = asyncio.run(main())
    assert code == 0 and took_s < 2.0


# ----- the autopilot link -------------------------------------------------------------------------


async def _until(condition, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        await asyncio.sleep(0.02)


def _fly(rules: AutopilotRules, duration_s: float, act) -> Daemon:
    """The daemon on the arc (no GPS: origin and initial pose from the config) against the emulated
    autopilot; `act(emu, daemon)` injects the fault while it runs. Returns the finished daemon."""
    with AutopilotEmulator(rules) as emu:
        config = _config_without_gps(emu.endpoint)
        config.daemon.status_interval_s = 60.0
        daemon = Daemon(
            config,
            _arc_inputs(duration_s),
            estimator_factory=lambda name: TruthEstimator(ARC.T_map_vehicle),
            notifier=SdNotify(""),
        )

        async def main():
            run = asyncio.create_task(daemon.run())
            await act(emu, daemon)
            return await run

        assert asyncio.run(asyncio.wait_for(main(), duration_s + 30)) == 0
    return daemon


def _tracking_for(rules: AutopilotRules, n: int):
    return _until(lambda: len(rules.samples) >= n)


def test_the_autopilot_link_down_for_2_s_is_one_gap_and_the_stream_goes_on_unchanged():
    """A cable out for 2 s (scaled down from the issue's 10 s: the code path is the same, nothing in
    the daemon times out on autopilot silence): the autopilot sees one 2 s gap, then the stream as
    before: same reset_counter, time_usec on the same clock, nothing flagged."""
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    down = {}

    async def act(emu, daemon):
        await _tracking_for(rules, 40)
        down["s"] = time.monotonic()
        emu.link_down(2.0)
        await asyncio.sleep(5.0)
        daemon._stop.set()  # the mission is longer, so it cannot end while the link is down

    daemon = _fly(rules, 40.0, act)
    gaps = [g for g in rules.close_gaps() if g[1] is not None]  # not the one the mission's end opens
    assert len(gaps) == 1, gaps
    start_s, end_s = gaps[0]
    assert -0.1 < start_s - down["s"] < 0.1 and 2.0 <= end_s - down["s"] < 2.5  # back within 0.5 s (a loaded CI)
    i = next(k for k, s in enumerate(rules.samples) if s.arrival_s == end_s)
    before, after = rules.samples[i - 1], rules.samples[i]
    assert (after.usec - before.usec) * 1e-6 == pytest.approx(end_s - start_s, abs=0.06)
    assert {s.reset_counter for s in rules.samples} == {before.reset_counter}
    assert min(s.quality for s in rules.samples) > 0 and not rules.violations
    assert rules.counters["rx_while_down"] >= 10 and len(rules.samples) > 60  # 20 Hz poses lost while down
    assert not daemon.restarts and daemon.output.state.value == "tracking"


def test_a_rebooted_autopilot_gets_the_origin_and_source_set_again():
    """Power-cycled autopilot (1 s down, a new EKF without origin): the daemon notices, holds the
    poses, sends the origin again once the new EKF is up, selects the source set again and goes on."""
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    down = {}

    async def act(emu, daemon):
        await _tracking_for(rules, 40)
        down["s"] = time.monotonic()
        emu.link_down(1.0, reboot=True)
        await asyncio.sleep(7.5)
        daemon._stop.set()

    daemon = _fly(rules, 40.0, act)
    origins = [t for t, kind, by in rules.events if kind == "origin"]
    assert [by for _, kind, by in rules.events if kind == "origin"] == ["companion", "companion"]
    boot_s = next(t for t, kind, _ in rules.events if kind == "reboot")
    assert 1.0 <= boot_s - down["s"] < 1.1
    assert 0.3 <= origins[1] - boot_s < 2.0  # its EKF initialises 0.3 s after boot
    assert any(kind == "source_set" and t > boot_s for t, kind, _ in rules.events)
    assert daemon.output.counters["autopilot_restarts"] == 1
    # the silence holds the poses; back, its boot time (SYSTEM_TIME, asked for at its first message)
    # says it is a new boot before its first EKF_STATUS_REPORT (0.5 s after boot): no pose reaches it
    # before its new origin
    assert rules.counters["sample_without_origin"] == 0 and daemon.output.counters["boot_checks"] == 1
    after = [s.arrival_s for s in rules.samples if s.arrival_s > origins[1]]
    assert after and after[0] - origins[1] < 0.5 and after[-1] > boot_s + 5.0
    counters = {s.reset_counter for s in rules.samples if s.arrival_s < down["s"]}
    assert len(counters) == 1 and rules.samples[-1].reset_counter not in counters  # a new one after the boot
    assert daemon.propagator.resets["autopilot_restart"] == 1
    assert np.all(np.diff(after) < 0.3) and not rules.violations


def test_sighup_is_ignored_said_and_counted_and_the_stream_goes_on(caplog):
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    died = []
    previous = signal.signal(signal.SIGHUP, lambda *a: died.append("the daemon left SIGHUP to its default"))

    async def act(emu, daemon):
        await _tracking_for(rules, 20)
        for _ in range(2):
            os.kill(os.getpid(), signal.SIGHUP)
            await asyncio.sleep(0.5)

    try:
        with caplog.at_level(logging.WARNING, logger="companion.daemon"):
            daemon = _fly(rules, 5.0, act)
    finally:
        signal.signal(signal.SIGHUP, previous)
    assert not died and daemon.counters["sighup_ignored"] == 2
    assert sum("SIGHUP ignored" in r.getMessage() for r in caplog.records) == 2
    assert not [g for g in rules.close_gaps() if g[1] is not None] and len(rules.samples) > 60


# ----- the Ouster UDP source ----------------------------------------------------------------------


def _live_lidar(sim_recording, sweeps: int = 3):
    """(the first sweeps' packets of the simulated capture, a LidarSensor on free loopback ports)."""
    packets = capture_packets(sim_recording / "lidar.pcap", sim_recording / "lidar.json")[: sweeps * PACKETS_PER_SWEEP]
    lidar_port, imu_port = free_udp_ports()
    config = LidarSensor(
        hostname="127.0.0.1", udp_port_lidar=lidar_port, udp_port_imu=imu_port, metadata=sim_recording / "lidar.json"
    )
    return packets, config


def _take_scans(config: LidarSensor, n: int, send, **kwargs) -> tuple[OusterUdpSource, list[tuple[float, LidarScan]]]:
    """A live source on config and (time taken, scan) of its scans while `send()` runs, until n
    complete ones have come in a row."""
    source = OusterUdpSource(config, **kwargs)

    async def main():
        stream, got = source.__aiter__(), []
        sender = asyncio.ensure_future(send())
        try:
            while len(got) < n or not all(scan.complete for _, scan in got[-n:]):
                scan = await asyncio.wait_for(stream.__anext__(), 5)
                got.append((time.monotonic(), scan))
            await sender
        finally:
            source.close()
        return got

    return source, asyncio.run(main())


def test_a_rebooted_ouster_restarts_its_frame_ids_and_clock_and_scan_times_go_on(sim_recording, caplog):
    """The sensor reboots: 1.2 s of silence, then its frame ids start from 0 (they were at 30000)
    and its clock from where the first boot started. The new frames are taken (the SDK's batcher
    alone would drop them until the ids pass 30000), scan times stay on the host clock, increasing,
    with the real pause between them; each said once and counted."""
    packets, config = _live_lidar(sim_recording)

    async def send():
        await asyncio.sleep(0.3)  # the source's socket is bound
        await send_packets(
            with_frame_ids_from(packets, 30_000, config.metadata), config.udp_port_lidar, config.udp_port_imu
        )
        await asyncio.sleep(1.2)
        await send_packets(packets, config.udp_port_lidar, config.udp_port_imu)

    with caplog.at_level(logging.WARNING):
        source, got = _take_scans(config, 6, send, silence_timeout_s=0.3)
    assert len(got) == 6
    t_s = np.array([scan.t_s for _, scan in got])
    taken_s = np.array([t for t, _ in got])
    assert len(got) == 6 and np.all(np.diff(t_s) > 0)
    # a loaded machine sends slower than the sensor's clock runs, which looks like more clock restarts
    assert source.counters["sensor_restarts"] == 1 and source.counters["sensor_clock_restarts"] >= 1
    assert t_s[3] - t_s[2] > 1.2  # the reboot's pause, not the sensor clock's step back
    assert np.all((taken_s - t_s > 0) & (taken_s - t_s < 5.0))  # on the host clock, before it came
    messages = [r.getMessage() for r in caplog.records]
    assert sum("sensor clock started again" in m for m in messages) == 1
    assert sum("frame id back from 30002 to 0" in m for m in messages) == 1


def test_a_capture_repeated_with_frame_ids_and_clock_going_on_reads_as_one_stream(sim_recording, caplog):
    """bench_faults' LiDAR stand-in: the capture sent again renumbered (frame ids and column times
    moved on by its length) is one continuous stream to the source: no restart seen, 0.1 s apart."""
    packets, config = _live_lidar(sim_recording)
    again = with_frame_ids_from(packets, 3, config.metadata, shift_ns=300_000_000)

    async def send():
        await asyncio.sleep(0.3)
        await send_packets(packets + again, config.udp_port_lidar, config.udp_port_imu, pace_s=0.1 / PACKETS_PER_SWEEP)

    with caplog.at_level(logging.WARNING):
        source, got = _take_scans(config, 6, send)
    t_s = np.array([scan.t_s for _, scan in got])
    assert len(got) == 6 and all(scan.complete for _, scan in got)
    assert np.diff(t_s) == pytest.approx(0.1, abs=1e-3)
    assert source.counters["sensor_restarts"] == 0 and source.counters["sensor_clock_restarts"] == 0


def test_the_ouster_source_closed_and_reopened_on_the_same_ports_reads_again(sim_recording):
    """The daemon's retry makes a new source on the same UDP ports (the old socket closed): no
    'address in use', the new one reads the sweeps sent after it opened."""
    packets, config = _live_lidar(sim_recording)

    async def send():
        await asyncio.sleep(0.3)
        await send_packets(packets, config.udp_port_lidar, config.udp_port_imu)

    counts = []
    for _ in range(2):
        source, got = _take_scans(config, 3, send)
        counts.append((len(got), source.counters["open_errors"], source.counters["dropped_packets"]))
    assert counts == [(3, 0, 0), (3, 0, 0)]


def test_real_udp_loss_is_counted_and_the_stream_goes_on(sim_recording):
    """Packets sent faster than the source reads overflow the socket buffer (the kernel drops them):
    the lost packets are counted as dropped, the scans that come are flagged partial, none is wrong."""
    packets, config = _live_lidar(sim_recording, sweeps=6)
    burst, clean = packets[: 3 * PACKETS_PER_SWEEP], packets[3 * PACKETS_PER_SWEEP :]

    async def send():
        await asyncio.sleep(0.3)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for buf, _ in burst:  # 3 sweeps at once, 8 times what the socket buffer holds
                sock.sendto(buf, ("127.0.0.1", config.udp_port_lidar))
        await asyncio.sleep(0.2)
        await send_packets(clean, config.udp_port_lidar, config.udp_port_imu)  # then 3 at the sensor's pace

    source, got = _take_scans(config, 3, send)
    scans = [scan for _, scan in got]
    c = source.counters
    lost = len(packets) - c["lidar_packets"]
    assert lost > 20, c  # the kernel did drop
    assert c["dropped_packets"] >= lost - PACKETS_PER_SWEEP  # all but a lost sweep tail are counted
    assert c["partial_scans"] >= 1 and c["partial_scans"] == sum(not s.complete for s in scans)
    assert np.all(np.diff([s.t_s for s in scans]) > 0)


@pytest.mark.parametrize("step_s", [3600.0, -3600.0])
def test_a_host_clock_step_moves_no_scan_time(sim_recording, monkeypatch, caplog, step_s):
    """The wall clock (which the SDK stamps packets with) stepped by +-1 h mid-stream, monotonic
    unchanged: scan times stay on the monotonic clock, the step is said once and counted."""
    packets, config = _live_lidar(sim_recording, sweeps=6)
    real_time = time.time

    async def send():
        await asyncio.sleep(0.3)
        await send_packets(packets[: 3 * PACKETS_PER_SWEEP], config.udp_port_lidar, config.udp_port_imu)
        monkeypatch.setattr(time, "time", lambda: real_time() + step_s)
        await send_packets(packets[3 * PACKETS_PER_SWEEP :], config.udp_port_lidar, config.udp_port_imu)

    with caplog.at_level(logging.WARNING):
        source, got = _take_scans(config, 6, send)
    t_s = np.array([scan.t_s for _, scan in got])
    taken_s = np.array([t for t, _ in got])
    assert len(got) == 6 and np.all(np.diff(t_s) > 0.05)
    assert np.all((taken_s - t_s > 0) & (taken_s - t_s < 5.0))  # not an hour off
    assert source.counters["host_clock_steps"] > 0
    assert sum("host stamp is" in r.getMessage() for r in caplog.records) == 1
