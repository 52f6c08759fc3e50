"""Soak with faults: the daemon on a long synthetic mission against the emulated autopilot while
faults are injected on a seeded schedule (one every 30-120 s), then, per fault, what the autopilot saw.

    python bench/bench_soak.py --duration 600 --seed 1      # 10 minutes, bench/results/soak.json

Faults (data-time windows; the daemon, its propagator and the MAVLink output are the product's):
- lidar_drop_1pct / lidar_drop_10pct: 20 s with 1 % / 10 % of the scans lost
- lidar_burst_1s / lidar_silent_5s: no scans for 1 s / 5 s
- imu_silent_2s: no IMU samples for 2 s
- estimator_lost_3s: the estimator reports quality 0 for 3 s
- estimator_stall_2s: one scan takes 2 s to compute
- gps_loss_20s: the autopilot's GPS off for 20 s (source set switch and back)

Per fault: gaps > 300 ms in the output that started in its window (or up to 3 s after), the time
from the fault's end to the next trusted position, and positions the autopilot got with quality > 0
more than daemon.estimator_timeout_s + mavlink.max_propagation_s into an estimator_lost window (an
untrusted position sent). Over the run: RSS growth [MB/h] after the first quarter, CPU, counters.
The emulated autopilot runs in this process and keeps every pose it receives (about 0.5 kB each),
and the daemon's latency / interval records fill up to 100 000 entries each (83 min at 20 Hz), so
the RSS slope of a run shorter than that is an upper bound on the daemon's own growth.
The LiDAR / IMU here are the synthetic arc's measurement stream, not the drivers: driver-level
faults (packets, pty unplug, byte corruption) are tested in tests/test_faults.py,
tests/test_ouster_io.py and tests/test_sbg*.py.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from provenance import stamped  # bench/provenance.py
from usage import rss_mb, usage_summary  # bench/usage.py

from companion.config import Config
from companion.daemon import Daemon
from companion.frames import GeodeticOrigin
from companion.health import SdNotify
from companion.inputs import Inputs
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules
from companion.sitl.synthetic import T_VEHICLE_IMU, Arc, TruthEstimator
from companion.types import ImuSample, LidarScan

ROOT = Path(__file__).resolve().parents[1]
HOME = GeodeticOrigin(21.5975, -158.104, 0.0)
ARC = Arc(speed_mps=2.0, yaw_rate_radps=0.01)
FAULT_S = {
    "lidar_drop_1pct": 20.0,
    "lidar_drop_10pct": 20.0,
    "lidar_burst_1s": 1.0,
    "lidar_silent_5s": 5.0,
    "imu_silent_2s": 2.0,
    "estimator_lost_3s": 3.0,
    "estimator_stall_2s": 2.0,
    "gps_loss_20s": 20.0,
}


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float  # data time (the mission's clock, from 0)
    end_s: float


def schedule(duration_s: float, seed: int, first_s: float = 30.0) -> list[Fault]:
    """One fault every 30-120 s, kinds drawn in turn from a shuffled list (each kind appears)."""
    rng = np.random.default_rng(seed)
    kinds, out, t = [], [], first_s
    while t < duration_s - 30.0:
        kinds = kinds or list(rng.permutation(list(FAULT_S)))
        kind = kinds.pop()
        out.append(Fault(kind, t, t + FAULT_S[kind]))
        t += FAULT_S[kind] + rng.uniform(30.0, 120.0)
    return out


def active(faults: list[Fault], kind: str, t_s: float) -> bool:
    return any(f.kind == kind and f.start_s <= t_s < f.end_s for f in faults)


def faulty_measurements(duration_s: float, faults: list[Fault], seed: int):
    """The arc's IMU (200 Hz) and scans (10 Hz), with the scheduled sensor faults applied."""
    rng = np.random.default_rng(seed + 1)
    drop = {"lidar_drop_1pct": 0.01, "lidar_drop_10pct": 0.10}
    for m in ARC.measurements(duration_s, imu_rate_hz=200):
        t = m.t_s
        if isinstance(m, LidarScan):
            if active(faults, "lidar_burst_1s", t) or active(faults, "lidar_silent_5s", t):
                continue
            if any(active(faults, k, t) and rng.random() < p for k, p in drop.items()):
                continue
        elif isinstance(m, ImuSample) and active(faults, "imu_silent_2s", t):
            continue
        yield m


class FaultyEstimator(TruthEstimator):
    """The truth stand-in, lost (quality 0) or stalled as the schedule says."""

    def __init__(self, faults: list[Fault]):
        super().__init__(ARC.T_map_vehicle, noise_m=0.3)
        self.faults, self.stalled = faults, set()

    def add_scan(self, scan):
        stall = next((f for f in self.faults if f.kind == "estimator_stall_2s" and f.start_s <= scan.t_s), None)
        if stall is not None and stall not in self.stalled and scan.t_s < stall.end_s:
            self.stalled.add(stall)
            time.sleep(stall.end_s - stall.start_s)
        out = super().add_scan(scan)
        if active(self.faults, "estimator_lost_3s", scan.t_s):
            out = [dataclasses.replace(e, quality=0) for e in out]
        return out


async def _aiter(it):
    for item in it:
        yield item


async def soak(duration_s: float, seed: int) -> dict:
    faults = schedule(duration_s, seed)
    start = {"mono": None}

    def data_time(now_s: float) -> float:
        return now_s - start["mono"] if start["mono"] is not None else 0.0

    rules = AutopilotRules(home=HOME, truth=ARC.gps(HOME, data_time), ekf_init_s=2.0)
    with AutopilotEmulator(rules) as emu:
        config = Config()
        config.mavlink.endpoint = emu.endpoint
        config.mavlink.initial_pose.gps_settle_s = 0.0
        config.daemon.status_interval_s = 60.0
        inputs = Inputs(
            measurements=lambda: _aiter(faulty_measurements(duration_s, faults, seed)),
            paced=True,
            finite=True,
            T_vehicle_imu=T_VEHICLE_IMU,
            truth=ARC.T_map_vehicle,
            origin=HOME,
        )
        daemon = Daemon(config, inputs, estimator_factory=lambda name: FaultyEstimator(faults), notifier=SdNotify(""))
        usage = []

        async def supervise():
            t0, cpu0 = time.monotonic(), time.process_time()
            gps_on = True
            while True:
                await asyncio.sleep(0.1)
                if daemon.clock_offset_s is not None and start["mono"] is None:
                    start["mono"] = daemon.clock_offset_s + (daemon.t_first_s or 0.0)
                t_data = daemon.data_now() if daemon.clock_offset_s is not None else -1.0
                want_gps = not active(faults, "gps_loss_20s", t_data)
                if want_gps != gps_on:
                    emu.set_gps(want_gps)
                    gps_on = want_gps
                if not usage or time.monotonic() - t0 - usage[-1][0] >= 10.0:
                    usage.append((time.monotonic() - t0, time.process_time() - cpu0, rss_mb()))

        task = asyncio.create_task(supervise())
        code = await daemon.run()
        task.cancel()
    return report(faults, rules, daemon, config, usage, code)


def report(faults: list[Fault], rules: AutopilotRules, daemon: Daemon, config: Config, usage, code: int) -> dict:
    offset = daemon.clock_offset_s or 0.0
    sent_t = np.array([s.usec * 1e-6 - offset for s in rules.samples])  # data time of each pose
    quality = np.array([s.quality for s in rules.samples])
    gaps = [(a - offset, (b - offset) if b is not None else None) for a, b in rules.close_gaps()]
    untrusted_after_s = config.daemon.estimator_timeout_s + config.mavlink.max_propagation_s
    rows = []
    for f in faults:
        in_gaps = [(a, b) for a, b in gaps if f.start_s - 0.5 <= a <= f.end_s + 3.0]
        trusted_after = sent_t[(sent_t >= f.end_s) & (quality > 0)]
        untrusted = 0
        if f.kind == "estimator_lost_3s":
            untrusted = int(np.sum((sent_t >= f.start_s + untrusted_after_s) & (sent_t < f.end_s) & (quality > 0)))
        rows.append(
            {
                "fault": f.kind,
                "start_s": round(f.start_s, 1),
                "gaps_over_300ms": len(in_gaps),
                "longest_gap_s": max(((b or np.inf) - a for a, b in in_gaps), default=0.0),
                "recovered_after_end_s": float(trusted_after[0] - f.end_s) if trusted_after.size else None,
                "untrusted_positions_sent": untrusted,
            }
        )
    stats = daemon.stats()
    return {
        "exit_code": code,
        "duration_s": usage[-1][0] if usage else None,
        "faults": rows,
        "positions_sent": len(rules.samples),
        "untrusted_positions_sent": sum(r["untrusted_positions_sent"] for r in rows),
        "rule_violations": dict(rules.violations),
        "resets_accepted": rules.resets_accepted,
        **usage_summary(usage, warm_after_s=usage[-1][0] / 4 if usage else 0.0),
        "counters": stats["counters"],
        "resets": stats["resets"],
        "output": stats["output"],
    }


def print_table(result: dict) -> None:
    print(
        f"{'fault':20s} {'start [s]':>9s} {'gaps>300ms':>10s} {'longest gap [s]':>15s} {'recovered [s]':>13s} untrusted"
    )
    for r in result["faults"]:
        rec = "n/a" if r["recovered_after_end_s"] is None else f"{r['recovered_after_end_s']:.2f}"
        print(
            f"{r['fault']:20s} {r['start_s']:9.1f} {r['gaps_over_300ms']:10d} {r['longest_gap_s']:15.2f} {rec:>13s} "
            f"{r['untrusted_positions_sent']}"
        )
    print(
        f"positions sent {result['positions_sent']}, untrusted {result['untrusted_positions_sent']}, rule violations "
        f"{result['rule_violations'] or 'none'}, RSS {result['rss_mb_start']:.0f} -> {result['rss_mb_end']:.0f} MB "
        f"({result['rss_growth_mb_per_h']:+.1f} MB/h), CPU {result['cpu_percent_of_one_core']:.0f} % of a core"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="mission length [s]")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    args = parser.parse_args(argv)
    result = asyncio.run(soak(args.duration, args.seed))
    print_table(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stamped({"seed": args.seed, **result}), indent=2, default=float) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
