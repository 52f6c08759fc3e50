"""Write a simulated mission as a recording directory (drivers/recording.py describes the layout).

Deterministic for a seed: every random draw comes from generators seeded by (seed, stream, index),
times come from the simulated clocks, and nothing reads the wall clock.
"""
from __future__ import annotations

import importlib.util
import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np

from companion.eval.trajectory import Trajectory, write_tum
from companion.sim.config import SimConfig
from companion.sim.imu import simulate_imu, write_sbg
from companion.sim.lidar import LidarSimulator
from companion.sim.mission import Mission, build_mission
from drivers.ouster import ScanWriter, write_metadata
from drivers.recording import RecordingMeta

log = logging.getLogger(__name__)
TRUTH_RATE_HZ = 50.0


def write_recording(config: SimConfig, out_dir: str | Path,
                    progress: Callable[[int, str], None] | None = None,
                    timings: dict[str, float] | None = None) -> RecordingMeta:
    """Generate the mission of `config` into out_dir; returns the metadata it wrote.

    `progress(n, stream)` is called as LiDAR scans / camera frames are done. `timings` (if given) receives the
    wall-clock seconds of each stage (for benchmarks; nothing written depends on them).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clock = _StageClock(timings)
    mission = build_mission(config)
    clock.lap("world")
    world, vessel, t0 = mission.world, mission.vessel, config.t0_s
    world.map.to_geotiff(out / "map.tif")
    t_truth = t0 + np.arange(0.0, config.duration_s + 1e-9, 1.0 / TRUTH_RATE_HZ)
    write_tum(out / "truth.tum", Trajectory(t_truth, vessel.pose_at(t_truth)))
    streams: dict = {"cameras": []}
    clock.lap("truth")
    if config.imu.enabled:
        logs, device, _ = simulate_imu(vessel, config.imu, t0, config.duration_s, config.seed)
        write_sbg(out / "imu.sbg", logs)
        streams["imu"] = {"file": "imu.sbg", "format": "sbgecom",
                          "clock": {"offset_s": device.offset_s, "scale": device.scale},
                          "T_vehicle_sensor": config.imu.T_vehicle_sensor.matrix().tolist()}
        clock.lap("imu")
    if config.lidar.enabled:
        streams["lidar"] = _write_lidar(mission, out, progress, clock)
    if config.cameras and importlib.util.find_spec("companion.sim.camera") is not None:
        streams["cameras"] = _write_cameras(mission, out, progress)
        clock.lap("cameras")
    meta = RecordingMeta(
        seed=config.seed, preset=config.preset, origin=config.origin.model_dump(),
        map={"path": "map.tif", "resolution_m": world.map.resolution_m}, duration_s=config.duration_s,
        t0_s=t0, streams=streams, stats=mission_stats(mission))
    meta.save(out)
    return meta


class _StageClock:
    """Accumulates wall-clock seconds per stage into a dict (no-op without one)."""

    def __init__(self, timings: dict[str, float] | None):
        self.timings, self.last = timings, time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now


def _write_lidar(mission: Mission, out: Path, progress, clock: _StageClock) -> dict:
    config = mission.config
    sim = LidarSimulator(mission.world, mission.vessel, config.lidar, config.seed)
    n_scans = int(np.floor(config.duration_s * config.lidar.fps + 1e-9))
    fmt = config.lidar_format
    name = f"lidar.{fmt}"
    if fmt == "pcap":
        write_metadata(sim.info, out / "lidar.json")
    with ScanWriter(out / name, sim.info, fmt=fmt) as writer:
        clock.lap("lidar_setup")
        for frame in map(sim.scan, range(n_scans)):
            clock.lap("lidar_scans")
            writer.write(frame.range_m, np.rint(frame.column_t_s * 1e9).astype(np.int64), frame.reflectivity,
                         frame_id=frame.frame_id)
            clock.lap("lidar_encode")
            if progress:
                progress(1, "lidar")
    return {"file": name, "metadata": "lidar.json" if fmt == "pcap" else None, "format": fmt,
            "T_vehicle_sensor": sim.T_vehicle_sensor.tolist()}


def _write_cameras(mission: Mission, out: Path, progress) -> list[dict]:
    from companion.sim import camera

    config = mission.config
    rig = camera.CameraRig(mission.world, camera.get_cameras(config.duration_s),
                           camera.get_render_style(config.preset), seed=config.seed)
    long_mission = config.duration_s > camera.LONG_MISSION_S
    return camera.record_cameras(rig, mission.vessel.pose_at, config.t0_s, config.duration_s, out,
                                 config.imu.T_vehicle_sensor.matrix(), label_every=4 if long_mission else 1,
                                 progress=(lambda n: progress(n, "camera")) if progress else None)


def mission_stats(mission: Mission) -> dict[str, float]:
    """Route and motion summary over the mission (what the preset promised, as generated)."""
    config, vessel = mission.config, mission.vessel
    t = config.t0_s + np.arange(0.0, config.duration_s, 0.1)
    state = vessel.state(t)
    xy = state.T_map_vehicle[:, :2, 3]
    shore = mission.world.waterline_map.distance_to_coast_m(xy)
    rpy = np.degrees(state.rpy_rad)
    return {
        "length_m": float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1))),
        "speed_mps": float(np.linalg.norm(state.velocity_map_mps[:, :2], axis=1).mean()),
        "shore_distance_mean_m": float(np.nanmean(shore)), "shore_distance_max_m": float(np.nanmax(shore)),
        "shore_distance_min_m": float(np.nanmin(shore)),
        "roll_std_deg": float(rpy[:, 0].std()), "pitch_std_deg": float(rpy[:, 1].std()),
        "heave_std_m": float(state.T_map_vehicle[:, 2, 3].std()), "hs_m": mission.world.waves.hs_m,
    }
