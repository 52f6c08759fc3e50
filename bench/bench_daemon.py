"""Daemon output layer over a long simulated mission: latency, rate jitter, CPU and memory.

The daemon runs with the synthetic arc mission (IMU 200 Hz, 10 Hz scans) and the truth stand-in
estimator (fixed compute time), talking MAVLink over loopback UDP to the autopilot emulator in a
separate process, which checks the ArduPilot rules. It measures what the daemon adds, not the
estimator: capture-to-write latency (newest input; and estimate capture, which includes the
stand-in's compute), the interval between pose writes, the daemon process's CPU and RSS.

    python bench/bench_daemon.py --duration 1800        # 30 minutes, JSON to bench/results/daemon.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import platform
import time
from provenance import stamped  # bench/provenance.py
from usage import rss_mb, usage_summary  # bench/usage.py
from pathlib import Path

import numpy as np

from companion.config import Config
from companion.daemon import Daemon
from companion.health import SdNotify
from companion.inputs import Inputs
from companion.frames import GeodeticOrigin
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules
from companion.sitl.synthetic import T_VEHICLE_IMU, Arc, TruthEstimator

HOME = GeodeticOrigin(21.5975, -158.104, 0.0)
ARC = Arc(speed_mps=2.0, yaw_rate_radps=0.01)


def emulator_process(port_queue, result_queue, stop_event):
    start = {"t": None}

    def data_time(now_s):  # the GPS reads truth; the daemon's data clock starts with its first sample
        start["t"] = start["t"] or now_s
        return now_s - start["t"]

    rules = AutopilotRules(home=HOME, truth=ARC.gps(HOME, data_time), ekf_init_s=2.0)
    with AutopilotEmulator(rules) as emu:
        port_queue.put(emu.endpoint)
        stop_event.wait()
    usec = np.array([s.usec for s in rules.samples], dtype=np.int64)
    arrivals = np.array([s.arrival_s for s in rules.samples])
    result_queue.put(
        {
            "samples": len(rules.samples),
            "violations": dict(rules.violations),
            "gaps_over_300ms": len(rules.close_gaps()),
            "resets_accepted": rules.resets_accepted,
            "usec_interval_ms": _pct(np.diff(usec) * 1e-3) if len(usec) > 1 else {},
            "arrival_interval_ms": _pct(np.diff(arrivals) * 1e3) if len(arrivals) > 1 else {},
        }
    )


def _pct(v_ms: np.ndarray) -> dict:
    v = np.asarray(v_ms, dtype=float)
    return {
        "median": float(np.median(v)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
        "min": float(v.min()),
        "std": float(v.std()),
        "n": int(v.size),
    }


async def _aiter(it):
    for item in it:
        yield item


async def run_daemon(endpoint: str, duration_s: float, compute_s: float, window_s: float) -> dict:
    config = Config()
    config.mavlink.endpoint = endpoint
    config.mavlink.initial_pose.gps_settle_s = 0.0  # the emulator's heading is right from the first fix
    config.daemon.status_interval_s = 60.0
    inputs = Inputs(
        measurements=lambda: _aiter(ARC.measurements(duration_s, imu_rate_hz=200)),
        paced=True,
        finite=True,
        T_vehicle_imu=T_VEHICLE_IMU,
        truth=ARC.T_map_vehicle,
        origin=HOME,
    )
    estimator = TruthEstimator(ARC.T_map_vehicle, compute_s=compute_s)
    daemon = Daemon(config, inputs, estimator_factory=lambda name: estimator, notifier=SdNotify(""))
    kept = {"latency": [], "age": [], "interval": []}
    usage = []

    async def sample_usage():
        t0, cpu0 = time.monotonic(), time.process_time()
        while True:
            await asyncio.sleep(window_s)
            for key, dq in (
                ("latency", daemon.latency_s),
                ("age", daemon.estimate_age_s),
                ("interval", daemon.intervals_s),
            ):
                kept[key].append(np.asarray(dq, dtype=np.float32))
                dq.clear()
            usage.append((time.monotonic() - t0, time.process_time() - cpu0, rss_mb()))

    sampler = asyncio.create_task(sample_usage())
    code = await daemon.run()
    sampler.cancel()
    stats = daemon.stats()
    ms = {
        k: np.concatenate(v + [np.asarray(dq, np.float32)]) * 1e3
        for (k, v), dq in zip(kept.items(), (daemon.latency_s, daemon.estimate_age_s, daemon.intervals_s))
    }
    return {
        "exit_code": code,
        "latency_newest_input_to_write_ms": _pct(ms["latency"]),
        "latency_estimate_capture_to_write_ms": _pct(ms["age"]),
        "write_interval_ms": _pct(ms["interval"]),
        **usage_summary(usage, warm_after_s=min(120.0, duration_s / 4)),
        "counters": stats["counters"],
        "resets": stats["resets"],
        "estimator_compute": stats["estimator_compute"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=1800.0, help="mission length [s] (real time)")
    parser.add_argument("--compute-ms", type=float, default=30.0, help="stand-in estimator compute per scan")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "daemon.json")
    args = parser.parse_args()
    ctx = multiprocessing.get_context("fork")
    ports, results, stop = ctx.Queue(), ctx.Queue(), ctx.Event()
    emu = ctx.Process(target=emulator_process, args=(ports, results, stop), daemon=True)
    emu.start()
    endpoint = ports.get(timeout=30)
    load_before = os.getloadavg()
    daemon = asyncio.run(run_daemon(endpoint, args.duration, args.compute_ms * 1e-3, window_s=10.0))
    stop.set()
    autopilot = results.get(timeout=60)
    emu.join(timeout=10)
    report = {
        "duration_s": args.duration,
        "stand_in_compute_ms": args.compute_ms,
        "rate_hz": 20.0,
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "daemon": daemon,
        "autopilot_emulator": autopilot,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stamped(report), indent=2))
    lat, age, iv = (
        daemon[k]
        for k in ("latency_newest_input_to_write_ms", "latency_estimate_capture_to_write_ms", "write_interval_ms")
    )
    print(f"{'metric':<44} {'median':>8} {'p99':>8} {'max':>8}")
    print(f"{'latency newest input -> write [ms]':<44} {lat['median']:8.2f} {lat['p99']:8.2f} {lat['max']:8.2f}")
    print(f"{'latency estimate capture -> write [ms]':<44} {age['median']:8.2f} {age['p99']:8.2f} {age['max']:8.2f}")
    label = f"write interval [ms] (std {iv['std']:.2f})"
    print(f"{label:<44} {iv['median']:8.2f} {iv['p99']:8.2f} {iv['max']:8.2f}")
    print(
        f"CPU {daemon['cpu_percent_of_one_core']:.1f} % of a core, RSS {daemon['rss_mb_start']:.0f} -> "
        f"{daemon['rss_mb_end']:.0f} MB ({daemon['rss_growth_mb_per_h']} MB/h), autopilot: "
        f"{autopilot['samples']} samples, violations {autopilot['violations']}, gaps {autopilot['gaps_over_300ms']}"
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
