"""Write a simulated mission as a recording directory (drivers/recording.py describes the layout).

Deterministic for a seed: every random draw comes from generators seeded by (seed, stream, index),
times come from the simulated clocks, and nothing reads the wall clock. The cameras render in a
second (spawned) process that rebuilds the mission from the same SimConfig, concurrently with the
LiDAR in this one; the two write disjoint files.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import time
import traceback
from pathlib import Path
from collections.abc import Callable

import numpy as np

from companion.eval.trajectory import Trajectory, write_tum
from companion.sim.config import SimConfig
from companion.sim.imu import simulate_imu, write_sbg
from companion.sim.lidar import LidarSimulator
from companion.sim.mission import Mission, build_mission
from drivers.ouster import ScanWriter, write_metadata
from drivers.recording import CameraStream, RecordingMeta, load_meta

log = logging.getLogger(__name__)
TRUTH_RATE_HZ = 50.0


def write_recording(
    config: SimConfig,
    out_dir: str | Path,
    progress: Callable[[int, str], None] | None = None,
    timings: dict[str, float] | None = None,
) -> RecordingMeta:
    """Generate the mission of `config` into out_dir; returns the metadata it wrote.

    `progress(n, stream)` is called (in this process) as LiDAR scans / camera frames are done. `timings`
    (if given) receives the wall-clock seconds of each stage (for benchmarks; nothing written depends
    on them): "cameras" is the camera process's own wall time, "cameras_wait" the time spent waiting
    for it after the LiDAR. An error in the camera process is raised here as a RuntimeError that
    carries its traceback.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clock = _StageClock(timings)
    cameras = _CameraProcess(config, out, progress) if config.cameras else None
    try:
        mission = build_mission(config)
        clock.lap("world")
        world, vessel, t0 = mission.world, mission.vessel, config.t0_s
        shipped_map(mission).to_geotiff(out / "map.tif")
        t_truth = t0 + np.arange(0.0, config.duration_s + 1e-9, 1.0 / TRUTH_RATE_HZ)
        write_tum(out / "truth.tum", Trajectory(t_truth, vessel.pose_at(t_truth)))
        streams: dict = {"cameras": []}
        clock.lap("truth")
        if config.imu.enabled:
            logs, device, _ = simulate_imu(vessel, config.imu, t0, config.duration_s, config.seed)
            write_sbg(out / "imu.sbg", logs)
            streams["imu"] = {
                "file": "imu.sbg",
                "format": "sbgecom",
                "clock": {"offset_s": device.offset_s, "scale": device.scale},
                "T_vehicle_sensor": config.imu.T_vehicle_sensor.matrix().tolist(),
            }
            clock.lap("imu")
        if config.lidar.enabled:
            streams["lidar"] = _write_lidar(mission, out, progress, clock, cameras)
        if cameras is not None:
            streams["cameras"], camera_wall_s = cameras.join()
            clock.lap("cameras_wait")
            if timings is not None:
                timings["cameras"] = camera_wall_s
    finally:
        if cameras is not None:
            cameras.close()
    meta = RecordingMeta(
        seed=config.seed,
        preset=config.preset,
        origin=config.origin.model_dump(),
        map={"path": "map.tif", "resolution_m": world.map.resolution_m, "edge": config.map.edge},
        duration_s=config.duration_s,
        t0_s=t0,
        streams=streams,
        stats=mission_stats(mission),
    )
    meta.save(out)
    return meta


def add_cameras(config: SimConfig, out_dir: str | Path, cameras: list, label_every: int = 1) -> RecordingMeta:
    """Render the rig `cameras` (camera_model.SimCamera) into a recording of `config` written without
    cameras (a small or slow rig for tests and benchmarks); recording.yaml gets their streams."""
    out = Path(out_dir)
    entries = _render_cameras(build_mission(config), out, cameras, label_every)
    meta = load_meta(out)
    meta.streams.cameras = [CameraStream(**entry) for entry in entries]
    meta.save(out)
    return meta


def shipped_map(mission: Mission):
    """The map a recording of the mission carries: the overhead view or the waterline (map.edge)."""
    world = mission.world
    return world.waterline_map if mission.config.map.edge == "waterline" else world.map


class _StageClock:
    """Accumulates wall-clock seconds per stage into a dict (no-op without one)."""

    def __init__(self, timings: dict[str, float] | None):
        self.timings, self.last = timings, time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now


def _write_lidar(mission: Mission, out: Path, progress, clock: _StageClock, cameras: _CameraProcess | None) -> dict:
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
            writer.write(
                frame.range_m,
                np.rint(frame.column_t_s * 1e9).astype(np.int64),
                frame.reflectivity,
                frame_id=frame.frame_id,
            )
            clock.lap("lidar_encode")
            if progress:
                progress(1, "lidar")
            if cameras is not None:
                cameras.poll()
    return {
        "file": name,
        "metadata": "lidar.json" if fmt == "pcap" else None,
        "format": fmt,
        "T_vehicle_sensor": sim.T_vehicle_sensor.tolist(),
    }


def _write_cameras(mission: Mission, out: Path, progress) -> list[dict]:
    from companion.sim.camera_model import LONG_MISSION_S, get_cameras

    duration_s = mission.config.duration_s
    label_every = 4 if duration_s > LONG_MISSION_S else 1
    return _render_cameras(mission, out, get_cameras(duration_s), label_every, progress)


def _render_cameras(mission: Mission, out: Path, cameras: list, label_every: int, progress=None) -> list[dict]:
    from companion.sim import camera
    from companion.sim.camera_model import get_render_style

    config = mission.config
    rig = camera.CameraRig(mission.world, cameras, get_render_style(config.preset), seed=config.seed)
    return camera.record_cameras(
        rig,
        mission.vessel.pose_at,
        config.t0_s,
        config.duration_s,
        out,
        config.imu.T_vehicle_sensor.matrix(),
        label_every=label_every,
        progress=(lambda n: progress(n, "camera")) if progress else None,
    )


class _CameraProcess:
    """The camera recording of `config` in a spawned child process (not forked: numba's threading
    layer in this process makes fork unsafe). The child reports ("frames", n), then ("done", (entries,
    wall_s)) or ("error", traceback text) on a queue; poll() forwards its progress to `progress`."""

    def __init__(self, config: SimConfig, out: Path, progress: Callable[[int, str], None] | None):
        ctx = multiprocessing.get_context("spawn")
        self.progress, self.result = progress, None
        self.queue = ctx.Queue()
        self.process = ctx.Process(
            target=_camera_child,
            args=(config, out, self.queue, progress is not None),
            name="companion-sim-cameras",
            daemon=True,
        )
        self.process.start()

    def poll(self, timeout_s: float = 0.0) -> None:
        """Handle the child's messages, waiting up to timeout_s for the first one."""
        try:
            while self.result is None:
                self._handle(*self.queue.get(block=timeout_s > 0, timeout=timeout_s))
                timeout_s = 0.0
        except queue.Empty:
            pass

    def join(self) -> tuple[list[dict], float]:
        """Wait for the child; returns (recording.yaml camera entries, its wall seconds)."""
        while self.result is None:
            alive = self.process.is_alive()
            self.poll(timeout_s=1.0)
            if self.result is None and not alive:
                raise RuntimeError(f"camera process exited with code {self.process.exitcode} without a result")
        self.process.join()
        return self.result

    def close(self) -> None:
        """Stop the child if it still runs (this process failed first)."""
        if self.process.is_alive():
            self.process.terminate()
        self.process.join()
        self.queue.close()

    def _handle(self, kind: str, value) -> None:
        if kind == "frames":
            if self.progress:
                self.progress(value, "camera")
        elif kind == "done":
            self.result = value
        else:
            raise RuntimeError(f"camera process failed:\n{value}")


def _camera_child(config: SimConfig, out: Path, messages, report_progress: bool) -> None:
    """Child process body: rebuild the mission (deterministic) and record its cameras."""
    try:
        wall0 = time.perf_counter()
        progress = (lambda n, _stream: messages.put(("frames", n))) if report_progress else None
        entries = _write_cameras(build_mission(config), out, progress)
        messages.put(("done", (entries, time.perf_counter() - wall0)))
    except BaseException:
        messages.put(("error", traceback.format_exc()))
        raise SystemExit(1) from None


def mission_stats(mission: Mission) -> dict[str, float]:
    """Route and motion summary over the mission (what the preset promised, as generated)."""
    config, vessel = mission.config, mission.vessel
    t = config.t0_s + np.arange(0.0, config.duration_s, 0.1)
    state = vessel.state(t)
    xy = state.T_map_vehicle[:, :2, 3]
    shore = mission.world.waterline_map.distance_to_coast_m(xy)
    canopy = mission.world.map.signed_distance_at(xy)  # to land or overhanging canopy; - under it
    rpy = np.degrees(state.rpy_rad)
    return {
        "length_m": float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1))),
        "speed_mps": float(np.linalg.norm(state.velocity_map_mps[:, :2], axis=1).mean()),
        "shore_distance_mean_m": float(np.nanmean(shore)),
        "shore_distance_max_m": float(np.nanmax(shore)),
        "shore_distance_min_m": float(np.nanmin(shore)),
        "canopy_distance_min_m": float(np.nanmin(canopy)),
        "roll_std_deg": float(rpy[:, 0].std()),
        "pitch_std_deg": float(rpy[:, 1].std()),
        "heave_std_m": float(state.T_map_vehicle[:, 2, 3].std()),
        "hs_m": mission.world.waves.hs_m,
    }
