"""Soak with faults: the daemon on a long synthetic mission against the emulated autopilot while
faults are injected on a seeded schedule (one every 30-120 s), then, per fault, what the autopilot saw.

    nice -n 19 python bench/bench_soak.py --duration 1800 --seed 1   # 30 minutes, bench/results/soak.json

Faults (data-time windows; the daemon, its propagator and the MAVLink output are the product's):
- lidar_drop_1pct / lidar_drop_10pct: 20 s with 1 % / 10 % of the scans lost
- lidar_burst_1s / lidar_silent_5s: no scans for 1 s / 5 s
- imu_silent_2s: no IMU samples for 2 s
- estimator_lost_3s: the estimator reports quality 0 for 3 s
- estimator_stall_2s: one scan takes 2 s to compute
- gps_loss_20s: the autopilot's GPS off for 20 s (source set switch and back)
- autopilot_down_10s: the MAVLink link dropped both ways for 10 s
- autopilot_reboot: the link down 1 s, then the autopilot back as a new boot (EKF uninitialised,
  origin and source set lost): the daemon must send the origin again
- sighup: SIGHUP sent to the daemon's process
- clock_step_plus_1h / clock_step_minus_1h: the host wall clock (time.time) stepped by +-1 h for
  the rest of the run (or until the opposite step); monotonic time is unchanged

Per fault: gaps > 300 ms in the output that started in its window (or up to 3 s after), the
reset_counter steps the autopilot saw in that span, the time from the fault's end to the next trusted
position, and positions the autopilot got with quality > 0 more than daemon.estimator_timeout_s +
mavlink.max_propagation_s into an estimator_lost window (an untrusted position sent); over the run,
positions that reached an autopilot without an origin. Over the run: RSS growth [MB/h] after the
first quarter, CPU, open fds and threads at start and end, the output rate per minute, counters.
The emulated autopilot runs in its own (spawned) process, so RSS, CPU, fds and threads are the
daemon's alone (with this bench's small supervisor); the daemon's records are bounded
(companion/daemon.py RECORD_LEN).
The LiDAR / IMU here are the synthetic arc's measurement stream, not the drivers: driver-level
faults (packets, pty unplug, byte corruption) are measured by bench/bench_faults.py and tested in
tests/test_faults.py, tests/test_ouster_io.py and tests/test_sbg*.py.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import multiprocessing
import os
import signal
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
    "autopilot_down_10s": 10.0,
    "autopilot_reboot": 1.0,
    "sighup": 0.0,
    "clock_step_plus_1h": 0.0,
    "clock_step_minus_1h": 0.0,
}
CLOCK_STEP_S = {"clock_step_plus_1h": 3600.0, "clock_step_minus_1h": -3600.0}
ACTED = ("autopilot_down_10s", "autopilot_reboot", "sighup", *CLOCK_STEP_S)  # done once, at the fault's start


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


def _autopilot_main(conn, seed: int) -> None:
    """The spawned autopilot process: AutopilotRules on loopback, driven over `conn`."""
    start = {"mono": None}

    def data_time(now_s: float) -> float:
        return now_s - start["mono"] if start["mono"] is not None else 0.0

    rules = AutopilotRules(home=HOME, truth=ARC.gps(HOME, data_time), ekf_init_s=2.0)
    with AutopilotEmulator(rules) as emu:
        conn.send(emu.endpoint)
        while (cmd := conn.recv())[0] != "report":
            if cmd[0] == "start":
                start["mono"] = cmd[1]
            elif cmd[0] == "gps":
                emu.set_gps(cmd[1])
            elif cmd[0] == "down":
                emu.link_down(cmd[1], reboot=cmd[2])
        with emu._lock:
            conn.send(_autopilot_record(rules))


def _autopilot_record(rules: AutopilotRules) -> dict:
    return {
        "usec": np.array([s.usec for s in rules.samples], dtype=np.int64),
        "quality": np.array([s.quality for s in rules.samples], dtype=np.int16),
        "reset_counter": np.array([s.reset_counter for s in rules.samples], dtype=np.int16),
        "arrival_s": np.array([s.arrival_s for s in rules.samples]),
        "gaps": rules.close_gaps(),
        "violations": dict(rules.violations),
        "counters": dict(rules.counters),
        "resets_accepted": rules.resets_accepted,
        "origins": [(t, by) for t, kind, by in rules.events if kind == "origin"],
    }


class AutopilotProcess:
    """The emulated autopilot in a spawned process (so this one's RSS and CPU are the daemon's)."""

    def __init__(self, seed: int):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_autopilot_main, args=(child, seed), name="autopilot", daemon=True)
        self._process.start()
        self.endpoint: str = self._conn.recv()

    def send(self, *cmd) -> None:
        self._conn.send(cmd)

    def record(self) -> dict:
        self.send("report")
        out = self._conn.recv()
        self._process.join(timeout=5.0)
        return out


def _step_wall_clock(step_s: float) -> None:
    """Step this process's wall clock (time.time / time.time_ns) by step_s; monotonic is untouched."""
    real, real_ns = time.time, time.time_ns
    time.time = lambda: real() + step_s  # type: ignore[assignment]
    time.time_ns = lambda: real_ns() + int(step_s * 1e9)  # type: ignore[assignment]


def _process_counts() -> tuple[int, int]:
    """(open file descriptors, threads) of this process."""
    status = Path("/proc/self/status").read_text().splitlines()
    threads = next(int(x.split()[1]) for x in status if x.startswith("Threads:"))
    return len(os.listdir("/proc/self/fd")), threads


async def soak(duration_s: float, seed: int) -> dict:
    faults = schedule(duration_s, seed)
    autopilot = AutopilotProcess(seed)
    config = Config()
    config.mavlink.endpoint = autopilot.endpoint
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
    usage, counts = [], []

    def act(f: Fault) -> None:
        if f.kind in ("autopilot_down_10s", "autopilot_reboot"):
            autopilot.send("down", f.end_s - f.start_s, f.kind == "autopilot_reboot")
        elif f.kind == "sighup":
            os.kill(os.getpid(), signal.SIGHUP)
        elif f.kind in CLOCK_STEP_S:
            _step_wall_clock(CLOCK_STEP_S[f.kind])

    async def supervise():
        t0, cpu0 = time.monotonic(), time.process_time()
        gps_on, started, done = True, False, set()
        while True:
            await asyncio.sleep(0.1)
            if daemon.clock_offset_s is not None and not started:
                autopilot.send("start", daemon.clock_offset_s + (daemon.t_first_s or 0.0))
                started = True
            t_data = daemon.data_now() if daemon.clock_offset_s is not None else -1.0
            want_gps = not active(faults, "gps_loss_20s", t_data)
            if want_gps != gps_on:
                autopilot.send("gps", want_gps)
                gps_on = want_gps
            for f in faults:
                if f.kind in ACTED and f not in done and t_data >= f.start_s:
                    done.add(f)
                    act(f)
            if not usage or time.monotonic() - t0 - usage[-1][0] >= 10.0:
                usage.append((time.monotonic() - t0, time.process_time() - cpu0, rss_mb()))
                counts.append(_process_counts())

    task = asyncio.create_task(supervise())
    code = await daemon.run()
    task.cancel()
    return report(faults, autopilot.record(), daemon, config, usage, counts, code)


def _counts_start_end(usage, counts, settled_s: float = 60.0) -> dict:
    """Open fds and threads once the daemon has settled (the first sample after settled_s) and at the end."""
    first = next((k for k, u in enumerate(usage) if u[0] >= settled_s), 0)
    return {
        "fds_start_end": [counts[first][0], counts[-1][0]] if counts else None,
        "threads_start_end": [counts[first][1], counts[-1][1]] if counts else None,
    }


def _rate_per_minute(sent_t: np.ndarray) -> dict:
    """Poses per second in each whole minute of the run (the first and last minute left out)."""
    if sent_t.size < 2:
        return {}
    edges = np.arange(np.floor(sent_t[0] / 60.0) * 60.0 + 60.0, sent_t[-1] - 60.0, 60.0)
    if edges.size < 2:
        return {}
    rate = np.histogram(sent_t, bins=edges)[0] / 60.0
    return {"min": float(rate.min()), "median": float(np.median(rate)), "max": float(rate.max()), "minutes": rate.size}


def autopilot_saw(f: Fault, sent_t, arrival_t, quality, reset_counter, gaps) -> dict:
    """What the autopilot saw of one fault (every time on the fault's clock): the gaps over 300 ms
    that started in it or up to 3 s after, the reset_counter steps in that span, and the time from
    its end to the next trusted position sent (None: none came)."""
    in_gaps = [(a, b) for a, b in gaps if f.start_s - 0.5 <= a <= f.end_s + 3.0]
    span = (arrival_t >= f.start_s - 0.5) & (arrival_t <= f.end_s + 3.0)
    trusted_after = sent_t[(sent_t >= f.end_s) & (quality > 0)]
    return {
        "gaps_over_300ms": len(in_gaps),
        "longest_gap_s": max(((b or np.inf) - a for a, b in in_gaps), default=0.0),
        "reset_counter_steps": int(np.count_nonzero(np.diff(reset_counter[span]))) if span.sum() > 1 else 0,
        "recovered_after_end_s": float(trusted_after[0] - f.end_s) if trusted_after.size else None,
    }


def report(faults: list[Fault], ap: dict, daemon: Daemon, config: Config, usage, counts, code: int) -> dict:
    offset = daemon.clock_offset_s or 0.0
    sent_t = ap["usec"] * 1e-6 - offset  # data time of each pose
    arrival_t = ap["arrival_s"] - offset
    quality, reset_counter = ap["quality"], ap["reset_counter"]
    gaps = [(a - offset, (b - offset) if b is not None else None) for a, b in ap["gaps"]]
    untrusted_after_s = config.daemon.estimator_timeout_s + config.mavlink.max_propagation_s
    rows = []
    for f in faults:
        untrusted = 0
        if f.kind == "estimator_lost_3s":
            untrusted = int(np.sum((sent_t >= f.start_s + untrusted_after_s) & (sent_t < f.end_s) & (quality > 0)))
        seen = autopilot_saw(f, sent_t, arrival_t, quality, reset_counter, gaps)
        rows.append({"fault": f.kind, "start_s": round(f.start_s, 1), **seen, "untrusted_positions_sent": untrusted})
    stats = daemon.stats()
    return {
        "exit_code": code,
        "duration_s": usage[-1][0] if usage else None,
        "faults": rows,
        "positions_sent": int(sent_t.size),
        "untrusted_positions_sent": sum(r["untrusted_positions_sent"] for r in rows),
        "positions_without_origin": ap["counters"].get("sample_without_origin", 0),
        "origins_set": [by for _, by in ap["origins"]],
        "rule_violations": ap["violations"],
        "resets_accepted": ap["resets_accepted"],
        "output_rate_per_minute_hz": _rate_per_minute(sent_t),
        **usage_summary(usage, warm_after_s=usage[-1][0] / 4 if usage else 0.0),
        **_counts_start_end(usage, counts),
        "counters": stats["counters"],
        "resets": stats["resets"],
        "output": stats["output"],
    }


def print_table(result: dict) -> None:
    print(
        f"{'fault':20s} {'start [s]':>9s} {'gaps>300ms':>10s} {'longest gap [s]':>15s} {'resets':>6s} "
        f"{'recovered [s]':>13s} untrusted"
    )
    for r in result["faults"]:
        rec = "n/a" if r["recovered_after_end_s"] is None else f"{r['recovered_after_end_s']:.2f}"
        print(
            f"{r['fault']:20s} {r['start_s']:9.1f} {r['gaps_over_300ms']:10d} {r['longest_gap_s']:15.2f} "
            f"{r['reset_counter_steps']:6d} {rec:>13s} {r['untrusted_positions_sent']}"
        )
    print(
        f"positions sent {result['positions_sent']}, untrusted {result['untrusted_positions_sent']}, without origin "
        f"{result['positions_without_origin']}, rule violations {result['rule_violations'] or 'none'}, "
        f"RSS {result['rss_mb_start']:.0f} -> {result['rss_mb_end']:.0f} MB "
        f"({result['rss_growth_mb_per_h']:+.1f} MB/h), "
        f"CPU {result['cpu_percent_of_one_core']:.0f} % of a core, fds {result['fds_start_end']}, threads "
        f"{result['threads_start_end']}, output rate per minute {result['output_rate_per_minute_hz']}"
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
