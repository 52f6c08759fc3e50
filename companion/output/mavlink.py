"""MAVLink 2 external-navigation output to ArduPilot (see ../shared/docs/ardupilot-external-nav.md).

Two layers:
- `MavlinkOutput`: the protocol state machine. Autopilot messages in (`handle`), messages to send out
  (`poll`), every time passed explicitly, no sockets: unit-testable and deterministic.
- `MavlinkLink`: the pymavlink connection (serial / UDP / TCP, MAVLink 2, signing) that carries them.

Frames: our poses are vehicle FLU in the map ENU frame (at `map_origin`); the autopilot wants NED
metres from its EKF origin and body FRD. Positions go map ENU -> WGS84 -> EKF-origin NED exactly
(companion.frames.LocalFrame); attitude and velocity are rotated with the map's axes (the two
tangent planes differ by distance / earth radius, 1.6e-4 rad at 1 km).
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its dialect
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.config import MavlinkConfig
from companion.frames import (
    R_FLU_FRD,
    R_NED_ENU,
    GeodeticOrigin,
    LocalFrame,
    R_ned_frd_from_R_enu_flu,
    ardupilot_ned_m,
    enu_to_ned,
    flu_to_frd,
    heading_ned_to_yaw_enu,
    make_T,
    ned_to_enu,
    rot_from_rpy,
    rpy_from_rot,
)
from companion.output.propagate import PropagatedPose

log = logging.getLogger(__name__)
NO_AUTOPILOT_WARN_S = 10.0  # how long without an autopilot HEARTBEAT before saying so

MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_CMD_DO_SET_GLOBAL_ORIGIN = 611  # newer than pymavlink 2.4.50's common.xml
EKF3_READY_TEXT = "EKF3 IMU0 initialised"
MIN_INTERVAL_S = 0.02  # EKF3 drops samples closer than this
IDLE_POLL_S = 0.005  # shortest wait of the output loop [s]
MAX_GAP_S = 0.3  # longer makes the visual odometry unhealthy
GPS_TIMEOUT_S = 2.0
# EKF3 flags "GPS glitching" until its innovations have passed for 10 s, counted from when GPS data
# first reaches it and again from any innovation failure on another source (calcGpsGoodForFlight in
# AP_NavEKF3_VehicleStatus.cpp): for this long after GPS appears or its source set is taken, the flag
# says nothing about the GPS
GPS_GLITCH_SETTLE_S = 12.0
COMMAND_RETRY_S = 1.0
# a rebooted autopilot is silent while it boots: after a silence this many times its usual interval
# between reads (the median of the last 32; within these bounds) no pose goes out until its boot
# time says which boot it is
SILENCE_INTERVALS, SILENCE_S = 5.0, (0.5, 1.5)
BOOT_CHECK_S = 1.0  # no boot time this long after the request: taken as the same boot, and said
BOOT_BACK_MS = 500  # time_boot_ms going back by more than this is a new boot
UPPER_TRIANGLE = np.triu_indices(6)  # row-major upper triangle: diagonal at 0, 6, 11, 15, 18, 20


class LinkState(enum.Enum):
    WAIT_AUTOPILOT = "waiting for autopilot"
    WAIT_EKF = "waiting for EKF"
    WAIT_ORIGIN = "waiting for origin"
    WAIT_ESTIMATE = "waiting for estimate"
    TRACKING = "tracking"
    LOST = "estimator lost"


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing secret from a file holding it raw or as 64 hex digits."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"{path}: a signing key is 32 raw bytes or 64 hex digits")
    return key


def pose_covariance_urt(cov_6x6_map_flu: np.ndarray) -> list[float]:
    """21-entry upper triangle (x, y, z NED, roll, pitch, yaw FRD) of our (ENU, FLU-rotation) covariance."""
    J = np.zeros((6, 6))
    J[:3, :3], J[3:, 3:] = R_NED_ENU, R_FLU_FRD
    cov = J @ np.asarray(cov_6x6_map_flu, dtype=float) @ J.T
    if not np.all(np.isfinite(cov)):
        return [math.nan] + [0.0] * 20  # NaN in entry 0: unknown
    return [float(c) for c in cov[UPPER_TRIANGLE]]


def quaternion_wxyz(R: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [float(w), float(x), float(y), float(z)]


def yaw_ned_rad(R_ned_frd: np.ndarray) -> float:
    return math.atan2(R_ned_frd[1, 0], R_ned_frd[0, 0])


@dataclass
class RateLimiter:
    """Steady sample times: one every 1/rate_hz, never two under MIN_INTERVAL_S apart."""

    rate_hz: float = 20.0
    next_due_s: float = -math.inf
    last_s: float = -math.inf

    def due(self, now_s: float) -> bool:
        return now_s >= self.next_due_s and now_s - self.last_s >= MIN_INTERVAL_S * 1.1

    def sent(self, now_s: float) -> None:
        period = 1.0 / self.rate_hz
        # keep the phase while nearly on time; re-phase after a late tick or a pause
        late_s = now_s - self.next_due_s
        self.next_due_s = self.next_due_s + period if late_s < 0.25 * period else now_s + period
        self.last_s = now_s

    def sleep_s(self, now_s: float) -> float:
        return max(0.0, max(self.next_due_s, self.last_s + MIN_INTERVAL_S * 1.1) - now_s)


@dataclass
class _Command:
    command: int
    params: tuple
    next_try_s: float = -math.inf
    tries: int = 0


class MavlinkOutput:
    """The external-navigation protocol: origin handshake, source sets, health and the pose stream.

    `pose_at(t_s)` gives the propagated pose at a data-clock time (PosePropagator.sample);
    data time + clock_offset_s = the companion's monotonic clock, which every `now_s` is in.
    """

    def __init__(
        self,
        config: MavlinkConfig,
        map_origin: GeodeticOrigin,
        pose_at: Callable[[float], PropagatedPose | None],
        clock_offset_s: float = 0.0,
        on_autopilot_restart: Callable[[], None] = lambda: None,
    ):
        self.config = config
        self.on_autopilot_restart = on_autopilot_restart  # e.g. start a new reset_counter
        self.map_origin = map_origin
        self.map_frame = LocalFrame(map_origin)
        self.pose_at = pose_at
        self.clock_offset_s = clock_offset_s
        self.state = LinkState.WAIT_AUTOPILOT
        self.limiter = RateLimiter(config.rate_hz)
        self.counters: collections.Counter = collections.Counter()
        self.target_system: int | None = None  # the autopilot's system id, pinned at its first HEARTBEAT
        self._foreign_sources: set[tuple[int, int]] = set()
        self._first_poll_s: float | None = None
        self._no_autopilot_warned = False
        self.ekf_ready = False
        self.ekf_flags = 0
        self._last_rx_s: float | None = None  # the autopilot's newest message
        self._rx_gaps_s: collections.deque = collections.deque(maxlen=32)  # between its newest messages
        self._silence_limit_s = SILENCE_S[1]
        self._boot_ms: int | None = None  # its newest time_boot_ms
        self._boot_check_s: float | None = None  # since when its boot is in question (poses held)
        self._attitude_lost = False
        self.ekf_origin: GeodeticOrigin | None = None
        self.gps_fix_type = 0
        self.gps_last_s = -math.inf
        self.gps_good_since_s: float | None = None
        self.gps_lat_lon_deg: tuple[float, float] | None = None
        self.gps_heading_deg: float | None = None
        self.gps_velocity_ned_mps: np.ndarray | None = None  # the autopilot's (GLOBAL_POSITION_INT)
        self.gps_error_m: float | None = None  # our horizontal error against GPS, while GPS is good
        self.source_set: int | None = None  # the set the autopilot acknowledged
        self.estimator_healthy = False
        self._ekf_ready_s: float | None = None
        self._glitch_since_s: float | None = None
        self._gps_first_s: float | None = None
        self._gps_fix_first_s: float | None = None
        self._gps_set_since_s: float | None = None  # when the autopilot acknowledged the GPS source set
        self._next_heartbeat_s = -math.inf
        self._next_origin_s = -math.inf
        self._streams_requested = False
        self._pending: dict[int, _Command] = {}
        self._outbox: list = []
        self.last_sent: dict | None = None  # what the newest pose message carried (for status/latency)

    # ----- inputs ---------------------------------------------------------------------------------

    def handle(self, msg, now_s: float) -> None:
        """Take one message from the link: only the autopilot's (see _from_autopilot) are used."""
        if not self._from_autopilot(msg):
            return
        kind = msg.get_type()
        self.counters[f"rx_{kind}"] += 1
        self._on_arrival(msg, now_s)
        if kind == "STATUSTEXT" and EKF3_READY_TEXT in str(msg.text):
            if self.ekf_ready:
                self._autopilot_restarted("its EKF initialised again")
            self._set_ekf_ready(now_s)
        elif kind == "EKF_STATUS_REPORT":
            self.ekf_flags = msg.flags
            if msg.flags & mavlink.EKF_ATTITUDE:
                self._set_ekf_ready(now_s)
            elif self.ekf_ready and msg.flags & mavlink.EKF_UNINITIALIZED:
                self._autopilot_restarted("its EKF reports uninitialised")
            self._on_attitude_flag(bool(msg.flags & mavlink.EKF_ATTITUDE))
            self._on_glitch_flag(bool(msg.flags & mavlink.EKF_GPS_GLITCHING), now_s)
        elif kind == "GPS_GLOBAL_ORIGIN" and (msg.latitude or msg.longitude):
            self._set_ekf_origin(GeodeticOrigin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3))
        elif kind == "GPS_RAW_INT":
            self._on_gps(msg, now_s)
        elif kind == "GLOBAL_POSITION_INT":
            self.gps_velocity_ned_mps = 0.01 * np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if msg.hdg != 65535:
                self.gps_heading_deg = msg.hdg * 0.01
        elif kind == "COMMAND_ACK" and msg.command in self._pending:
            self._on_ack(msg, now_s)

    def _on_arrival(self, msg, now_s: float) -> None:
        """Every autopilot message: after a silence (a reboot looks like one) its boot is in question
        until a time_boot_ms answers (SYSTEM_TIME is asked for); a time_boot_ms that goes back is a
        new boot."""
        if self._last_rx_s is not None:
            gap_s = now_s - self._last_rx_s
            if gap_s > self._silence_limit_s and self._boot_check_s is None:
                self._boot_check_s = now_s
                self.counters["boot_checks"] += 1
                request = (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,)
                self._outbox.append(self._command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, request))
            if gap_s > 1e-3:  # not the messages of one read
                self._rx_gaps_s.append(gap_s)
                if len(self._rx_gaps_s) >= 8:  # the longest limit until then
                    usual_s = float(np.median(self._rx_gaps_s))
                    self._silence_limit_s = min(max(SILENCE_INTERVALS * usual_s, SILENCE_S[0]), SILENCE_S[1])
        self._last_rx_s = now_s
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is None:
            return
        previous_ms, self._boot_ms, self._boot_check_s = self._boot_ms, int(boot_ms), None
        if previous_ms is not None and boot_ms < previous_ms - BOOT_BACK_MS:
            self._autopilot_restarted(
                f"its boot time went back from {previous_ms / 1e3:.1f} s to {boot_ms / 1e3:.1f} s"
            )

    def _boot_in_question(self, now_s: float) -> bool:
        """Silent for longer than _silence_limit_s, or back from a silence with no boot time yet (given
        up after BOOT_CHECK_S: an autopilot that never sends one is taken at its word)."""
        if self._last_rx_s is not None and now_s - self._last_rx_s > self._silence_limit_s:
            return True
        if self._boot_check_s is not None and now_s - self._boot_check_s > BOOT_CHECK_S:
            self._boot_check_s = None
            self.counters["boot_check_unanswered"] += 1
            log.warning(
                "no boot time (SYSTEM_TIME) from the autopilot %.0f s after a silence: taken as the same boot",
                BOOT_CHECK_S,
            )
        return self._boot_check_s is not None

    def _on_attitude_flag(self, attitude: bool) -> None:
        """An EKF that loses its attitude for a while is the same boot, origin and all: said, counted."""
        if self.ekf_ready and not attitude and not self._attitude_lost:
            self.counters["ekf_attitude_lost"] += 1
            log.warning("autopilot EKF reports no attitude (the same boot: origin and source set kept)")
        elif attitude and self._attitude_lost:
            log.info("autopilot EKF attitude back")
        self._attitude_lost = self.ekf_ready and not attitude

    def _warn_if_no_autopilot(self, now_s: float) -> None:
        """Say, once, when no autopilot HEARTBEAT has come NO_AUTOPILOT_WARN_S after the first poll."""
        self._first_poll_s = now_s if self._first_poll_s is None else self._first_poll_s
        waited_s = now_s - self._first_poll_s
        if self.target_system is None and not self._no_autopilot_warned and waited_s >= NO_AUTOPILOT_WARN_S:
            self._no_autopilot_warned = True
            log.warning(
                "no autopilot HEARTBEAT on %s after %.0f s (%d messages from other systems): "
                "is the autopilot there, and is the endpoint's host/port/baud right? (still waiting)",
                self.config.endpoint,
                NO_AUTOPILOT_WARN_S,
                self.counters["rx_before_autopilot"],
            )

    def _from_autopilot(self, msg) -> bool:
        """The autopilot is the system of the first autopilot HEARTBEAT (component 1, a real autopilot
        type), or mavlink.autopilot_system; it stays pinned. Everything else (a GCS, another vehicle,
        a stranger on the link) is counted in rx_foreign and logged once per source."""
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.target_system is None:
            wanted = self.config.autopilot_system
            if not (
                msg.get_type() == "HEARTBEAT"
                and source[1] == mavlink.MAV_COMP_ID_AUTOPILOT1
                and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
                and wanted in (None, source[0])
            ):
                self.counters["rx_before_autopilot"] += 1
                return False
            self.target_system = source[0]
            log.info("autopilot: MAVLink system %d (pinned; other systems are ignored)", source[0])
        if source == (self.target_system, mavlink.MAV_COMP_ID_AUTOPILOT1):
            return True
        self.counters["rx_foreign"] += 1
        if source not in self._foreign_sources:
            self._foreign_sources.add(source)
            log.warning(
                "ignoring MAVLink from system %d component %d (%s): the autopilot is system %d component 1",
                *source,
                msg.get_type(),
                self.target_system,
            )
        return False

    def set_estimator_healthy(self, healthy: bool) -> None:
        self.estimator_healthy = healthy

    # ----- derived state --------------------------------------------------------------------------

    @property
    def gps_good(self) -> bool:
        return self.gps_good_since_s is not None

    def initial_T_map_vehicle(self) -> np.ndarray | None:
        """Vehicle FLU in map ENU for initialising an estimator: autopilot GPS + heading, or config."""
        init = self.config.initial_pose
        if init.source == "config":
            if init.lat_deg is None or init.lon_deg is None or init.heading_deg is None:
                return None
            lat, lon, heading_deg = init.lat_deg, init.lon_deg, init.heading_deg
        else:
            if not self.gps_good or self.gps_lat_lon_deg is None or self.gps_heading_deg is None:
                return None
            if self.gps_last_s - self.gps_good_since_s < init.gps_settle_s:
                return None
            (lat, lon), heading_deg = self.gps_lat_lon_deg, self.gps_heading_deg
        p_enu = self.map_frame.geodetic_to_enu(lat, lon, self.map_origin.alt_m)
        p_enu[2] = 0.0
        yaw = float(heading_ned_to_yaw_enu(math.radians(heading_deg)))
        return make_T(rot_from_rpy(0.0, 0.0, yaw), p_enu)

    def initial_velocity_map_mps(self) -> np.ndarray | None:
        """The autopilot's velocity [m/s, map ENU] while its GPS is good (with initial_T_map_vehicle)."""
        if self.config.initial_pose.source == "config" or not self.gps_good or self.gps_velocity_ned_mps is None:
            return None
        return ned_to_enu(self.gps_velocity_ned_mps)

    def position_ned_m(self, p_map_enu_m: np.ndarray) -> np.ndarray:
        """Map ENU position -> NED metres from the EKF origin, in ArduPilot's own flat-earth frame
        (frames.ardupilot_ne_m), which its GPS and waypoints are in; the map's exact tangent frame is
        0.5 % longer north-south at 21 deg N (25 m at 5 km). Down: the height below the origin."""
        lat, lon, _ = self.map_frame.enu_to_geodetic(p_map_enu_m)
        height_m = self.map_origin.alt_m + p_map_enu_m[2]  # above the map's water plane, not the ellipsoid
        return ardupilot_ned_m(lat, lon, height_m, self.ekf_origin or self.map_origin)

    # ----- output ---------------------------------------------------------------------------------

    def poll(self, now_s: float) -> list:
        """Everything to send at now_s (monotonic seconds): heartbeat, handshake, commands, pose."""
        out, self._outbox = self._outbox, []
        self._warn_if_no_autopilot(now_s)
        if now_s >= self._next_heartbeat_s:
            out.append(
                mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink.MAV_STATE_ACTIVE if self.state == LinkState.TRACKING else mavlink.MAV_STATE_STANDBY,
                    3,
                )
            )
            self._next_heartbeat_s = now_s + 1.0
        if self.target_system is None:
            return out + self._update_state(now_s)
        if not self._streams_requested:
            out += self._stream_requests()
            self._streams_requested = True
        out += self._origin_handshake(now_s)
        self._choose_source_set(now_s)
        out += self._commands(now_s)
        out += self._update_state(now_s)
        if self.limiter.due(now_s):
            out += self._pose_messages(now_s)
        return out

    def sleep_s(self, now_s: float) -> float:
        """How long the caller may sleep before the next poll is useful; at least IDLE_POLL_S, so a
        sample that is due but has no pose to send (no estimate yet, lost) does not spin the loop."""
        return max(IDLE_POLL_S, min(self.limiter.sleep_s(now_s), max(0.0, self._next_heartbeat_s - now_s), 0.05))

    # ----- internals: inputs ----------------------------------------------------------------------

    def _set_ekf_ready(self, now_s: float) -> None:
        if not self.ekf_ready:
            self.ekf_ready, self._ekf_ready_s = True, now_s
            log.info("autopilot EKF initialised")

    def _autopilot_restarted(self, why: str) -> None:
        """A rebooted autopilot (a new EKF) has lost its origin, source set and stream rates: forget
        them, so the handshake runs again (poses wait for the new origin), and tell the owner: poses
        that reached it before this was noticed are in no frame it knows, the next start a new one."""
        self.counters["autopilot_restarts"] += 1
        log.warning("autopilot restarted (%s): sending the origin, source set and stream requests again", why)
        self.ekf_ready, self._ekf_ready_s, self.ekf_origin, self.source_set = False, None, None, None
        self._streams_requested, self._next_origin_s = False, -math.inf
        self._boot_check_s, self._attitude_lost = None, False
        self._gps_first_s = self._gps_fix_first_s = self._gps_set_since_s = None  # its GPS settles again
        self._pending.clear()
        self.on_autopilot_restart()

    def _set_ekf_origin(self, origin: GeodeticOrigin) -> None:
        if origin != self.ekf_origin:
            self.ekf_origin = origin
            log.info("EKF origin %.7f %.7f %.2f m", origin.lat_deg, origin.lon_deg, origin.alt_m)
            self._statustext(f"CC origin {origin.lat_deg:.5f} {origin.lon_deg:.5f}")

    def _on_gps(self, msg, now_s: float) -> None:
        self.gps_fix_type, self.gps_last_s = msg.fix_type, now_s
        self._gps_first_s = now_s if self._gps_first_s is None else self._gps_first_s
        if msg.fix_type >= 3 and self._gps_fix_first_s is None:
            self._gps_fix_first_s = now_s
        good = msg.fix_type >= 3 and not self._glitching(now_s)
        if good:
            self.gps_lat_lon_deg = (msg.lat * 1e-7, msg.lon * 1e-7)
            if msg.cog != 65535 and self.gps_heading_deg is None:
                self.gps_heading_deg = msg.cog * 0.01
            self._update_gps_error(now_s)
        if good and self.gps_good_since_s is None:
            self.gps_good_since_s = now_s
            self._statustext("CC GPS good")
        elif not good and self.gps_good_since_s is not None:
            self._gps_lost("EKF: GPS glitching" if msg.fix_type >= 3 else "no fix")

    def _glitching(self, now_s: float) -> bool:
        """The EKF has flagged the GPS as glitching for GPS_TIMEOUT_S on end (brief flags are ignored)."""
        return self._glitch_since_s is not None and now_s - self._glitch_since_s >= GPS_TIMEOUT_S

    def _gps_settling(self, now_s: float) -> bool:
        """Within GPS_GLITCH_SETTLE_S of the GPS's first fix or of the last switch to its source set."""
        starts = [t for t in (self._gps_fix_first_s, self._gps_set_since_s) if t is not None]
        return bool(starts) and now_s - max(starts) < GPS_GLITCH_SETTLE_S

    def _on_glitch_flag(self, flagged: bool, now_s: float) -> None:
        if not flagged or self._gps_settling(now_s):
            self._glitch_since_s = None
            return
        self._glitch_since_s = self._glitch_since_s if self._glitch_since_s is not None else now_s
        if self._glitching(now_s) and self.gps_good_since_s is not None:
            self._gps_lost("EKF: GPS glitching")  # good again only after gps_recover_s without it

    def _gps_lost(self, why: str) -> None:
        self.gps_good_since_s, self.gps_error_m = None, None
        log.warning("GPS lost (%s)", why)
        self._statustext(f"CC GPS lost ({why})")

    def _update_gps_error(self, now_s: float) -> None:
        pose = self.pose_at(now_s - self.clock_offset_s)
        if pose is None or self.gps_lat_lon_deg is None:
            return
        p_gps = self.map_frame.geodetic_to_enu(*self.gps_lat_lon_deg, self.map_origin.alt_m)
        self.gps_error_m = float(np.linalg.norm(p_gps[:2] - pose.position_map_m[:2]))

    def _on_ack(self, msg, now_s: float) -> None:
        cmd = self._pending[msg.command]
        if msg.command == mavlink.MAV_CMD_SET_EKF_SOURCE_SET:
            if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                if int(cmd.params[0]) == self.config.ekf_source_set_gps and self.source_set != int(cmd.params[0]):
                    self._gps_set_since_s = now_s
                self.source_set = int(cmd.params[0])
                self._statustext(f"CC EKF source set {self.source_set}")
                del self._pending[msg.command]
        elif msg.command == MAV_CMD_DO_SET_GLOBAL_ORIGIN:
            del self._pending[msg.command]  # its ack may say FAILED although it worked: trust GPS_GLOBAL_ORIGIN
        elif msg.result == mavlink.MAV_RESULT_ACCEPTED:
            del self._pending[msg.command]

    # ----- internals: outputs ---------------------------------------------------------------------

    def _statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._outbox.append(mavlink.MAVLink_statustext_message(severity, text[:50].encode()))

    def _stream_requests(self) -> list:
        rates_hz = {
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
            mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,  # its time_boot_ms: a reboot
        }
        return [
            self._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / hz))
            for msg_id, hz in rates_hz.items()
        ]

    def _command_long(self, command: int, params: tuple):
        p = list(params) + [0.0] * (7 - len(params))
        return mavlink.MAVLink_command_long_message(self.target_system, 1, command, 0, *p)

    def _origin_handshake(self, now_s: float) -> list:
        if self.ekf_origin is not None or not self.ekf_ready or now_s < self._next_origin_s:
            return []
        self._next_origin_s = now_s + COMMAND_RETRY_S
        request = self._command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,))
        if self.gps_good and now_s - self._ekf_ready_s < self.config.origin_wait_gps_s:
            return [request]  # a GPS sets the origin itself: read it
        o = self.map_origin
        lat, lon, alt_mm = round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1e3)
        self.counters["origin_sent"] += 1
        return [
            mavlink.MAVLink_set_gps_global_origin_message(self.target_system, lat, lon, alt_mm, 0),
            mavlink.MAVLink_command_int_message(
                self.target_system, 1, 0, MAV_CMD_DO_SET_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0, lat, lon, o.alt_m
            ),
            request,
        ]

    def _choose_source_set(self, now_s: float) -> None:
        if self.gps_good_since_s is not None and now_s - self.gps_last_s > GPS_TIMEOUT_S:
            self._gps_lost("silent")
        cfg = self.config
        if self.ekf_origin is None or (cfg.ekf_source == "switch" and not self._gps_verdict(now_s)):
            return
        # on GPS while it stays good; back to it only once it has been good for gps_recover_s
        on_gps_or_start = self.source_set in (None, cfg.ekf_source_set_gps)
        gps_settled = self.gps_good and (on_gps_or_start or now_s - self.gps_good_since_s >= cfg.gps_recover_s)
        use_gps = cfg.ekf_source == "switch" and gps_settled
        wanted = cfg.ekf_source_set_gps if use_gps else cfg.ekf_source_set_external
        if wanted == cfg.ekf_source_set_external and self.state != LinkState.TRACKING:
            return  # no trusted pose in the stream yet: the EKF would fail over to nothing
        pending = self._pending.get(mavlink.MAV_CMD_SET_EKF_SOURCE_SET)
        if wanted != self.source_set and (pending is None or pending.params[0] != wanted):
            self._pending[mavlink.MAV_CMD_SET_EKF_SOURCE_SET] = _Command(mavlink.MAV_CMD_SET_EKF_SOURCE_SET, (wanted,))

    def _gps_verdict(self, now_s: float) -> bool:
        """Enough seen to choose a source set: a good GPS, or none/no fix for GPS_TIMEOUT_S."""
        if self.gps_good:
            return True
        since = self._gps_first_s if self._gps_first_s is not None else self._ekf_ready_s
        return since is not None and now_s - since >= GPS_TIMEOUT_S

    def _commands(self, now_s: float) -> list:
        out = []
        for cmd in self._pending.values():
            if now_s >= cmd.next_try_s:
                out.append(self._command_long(cmd.command, cmd.params))
                cmd.next_try_s, cmd.tries = now_s + COMMAND_RETRY_S, cmd.tries + 1
        return out

    def _update_state(self, now_s: float) -> list:
        pose = self.pose_at(now_s - self.clock_offset_s)
        if self.target_system is None:
            state = LinkState.WAIT_AUTOPILOT
        elif not self.ekf_ready:
            state = LinkState.WAIT_EKF
        elif self.ekf_origin is None:
            state = LinkState.WAIT_ORIGIN
        elif pose is None and self.state not in (LinkState.TRACKING, LinkState.LOST):
            state = LinkState.WAIT_ESTIMATE
        elif pose is None or pose.quality <= 0 or not self.estimator_healthy:
            state = LinkState.LOST
        else:
            state = LinkState.TRACKING
        if state != self.state:
            log.info("link state: %s -> %s", self.state.value, state.value)
            sev = mavlink.MAV_SEVERITY_WARNING if state == LinkState.LOST else mavlink.MAV_SEVERITY_INFO
            self.state = state
            self._statustext(f"CC {state.value}", sev)
        out, self._outbox = self._outbox, []
        return out

    def _pose_messages(self, now_s: float) -> list:
        if self.state not in (LinkState.TRACKING, LinkState.LOST):
            return []
        pose = self.pose_at(now_s - self.clock_offset_s)
        if self.state == LinkState.LOST and (self.config.lost_action == "stop" or pose is None):
            return []
        if self._boot_in_question(now_s):
            self.counters["poses_held_boot_unknown"] += 1
            return []
        quality = max(1, min(100, pose.quality)) if self.state == LinkState.TRACKING else -1
        usec = int(round((pose.t_s + self.clock_offset_s) * 1e6))
        self.limiter.sent(now_s)
        self.counters["poses_sent"] += 1
        self.last_sent = {"now_s": now_s, "usec": usec, "pose": pose, "quality": quality}
        return self.pose_to_messages(pose, usec, quality)

    def pose_to_messages(self, pose: PropagatedPose, usec: int, quality: int) -> list:
        """ODOMETRY, or VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE, for one propagated pose."""
        p_ned = self.position_ned_m(pose.position_map_m)
        R_ned_frd = R_ned_frd_from_R_enu_flu(pose.T_map_vehicle[:3, :3])
        cov = pose_covariance_urt(pose.cov_6x6)
        if self.config.message == "odometry":
            v_frd = flu_to_frd(pose.T_map_vehicle[:3, :3].T @ pose.velocity_map_mps)
            w_frd = flu_to_frd(pose.angular_rate_flu_radps)
            vel_cov = [math.nan] + [0.0] * 20
            return [
                mavlink.MAVLink_odometry_message(
                    usec,
                    MAV_FRAME_LOCAL_FRD,
                    MAV_FRAME_BODY_FRD,
                    *map(float, p_ned),
                    quaternion_wxyz(R_ned_frd),
                    *map(float, v_frd),
                    *map(float, w_frd),
                    cov,
                    vel_cov,
                    pose.reset_counter,
                    mavlink.MAV_ESTIMATOR_TYPE_LIDAR,
                    quality,
                )
            ]
        roll, pitch, yaw = rpy_from_rot(R_ned_frd)
        v_ned = enu_to_ned(pose.velocity_map_mps)
        return [
            mavlink.MAVLink_vision_position_estimate_message(
                usec, *map(float, p_ned), float(roll), float(pitch), float(yaw), cov, pose.reset_counter
            ),
            mavlink.MAVLink_vision_speed_estimate_message(
                usec, *map(float, v_ned), [math.nan] + [0.0] * 8, pose.reset_counter
            ),
        ]


# ----- transport ----------------------------------------------------------------------------------


def connection_url(endpoint: str) -> tuple[str, dict]:
    """config endpoint -> (pymavlink device, kwargs): serial:DEV:BAUD, udpout:H:P, udpin:H:P, tcp:H:P."""
    if endpoint.startswith("serial:"):
        device, _, baud = endpoint[len("serial:") :].rpartition(":")
        if not device or not baud.isdigit():
            raise ValueError(f"serial endpoint must be serial:DEVICE:BAUD, got {endpoint!r}")
        return device, {"baud": int(baud)}
    if endpoint.split(":", 1)[0] not in ("udpout", "udpin", "udp", "tcp", "tcpin"):
        raise ValueError(f"unknown MAVLink endpoint {endpoint!r} (serial:DEV:BAUD, udpout:H:P, udpin:H:P, tcp:H:P)")
    return endpoint, {}


def carries_signature(msg) -> bool:
    """A MAVLink 2 frame with its signature block (incompat flag 0x01)."""
    buf = msg.get_msgbuf()
    return len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)


class MavlinkLink:
    """A pymavlink MAVLink 2 connection: non-blocking receive, signed send."""

    def __init__(self, config: MavlinkConfig):
        device, kwargs = connection_url(config.endpoint)
        self.conn = mavutil.mavlink_connection(
            device,
            source_system=config.source_system,
            source_component=config.source_component,
            dialect="ardupilotmega",
            autoreconnect=True,
            **kwargs,
        )
        self.conn.mav.robust_parsing = True
        self.counters: collections.Counter = collections.Counter()
        self.signed = config.signing.key_file is not None
        if self.signed:
            allow = None if config.signing.require_signed else (lambda mav, msg_id: True)
            self.conn.setup_signing(
                load_signing_key(config.signing.key_file),
                sign_outgoing=True,
                allow_unsigned_callback=allow,
                link_id=config.signing.link_id,
            )

    def send(self, msg) -> None:
        try:
            self.conn.mav.send(msg)
            self.counters["tx"] += 1
        except OSError as exc:  # a UDP peer not there yet, a serial hiccup: count and go on
            self.counters["tx_error"] += 1
            self._warn_once("tx_error", f"MAVLink send failed: {exc} (retrying; counted in tx_error)")

    def receive(self) -> list:
        """All messages waiting now; bad data (CRC, signature) is counted and dropped."""
        out = []
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except (OSError, mavlink.MAVError) as exc:  # e.g. ECONNREFUSED: nothing listens at a udpout port
                self.counters["rx_error"] += 1
                self._warn_once("rx_error", f"MAVLink receive failed: {exc} (retrying; counted in rx_error)")
                break
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    self._bad_signature("unsigned or badly signed")
                else:
                    self.counters["rx_bad"] += 1
                continue
            if self.signed and carries_signature(msg) and not msg.get_signed():
                # pymavlink lets a badly signed message through when unsigned ones are allowed
                self._bad_signature(f"system {msg.get_srcSystem()}, badly signed")
                continue
            out.append(msg)
        return out

    def _warn_once(self, counter: str, text: str) -> None:
        if self.counters[counter] == 1:
            log.warning(text)
        else:
            log.debug(text)

    def _bad_signature(self, what: str) -> None:
        self.counters["rx_bad_signature"] += 1
        if self.counters["rx_bad_signature"] == 1:
            log.warning(
                "MAVLink: dropped a message with a bad signature (%s; counted in rx_bad_signature): "
                "is mavlink.signing.key_file the autopilot's key?",
                what,
            )

    def close(self) -> None:
        self.conn.close()


def exchange(output: MavlinkOutput, link: MavlinkLink, now_s: float) -> list:
    """One round: hand the autopilot's messages to the protocol, send what it wants sent; returns those."""
    for msg in link.receive():
        output.handle(msg, now_s)
    sent = output.poll(now_s)
    for msg in sent:
        link.send(msg)
    return sent
