"""Simulator generation time and size per preset; writes bench/results/sim.json.

Short presets are generated in full; full presets for `--full-seconds` of mission (default 30 s)
and extrapolated linearly to their duration (world build counted once), as the table says.
Times are wall clock on a shared machine; CPU seconds of this process are given beside them.

    PYTHONPATH=$PWD python bench/bench_sim.py [--presets makalii-short ...] [--full-seconds 30]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from provenance import stamped  # bench/provenance.py
from pathlib import Path

from companion.sim.config import load_sim_config
from companion.sim.recording import write_recording

RESULTS = Path(__file__).with_name("results") / "sim.json"
DEFAULT_RUNS = [
    ("makalii-short", None, "pcap"),
    ("kaneohe-short", None, "pcap"),
    ("anahulu-short", None, "pcap"),
    ("makalii-short", 20.0, "osf"),
    ("makalii", "full", "pcap"),
    ("kaneohe", "full", "pcap"),
    ("anahulu", "full", "pcap"),
]


def run_one(preset: str, duration_s: float | None, fmt: str, scratch: Path) -> dict:
    config = load_sim_config(preset, duration_s=duration_s, lidar_format=fmt, cameras=False)
    out = scratch / f"{preset}-{fmt}"
    timings: dict[str, float] = {}
    wall0, cpu0 = time.perf_counter(), time.process_time()
    write_recording(config, out, timings=timings)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    sizes = {p.name: p.stat().st_size for p in out.iterdir() if p.is_file()}
    shutil.rmtree(out)
    scans = int(config.duration_s * config.lidar.fps)
    scan_s = timings.get("lidar_scans", 0.0) + timings.get("lidar_encode", 0.0)
    return {
        "preset": preset,
        "format": fmt,
        "duration_s": config.duration_s,
        "scans": scans,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "scans_per_s_wall": round(scans / max(scan_s, 1e-9), 2),
        "stages_s": {k: round(v, 2) for k, v in timings.items()},
        "bytes": sizes,
        "lidar_mb_per_s": round(
            sum(v for k, v in sizes.items() if k.startswith("lidar.")) / 1e6 / config.duration_s, 2
        ),
    }


def extrapolate(partial: dict, full_duration_s: float) -> dict:
    per_s = (partial["wall_s"] - partial["stages_s"].get("world", 0.0)) / partial["duration_s"]
    wall = partial["stages_s"].get("world", 0.0) + per_s * full_duration_s
    return {
        "extrapolated_from_s": partial["duration_s"],
        "duration_s": full_duration_s,
        "wall_s": round(wall, 1),
        "wall_min": round(wall / 60, 1),
        "cpu_min": round((partial["cpu_s"] / partial["duration_s"]) * full_duration_s / 60, 1),
        "lidar_gb": round(partial["lidar_mb_per_s"] * full_duration_s / 1e3, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full-seconds", type=float, default=30.0)
    parser.add_argument("--only", nargs="*", help="preset names to run (default: all)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as tmp:
        for preset, duration, fmt in DEFAULT_RUNS:
            if args.only and preset not in args.only:
                continue
            full = duration == "full"
            row = run_one(preset, args.full_seconds if full else duration, fmt, Path(tmp))
            if full:
                row["full_mission"] = extrapolate(row, load_sim_config(preset).duration_s)
            rows.append(row)
            print(
                f"{preset:14s} {fmt:4s} {row['duration_s']:6.0f} s  {row['scans']:5d} scans"
                f"  wall {row['wall_s']:7.1f} s  cpu {row['cpu_s']:7.1f} s"
                f"  {row['scans_per_s_wall']:5.2f} scans/s  lidar {row['lidar_mb_per_s']:5.2f} MB/s"
                + (
                    f"  -> full {row['full_mission']['wall_min']} min, {row['full_mission']['lidar_gb']} GB"
                    if full
                    else ""
                ),
                flush=True,
            )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(stamped({"runs": rows}), indent=1))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
