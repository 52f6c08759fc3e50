"""Closed loop with ArduPilot Rover SITL (`--model motorboat`), run inside a private network namespace.

    unshare -n sh -c 'ip link set lo up && python -m companion.sitl.harness --ardurover BIN --out r.json \
        [--estimator coastal-kiss]'

Starts `ardurover` (its defaults, then companion/sitl/external_nav.parm and sitl_link.parm), connects
as a GCS on SERIAL0 (tcp 5760), runs the companion daemon on SERIAL1 (tcp 5762), drives a GUIDED
mission along a coastline (companion/sitl/scenario.py, mission.py), switches the simulated GPS off
(SIM_GPS1_ENABLE 0; optionally back on and off again), and writes what happened as JSON: whether the
mission completed, EKF failsafes and absolute-position flags, the EKF's horizontal error against
SIM_STATE truth (lat_int/lon_int), the position fed to the EKF in the autopilot's own time (its
dataflash log: companion/sitl/dataflash.py), the estimator's own error, scans and CPU.

Two estimators (`--estimator`):
- `coastal-kiss` (the product): a preset's simulated world (companion.sim: map, terrain, canopy,
  waves; `--preset`, default kaneohe-short; building it costs about 1 s) is put around the SITL home,
  which sits at the start of the preset's own planned route (25-55 m off its shore); five waypoints
  follow that route every 40 m, at the preset's boat speed (WP_SPEED). The simulated OS1-128 (512 x
  10 Hz by default, `--columns`) has its sweeps rendered, each once it has ended, for where the SITL
  boat was (SIM_STATE extrapolated with its velocity and body rates to each column's time, heave from
  the wave field: companion/sitl/live_lidar.py), in their own process, every `--render-every`-th
  sweep (default every one); a sweep that ends while a render is still running is dropped and
  counted, as the daemon counts the scans it drops while Coastal-KISS is busy. The daemon runs
  Coastal-KISS as it always does (its own process, the product's configuration, the preset's
  satellite map), initialised from the autopilot's GPS position and heading; the LiDAR starts 8 s
  after the GPS's first fix, when the autopilot's heading has the magnetic declination in it.
  `--no-kiss-deskew` turns the odometry's deskew off (without it fast turns smear the sweep). The
  daemon gets SIM_STATE's gyro and accelerometer as ImuSamples (10 Hz, as they arrive; `--no-imu`
  leaves them out): Coastal-KISS predicts KISS-ICP's rotation with the gyro and filters its velocity
  with the IMU, and the output is propagated with the IMU between estimates (at constant velocity
  with `--no-imu`). `--param NAME=VALUE` sets
  autopilot parameters at start, `--gps-off-delay` moves the GPS loss off the turn at the middle
  waypoint.
- `visual` (a boat with cameras and no LiDAR): the same world and route, seen by three cameras on the
  mast (forward, port, starboard; 480 x 300), each rendered once a second for where the SITL boat is
  (companion/sitl/live_camera.py, its own process) with its ground-truth label image, which the
  daemon's visual estimator uses instead of the segmenter (labels-only: perception is measured apart,
  on real photographs). SIM_STATE's IMU (10 Hz) and attitude (its heading 1.5 deg off, as the
  simulator's SBG model draws it) go to the daemon; the visual estimator runs in its own process,
  initialised from the autopilot's GPS, with the preset's map.
- `noisy-truth` (a stand-in of known error): the SITL truth plus time-correlated position noise and an
  odometry-like velocity error, on 10 Hz scan markers, off the O'ahu north shore.

SITL runs at real time (no --speedup): the daemon stamps and propagates on the host clock, so a
simulation running slower than the wall clock would make every velocity we send wrong by that factor.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import logging
import math
import os
import resource
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from typing import cast
from pathlib import Path
from collections.abc import AsyncIterator, Callable

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from companion.config import VISUAL_MODES, Config, VisualMode
from companion.daemon import Daemon
from companion.health import SdNotify
from companion.inputs import Inputs
from companion.sitl.dataflash import autopilot_view
from companion.frames import wrap_angle_rad
from companion.sim.camera_model import default_cameras
from companion.sim.config import SimConfig
from companion.sitl.live_camera import CameraRenderProcess
from companion.sitl.live_lidar import LidarRenderProcess
from companion.sitl.mission import Gcs, GpsSchedule, SharedTruth, in_gps_off, mission
from companion.sitl.scenario import STAND_IN, Scenario, preset_scenario
from companion.sitl.synthetic import T_VEHICLE_IMU
from companion.types import AttitudeSample, CameraFrame, ImuSample, LidarScan, PoseEstimate

log = logging.getLogger("companion.sitl")
PARM = Path(__file__).with_name("external_nav.parm")
LINK_PARM = Path(__file__).with_name("sitl_link.parm")
IMU_POLL_S = 0.01  # how often the LiDAR stream passes on new SIM_STATE IMU samples
CAMERAS = default_cameras(3, scale=0.5)  # visual: forward, port, starboard, 480 x 300 (as bench_visual)
CAMERA_PERIOD_S = 1.0  # visual: one frame per camera per second (the rate bench_visual measures at)


class NoisyTruth:
    """Stand-in estimator: SITL truth + AR(1) position noise (sigma_m per axis, correlation time tau_s),
    the slowly varying error of a map-aligned pose; its velocity is the true velocity plus white noise
    (velocity_sigma_mps per axis), the error of a velocity from scan-to-scan odometry (Coastal-KISS
    takes it from KISS-ICP's displacement over 1 s, not from the map-aligned pose)."""

    def __init__(
        self,
        truth: SharedTruth,
        sigma_m: float = 0.5,
        tau_s: float = 5.0,
        velocity_sigma_mps: float = 0.1,
        seed: int = 1,
    ):
        self.truth, self.sigma_m, self.tau_s = truth, sigma_m, tau_s
        self.velocity_sigma_mps = velocity_sigma_mps
        self.rng = np.random.default_rng(seed)
        self.noise = np.zeros(2)
        self.errors_m: list[tuple[float, float]] = []
        self._last_t_s: float | None = None

    def initialize(self, t_s, T_map_vehicle, velocity_map_mps=None, cov_6x6=None) -> None:
        pass

    def add_scan(self, scan: LidarScan) -> list[PoseEstimate]:
        T = self.truth.T_at(scan.t_s)
        if T is None or (self._last_t_s is not None and scan.t_s <= self._last_t_s):
            return []
        dt = 0.1 if self._last_t_s is None else scan.t_s - self._last_t_s
        self._last_t_s = scan.t_s
        a = math.exp(-dt / self.tau_s)
        self.noise = a * self.noise + math.sqrt(1 - a * a) * self.sigma_m * self.rng.standard_normal(2)
        T[:2, 3] += self.noise
        v = self.truth.v_map_mps.copy()
        v[:2] += self.velocity_sigma_mps * self.rng.standard_normal(2)
        self.errors_m.append((scan.t_s, float(np.linalg.norm(self.noise))))
        cov = np.diag([self.sigma_m**2, self.sigma_m**2, 1.0, 1e-3, 1e-3, 1e-2])
        return [PoseEstimate(scan.t_s, T, v, cov, 80, 0, "noisy-truth")]


async def scan_markers():
    """10 Hz scan markers on the host clock (the estimator reads the truth itself)."""
    while True:
        t = time.monotonic()
        yield LidarScan(t, int(t * 1e9), np.zeros((1, 1), np.float32), np.zeros((1, 1, 3), np.float32), np.full(1, t))
        await asyncio.sleep(0.1)


def start_sitl(binary: str, defaults: list[str], workdir: Path, scenario: Scenario) -> subprocess.Popen:
    parms = ",".join([*defaults, str(PARM), str(LINK_PARM)])
    home = scenario.home
    cmd = [
        binary,
        "--model",
        "motorboat",
        "--defaults",
        parms,
        "--home",
        f"{home.lat_deg:.8f},{home.lon_deg:.8f},0,{scenario.home_heading_deg:.1f}",
        "-I0",
        "--wipe",
    ]
    log.info("starting %s", " ".join(cmd))
    return subprocess.Popen(
        cmd,
        cwd=workdir,
        stdin=subprocess.DEVNULL,
        stdout=open(workdir / "sitl.log", "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


async def rendered_scans(
    renderer: LidarRenderProcess,
    truth: SharedTruth,
    counters: collections.Counter,
    render_every: int = 1,
    start: Callable[[], bool] = lambda: True,
    imu: bool = True,
) -> AsyncIterator[LidarScan | ImuSample]:
    """The simulated LiDAR's sweeps (every render_every-th of its fixed 10 Hz grid) from when start()
    is first true, each rendered once it has ended from the truth sample nearest its middle. Sweeps
    that end while a render is still running are dropped (counters["sweeps_dropped_render_busy"]);
    rendering runs in its own process. With imu, SIM_STATE's gyro and accelerometer (body FRD, 10 Hz)
    go out as ImuSamples as they arrive, as an IMU would."""
    loop = asyncio.get_running_loop()
    while not start():
        await asyncio.sleep(0.1)
    truth.imu.clear()
    next_k = -(-renderer.frame_at(time.monotonic()) // render_every) * render_every
    while True:
        while imu and truth.imu:
            yield truth.imu.popleft()
        newest = renderer.frame_at(time.monotonic()) - 1  # the newest sweep that has ended
        newest -= newest % render_every
        if newest < next_k:
            wait_s = max(renderer.sweep_end_s(next_k) - time.monotonic(), 0.0) + 1e-3
            await asyncio.sleep(min(wait_s, IMU_POLL_S) if imu else wait_s)
            continue
        counters["sweeps_dropped_render_busy"] += (newest - next_k) // render_every
        next_k = newest + render_every
        sample = truth.nearest(renderer.sweep_end_s(newest) - 0.5 / renderer.fps)
        if sample is None:
            counters["sweeps_without_truth"] += 1
            continue
        scan = await loop.run_in_executor(None, renderer.render, sample, newest)
        if scan is not None:
            counters["scans_rendered"] += 1
            yield scan


async def rendered_frames(
    renderer: CameraRenderProcess,
    truth: SharedTruth,
    counters: collections.Counter,
    period_s: float,
    start: Callable[[], bool] = lambda: True,
) -> AsyncIterator[CameraFrame | ImuSample | AttitudeSample]:
    """Every camera's frame every period_s from when start() is first true, rendered (in its own
    process, while the IMU flows on) from the newest truth sample; a frame time that passes while a
    render is still running is skipped (counters["frames_dropped_render_busy"]). SIM_STATE's IMU and
    attitude go out as they arrive, as the SBG's would."""
    loop = asyncio.get_running_loop()
    while not start():
        await asyncio.sleep(0.1)
    truth.imu.clear()
    truth.attitude.clear()
    next_s, rendering = time.monotonic(), None
    while True:
        while truth.imu or truth.attitude:
            queue = truth.imu if truth.imu else truth.attitude
            yield queue.popleft()
        if rendering is not None and rendering.done():
            for frame in rendering.result() or []:
                counters["frames_rendered"] += 1
                yield frame
            rendering = None
        now = time.monotonic()
        if rendering is None and now >= next_s:
            missed = int((now - next_s) // period_s)
            counters["frames_dropped_render_busy"] += missed
            next_s += (missed + 1) * period_s
            sample = truth.nearest(now)
            if sample is None:
                counters["frames_without_truth"] += 1
            else:
                rendering = loop.run_in_executor(None, renderer.render, sample)
        await asyncio.sleep(IMU_POLL_S)


class ObservedDaemon(Daemon):
    """The daemon, keeping every estimate of its active estimator (t_s, position, quality) for the report."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.estimates: list[PoseEstimate] = []
        self.initial_poses: list[tuple[float, np.ndarray]] = []  # what the estimator was (re)initialised with

    def _on_estimates(self, worker, future) -> None:
        if not future.cancelled() and future.exception() is None and worker.name == self.active:
            self.estimates.extend(future.result() or [])
        super()._on_estimates(worker, future)

    def _initial_pose(self, t_s: float):
        start = super()._initial_pose(t_s)
        if start is not None:
            self.initial_poses.append((t_s, start[0].copy()))
        return start


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a live process (Linux /proc), None when it cannot be read."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _rms_max(errors: list[float]) -> tuple[float | None, float | None]:
    if not errors:
        return None, None
    return float(np.sqrt(np.mean(np.square(errors)))), float(max(errors))


def _errors(samples, truth: SharedTruth) -> list[tuple[float, float]]:
    """(t_s, horizontal error) of (t_s, position) samples against the truth at their own times."""
    out = []
    for t_s, p in samples:
        T = truth.T_at(t_s)
        if T is not None:
            out.append((t_s, float(np.linalg.norm(p[:2] - T[:2, 3]))))
    return out


def _pose_error(t_s: float, T: np.ndarray, T_true: np.ndarray | None) -> dict:
    if T_true is None:
        return {"t_s": round(t_s, 1)}
    yaw_rad = wrap_angle_rad(math.atan2(T[1, 0], T[0, 0]) - math.atan2(T_true[1, 0], T_true[0, 0]))
    return {
        "t_s": round(t_s, 1),
        "position_error_m": round(float(np.linalg.norm(T[:2, 3] - T_true[:2, 3])), 2),
        "yaw_error_deg": round(math.degrees(float(yaw_rad)), 2),
    }


def _velocity_yaw_errors(estimates: list[PoseEstimate], truth: SharedTruth) -> dict:
    """RMS / max of the estimates' horizontal velocity error [m/s] and yaw error [deg] against the
    nearest SIM_STATE (10 Hz)."""
    v_err, yaw_err = [], []
    for e in estimates:
        s = truth.nearest(e.t_s)
        if s is None or abs(s.t_s - e.t_s) > 0.1:
            continue
        v_err.append(float(np.linalg.norm(e.velocity_map_mps[:2] - s.velocity_map_mps[:2])))
        yaw_err.append(abs(_pose_error(0.0, e.T_map_vehicle, s.T_map_vehicle)["yaw_error_deg"]))
    (v_rms, v_max), (y_rms, y_max) = _rms_max(v_err), _rms_max(yaw_err)
    return {
        "velocity_error_rms_mps": v_rms,
        "velocity_error_max_mps": v_max,
        "yaw_error_rms_deg": y_rms,
        "yaw_error_max_deg": y_max,
        "n": len(v_err),
    }


def _trace(errors: list[tuple[float, float]], t_ref_s: float, period_s: float = 2.0) -> list[tuple[float, float]]:
    """(t - t_ref, error) every period_s, for the report."""
    out, next_t = [], -math.inf
    for t, e in errors:
        if t >= next_t:
            out.append((round(t - t_ref_s, 1), round(e, 2)))
            next_t = t + period_s
    return out


@dataclass
class Loop:
    """What one closed-loop run is made of (for the report)."""

    daemon: Daemon
    estimator_errors: Callable[[], list[tuple[float, float]]]  # the estimator's own (t_s, horizontal error)
    renderer: LidarRenderProcess | CameraRenderProcess | None = None
    counters: collections.Counter = field(default_factory=collections.Counter)
    start_state: str = "tracking"  # the daemon's link state the mission starts in


def build_loop(
    estimator: str,
    scenario: Scenario,
    gcs: Gcs,
    sigma_m: float,
    render_every: int,
    kiss_deskew: bool = True,
    imu: bool = True,
    settle_s: float = 8.0,
    visual_mode: VisualMode = "hierarchy",
) -> Loop:
    """The daemon and its inputs. coastal-kiss: the LiDAR starts settle_s after the GPS's first 3D fix,
    so the daemon initialises Coastal-KISS from a heading with the magnetic declination applied (at the
    first fix GLOBAL_POSITION_INT.hdg was 9.6 degrees off SIM_STATE's yaw at Kane'ohe: the declination)."""
    truth = gcs.truth
    config = Config()
    config.mavlink.endpoint = "tcp:127.0.0.1:5762"
    config.daemon.status_interval_s = 5.0
    if estimator == "noisy-truth":
        stand_in = NoisyTruth(truth, sigma_m=sigma_m)
        inputs = Inputs(measurements=scan_markers, paced=False, finite=False, origin=scenario.map_origin)
        daemon = Daemon(
            config, inputs, estimator_factory=lambda name: stand_in, notifier=SdNotify(""), record_output=True
        )
        return Loop(daemon, lambda: stand_in.errors_m)
    sim = scenario.sim_config
    counters: collections.Counter = collections.Counter()
    settled = lambda: gcs.gps_fix_s is not None and time.monotonic() - gcs.gps_fix_s > settle_s  # noqa: E731
    if estimator == "visual":
        config.estimator.visual.mode = visual_mode
        return _visual_loop(config, scenario, gcs, counters, settled)
    config.estimator.primary, config.estimator.fallback = "coastal-kiss", "none"
    config.estimator.coastal_kiss.odometry.deskew = kiss_deskew
    renderer = LidarRenderProcess(sim, t0_s=time.monotonic())
    stream = lambda: rendered_scans(renderer, truth, counters, render_every, settled, imu)  # noqa: E731
    return _rendered_loop(
        config, scenario, truth, renderer, counters, stream, T_vehicle_lidar=sim.lidar.T_vehicle_sensor.matrix()
    )


def _rendered_loop(config, scenario, truth, renderer, counters, stream, start_state="tracking", **sensors) -> Loop:
    """The daemon on a rendered sensor stream (its mounts in sensors), the preset's map and truth."""
    inputs = Inputs(
        measurements=stream,
        paced=False,
        finite=False,
        coastline_map=scenario.coastline_map,
        T_vehicle_imu=T_VEHICLE_IMU,
        truth=truth.T_at,
        origin=scenario.map_origin,
        **sensors,
    )
    daemon = ObservedDaemon(config, inputs, notifier=SdNotify(""), record_output=True)
    return Loop(
        daemon,
        lambda: _errors([(e.t_s, e.position_map_m) for e in daemon.estimates if e.quality > 0], truth),
        renderer,
        counters,
        start_state,
    )


def _visual_loop(config: Config, scenario: Scenario, gcs: Gcs, counters, settled) -> Loop:
    """The visual estimator alone (a boat with cameras and no LiDAR): CAMERAS on the mast, rendered
    every CAMERA_PERIOD_S with their label images (the segmenter bypassed), the SITL IMU and
    attitude, the preset's map; initialised from the autopilot's GPS like Coastal-KISS, once the boat
    is at its cruise speed (the mission starts without waiting for an estimate): the local smoother's
    forward-speed prior is centred on the speed at its start (local.forward_speed_source), so a
    start at rest or while accelerating would hold it at that speed."""
    config.estimator.primary, config.estimator.fallback = "visual", "none"
    sim = cast(SimConfig, scenario.sim_config)
    speed_mps = sim.route.speed_mps
    truth = gcs.truth
    at_cruise = lambda: bool(settled() and np.linalg.norm(truth.v_map_mps[:2]) > 0.95 * speed_mps)  # noqa: E731
    renderer = CameraRenderProcess(sim, CAMERAS, t0_s=time.monotonic())
    stream = lambda: rendered_frames(renderer, truth, counters, CAMERA_PERIOD_S, at_cruise)  # noqa: E731
    return _rendered_loop(
        config, scenario, truth, renderer, counters, stream, "waiting for estimate", cameras=renderer.cameras
    )


def _cpu_report(loop: Loop, sitl_pid: int, wall_s: float) -> dict:
    worker = loop.daemon.workers.get(loop.daemon.primary)
    process = getattr(worker, "_process", None)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu = {"sitl_s": cpu_s(sitl_pid), "harness_and_daemon_s": usage.ru_utime + usage.ru_stime, "wall_s": wall_s}
    if process is not None:
        cpu["estimator_process_s"] = cpu_s(process.pid)
    if loop.renderer is not None:
        what = loop.renderer.what
        cpu[f"{what}_render_s"], cpu[f"{what}_render_startup_s"] = loop.renderer.cpu_s, loop.renderer.startup_cpu_s
    return cpu


def _frame_report(loop: Loop, renderer: CameraRenderProcess) -> dict:
    counters = loop.daemon.counters
    return {
        "rendered": loop.counters["frames_rendered"],
        "render_errors": renderer.counters["errors"],
        "dropped_render_busy": loop.counters["frames_dropped_render_busy"],
        "without_truth": loop.counters["frames_without_truth"],
        "to_estimator": sum(n for k, n in counters.items() if k.startswith("frame_to_visual_")),
        "dropped_estimator_busy": counters["frame_dropped_busy"],
        "estimates": len(getattr(loop.daemon, "estimates", [])),
    }


def _scan_report(loop: Loop) -> dict:
    if isinstance(loop.renderer, CameraRenderProcess):
        return _frame_report(loop, loop.renderer)
    counters = loop.daemon.counters
    out = {
        "to_estimator": counters["LidarScan"],
        "dropped_estimator_busy": counters["scan_dropped_busy"],
        "estimates": len(getattr(loop.daemon, "estimates", [])),
    }
    if loop.renderer is not None:
        out.update(
            rendered=loop.renderer.counters["rendered"],
            render_errors=loop.renderer.counters["errors"],
            dropped_render_busy=loop.counters["sweeps_dropped_render_busy"],
            without_truth=loop.counters["sweeps_without_truth"],
        )
    return out


async def run_loop(
    binary: str,
    defaults: list[str],
    timeout_s: float,
    sigma_m: float,
    estimator: str = "noisy-truth",
    preset: str = "kaneohe-short",
    render_every: int = 1,
    speed_mps: float | None = None,
    lidar_columns: int = 512,
    kiss_deskew: bool = True,
    params: dict | None = None,
    gps: GpsSchedule | None = None,
    imu: bool = True,
    legs: int = 5,
    out_and_back: bool = False,
    visual_mode: VisualMode = "hierarchy",
) -> dict:
    gps = gps or GpsSchedule()
    scenario = (
        STAND_IN
        if estimator == "noisy-truth"
        else preset_scenario(preset, legs=legs, lidar_columns=lidar_columns, out_and_back=out_and_back)
    )
    if speed_mps is None and scenario.sim_config is not None:
        speed_mps = scenario.sim_config.route.speed_mps  # the preset's own boat speed
    workdir = Path(tempfile.mkdtemp(prefix="companion-sitl-"))
    truth = SharedTruth(scenario.map_origin)
    gcs = Gcs(truth)
    loop = build_loop(estimator, scenario, gcs, sigma_m, render_every, kiss_deskew, imu, visual_mode=visual_mode)
    sitl = start_sitl(binary, defaults, workdir, scenario)
    wall0 = time.monotonic()
    try:
        await asyncio.get_running_loop().run_in_executor(None, gcs.connect)
        if speed_mps is not None:
            for name in ("WP_SPEED", "CRUISE_SPEED"):
                gcs.set_param(name, speed_mps)
        for name, value in (params or {}).items():
            gcs.set_param(name, value)
        daemon = loop.daemon
        stop = asyncio.Event()
        pump = asyncio.create_task(gcs.pump())
        daemon_task = asyncio.create_task(daemon.run(stop))
        result = await mission(gcs, daemon, scenario.waypoints_enu, timeout_s, gps, loop.start_state)
        cpu = _cpu_report(loop, sitl.pid, time.monotonic() - wall0)
        stop.set()
        await daemon_task
        pump.cancel()
    finally:
        os.killpg(sitl.pid, signal.SIGTERM)
        sitl.wait(timeout=10)
        if loop.renderer is not None:
            loop.renderer.close()
    off = result["gps_off_s"] or math.inf
    denied = gps.off_intervals(time.monotonic())
    ekf_rms, ekf_max = _rms_max([e for t, e in gcs.ekf_errors if in_gps_off(t, denied)])
    own = loop.estimator_errors()
    own_rms, own_max = _rms_max([e for t, e in own if in_gps_off(t, denied)])
    abs_flag = mavutil.mavlink.EKF_POS_HORIZ_ABS
    report = {
        **result,
        "estimator": estimator,
        "waypoints": len(scenario.waypoints_enu),
        "ekf_abs_position_kept": all(f & abs_flag for t, f in gcs.ekf_flags if t > off),
        "gps_off_total_s": sum(b - a for a, b in denied),
        "failsafe_texts": [t for t in gcs.texts if "failsafe" in t.lower() or "variance" in t.lower()],
        "ekf_error_after_gps_off_rms_m": ekf_rms,
        "ekf_error_after_gps_off_max_m": ekf_max,
        "estimator_error_after_gps_off_rms_m": own_rms,
        "estimator_error_after_gps_off_max_m": own_max,
        "estimator_error_before_gps_off_rms_m": _rms_max([e for t, e in own if t <= off])[0],
        "scans": _scan_report(loop),
        "cpu": cpu,
        "params": params or {},
        "daemon": daemon.stats(),
        "statustexts": gcs.texts[-40:],
        "workdir": str(workdir),
        "autopilot_texts": [t for t in gcs.texts if not t.startswith("CC ")][:80],
    }
    series = {"truth": ([x.t_s for x in truth.samples], [x.p_map_m for x in truth.samples])}
    if daemon.output_log:
        series["output"] = (
            [t for t, T, q in daemon.output_log if q > 0],
            [T[:3, 3] for t, T, q in daemon.output_log if q > 0],
        )
    good = [e for e in getattr(daemon, "estimates", []) if e.quality > 0]
    if good:
        series["estimates"] = ([e.t_s for e in good], [e.position_map_m for e in good])
    view = autopilot_view(workdir / "logs", scenario.map_origin, denied, series)
    report["autopilot_time"] = view
    fed = view.get("fed_after_gps_off", {})
    report["fed_error_autopilot_time_after_gps_off_rms_m"] = fed.get("rms_m")
    report["fed_error_autopilot_time_after_gps_off_max_m"] = fed.get("max_m")
    t_ref = off if math.isfinite(off) else result["mission_start_s"]
    report["ekf_error_trace_s_m"] = _trace(gcs.ekf_errors, t_ref)
    report["estimator_error_trace_s_m"] = _trace(own, t_ref)
    rates = [abs(float(x.omega_vehicle_radps[2])) for x in truth.samples if off - 10.0 < x.t_s < off + 10.0]
    report["truth_yaw_rate_max_degps_around_gps_off"] = math.degrees(max(rates)) if rates else None
    if isinstance(daemon, ObservedDaemon):
        report["initialisations"] = [_pose_error(t - t_ref, T, truth.T_at(t)) for t, T in daemon.initial_poses]
        report["estimator_after_gps_off"] = _velocity_yaw_errors(
            [e for e in daemon.estimates if e.quality > 0 and in_gps_off(e.t_s, denied)], truth
        )
        report["estimator_before_gps_off"] = _velocity_yaw_errors(
            [e for e in daemon.estimates if e.quality > 0 and e.t_s <= off], truth
        )
    if daemon.output_log is not None:  # what the EKF was fed: the propagated 20 Hz output stream
        sent = [(t, T[:3, 3]) for t, T, q in daemon.output_log if q > 0]
        report["output_error_after_gps_off_rms_m"], report["output_error_after_gps_off_max_m"] = _rms_max(
            [e for t, e in _errors(sent, truth) if in_gps_off(t, denied)]
        )
    if scenario.sim_config is not None:
        report["scenario"] = {
            "preset": scenario.sim_config.preset,
            "home_enu": scenario.home_enu,
            "home_heading_deg": scenario.home_heading_deg,
            "waypoints_enu": scenario.waypoints_enu,
            "shore_distance_m": [
                float(d) for d in scenario.coastline_map.distance_to_coast_m(np.array(scenario.waypoints_enu))
            ],
        }
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ardurover", required=True)
    parser.add_argument("--defaults", default="", help="comma-separated default parameter files")
    parser.add_argument("--estimator", choices=("noisy-truth", "coastal-kiss", "visual"), default="noisy-truth")
    parser.add_argument("--preset", default="kaneohe-short", help="coastal-kiss: the simulated world")
    parser.add_argument("--render-every", type=int, default=1, help="coastal-kiss: render every n-th 10 Hz sweep")
    parser.add_argument(
        "--columns",
        type=int,
        choices=(512, 1024, 2048),
        default=512,
        help="coastal-kiss: LiDAR columns per 10 Hz sweep",
    )
    parser.add_argument(
        "--no-kiss-deskew",
        dest="kiss_deskew",
        action="store_false",
        help="coastal-kiss: the odometry's deskew off (the product default; fast turns smear the sweep)",
    )
    parser.add_argument(
        "--no-imu",
        dest="imu",
        action="store_false",
        help="coastal-kiss: no IMU samples (from SIM_STATE) to the daemon: KISS-ICP predicts at "
        "constant velocity, the output is propagated at constant velocity",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=None,
        help="WP_SPEED / CRUISE_SPEED [m/s] (default: the preset's speed; noisy-truth: SITL's)",
    )
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an autopilot parameter set at start (e.g. VISO_POS_M_NSE=1.0); repeatable",
    )
    parser.add_argument(
        "--gps-off-delay", type=float, default=0.0, help="switch the GPS off this long after the middle waypoint [s]"
    )
    parser.add_argument(
        "--gps-cycle",
        type=lambda text: tuple(float(v) for v in text.split(",")),
        default=None,
        metavar="RECOVER_S,ON_S",
        help="after the GPS goes off: back on RECOVER_S later, off again ON_S after that",
    )
    parser.add_argument(
        "--gps-off-after", type=int, default=None, help="the waypoint the GPS goes off after (default: the middle)"
    )
    parser.add_argument("--legs", type=int, default=5, help="coastal-kiss: waypoints, one every 40 m of route")
    parser.add_argument(
        "--out-and-back",
        action="store_true",
        help="coastal-kiss: half the legs along the route, the rest back (turns both ways, shore on both sides)",
    )
    parser.add_argument("--visual-mode", choices=VISUAL_MODES, default="hierarchy", help="visual: the estimator's mode")
    parser.add_argument("--timeout", type=float, default=400.0, help="mission time limit [s]")
    parser.add_argument("--sigma", type=float, default=0.5, help="noisy-truth: stand-in estimator error [m]")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    defaults = [d for d in args.defaults.split(",") if d]
    result = asyncio.run(
        run_loop(
            args.ardurover,
            defaults,
            args.timeout,
            args.sigma,
            args.estimator,
            args.preset,
            args.render_every,
            args.speed,
            args.columns,
            args.kiss_deskew,
            {k: float(v) for k, v in (p.split("=", 1) for p in args.param)},
            GpsSchedule(args.gps_off_delay, args.gps_cycle, args.gps_off_after),
            args.imu,
            args.legs,
            args.out_and_back,
            args.visual_mode,
        )
    )
    args.out.write_text(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
