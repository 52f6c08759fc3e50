"""Camera simulator speed (#21 item 7): where a frame's time goes, and a camera recording rendered
the way bench_visual.py makes one (no LiDAR; three cameras at its rate and scale), timed end to end.

  PYTHONPATH=. python bench/bench_camsim.py [--presets kaneohe ...] [--duration S] [--fps HZ]
      [--scale K] [--profile PRESET] [--profile-s S] [--work DIR]

Profile: --profile-s seconds of --profile (after one warm-up frame per camera: numba's caches),
cProfile on CPU time; each renderer stage's cumulative CPU ms per frame (a stage's callees are in
it). Recordings: wall and CPU seconds (this process and its children) of world, truth, IMU and
cameras, frames rendered, the load average at start and end. Writes bench/results/camsim.json (each
entry with the commit it ran at; a run replaces the entries it makes).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import cProfile
import json
import pstats
import resource
import shutil
import time
from pathlib import Path

from bench_visual import FPS, SCALE, make_recording  # bench/bench_visual.py
from provenance import provenance  # bench/provenance.py

from companion.sim import camera
from companion.sim.camera_model import default_cameras, get_render_style
from companion.sim.config import load_sim_config
from companion.sim.mission import build_mission

RESULTS = Path(__file__).with_name("results") / "camsim.json"
STAGES = (  # CameraRig methods and camera.py functions, in pipeline order
    "render_camera",
    "_rays",
    "_fan",
    "_fan_layers",
    "_profiles",
    "_first_hit",
    "_sky",
    "_land",
    "_water",
    "_wave_slopes",
    "_reflection",
    "_mean_fresnel",
    "_glint",
    "_foam",
    "_haze",
)


def cpu_s() -> float:
    """CPU seconds of this process and its finished children (user + system)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def profile(preset: str, seconds: float, fps: float, scale: float) -> dict:
    """CPU ms per frame of each stage over `seconds` of the preset's cameras."""
    config = load_sim_config(preset, duration_s=seconds, cameras=False)
    mission = build_mission(config)
    cams = default_cameras(3, scale=scale, fps=fps)
    rig = camera.CameraRig(mission.world, cams, get_render_style(config.preset), seed=config.seed)
    times = camera.frame_times_s(config.t0_s, seconds, fps)
    pose = mission.vessel.pose_at
    for i in range(len(cams)):  # warm-up: numba loads its cached kernels on the first call
        rig.render_camera(i, float(times[0]), pose(float(times[0])), frame_index=0)
    profiler = cProfile.Profile(time.process_time)
    profiler.enable()
    for i in range(len(cams)):
        for k, t in enumerate(times):
            rig.render_camera(i, float(t), pose(float(t)), frame_index=k)
    profiler.disable()
    frames = len(cams) * len(times)
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    per_stage = {name: 0.0 for name in STAGES}
    for (path, _line, name), (_cc, _nc, _tt, cumulative, _callers) in stats.items():
        if name in per_stage and Path(path).parent.name == "sim":
            per_stage[name] += 1e3 * cumulative / frames
    return {"preset": preset, "seconds": seconds, "frames": frames, "cpu_ms_per_frame": per_stage}


def record(preset: str, duration_s: float | None, fps: float, scale: float, work: Path) -> dict:
    """A bench_visual recording of the preset rendered from scratch, timed."""
    out = work / preset
    shutil.rmtree(out, ignore_errors=True)
    config = load_sim_config(preset, duration_s=duration_s, cameras=False)
    load0, wall0, cpu0 = os.getloadavg()[0], time.perf_counter(), cpu_s()
    make_recording(preset, config.duration_s, fps, scale, out)
    wall, cpu = time.perf_counter() - wall0, cpu_s() - cpu0
    frames = sum(len((out / f"cam{i}_times.txt").read_text().split()) for i in range(3))
    return {
        "preset": preset,
        "duration_s": config.duration_s,
        "cameras": 3,
        "fps": fps,
        "camera_px": [round(960 * scale), round(600 * scale)],
        "frames": frames,
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_ms_per_frame": 1e3 * cpu / frames,
        "load_average_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "out": str(out),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="*", default=["kaneohe"], help="recordings to time (none: skip)")
    parser.add_argument("--duration", type=float, default=None, help="seconds of each (default: full)")
    parser.add_argument("--fps", type=float, default=FPS)
    parser.add_argument("--scale", type=float, default=SCALE)
    parser.add_argument("--profile", default="kaneohe-short")
    parser.add_argument("--profile-s", type=float, default=25.0, help="0: no profile")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_camsim"))
    args = parser.parse_args()
    result = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}  # a run adds to the last
    if args.profile_s > 0:
        result["profile"] = {**provenance(), **profile(args.profile, args.profile_s, args.fps, args.scale)}
        print(json.dumps(result["profile"], indent=1), flush=True)
    recordings = result.setdefault("recordings", {})
    for preset in args.presets:
        at_start = provenance()  # the commit the run starts at (one may land while it renders)
        recordings[preset] = {**at_start, **record(preset, args.duration, args.fps, args.scale, args.work)}
        print(json.dumps(recordings[preset]), flush=True)
        RESULTS.write_text(json.dumps({**result, **provenance()}, indent=1))
    RESULTS.write_text(json.dumps({**result, **provenance()}, indent=1))
    print(f"-> {RESULTS}")


if __name__ == "__main__":
    main()
