"""The mission side of the SITL loop: SITL's truth as it arrives, a pymavlink GCS on SERIAL0, the
GPS switched off and on on a schedule, and the GUIDED mission itself."""

from __future__ import annotations

import asyncio
import bisect
import collections
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink import mavutil

from companion.daemon import Daemon
from companion.frames import GeodeticOrigin, LocalFrame
from companion.sitl.live_lidar import TruthSample, truth_from_sim_state
from companion.sitl.scenario import HOME
from companion.types import AttitudeSample, ImuSample

log = logging.getLogger("companion.sitl")

ROVER_GUIDED, ROVER_HOLD = 15, 4


# the IMU's own attitude (an SBG EKF_EULER) from SIM_STATE: its heading one sigma off, as the
# simulator's ImuModel draws it (ekf_heading_error_deg 1.5, roll/pitch 0.1 deg)
EKF_ATTITUDE_STD_RAD = np.radians([0.1, 0.1, 1.5])
EKF_HEADING_OFFSET_RAD = float(EKF_ATTITUDE_STD_RAD[2])
HOLD_GIVE_UP_S = 20.0  # the mission has failed once the boat sits in HOLD this long after GPS off


class SharedTruth:
    """Every SIM_STATE of the run as TruthSamples in the map frame, received at t_s (monotonic)."""

    def __init__(self, map_origin: GeodeticOrigin = HOME):
        self.frame = LocalFrame(map_origin)
        self.samples: list[TruthSample] = []
        self._times: list[float] = []
        self.imu: collections.deque[ImuSample] = collections.deque(maxlen=1000)  # not yet taken by the daemon
        self.attitude: collections.deque[AttitudeSample] = collections.deque(maxlen=1000)  # likewise

    def update(self, msg, now_s: float) -> None:
        self.samples.append(truth_from_sim_state(msg, self.frame, now_s))
        self._times.append(now_s)
        self.imu.append(
            ImuSample(
                now_s,
                int(now_s * 1e6),
                np.array([msg.xacc, msg.yacc, msg.zacc]),
                np.array([msg.xgyro, msg.ygyro, msg.zgyro]),
            )
        )
        self.attitude.append(
            AttitudeSample(
                now_s, int(now_s * 1e6), msg.roll, msg.pitch, msg.yaw + EKF_HEADING_OFFSET_RAD, EKF_ATTITUDE_STD_RAD
            )
        )

    @property
    def T_map_vehicle(self) -> np.ndarray | None:
        return self.samples[-1].T_map_vehicle if self.samples else None

    @property
    def v_map_mps(self) -> np.ndarray:
        return self.samples[-1].velocity_map_mps if self.samples else np.zeros(3)

    def nearest(self, t_s: float) -> TruthSample | None:
        i = bisect.bisect_left(self._times, t_s)
        near = [self.samples[j] for j in (i - 1, i) if 0 <= j < len(self.samples)]
        return min(near, key=lambda s: abs(s.t_s - t_s)) if near else None

    def T_at(self, t_s: float) -> np.ndarray | None:
        """The truth pose at t_s: positions interpolated between samples (SIM_STATE arrives at 10 Hz),
        extrapolated with the velocity beyond the newest (or before the oldest)."""
        if not self.samples:
            return None
        i = bisect.bisect_left(self._times, t_s)
        if 0 < i < len(self.samples):
            a, b = self.samples[i - 1], self.samples[i]
            w = (t_s - a.t_s) / max(b.t_s - a.t_s, 1e-9)
            T = a.T_map_vehicle
            T[:3, 3] = (1 - w) * a.p_map_m + w * b.p_map_m
            return T
        s = self.samples[-1] if i else self.samples[0]
        T = s.T_map_vehicle
        T[:3, 3] += s.velocity_map_mps * (t_s - s.t_s)
        return T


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
        self.gps_fix_s: float | None = None  # first GPS_RAW_INT with a 3D fix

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
            elif kind == "GPS_RAW_INT" and msg.fix_type >= 3 and self.gps_fix_s is None:
                self.gps_fix_s = now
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
            0,
            self.conn.target_system,
            self.conn.target_component,
            mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            0b110111111000,
            int(lat * 1e7),
            int(lon * 1e7),
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def set_param(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(
            self.conn.target_system,
            self.conn.target_component,
            name.encode(),
            value,
            mavutil.mavlink.MAV_PARAM_TYPE_REAL32,
        )


@dataclass
class GpsSchedule:
    """When the simulated GPS goes off and on (host monotonic seconds): off `delay_s` after waypoint
    `after_waypoint` (None: the middle one); with a cycle (recover_s, on_s), back on recover_s after
    that and off again on_s later."""

    delay_s: float = 0.0
    cycle: tuple[float, float] | None = None
    after_waypoint: int | None = None
    switches: list[tuple[float, bool]] = field(default_factory=list)  # (t_s, enabled) as applied

    def plan(self, first_off_s: float) -> list[tuple[float, bool]]:
        if self.cycle is None:
            return [(first_off_s, False)]
        recover_s, on_s = self.cycle
        return [(first_off_s, False), (first_off_s + recover_s, True), (first_off_s + recover_s + on_s, False)]

    def off_intervals(self, end_s: float) -> list[tuple[float, float]]:
        """The (start, end) host times the GPS was off, as applied."""
        out, start = [], None
        for t, enabled in self.switches:
            if not enabled and start is None:
                start = t
            elif enabled and start is not None:
                out.append((start, t))
                start = None
        return out + ([(start, end_s)] if start is not None else [])


def in_gps_off(t_s: float, intervals: list[tuple[float, float]], settle_s: float = 2.0) -> bool:
    """t_s lies in a GPS-off interval, settle_s or more after its start (the switch to external nav)."""
    return any(a + settle_s < t_s <= b for a, b in intervals)


async def mission(
    gcs: Gcs, daemon: Daemon, waypoints: list, timeout_s: float, gps: GpsSchedule, start_state: str = "tracking"
) -> dict:
    """Drive the waypoints once the daemon's link is in start_state (tracking: an estimate is fed;
    "waiting for estimate": the estimator starts under way), switching the GPS as `gps` plans."""
    t0 = time.monotonic()
    while daemon.output.state.value != start_state and time.monotonic() - t0 < 120:
        await asyncio.sleep(0.1)
    reached, gps_off_s, switched_s, held, next_arm_s, external_s = 0, None, None, False, 0.0, 0.0
    pending: list[tuple[float, bool]] = []
    source_sets: list[tuple[float, int | None]] = []
    t_start = last = time.monotonic()
    while reached < len(waypoints) and time.monotonic() - t_start < timeout_s:
        now = time.monotonic()
        source = daemon.output.source_set
        if not source_sets or source_sets[-1][1] != source:
            source_sets.append((now, source))
        if source == daemon.config.mavlink.ekf_source_set_external:
            external_s += now - last
            if gps_off_s is not None and switched_s is None:
                switched_s = now
                log.info("on external navigation %.1f s after GPS off", now - gps_off_s)
        last = now
        ekf_absolute = bool(gcs.ekf_flags) and bool(gcs.ekf_flags[-1][1] & mavutil.mavlink.EKF_POS_HORIZ_ABS)
        if (not gcs.armed or gcs.mode != ROVER_GUIDED) and gps_off_s is None and now > next_arm_s and ekf_absolute:
            # arming before the EKF has an absolute position trips its failsafe (GPS found late)
            gcs.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, ROVER_GUIDED)
            gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)  # SITL: force
            next_arm_s = now + 2.0
        target = waypoints[reached]
        gcs.goto(target)
        T = gcs.truth.T_map_vehicle
        if T is not None and math.dist(T[:2, 3], target) < 8.0:
            reached += 1
            log.info("waypoint %d reached", reached)
            off_after = len(waypoints) // 2 if gps.after_waypoint is None else gps.after_waypoint
            if reached == off_after and not gps.switches and not pending:
                pending = gps.plan(now + gps.delay_s)  # mid-leg, away from the turn at the waypoint
        while pending and now >= pending[0][0]:
            enabled = pending.pop(0)[1]
            gcs.set_param("SIM_GPS1_ENABLE", int(enabled))
            gps.switches.append((now, enabled))
            gps_off_s = now if gps_off_s is None else gps_off_s
            log.info("GPS %s", "on" if enabled else "off")
        if gps_off_s is not None and gcs.mode == ROVER_HOLD:
            held = held or now
            if now - held > HOLD_GIVE_UP_S:
                log.warning("in HOLD for %.0f s after GPS off: mission failed", HOLD_GIVE_UP_S)
                break
        await asyncio.sleep(0.2)
    return {
        "waypoints_reached": reached,
        "gps_off_s": gps_off_s,
        "hold_after_gps_off": bool(held),
        "mission_start_s": t_start,
        "mission_s": time.monotonic() - t_start,
        "external_nav_s": external_s,
        "switch_delay_s": None if switched_s is None else switched_s - gps_off_s,
        "external_nav_after_gps_off_s": None if switched_s is None else time.monotonic() - switched_s,
        "gps_switches_s": [(t - t_start, enabled) for t, enabled in gps.switches],
        "source_sets_s": [(t - t_start, source) for t, source in source_sets],
    }
