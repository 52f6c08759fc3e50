"""Closed loop with ArduPilot Rover SITL (`--model motorboat`), run inside a private network namespace.

    unshare -n sh -c 'ip link set lo up && python -m companion.sitl.harness --ardurover BIN --out r.json'

Starts `ardurover` (its defaults, then companion/sitl/external_nav.parm), connects as a GCS on
SERIAL0 (tcp 5760), runs the companion daemon on SERIAL1 (tcp 5762), drives a GUIDED mission along a
coastline offshore of the home position, switches the simulated GPS off halfway
(SIM_GPS1_ENABLE 0), and writes what happened as JSON: whether the mission completed, EKF failsafes
and absolute-position flags, the EKF's horizontal error against SIM_STATE truth (lat_int/lon_int),
and the estimator's own error.

The estimator here is `NoisyTruth`: the SITL truth plus time-correlated position noise of a chosen
size and an odometry-like velocity, so the loop tests what the autopilot makes of our output for an
estimator of known error (sensor synthesis for the SITL vehicle's own trajectory, which would put
Coastal-KISS itself in the loop, is not wired here).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion.config import Config  # noqa: E402
from companion.daemon import Daemon, Inputs, SdNotify  # noqa: E402
from companion.frames import GeodeticOrigin, LocalFrame, heading_ned_to_yaw_enu, make_T, ned_to_enu, rot_from_rpy  # noqa: E402
from companion.types import LidarScan, PoseEstimate  # noqa: E402

log = logging.getLogger("companion.sitl")
PARM = Path(__file__).with_name("external_nav.parm")
HOME = GeodeticOrigin(21.5975, -158.104, 0.0)  # off the O'ahu north shore, the map origin
ROVER_GUIDED, ROVER_HOLD = 15, 4
# a leg parallel to the coast and back out: ENU metres from home
WAYPOINTS_ENU = [(0.0, -40.0), (60.0, -40.0), (120.0, -30.0), (180.0, -40.0), (240.0, -40.0)]


class SharedTruth:
    """The newest SIM_STATE (position, velocity, yaw) in the map frame, received at t_s (monotonic)."""

    def __init__(self):
        self.frame = LocalFrame(HOME)
        self.t_s: float | None = None
        self.T_map_vehicle: np.ndarray | None = None
        self.v_map_mps = np.zeros(3)

    def update(self, msg, now_s: float) -> None:
        p = self.frame.geodetic_to_enu(msg.lat_int * 1e-7, msg.lon_int * 1e-7, 0.0)
        p[2] = 0.0
        yaw = float(heading_ned_to_yaw_enu(msg.yaw))
        self.t_s, self.T_map_vehicle = now_s, make_T(rot_from_rpy(0.0, 0.0, yaw), p)
        self.v_map_mps = ned_to_enu(np.array([msg.vn, msg.ve, 0.0]))

    def T_at(self, t_s: float) -> np.ndarray | None:
        """The truth pose extrapolated with its velocity to t_s (SIM_STATE arrives at 10 Hz)."""
        if self.T_map_vehicle is None:
            return None
        T = self.T_map_vehicle.copy()
        T[:3, 3] += self.v_map_mps * (t_s - self.t_s)
        return T


class NoisyTruth:
    """Stand-in estimator: SITL truth + AR(1) position noise (sigma_m per axis, correlation time tau_s),
    the slowly varying error of a map-aligned pose; its velocity is the true velocity plus white noise
    (velocity_sigma_mps per axis), the error of a velocity from scan-to-scan odometry (Coastal-KISS
    takes it from KISS-ICP's displacement over 1 s, not from the map-aligned pose)."""

    def __init__(self, truth: SharedTruth, sigma_m: float = 0.5, tau_s: float = 5.0,
                 velocity_sigma_mps: float = 0.1, seed: int = 1):
        self.truth, self.sigma_m, self.tau_s = truth, sigma_m, tau_s
        self.velocity_sigma_mps = velocity_sigma_mps
        self.rng = np.random.default_rng(seed)
        self.noise = np.zeros(2)
        self.errors_m: list[tuple[float, float]] = []
        self._last_t_s: float | None = None

    def initialize(self, t_s, T_map_vehicle) -> None:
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
        cov = np.diag([self.sigma_m ** 2, self.sigma_m ** 2, 1.0, 1e-3, 1e-3, 1e-2])
        return [PoseEstimate(scan.t_s, T, v, cov, 80, 0, "noisy-truth")]


async def scan_markers():
    """10 Hz scan markers on the host clock (the estimator reads the truth itself)."""
    while True:
        t = time.monotonic()
        yield LidarScan(t, int(t * 1e9), np.zeros((1, 1), np.float32), np.zeros((1, 1, 3), np.float32), np.full(1, t))
        await asyncio.sleep(0.1)


def start_sitl(binary: str, defaults: list[str], workdir: Path) -> subprocess.Popen:
    parms = ",".join([*defaults, str(PARM)])
    cmd = [binary, "--model", "motorboat", "--defaults", parms, "--home", f"{HOME.lat_deg},{HOME.lon_deg},0,90",
           "-I0", "--wipe"]
    log.info("starting %s", " ".join(cmd))
    return subprocess.Popen(cmd, cwd=workdir, stdin=subprocess.DEVNULL, stdout=open(workdir / "sitl.log", "w"),
                            stderr=subprocess.STDOUT, start_new_session=True)


class Gcs:
    """The mission side: a pymavlink GCS on SERIAL0."""

    def __init__(self, truth: SharedTruth):
        self.conn = None
        self.truth = truth
        self.texts: list[str] = []
        self.ekf_flags: list[tuple[float, int]] = []
        self.ekf_errors: list[tuple[float, float]] = []
        self.mode: int | None = None
        self.armed = False

    def connect(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                self.conn = mavutil.mavlink_connection("tcp:127.0.0.1:5760", source_system=255, dialect="ardupilotmega")
                if self.conn.wait_heartbeat(timeout=10):
                    break
            except OSError:
                time.sleep(1.0)
        else:
            raise TimeoutError("no heartbeat from SITL")
        for msg_id, hz in ((108, 10), (33, 10), (193, 2), (0, 1)):  # SIM_STATE, GLOBAL_POSITION_INT, EKF_STATUS
            self.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component, cmd, 0, *p)

    def poll(self) -> None:
        now = time.monotonic()
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            kind = msg.get_type()
            if kind == "SIM_STATE":
                self.truth.update(msg, now)
            elif kind == "GLOBAL_POSITION_INT" and self.truth.T_map_vehicle is not None:
                p = self.truth.frame.geodetic_to_enu(msg.lat * 1e-7, msg.lon * 1e-7, 0.0)
                self.ekf_errors.append((now, float(np.linalg.norm(p[:2] - self.truth.T_at(now)[:2, 3]))))
            elif kind == "EKF_STATUS_REPORT":
                self.ekf_flags.append((now, msg.flags))
            elif kind == "STATUSTEXT":
                self.texts.append(str(msg.text))
                log.info("SITL: %s", msg.text)
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.mode = msg.custom_mode
                self.armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    async def pump(self, period_s: float = 0.01) -> None:
        """Read the autopilot's stream as it comes (truth must be fresh for the estimator)."""
        while True:
            self.poll()
            await asyncio.sleep(period_s)

    def goto(self, p_enu) -> None:
        lat, lon, _ = self.truth.frame.enu_to_geodetic(np.array([p_enu[0], p_enu[1], 0.0]))
        self.conn.mav.set_position_target_global_int_send(
            0, self.conn.target_system, self.conn.target_component,
            mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, int(lat * 1e7), int(lon * 1e7), 0,
            0, 0, 0, 0, 0, 0, 0, 0)

    def set_param(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(self.conn.target_system, self.conn.target_component, name.encode(), value,
                                     mavutil.mavlink.MAV_PARAM_TYPE_REAL32)


async def mission(gcs: Gcs, daemon: Daemon, timeout_s: float) -> dict:
    t0 = time.monotonic()
    while daemon.output.state.value != "tracking" and time.monotonic() - t0 < 120:
        await asyncio.sleep(0.1)
    reached, gps_off_s, switched_s, held, next_arm_s, external_s = 0, None, None, False, 0.0, 0.0
    t_start = last = time.monotonic()
    while reached < len(WAYPOINTS_ENU) and time.monotonic() - t_start < timeout_s:
        now = time.monotonic()
        if daemon.output.source_set == daemon.config.mavlink.ekf_source_set_external:
            external_s += now - last
            if gps_off_s is not None and switched_s is None:
                switched_s = now
                log.info("on external navigation %.1f s after GPS off", now - gps_off_s)
        last = now
        if (not gcs.armed or gcs.mode != ROVER_GUIDED) and gps_off_s is None and now > next_arm_s:
            gcs.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, ROVER_GUIDED)
            gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)  # SITL: force
            next_arm_s = now + 2.0
        target = WAYPOINTS_ENU[reached]
        gcs.goto(target)
        T = gcs.truth.T_map_vehicle
        if T is not None and math.dist(T[:2, 3], target) < 8.0:
            reached += 1
            log.info("waypoint %d reached", reached)
            if reached == len(WAYPOINTS_ENU) // 2 and gps_off_s is None:
                gcs.set_param("SIM_GPS1_ENABLE", 0)
                gps_off_s = now
                log.info("GPS off")
        held = held or (gps_off_s is not None and gcs.mode == ROVER_HOLD)
        await asyncio.sleep(0.2)
    return {"waypoints_reached": reached, "gps_off_s": gps_off_s, "hold_after_gps_off": held,
            "mission_s": time.monotonic() - t_start, "external_nav_s": external_s,
            "switch_delay_s": None if switched_s is None else switched_s - gps_off_s,
            "external_nav_after_gps_off_s": None if switched_s is None else time.monotonic() - switched_s}


async def run_loop(binary: str, defaults: list[str], timeout_s: float, sigma_m: float) -> dict:
    workdir = Path(tempfile.mkdtemp(prefix="companion-sitl-"))
    sitl = start_sitl(binary, defaults, workdir)
    truth = SharedTruth()
    try:
        gcs = Gcs(truth)
        await asyncio.get_running_loop().run_in_executor(None, gcs.connect)
        config = Config()
        config.mavlink.endpoint = "tcp:127.0.0.1:5762"
        config.daemon.status_interval_s = 5.0
        estimator = NoisyTruth(truth, sigma_m=sigma_m)
        inputs = Inputs(measurements=scan_markers, paced=False, finite=False, origin=HOME)
        daemon = Daemon(config, inputs, estimator_factory=lambda name: estimator, notifier=SdNotify(""))
        stop = asyncio.Event()
        daemon_task = asyncio.create_task(daemon.run(stop))
        pump = asyncio.create_task(gcs.pump())
        result = await mission(gcs, daemon, timeout_s)
        stop.set()
        await daemon_task
        pump.cancel()
    finally:
        os.killpg(sitl.pid, signal.SIGTERM)
        sitl.wait(timeout=10)
    off = result["gps_off_s"] or math.inf
    ekf_err = [e for t, e in gcs.ekf_errors if t > off + 2.0]
    own_err = [e for t, e in estimator.errors_m if t > off + 2.0]
    abs_flag = mavutil.mavlink.EKF_POS_HORIZ_ABS
    return {
        **result, "waypoints": len(WAYPOINTS_ENU),
        "ekf_abs_position_kept": all(f & abs_flag for t, f in gcs.ekf_flags if t > off),
        "failsafe_texts": [t for t in gcs.texts if "failsafe" in t.lower() or "variance" in t.lower()],
        "ekf_error_after_gps_off_rms_m": float(np.sqrt(np.mean(np.square(ekf_err)))) if ekf_err else None,
        "ekf_error_after_gps_off_max_m": float(max(ekf_err)) if ekf_err else None,
        "estimator_error_after_gps_off_rms_m": float(np.sqrt(np.mean(np.square(own_err)))) if own_err else None,
        "daemon": daemon.stats(), "statustexts": gcs.texts[-40:], "workdir": str(workdir),
        "autopilot_texts": [t for t in gcs.texts if not t.startswith("CC ")][:80],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ardurover", required=True)
    parser.add_argument("--defaults", default="", help="comma-separated default parameter files")
    parser.add_argument("--timeout", type=float, default=400.0, help="mission time limit [s]")
    parser.add_argument("--sigma", type=float, default=0.5, help="stand-in estimator error [m]")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    defaults = [d for d in args.defaults.split(",") if d]
    result = asyncio.run(run_loop(args.ardurover, defaults, args.timeout, args.sigma))
    args.out.write_text(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
