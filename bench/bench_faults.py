"""Driver-level faults, which bench_soak.py cannot inject (its sensors are synthetic measurements):
the daemon on its real drivers, the SBG on a pseudo-terminal and the Ouster over loopback UDP,
against the emulated autopilot; the estimator's real process killed; `companion record` with a
full disk and SIGTERM. Then, per fault, what the autopilot saw and what the recording kept.

    nice -n 19 python bench/bench_faults.py   # about 4 minutes, bench/results/faults.json

Live faults (one mission, one after the other, 6 s apart; the sensor stand-ins run in their own
process; the estimator is the truth stand-in answering every scan, so what is measured is the
driver -> daemon -> autopilot path):
- none_10s: no fault, the same figures over 10 s (the baseline: a loaded machine alone gives gaps)
- imu_unplug_2s: the SBG's pty closed and its device node removed for 2 s, then a new one there
- sbg_corrupt_1s: 2 % of the sbgECom bytes replaced by random ones for 1 s
- lidar_drop_1pct / lidar_drop_10pct: 10 s with 1 % / 10 % of the UDP packets not sent
- lidar_burst_1s: no packet for 1 s
- ouster_restart: 1.2 s without packets, then frame ids and the sensor clock from the start again
The estimator process (estimator_killed): SIGKILL to the real estimator process (coastal-kiss in
kiss-icp mode on the synthetic arc's marker scans), the daemon restarts it with backoff; the
fault lasts until the new process is ready (restart_after_kill_s).
Recording (no autopilot involved: `companion record` only writes): disk_full (imu.sbg hits ENOSPC
after 40 kB) and sigterm_mid_write (SIGTERM while both streams flow).

Per live fault (bench_soak.autopilot_saw): gaps > 300 ms, reset_counter steps, the time from the
fault's end to the next trusted position, and positions sent with quality > 0 whose newest
estimate was older than mavlink.max_propagation_s (untrusted); plus when the faulty sensor's data
reached the daemon again. Per recording fault: how long the recorder took to stop, whether the
recording opens, and samples / scans the recorder had taken that the files do not give back (lost).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import multiprocessing
import os
import signal
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from bench_soak import Fault, autopilot_saw  # bench/bench_soak.py
from provenance import write_stamped  # bench/provenance.py

from ouster.sdk import core

from companion.config import Config, ImuSensor, LidarSensor, Sensors
from companion.daemon import Daemon
from companion.frames import GeodeticOrigin, LocalFrame
from companion.health import SdNotify
from companion.inputs import Inputs, live_inputs
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules
from companion.sitl.fake_sensors import (
    FailingFile,
    SerialPty,
    capture_packets,
    feed_sbg,
    free_udp_ports,
    with_frame_ids_from,
)
from companion.sitl.synthetic import T_VEHICLE_IMU, Arc, TruthEstimator
from companion.tools import record as rec
from drivers import sbgecom as s
from drivers.ouster import load_sensor_info
from drivers.recording import open_recording

ROOT = Path(__file__).resolve().parents[1]
HOME = GeodeticOrigin(21.5975, -158.104, 0.0)
ARC = Arc()
LIVE_FAULT_S = {
    "none_10s": 10.0,  # the baseline: what this machine's load alone does to the same figures
    "imu_unplug_2s": 2.0,
    "sbg_corrupt_1s": 1.0,
    "lidar_drop_1pct": 10.0,
    "lidar_drop_10pct": 10.0,
    "lidar_burst_1s": 1.0,
    "ouster_restart": 1.2,
}
DROP_P = {"lidar_drop_1pct": 0.01, "lidar_drop_10pct": 0.10, "lidar_burst_1s": 1.0, "ouster_restart": 1.0}
SENSOR_OF = {"imu_unplug_2s": "ImuSample", "sbg_corrupt_1s": "ImuSample"}  # the rest: LidarScan
SETTLE_S = 6.0
SWEEP_S = 0.1


def arc_imu_logs(i: int) -> list:
    """Sample i of a SYNTHETIC 200 Hz IMU_SHORT stream reading the arc's specific force and rate."""
    a_flu = np.array([0.0, ARC.speed_mps * ARC.yaw_rate_radps, 9.80665])
    R = T_VEHICLE_IMU[:3, :3].T
    accel, gyro = R @ a_flu, R @ np.array([0.0, 0.0, ARC.yaw_rate_radps])
    return [s.ImuShort((1_000_000 + 5000 * i) % (1 << 32), 0x3FF, tuple(accel), tuple(gyro), 21.5)]


class LiveSensors:
    """The SBG on a pty (arc_imu_logs at 200 Hz) and the Ouster on loopback UDP (the simulator's
    sweeps looped at 10 Hz, frame ids and column times going on), with a fault switch each."""

    def __init__(self, folder: Path, capture: Path, seed: int):
        self.pty = SerialPty(folder / "ttySBG")
        self.metadata = capture / "lidar.json"
        self.packets = capture_packets(capture / "lidar.pcap", self.metadata)
        pf = core.PacketFormat.from_info(load_sensor_info(self.metadata))
        self.per_sweep = load_sensor_info(self.metadata).format.columns_per_frame // pf.columns_per_packet
        self.sweeps = sum(is_lidar for _, is_lidar in self.packets) // self.per_sweep
        self.lidar_port, self.imu_port = free_udp_ports()
        self.fault: str | None = None
        self.rng = np.random.default_rng(seed)
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self._feeder = threading.Thread(target=self._feed, name="sbg-feeder", daemon=True)

    def sensors(self) -> Sensors:
        lidar = LidarSensor(
            hostname="127.0.0.1", udp_port_lidar=self.lidar_port, udp_port_imu=self.imu_port, metadata=self.metadata
        )
        return Sensors(lidar=lidar, imu=ImuSensor(port=self.pty.port), cameras=[])

    def start(self) -> None:
        self._feeder.start()

    def close(self) -> None:
        self.stop.set()
        self._feeder.join(timeout=2.0)
        with self._lock:
            if self.fault != "imu_unplug_2s":
                self.pty.unplug()

    def set_fault(self, kind: str | None) -> None:
        with self._lock:
            if kind == "imu_unplug_2s":
                self.pty.unplug()
            elif self.fault == "imu_unplug_2s":
                self.pty.plug()
            self.fault = kind

    def _feed(self) -> None:
        feed_sbg(self.pty, 10**7, self.stop, write=self._write, logs=arc_imu_logs)

    def _write(self, data: bytes) -> None:
        with self._lock:
            if self.fault == "imu_unplug_2s":
                return  # nothing to write to
            if self.fault == "sbg_corrupt_1s":
                buf = np.frombuffer(data, np.uint8).copy()
                hit = self.rng.random(buf.size) < 0.02
                buf[hit] = self.rng.integers(0, 256, int(hit.sum()))
                data = buf.tobytes()
            self.pty.write(data)

    def _loop_packets(self, k: int) -> list[tuple[bytes, bool]]:
        """The capture's k-th repetition: frame ids and column times go on from the one before."""
        return with_frame_ids_from(self.packets, k * self.sweeps, self.metadata, int(k * self.sweeps * SWEEP_S * 1e9))

    async def send_lidar(self) -> None:
        """Sweeps at 10 Hz on the host clock until stop, packets dropped as the fault says; after
        ouster_restart, frame ids and the sensor clock start from the capture's again (a new boot)."""
        loop_k, packets, next_s = 0, self.packets, time.monotonic()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            while not self.stop.is_set():
                upcoming = asyncio.ensure_future(asyncio.to_thread(self._loop_packets, loop_k + 1))
                for k in range(self.sweeps):
                    restarting = self.fault == "ouster_restart"
                    for j in range(8):  # an eighth every 12.5 ms (the socket buffer holds about 25)
                        step = self.per_sweep // 8
                        for buf, _ in packets[self.per_sweep * k + step * j : self.per_sweep * k + step * (j + 1)]:
                            if self.rng.random() >= DROP_P.get(self.fault, 0.0):
                                sock.sendto(buf, ("127.0.0.1", self.lidar_port))
                        await asyncio.sleep(max(0.0, next_s + (j + 1) * SWEEP_S / 8 - time.monotonic()))
                    next_s += SWEEP_S
                    if (restarting and self.fault != "ouster_restart") or self.stop.is_set():
                        break
                packets, loop_k = await upcoming, loop_k + 1
                if restarting and self.fault != "ouster_restart":
                    packets, loop_k = self.packets, 0


def _sensors_main(conn, folder: Path, capture: Path, seed: int) -> None:
    """The spawned sensor stand-ins: LiveSensors, told its faults over conn until "stop"."""
    sensors = LiveSensors(folder, capture, seed)
    conn.send(sensors.sensors())
    sensors.start()

    def listen() -> None:
        while (cmd := conn.recv()) != "stop":
            sensors.set_fault(cmd)
        sensors.stop.set()

    threading.Thread(target=listen, name="faults", daemon=True).start()
    asyncio.run(sensors.send_lidar())
    sensors.close()
    conn.send("closed")


class SensorProcess:
    """LiveSensors in their own (spawned) process: real sensors are other devices, which the
    daemon's load (its event loop, its GIL) does not slow down."""

    def __init__(self, folder: Path, capture: Path, seed: int):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_sensors_main, args=(child, folder, capture, seed), daemon=True)
        self._process.start()
        self.config: Sensors = self._conn.recv()

    def set_fault(self, kind: str | None) -> None:
        self._conn.send(kind)

    def close(self) -> None:
        self._conn.send("stop")
        self._conn.recv()
        self._process.join(timeout=5.0)


def _config(endpoint: str, sensors: Sensors | None = None) -> Config:
    """The daemon's config: no GPS, the origin and the initial pose (the arc's start) from it."""
    config = Config() if sensors is None else Config(sensors=sensors)
    config.mavlink.endpoint = endpoint
    config.origin.lat_deg, config.origin.lon_deg, config.origin.alt_m = HOME.lat_deg, HOME.lon_deg, HOME.alt_m
    config.daemon.status_interval_s = 60.0
    init = config.mavlink.initial_pose
    init.source = "config"
    init.lat_deg, init.lon_deg, _ = LocalFrame(HOME).enu_to_geodetic(ARC.T_map_vehicle(0.0)[:3, 3])
    init.heading_deg = 90.0
    return config


def _autopilot_arrays(rules: AutopilotRules) -> dict:
    return {
        "sent_t": np.array([x.usec * 1e-6 for x in rules.samples]),
        "arrival_t": np.array([x.arrival_s for x in rules.samples]),
        "quality": np.array([x.quality for x in rules.samples]),
        "reset_counter": np.array([x.reset_counter for x in rules.samples]),
        "gaps": rules.close_gaps(),
    }


def _saw(f: Fault, ap: dict) -> dict:
    """bench_soak.autopilot_saw, strict JSON: a gap still open at the end (inf) is None."""
    seen = autopilot_saw(f, ap["sent_t"], ap["arrival_t"], ap["quality"], ap["reset_counter"], ap["gaps"])
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in seen.items()}


def _record_sent(daemon: Daemon) -> list:
    """(monotonic time, age of its estimate [s], quality) of every pose message the daemon sends."""
    sent, record = [], daemon._record_write

    def record_write(write_s: float) -> None:
        if (last := daemon.output.last_sent) is not None:
            pose, offset_s = last["pose"], daemon.clock_offset_s or 0.0
            sent.append((pose.t_s + offset_s, pose.t_s - pose.anchor_t_s, last["quality"]))
        record(write_s)

    daemon._record_write = record_write  # type: ignore[method-assign]
    return sent


def _untrusted(daemon: Daemon, sent: list, f: Fault) -> int:
    """Poses in the fault's span sent with quality > 0 on an estimate older than max_propagation_s."""
    max_age_s = daemon.config.mavlink.max_propagation_s
    return sum(1 for t, age, q in sent if f.start_s - 0.5 <= t <= f.end_s + 3.0 and q > 0 and age > max_age_s)


def _back_after(samples: list, kind: str, end_s: float) -> float | None:
    """Seconds from end_s to the first sample of `kind` the daemon took after it."""
    before = next((n for t, n in reversed(samples) if t <= end_s), None)
    later = [t for t, n in samples if t > end_s and before is not None and n[kind] > before[kind]]
    return later[0] - end_s if later else None


def _gaps_between_faults(faults: list[Fault], ap: dict) -> dict:
    """The output gaps over 300 ms that no fault's span holds (not the one the mission's end opens):
    what the machine's load alone did."""
    spans = [(f.start_s - 0.5, f.end_s + 3.0) for f in faults]
    out = [b - a for a, b in ap["gaps"] if b is not None and not any(lo <= a <= hi for lo, hi in spans)]
    return {"gaps_over_300ms": len(out), "total_s": float(sum(out)), "longest_s": float(max(out, default=0.0))}


async def live_mission(capture: Path, folder: Path, seed: int) -> tuple[list[dict], dict]:
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    sensors = SensorProcess(folder, capture, seed)
    faults: list[Fault] = []
    counts: list = []  # (monotonic, the daemon's measurement counters)
    with AutopilotEmulator(rules) as emu:
        config = _config(emu.endpoint, sensors.config)
        t0 = time.monotonic()
        daemon = Daemon(
            config,
            live_inputs(config),
            estimator_factory=lambda name: TruthEstimator(lambda t: ARC.T_map_vehicle(max(t - t0, 0.0))),
            notifier=SdNotify(""),
        )
        sent = _record_sent(daemon)
        run = asyncio.ensure_future(daemon.run())

        async def watch():
            while True:
                counts.append((time.monotonic(), dict(daemon.counters)))
                await asyncio.sleep(0.02)

        watcher = asyncio.ensure_future(watch())
        try:
            await _until(lambda: len(rules.samples) >= 40, 300.0)
            for kind, duration_s in LIVE_FAULT_S.items():
                await asyncio.sleep(SETTLE_S)
                start_s = time.monotonic()
                sensors.set_fault(kind)
                await asyncio.sleep(duration_s)
                sensors.set_fault(None)
                faults.append(Fault(kind, start_s, time.monotonic()))
            await asyncio.sleep(SETTLE_S)
        finally:
            daemon._stop.set()
            await run
            watcher.cancel()
            sensors.close()
        ap = _autopilot_arrays(rules)
    rows = []
    for f in faults:
        rows.append(
            {
                "fault": f.kind,
                **_saw(f, ap),
                "untrusted_positions_sent": _untrusted(daemon, sent, f),
                "sensor_back_after_end_s": _back_after(counts, SENSOR_OF.get(f.kind, "LidarScan"), f.end_s),
                "violations": dict(rules.violations),
            }
        )
    mission = {
        "duration_s": float(ap["arrival_t"][-1] - ap["arrival_t"][0]) if ap["arrival_t"].size else 0.0,
        "between_faults": _gaps_between_faults(faults, ap),
        "sources": dict(daemon.inputs.counters),
        "restarts": dict(daemon.restarts),
    }
    return rows, mission


async def _until(condition, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not reached")
        await asyncio.sleep(0.05)


async def _aiter(it):
    for item in it:
        yield item


async def estimator_killed(wait_s: float = 90.0) -> dict:
    """SIGKILL the estimator's process once the autopilot tracks; run until trusted positions have
    come again for 3 s (or wait_s). The fault lasts until the restarted process is ready."""
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    with AutopilotEmulator(rules) as emu:
        config = _config(emu.endpoint)
        config.estimator.coastal_kiss.mode = "kiss-icp"  # no map: the process is what is tested
        config.daemon.estimator_process = True
        inputs = Inputs(
            measurements=lambda: _aiter(ARC.measurements(400.0)),
            paced=True,
            finite=True,
            T_vehicle_imu=T_VEHICLE_IMU,
            origin=HOME,
        )
        daemon = Daemon(config, inputs, notifier=SdNotify(""))
        sent = _record_sent(daemon)
        run = asyncio.ensure_future(daemon.run())
        try:
            await _until(lambda: len(rules.samples) >= 40, 180.0)
            dead, killed_s = daemon.workers["coastal-kiss"], time.monotonic()
            os.kill(dead._process.pid, signal.SIGKILL)
            await _until(lambda: daemon.workers.get("coastal-kiss") not in (None, dead), wait_s)
            restarted_s = time.monotonic()

            def back_for_3_s() -> bool:
                after = [x.arrival_s for x in rules.samples if x.arrival_s > killed_s + 1.5 and x.quality > 0]
                return bool(after) and after[-1] - after[0] >= 3.0

            await _until(back_for_3_s, wait_s)
        finally:
            daemon._stop.set()
            await run
        ap = _autopilot_arrays(rules)
    f = Fault("estimator_killed", killed_s, restarted_s)  # until the new process is ready
    return {
        "fault": f.kind,
        **_saw(f, ap),
        "untrusted_positions_sent": _untrusted(daemon, sent, f),
        "sensor_back_after_end_s": None,
        "violations": dict(rules.violations),
        "restarts": dict(daemon.restarts),
        "restart_after_kill_s": restarted_s - killed_s,  # backoff 1 s + the new process's start-up
    }


async def recording_fault(kind: str, capture: Path, folder: Path, seed: int) -> dict:
    """`companion record` of both live streams; disk_full: imu.sbg fills after 40 kB; sigterm_mid_write:
    SIGTERM 4 s in. Returns when the recorder stopped, and what the recording gives back."""
    sensors = SensorProcess(folder, capture, seed)
    out = folder / f"rec-{kind}"
    files: list[FailingFile] = []
    real_open = rec.open_output

    def full_disk(path: Path) -> FailingFile:
        files.append(FailingFile(path, 40_000))
        return files[-1]

    if kind == "disk_full":
        rec.open_output = full_disk
    config = Config(sensors=sensors.config)
    recorder = rec.Recorder(config, out, sbg_options={"reconnect_s": 0.02}, lidar_options={"silence_timeout_s": 0.3})
    try:
        task = asyncio.ensure_future(recorder.run(duration_s=30.0))
        fault_s, taken = None, {}
        if kind == "sigterm_mid_write":
            await asyncio.sleep(4.0)
            taken = {k: recorder.spans[k].n for k in ("imu", "lidar")}
            fault_s = time.monotonic()
            os.kill(os.getpid(), signal.SIGTERM)
        result = await task
        stopped_s = time.monotonic()
    finally:
        rec.open_output = real_open
        sensors.close()
    if kind == "disk_full":
        fault_s = files[0].full_s
        taken = {k: recorder.spans[k].n for k in ("imu", "lidar")}
    recording = open_recording(out)
    imu = sum(1 for _ in recording.imu_samples())
    scans = list(recording.lidar_scans())
    return {
        "fault": kind,
        "stop_reason": result.stop_reason,
        "stopped_after_fault_s": stopped_s - fault_s if fault_s is not None else None,
        "recording_opens": True,
        "imu_samples_taken": taken["imu"],
        "imu_samples_read_back": imu,
        "imu_lost": max(0, taken["imu"] - imu),
        "lidar_scans_taken": taken["lidar"],
        "lidar_scans_read_back": len(scans),
        "lidar_complete_read_back": sum(sc.complete for sc in scans),
        "lidar_lost": max(0, taken["lidar"] - len(scans)),
    }


def _simulated_capture(folder: Path) -> Path:
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    out = folder / "sim"
    config = load_sim_config("kaneohe-short", duration_s=2.0, cameras=False)
    lidar = config.lidar.model_copy(update={"columns": 512})  # 512 x 10 (half the CPU of 1024 x 10)
    imu = config.imu.model_copy(update={"rate_hz": 100.0})  # unused: the bench writes its own SBG bytes
    write_recording(config.model_copy(update={"lidar": lidar, "imu": imu}), out)
    return out


async def run_all(seed: int) -> dict:
    load = os.getloadavg()[0]  # of the machine (2 cores here, shared): timing figures depend on it
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
        folder = Path(tmp)
        capture = await asyncio.to_thread(_simulated_capture, folder)
        live, mission = await live_mission(capture, folder, seed)
        killed = await estimator_killed()
        recording = [await recording_fault(k, capture, folder, seed) for k in ("disk_full", "sigterm_mid_write")]
    return {
        "live": live + [killed],
        "live_mission": mission,
        "recording": recording,
        "load_average_1min_at_start": load,
        "load_average_1min_at_end": os.getloadavg()[0],
    }


def _fmt(x, spec: str = ".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def print_table(result: dict) -> None:
    print(
        f"{'fault':18s} {'gaps>300ms':>10s} {'longest [s]':>11s} {'resets':>6s} {'recovered [s]':>13s} "
        f"{'sensor back [s]':>15s} untrusted"
    )
    for r in result["live"]:
        print(
            f"{r['fault']:18s} {r['gaps_over_300ms']:10d} {_fmt(r['longest_gap_s']):>11s} "
            f"{r['reset_counter_steps']:6d} "
            f"{_fmt(r['recovered_after_end_s']):>13s} {_fmt(r['sensor_back_after_end_s']):>15s} "
            f"{r['untrusted_positions_sent']}"
        )
    for r in result["recording"]:
        print(
            f"{r['fault']:18s} stop: {r['stop_reason']} after {_fmt(r['stopped_after_fault_s'])} s; IMU taken "
            f"{r['imu_samples_taken']} read back {r['imu_samples_read_back']} (lost {r['imu_lost']}); scans taken "
            f"{r['lidar_scans_taken']} read back {r['lidar_scans_read_back']} (lost {r['lidar_lost']})"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "faults.json")
    args = parser.parse_args(argv)
    result = asyncio.run(run_all(args.seed))
    print_table(result)
    write_stamped(args.out, {"seed": args.seed, **result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
