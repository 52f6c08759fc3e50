"""Ouster I/O benchmark: bytes per scan (pcap vs OSF), read speed, and packet-to-scan latency in replay.

    python bench/bench_ouster_io.py [--scans 30] [--out bench/results/ouster_io.json]

The size test uses a SYNTHETIC coastal-like OS1-128 1024x10 scan (written by drivers.ouster's
ScanWriter): about 15 % of pixels return (a shore band at 30-90 m, smooth along azimuth with 3 cm
noise, plus sparse wake returns near the boat), the rest is water (no return). Read speed is measured
on those files and on the real OS-1-128 capture in ../shared/data/ouster. Latency is the time from
handing the packet that completes a frame to the FrameAssembler until the LidarScan (destaggered
range, xyz, times) is ready, on one core of this machine.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import time
from provenance import stamped  # bench/provenance.py
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ouster.sdk import core, pcap

from drivers.ouster import (
    FrameAssembler,
    ScanConverter,
    ScanReader,
    ScanWriter,
    simulated_sensor_info,
    write_metadata,
)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "ouster"
REAL = (SHARED / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap", SHARED / "OS-1-128_v2.3.0_1024x10.json")


def coastal_scan(info, rng, k):
    """SYNTHETIC destaggered range [m] and reflectivity with about 15 % returns."""
    h, w = info.h, info.w
    azimuth = np.linspace(0, 2 * np.pi, w, endpoint=False)
    shore_m = 60 + 30 * np.sin(azimuth + 0.01 * k) + 5 * np.sin(7 * azimuth)
    facing_shore = np.cos(azimuth - np.pi) > -0.2  # a bit over half the horizon
    rows = np.arange(h)[:, None]
    horizon_row = 64
    band = (rows >= horizon_row - 26) & (rows <= horizon_row + 4) & facing_shore[None, :]
    range_m = np.where(band, shore_m[None, :] + rng.normal(0, 0.03, (h, w)), 0.0)
    wake = (rng.random((h, w)) < 0.01) & (rows > 100)
    range_m = np.where(wake, rng.uniform(2, 10, (h, w)), range_m).astype(np.float32)
    refl = np.where(range_m > 0, 40 + 20 * np.sin(3 * azimuth)[None, :] + rng.normal(0, 3, (h, w)), 0)
    return range_m, np.clip(refl, 0, 255).astype(np.uint8)


def write_files(directory: Path, n: int) -> dict:
    rng = np.random.default_rng(0)
    info_full = simulated_sensor_info()
    info_lb = simulated_sensor_info(profile="RNG15_RFL8_NIR8")
    scans = [coastal_scan(info_full, rng, k) for k in range(n)]
    t0_ns = 1_700_000_000_000_000_000
    files = {}
    for label, info, fmt in (
        ("pcap RNG19_RFL8_SIG16_NIR16", info_full, "pcap"),
        ("pcap RNG15_RFL8_NIR8 (low bandwidth)", info_lb, "pcap"),
        ("osf RANGE+REFLECTIVITY", info_full, "osf"),
    ):
        path = directory / f"{label.split()[0]}_{label.split()[1]}.{fmt}"
        start = time.perf_counter()
        with ScanWriter(path, info, fmt) as writer:
            for k, (range_m, refl) in enumerate(scans):
                writer.write(range_m, t0_ns + k * 100_000_000 + np.arange(info.w) * 97_656, refl)
        write_seconds = time.perf_counter() - start
        write_metadata(info, path.with_suffix(".json"))
        files[label] = {"path": path, "bytes_per_scan": path.stat().st_size / n, "write_scans_per_s": n / write_seconds}
    returns = np.mean([np.mean(r > 0) for r, _ in scans])
    return {"files": files, "return_fraction": float(returns)}


def read_speed(path: Path, metadata: Path | None = None, repeat: int = 1) -> float:
    start = time.perf_counter()
    n = 0
    for _ in range(repeat):
        n += sum(1 for _ in ScanReader(path, metadata))
    return n / (time.perf_counter() - start)


def replay_latency(path: Path, metadata: Path, repeat: int = 5) -> dict:
    """Per scan: time from the completing packet into the assembler to the LidarScan being ready."""
    source = pcap.PcapPacketSource(str(path), meta=[str(metadata)])
    info = source.sensor_info[0]
    packets = [p for _, p in source if isinstance(p, core.LidarPacket)]
    latencies, per_packet = [], []
    for _ in range(repeat):
        counters: collections.Counter = collections.Counter()
        assembler, converter = FrameAssembler(info, counters), ScanConverter(info, counters)
        for packet in packets:
            start = time.perf_counter()
            frame = assembler.add(packet)
            if frame is not None:
                converter.convert(frame)
                latencies.append(time.perf_counter() - start)
            else:
                per_packet.append(time.perf_counter() - start)
    return {
        "scans": len(latencies),
        "latency_ms_median": 1e3 * float(np.median(latencies)),
        "latency_ms_p95": 1e3 * float(np.percentile(latencies, 95)),
        "latency_ms_max": 1e3 * float(np.max(latencies)),
        "batch_us_per_packet_median": 1e6 * float(np.median(per_packet)),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=30)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "ouster_io.json"))
    args = parser.parse_args()
    results: dict = {
        "synthetic_scans": args.scans,
        "load_average_1min_at_start": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }
    print(
        f"load average {results['load_average_1min_at_start']:.1f} on {results['cpus']} CPUs "
        "(a loaded machine inflates the times)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        written = write_files(Path(tmp), args.scans)
        results["return_fraction"] = written["return_fraction"]
        print(f"SYNTHETIC coastal OS1-128 1024x10 scans, {100 * written['return_fraction']:.1f} % returns")
        print(f"{'format':<38} {'bytes/scan':>12} {'MB/s @10Hz':>11} {'write scans/s':>14} {'read scans/s':>13}")
        for label, f in written["files"].items():
            f["read_scans_per_s"] = read_speed(f["path"])
            f.pop("path")
            print(
                f"{label:<38} {f['bytes_per_scan']:>12.0f} {f['bytes_per_scan'] * 10 / 1e6:>11.2f} "
                f"{f['write_scans_per_s']:>14.1f} {f['read_scans_per_s']:>13.1f}"
            )
        results["formats"] = written["files"]
        sim_pcap = Path(tmp) / "pcap_RNG19_RFL8_SIG16_NIR16.pcap"
        results["replay_sim_pcap"] = replay_latency(sim_pcap, sim_pcap.with_suffix(".json"))
    if REAL[0].is_file():
        results["real_os1_128_read_scans_per_s"] = read_speed(*REAL, repeat=10)
        results["replay_real_os1_128"] = replay_latency(*REAL, repeat=20)
        print(
            f"real OS-1-128 capture (RNG15 profile, 3 scans, reopened 10x): read "
            f"{results['real_os1_128_read_scans_per_s']:.1f} scans/s"
        )
    for name in ("replay_sim_pcap", "replay_real_os1_128"):
        if name in results:
            r = results[name]
            print(
                f"{name}: packet-to-scan latency median {r['latency_ms_median']:.2f} ms, p95 "
                f"{r['latency_ms_p95']:.2f} ms, max {r['latency_ms_max']:.2f} ms over {r['scans']} scans; batching "
                f"{r['batch_us_per_packet_median']:.1f} us/packet"
            )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(stamped(results), indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
