"""LiDAR synthesised live for a vehicle whose pose comes from outside (the ArduPilot SITL boat).

A preset's world (terrain, canopy, waves: companion.sim) is put around the SITL home; each SIM_STATE
becomes a `TruthSample` (vehicle FLU in the map ENU frame); `LiveVessel` stands in for
`companion.sim.vessel.Vessel`, so `LidarSimulator` renders every column of a sweep from where the SITL
boat is at that column's time (the sample extrapolated with its velocity and body rates, heave from
the wave field); `scan_from_frame` turns the simulator's frame into the `LidarScan` that the recording
path (ScanWriter -> pcap -> ScanReader) delivers: ranges quantised to the profile's step, xyz from the
sensor's ray table. `LidarRenderProcess` runs all this in a spawned child process (about 0.07 s CPU
per OS1-128 sweep), so the event loop of the harness and daemon never waits for a render.
"""

from __future__ import annotations

import functools
import logging
import math
import multiprocessing
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from companion.frames import LocalFrame, R_enu_flu_from_R_ned_frd, frd_to_flu, ned_to_enu, rot_from_rpy
from companion.sim.config import MotionConfig, SimConfig
from companion.sim.vessel import VesselState
from companion.sim.world import WaveField
from companion.types import LidarScan

HEAVE_DIFF_S = 0.01  # central difference of the heave along the track
RENDER_TIMEOUT_S = 10.0
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TruthSample:
    """The vehicle (FLU) in the map frame (ENU) at t_s [s, host monotonic]."""

    t_s: float
    p_map_m: np.ndarray  # (3,) the height is not used: the boat floats on the wave field
    velocity_map_mps: np.ndarray  # (3,)
    R_map_vehicle: np.ndarray  # (3, 3)
    omega_vehicle_radps: np.ndarray  # (3,) body rates, FLU

    @property
    def T_map_vehicle(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_map_vehicle, self.p_map_m
        return T


def truth_from_sim_state(msg, frame: LocalFrame, t_s: float) -> TruthSample:
    """A SIM_STATE message (NED/FRD attitude, NED velocity, FRD gyro, lat_int/lon_int) in the map frame."""
    p = frame.geodetic_to_enu(msg.lat_int * 1e-7, msg.lon_int * 1e-7, 0.0)
    p[2] = 0.0
    R = R_enu_flu_from_R_ned_frd(rot_from_rpy(msg.roll, msg.pitch, msg.yaw))
    return TruthSample(
        t_s,
        p,
        ned_to_enu(np.array([msg.vn, msg.ve, msg.vd])),
        R,
        frd_to_flu(np.array([msg.xgyro, msg.ygyro, msg.zgyro])),
    )


class LiveVessel:
    """What LidarSimulator reads of a Vessel (state(t), motion, t0_s) for an externally driven boat.

    state(t) extrapolates `truth` (set before each sweep) to the times t: position with its horizontal
    velocity, attitude with its constant body rates; the height is the wave elevation at the boat
    (its vertical velocity the time derivative of that), so the sensor rides the simulated sea.
    t0_s is the start of sweep 0 (LidarSimulator.column_times_s).
    """

    def __init__(self, waves: WaveField, motion: MotionConfig, t0_s: float = 0.0):
        self.waves, self.motion, self.t0_s = waves, motion, t0_s
        self.truth: TruthSample | None = None

    def state(self, t_s) -> VesselState:
        if self.truth is None:
            raise RuntimeError("LiveVessel.state before any truth sample")
        s = self.truth
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        dt = t - s.t_s
        rot = Rotation.from_matrix(s.R_map_vehicle) * Rotation.from_rotvec(dt[:, None] * s.omega_vehicle_radps)
        xy = s.p_map_m[:2] + dt[:, None] * s.velocity_map_mps[:2]
        z = self.waves.eta_m(xy, t)
        step = HEAVE_DIFF_S * s.velocity_map_mps[:2]
        dz = (self.waves.eta_m(xy + step, t + HEAVE_DIFF_S) - self.waves.eta_m(xy - step, t - HEAVE_DIFF_S)) / (
            2 * HEAVE_DIFF_S
        )
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = rot.as_matrix()
        T[:, :2, 3], T[:, 2, 3] = xy, z
        velocity = np.column_stack([np.broadcast_to(s.velocity_map_mps[:2], xy.shape), dz])
        return VesselState(
            t,
            T,
            velocity,
            np.zeros((len(t), 3)),
            np.tile(s.omega_vehicle_radps, (len(t), 1)),
            rot.as_euler("ZYX")[:, ::-1],
        )


def scan_from_frame(frame, simulator) -> LidarScan:
    """A LidarSimulator frame as the LidarScan a recording of it reads back (drivers.ouster): ranges
    quantised to the profile's range step, xyz = origin + range * direction of each pixel's ray."""
    from ouster.sdk import core

    mask = core.PacketFormat.from_info(simulator.info).field_value_mask("RANGE")
    lsb_mm = mask & -mask  # as ScanWriter encodes and ScanConverter decodes the range field
    range_mm = np.clip(np.round(np.nan_to_num(frame.range_m) * (1000.0 / lsb_mm)) * lsb_mm, 0, mask).astype(np.uint32)
    range_m = (range_mm * 1e-3).astype(np.float32)
    H, W = simulator.shape
    xyz = simulator.origins_sensor.reshape(H, W, 3) + range_m[..., None] * simulator.dirs_sensor.reshape(H, W, 3)
    xyz[range_m <= 0] = 0.0
    t_col = np.asarray(frame.column_t_s, dtype=float)
    return LidarScan(
        t_s=float(t_col[0]),
        t_source_ns=int(round(t_col[0] * 1e9)),
        range_m=range_m,
        xyz_lidar_m=xyz.astype(np.float32),
        column_t_s=t_col,
        reflectivity=frame.reflectivity,
        beam_altitude_rad=np.radians(np.asarray(simulator.info.beam_altitude_angles, dtype=float)),
        frame_id=int(frame.frame_id),
    )


class LiveLidar:
    """The preset's world and LiDAR model around a LiveVessel: render(truth, frame_id) -> LidarScan."""

    def __init__(self, sim_config: SimConfig, t0_s: float):
        from companion.sim.lidar import LidarSimulator
        from companion.sim.mission import build_mission

        mission = build_mission(sim_config)
        self.world = mission.world
        self.vessel = LiveVessel(self.world.waves, sim_config.motion, t0_s)
        self.simulator = LidarSimulator(self.world, self.vessel, sim_config.lidar, sim_config.seed)

    def render(self, truth: TruthSample, frame_id: int) -> LidarScan:
        self.vessel.truth = truth
        return scan_from_frame(self.simulator.scan(frame_id), self.simulator)


def _render_child(conn, make, threads: int) -> None:
    """Child process: build the renderer (make()), then answer each request's arguments with
    (renderer.render(*request), cpu_s) until None."""
    import numba

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    renderer = make()
    conn.send(("ready", time.process_time()))
    while (request := conn.recv()) is not None:
        c0 = time.process_time()
        try:
            result = renderer.render(*request)
            conn.send(("ok", (result, time.process_time() - c0)))
        except Exception as exc:
            conn.send(("error", repr(exc)))


class RenderProcess:
    """A live renderer (built by the picklable make()) in a spawned child process: `render(*request)`
    (blocking; call it from a thread) returns its result or None on a render error; counters:
    rendered, errors; cpu_s: the child's CPU time spent rendering (start-up in startup_cpu_s)."""

    def __init__(self, make, what: str, threads: int = 1, start_timeout_s: float = 120.0):
        ctx = multiprocessing.get_context("spawn")
        self.what = what
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_render_child, args=(child, make, threads), name=f"companion-sitl-{what}", daemon=True
        )
        self._process.start()
        self._lock = threading.Lock()
        status, value = self._recv(start_timeout_s)
        if status != "ready":
            self.close()
            raise RuntimeError(f"{what} render process failed to start: {value}")
        self.startup_cpu_s, self.cpu_s = float(value), 0.0
        self.counters = {"rendered": 0, "errors": 0}

    def render(self, *request):
        with self._lock:
            try:
                self._conn.send(request)
                status, value = self._recv(RENDER_TIMEOUT_S)
            except OSError as exc:
                status, value = "error", repr(exc)
        if status != "ok":
            log.warning("%s not rendered: %s", self.what, value)
            self.counters["errors"] += 1
            return None
        result, cpu_s = value
        self.counters["rendered"] += 1
        self.cpu_s += cpu_s
        return result

    def _recv(self, timeout_s: float) -> tuple[str, object]:
        """The child's next answer; ("error", why) when it died or stayed silent for timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not self._conn.poll(0.1):
            if not self._process.is_alive():
                return "error", f"render process exited with code {self._process.exitcode}"
            if time.monotonic() > deadline:
                return "error", f"no answer from the render process in {timeout_s:.0f} s"
        try:
            return self._conn.recv()
        except EOFError:
            return "error", "render process closed its pipe"

    def close(self) -> None:
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._process.join(timeout=1.0)
        if self._process.is_alive():
            self._process.kill()


class LidarRenderProcess(RenderProcess):
    """LiveLidar in its process. Sweep k of the sensor covers [t0_s + k / fps, + 1 / fps);
    `render(truth, k)` returns its LidarScan or None."""

    def __init__(self, sim_config: SimConfig, t0_s: float, threads: int = 1, start_timeout_s: float = 120.0):
        self.fps, self.t0_s = sim_config.lidar.fps, t0_s
        super().__init__(functools.partial(LiveLidar, sim_config, t0_s), "lidar", threads, start_timeout_s)

    def sweep_end_s(self, frame_id: int) -> float:
        return self.t0_s + (frame_id + 1) / self.fps

    def frame_at(self, t_s: float) -> int:
        """The sweep that is under way at t_s."""
        return int(math.floor((t_s - self.t0_s) * self.fps))
