"""`companion sim PRESET_OR_YAML --out DIR`: generate a simulated coastal mission recording."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from companion.sim.config import load_sim_config, preset_names
from companion.sim.progress import SimProgress, warn_camera_cost

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("preset", help=f"a preset ({', '.join(preset_names())}) or a SimConfig YAML file")
    parser.add_argument("--out", type=Path, required=True, help="recording directory to write")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: the preset's)")
    parser.add_argument("--duration", type=float, default=None, help="mission length [s] (default: the preset's)")
    parser.add_argument("--lidar-format", choices=("pcap", "osf"), default=None, help="LiDAR file format")
    parser.add_argument(
        "--no-cameras",
        action="store_true",
        help="skip the camera renderer (three cameras cost about 13 CPU-s per second of a mission up "
        "to 300 s long, 0.8 beyond; the LiDAR 1-3 CPU-s per second)",
    )


def run(args: argparse.Namespace) -> int:
    from companion.sim.recording import write_recording

    try:
        config = load_sim_config(
            args.preset,
            seed=args.seed,
            duration_s=args.duration,
            lidar_format=args.lidar_format,
            cameras=False if args.no_cameras else None,
        )
    except (ValueError, OSError) as exc:
        log.error("%s", exc)
        return 2
    warn_camera_cost(config)
    with SimProgress(config) as progress:
        meta = write_recording(config, args.out, progress=progress)
    s = meta.stats
    log.info(
        "wrote %s: %.0f s, %.0f m at %.2f m/s, shore %.1f m mean / %.1f m max, roll %.1f deg, Hs %.2f m",
        args.out,
        meta.duration_s,
        s["length_m"],
        s["speed_mps"],
        s["shore_distance_mean_m"],
        s["shore_distance_max_m"],
        s["roll_std_deg"],
        s["hs_m"],
    )
    return 0
