"""CPU share of the live drivers and of `companion record` at the real sensor rates.

    python bench/bench_drivers.py [--seconds 8] [--out bench/results/drivers.json]

Each case runs for --seconds in this process while a separate feeder process plays the sensor:
- Ouster: the packets of an OS1-128 1024x10 capture sent to 127.0.0.1 at the sensor's rate (10
  sweeps/s, the capture's sweeps looped): the real low-bandwidth capture in ../shared/data/ouster
  (RNG15_RFL8_NIR8, 64 packets of 12.6 kB a sweep) and a SYNTHETIC full-profile stream
  (RNG19_RFL8_SIG16_NIR16, 64 packets of 24.8 kB a sweep, written by drivers.ouster's ScanWriter).
- SBG: a pty fed with SYNTHETIC sbgECom (IMU_SHORT 200 Hz, EKF_EULER 50 Hz, MAG 10 Hz) in 10 ms chunks.
Cases: the bare source (drivers.ouster.OusterUdpSource / drivers.sbg.SbgSerialSource, measurements
consumed and dropped) and the recorder (companion.tools.record.Recorder with only that sensor on).
CPU share = process CPU time (all threads) / wall time, in % of one core. The machine is shared:
the load average is recorded with the results.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import tty
from provenance import stamped  # bench/provenance.py
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.config import Config, ImuSensor, LidarSensor, Sensors  # noqa: E402
from companion.sitl.fake_sensors import free_udp_ports  # noqa: E402
from companion.tools.record import Recorder  # noqa: E402
from drivers import sbgecom as s  # noqa: E402
from drivers.ouster import OusterUdpSource, ScanWriter, simulated_sensor_info, write_metadata  # noqa: E402
from drivers.sbg import SbgSerialSource  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "ouster"
REAL = (SHARED / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap", SHARED / "OS-1-128_v2.3.0_1024x10.json")


# ----- feeders (run as subprocesses) --------------------------------------------------------------


def feed_udp(pcap_path: str, meta_path: str, lidar_port: int, imu_port: int, seconds: float) -> None:
    """Send the capture at 10 sweeps/s, looped; each loop moves frame ids and column times on."""
    from ouster.sdk import core, pcap

    info = core.SensorInfo(Path(meta_path).read_text())
    fmt = core.PacketFormat.from_info(info)
    crc = core.Version.from_string(info.fw_rev).major >= 3
    packets = [
        (bytes(p.buf), isinstance(p, core.LidarPacket)) for _, p in pcap.PcapPacketSource(pcap_path, meta=[meta_path])
    ]
    sweeps = sum(is_lidar for _, is_lidar in packets) * fmt.columns_per_packet // info.w
    period_s = sweeps * 0.1 / len(packets)

    def moved(buf: bytes, loop: int) -> np.ndarray:
        packet = core.LidarPacket(fmt)
        packet.buf[:] = np.frombuffer(buf, np.uint8)
        fmt.set_frame_id(packet, (fmt.frame_id(packet.buf) + loop * sweeps) % (fmt.max_frame_id + 1))
        for j, t_ns in enumerate(fmt.packet_header(core.ColHeader.TIMESTAMP, packet.buf)):
            fmt.set_col_timestamp(packet, j, int(t_ns) + loop * sweeps * 100_000_000)
        if crc:
            packet.buf[-8:] = np.frombuffer(packet.calculate_crc().to_bytes(8, "little"), np.uint8)
        return packet.buf

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < seconds:
            loop, (buf, is_lidar) = divmod(k, len(packets))[0], packets[k % len(packets)]
            data = moved(buf, loop) if is_lidar else buf
            delay = start + k * period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sock.sendto(data, ("127.0.0.1", lidar_port if is_lidar else imu_port))
            k += 1


def sbg_second(i0: int) -> list[bytes]:
    """100 chunks of 10 ms: IMU_SHORT 200 Hz, EKF_EULER 50 Hz, MAG 10 Hz (SYNTHETIC)."""
    chunks = []
    for c in range(100):
        logs = []
        for i in range(i0 + 2 * c, i0 + 2 * c + 2):
            t_us = (5000 * i) % (1 << 32)
            logs.append(s.ImuShort(t_us, 0x3FF, (0.1, -9.81, 0.2), (0.001, -0.002, 0.003), 21.5))
            if i % 4 == 0:
                logs.append(s.EkfEuler(t_us, (0.01, -0.02, 0.5), (0.001, 0.001, 0.01), 0x4))
            if i % 20 == 0:
                logs.append(s.Mag(t_us, 0x1, (0.3, 0.1, 0.9), (0.1, -9.81, 0.2)))
        chunks.append(b"".join(s.encode_log(e) for e in logs))
    return chunks


def feed_sbg(seconds: float) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)  # a reader that stops must not block the feeder
    print(os.ttyname(slave), flush=True)
    sys.stdin.readline()  # the measured process has opened the port
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        if k % 100 == 0:
            chunks = sbg_second(2 * k)  # device time runs on (the encoder's cost stays in this process)
        delay = start + k * 0.01 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        try:
            os.write(master, chunks[k % 100])
        except BlockingIOError:
            pass
        k += 1


# ----- measured cases -----------------------------------------------------------------------------


def _run_fed(main, feeder: subprocess.Popen, counts: dict) -> dict:
    """asyncio.run(main()) while the feeder process plays the sensor; stop it whatever happens."""
    try:
        result = asyncio.run(main())
    finally:
        feeder.terminate()
        feeder.wait()
    result["counters"] = {k: int(v) for k, v in counts.items()}
    return result


async def _measure(consume, seconds: float, count) -> dict:
    """Run consume(); once count() grows (data flows), the CPU share of this process and the
    rate of count() over `seconds`."""
    task = asyncio.ensure_future(consume())
    for _ in range(6000):  # the feeder process takes a while to start on a loaded machine
        if count():
            break
        await asyncio.sleep(0.01)
    await asyncio.sleep(0.5)
    n0, cpu0, wall0 = count(), time.process_time(), time.monotonic()
    await asyncio.sleep(seconds)
    n, cpu, wall = count() - n0, time.process_time() - cpu0, time.monotonic() - wall0
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    return {"cpu_percent_of_one_core": 100.0 * cpu / wall, "wall_s": wall, "rate_per_s": n / wall}


def run_lidar_case(capture: tuple[Path, Path], record_dir: Path | None, seconds: float) -> dict:
    lidar_port, imu_port = free_udp_ports()
    config = LidarSensor(hostname="127.0.0.1", udp_port_lidar=lidar_port, udp_port_imu=imu_port, metadata=capture[1])
    feeder = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--feed-udp",
            str(capture[0]),
            str(capture[1]),
            str(lidar_port),
            str(imu_port),
            str(seconds + 60),
        ]
    )
    counts: dict = {}

    async def main():
        if record_dir is None:
            source = OusterUdpSource(config)

            async def consume():
                try:
                    async for _ in source:
                        pass
                finally:
                    source.close()

            result = await _measure(consume, seconds, lambda: source.counters["scans"])
            counts.update(source.counters)
            return result
        recorder = Recorder(Config(sensors=Sensors(lidar=config, imu=ImuSensor(enabled=False), cameras=[])), record_dir)
        result = await _measure(recorder.run, seconds, lambda: recorder.spans["lidar"].n)
        counts.update(recorder.lidar.counters)
        counts["pcap_bytes"] = recorder.lidar.writer.counters["bytes"]
        result["skew"] = recorder.skew.summary()
        return result

    return _run_fed(main, feeder, counts)


def run_sbg_case(record_dir: Path | None, seconds: float) -> dict:
    feeder = subprocess.Popen(
        [sys.executable, __file__, "--feed-sbg", str(seconds + 60)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    port = feeder.stdout.readline().strip()
    config = ImuSensor(port=port)
    counts: dict = {}

    async def main():
        if record_dir is None:
            source = SbgSerialSource(config)

            async def consume():
                async for _ in source:
                    pass

            opened = lambda: source.counters["opens"]  # noqa: E731
            logs = lambda: source.counters["logs"]  # noqa: E731
        else:
            recorder = Recorder(
                Config(sensors=Sensors(lidar=LidarSensor(enabled=False), imu=config, cameras=[])), record_dir
            )
            consume = recorder.run
            opened = lambda: recorder.imu is not None and recorder.imu.counters["opens"]  # noqa: E731
            logs = lambda: recorder.imu.counters["logs"] if recorder.imu is not None else 0  # noqa: E731

        async def start():
            while not opened():
                await asyncio.sleep(0.01)
            feeder.stdin.write("go\n")
            feeder.stdin.flush()

        starter = asyncio.ensure_future(start())
        result = await _measure(consume, seconds, logs)
        await starter
        counts.update((source if record_dir is None else recorder.imu).counters)
        if record_dir is not None:
            result["skew"] = recorder.skew.summary()
        return result

    return _run_fed(main, feeder, counts)


def synthetic_full_profile(directory: Path, sweeps: int = 10) -> tuple[Path, Path]:
    info = simulated_sensor_info()
    rng = np.random.default_rng(0)
    path = directory / "full.pcap"
    with ScanWriter(path, info) as writer:
        for k in range(sweeps):
            range_m = np.where(rng.random((info.h, info.w)) < 0.15, rng.uniform(30, 90, (info.h, info.w)), 0.0)
            column_t_ns = (k * 0.1 + np.arange(info.w) * 0.1 / info.w) * 1e9 + 1e12
            writer.write(range_m, column_t_ns.astype(np.int64), np.full((info.h, info.w), 40))
    write_metadata(info, directory / "full.json")
    return path, directory / "full.json"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "drivers.json"))
    parser.add_argument("--feed-udp", nargs=5, help=argparse.SUPPRESS)
    parser.add_argument("--feed-sbg", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.feed_udp:
        pcap_path, meta_path, lidar_port, imu_port, seconds = args.feed_udp
        feed_udp(pcap_path, meta_path, int(lidar_port), int(imu_port), float(seconds))
        return 0
    if args.feed_sbg:
        feed_sbg(args.feed_sbg)
        return 0
    results: dict = {
        "seconds_per_case": args.seconds,
        "load_average_1min_at_start": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "cases": {},
    }  # rate_per_s: scans or sbgECom logs per second
    print(f"load average {results['load_average_1min_at_start']:.1f} on {results['cpus']} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        full = synthetic_full_profile(tmp)
        cases = {
            "ouster_udp_os1_128_lowband_real": lambda: run_lidar_case(REAL, None, args.seconds),
            "record_ouster_os1_128_lowband_real": lambda: run_lidar_case(REAL, tmp / "rec_lb", args.seconds),
            "ouster_udp_os1_128_rng19_synthetic": lambda: run_lidar_case(full, None, args.seconds),
            "record_ouster_os1_128_rng19_synthetic": lambda: run_lidar_case(full, tmp / "rec_full", args.seconds),
            "sbg_serial_200hz_mix": lambda: run_sbg_case(None, args.seconds),
            "record_sbg_200hz_mix": lambda: run_sbg_case(tmp / "rec_sbg", args.seconds),
        }
        print(f"{'case':42s} {'CPU % of a core':>16s} {'rate /s':>9s}")
        for name, case in cases.items():
            result = case()
            results["cases"][name] = result
            print(f"{name:42s} {result['cpu_percent_of_one_core']:16.1f} {result['rate_per_s']:9.1f}")
    results["load_average_1min_at_end"] = os.getloadavg()[0]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(stamped(results), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
