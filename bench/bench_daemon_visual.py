"""The daemon with both estimators on a simulated mission: LiDAR rate kept, camera frames consumed.

A preset mission (LiDAR 10 Hz, IMU, three cameras rendered at the visual estimator's 3.75 Hz, 240 x 150
px with the default --scale) is replayed at real time through `companion.demo.run_mission`: the daemon
as `companion run` makes it (Coastal-KISS and the visual estimator, each in its own process, the
default choice on a boat with both sensors) against the emulated autopilot. Measured: the share of
scans dropped because Coastal-KISS was busy, frames per second per camera the visual estimator
took, each estimator's compute per call, the CPU time of the daemon and of its estimator
processes, RSS at start and end of each process, and each estimator's error against the truth.
The machine is shared: elapsed times are inflated, CPU times are the fairer cost.

    nice -n 19 python bench/bench_daemon_visual.py --duration 120   # bench/results/daemon_visual.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import tempfile
import time
from pathlib import Path

from provenance import stamped  # bench/provenance.py

from companion.config import Config
from companion.demo import estimator_errors, run_mission
from companion.inputs import replay_inputs, sim_inputs
from companion.sim.camera_model import default_cameras
from companion.sim.config import load_sim_config
from companion.sim.recording import add_cameras


def process_rss_mb(pid: int) -> float | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    return next((int(line.split()[1]) / 1024.0 for line in status.splitlines() if line.startswith("VmRSS:")), None)


def render(preset: str, duration_s: float, cameras: int, scale: float, out: Path) -> float:
    """The mission's recording (LiDAR, IMU, cameras) into out; returns the seconds it took."""
    t0 = time.perf_counter()
    sim_inputs(preset, Config(), out_dir=out, duration_s=duration_s, cameras=False)
    rig = default_cameras(cameras, scale=scale, fps=Config().estimator.visual.frame_rate_hz)
    add_cameras(load_sim_config(preset, duration_s=duration_s, cameras=False), out, rig)
    return time.perf_counter() - t0


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU [s] of a live process (/proc/PID/stat)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def observe(daemon, rss: dict, cpu: dict) -> None:
    """RSS [MB] of the daemon and of each estimator process, first and latest sample; the estimator
    processes' CPU [s] at the latest sample (every 2 s)."""
    while True:
        pids = {"daemon": os.getpid()}
        pids |= {name: w._process.pid for name, w in daemon.workers.items() if hasattr(w, "_process")}
        for name, pid in pids.items():
            if (mb := process_rss_mb(pid)) is not None:
                rss.setdefault(name, [mb, mb])[1] = mb
            if name != "daemon" and (cpu_s := process_cpu_s(pid)) is not None:
                cpu[name] = cpu_s
        await asyncio.sleep(2.0)


def measure(recording: Path, duration_s: float) -> dict:
    config = Config()
    config.daemon.status_interval_s = 30.0
    inputs = replay_inputs(recording, config)
    rss: dict = {}
    cpu: dict = {}
    cpu0, t0 = time.process_time(), time.perf_counter()
    daemon, rules = asyncio.run(run_mission(config, inputs, None, duration_s / 2, lambda d: observe(d, rss, cpu)))
    wall_s = time.perf_counter() - t0
    c, stats = daemon.counters, daemon.stats()
    log = daemon.output_log or []
    output_s = log[-1][0] - log[0][0] if len(log) > 1 else 0.0  # from the first to the last pose sent
    frames = {k.removeprefix("frame_to_visual_"): n for k, n in c.items() if k.startswith("frame_to_visual_")}
    return {
        "estimators": [daemon.primary, daemon.fallback],
        "wall_s": wall_s,
        "output_span_s": output_s,
        "poses_sent": len(log),
        "scans": c["LidarScan"],
        "scans_dropped_busy": c["scan_dropped_busy"],
        "scans_dropped_percent": 100.0 * c["scan_dropped_busy"] / max(c["LidarScan"], 1),
        "camera_frames": c["CameraFrame"],
        "frames_to_visual": frames,
        "frames_dropped_busy": c["frame_dropped_busy"],
        "frames_per_s_per_camera": {cam: n / duration_s for cam, n in frames.items()},  # over the mission
        "estimator_compute_ms": stats["estimator_compute"],
        "cpu_s": {"daemon": time.process_time() - cpu0, **cpu},  # estimators: their process, 2 s before the end
        "rss_mb_start_end": rss | {"daemon_max": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024},
        "handovers": c["estimator_handovers"],
        "resets": stats["resets"],
        "autopilot": {"violations": dict(rules.violations), "gaps_over_300ms": len(rules.close_gaps())},
        "errors_m": {
            name: {k: row[k] for k in ("T_xy_m", "R_deg", "n")}
            for name, row in estimator_errors(daemon, inputs).items()
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="kaneohe-short")
    parser.add_argument("--duration", type=float, default=120.0, help="mission length [s] (real time)")
    parser.add_argument("--cameras", type=int, default=3)
    parser.add_argument("--scale", type=float, default=0.25, help="of the 960 x 600 camera (0.25: 240 x 150)")
    parser.add_argument("--recording", type=Path, default=None, help="reuse a recording this bench rendered")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "daemon_visual.json")
    args = parser.parse_args()
    recording = args.recording or Path(tempfile.mkdtemp(prefix="bench-daemon-visual-")) / "rec"
    render_s = None if args.recording else render(args.preset, args.duration, args.cameras, args.scale, recording)
    load_before = os.getloadavg()
    result = measure(recording, args.duration)
    report = {
        "preset": args.preset,
        "duration_s": args.duration,
        "cameras": args.cameras,
        "camera_px": [round(960 * args.scale), round(600 * args.scale)],
        "render_s": render_s,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "daemon": result,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stamped(report), indent=2))
    print(f"{'what':<46} measured")
    print(
        f"{'scans dropped (Coastal-KISS busy)':<46} {result['scans_dropped_busy']} of {result['scans']} "
        f"({result['scans_dropped_percent']:.1f} %)"
    )
    for cam, rate in result["frames_per_s_per_camera"].items():
        print(f"{'frames/s to the visual estimator, ' + cam:<46} {rate:.2f}")
    for name, comp in result["estimator_compute_ms"].items():
        print(f"{'compute per call, ' + name + ' [ms] median/p99':<46} {comp['median_ms']:.0f} / {comp['p99_ms']:.0f}")
    for name, cpu_s in result["cpu_s"].items():
        print(f"{'CPU [s], ' + name:<46} {cpu_s:.0f} over {result['wall_s']:.0f} s")
    for name, (start, end) in ((k, v) for k, v in result["rss_mb_start_end"].items() if isinstance(v, list)):
        print(f"{'RSS [MB] start -> end, ' + name:<46} {start:.0f} -> {end:.0f}")
    for name, row in result["errors_m"].items():
        print(f"{'T_xy [m], ' + name:<46} {row['T_xy_m']:.2f} ({row['n']} estimates)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
