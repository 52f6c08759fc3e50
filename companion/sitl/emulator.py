"""A pymavlink ArduPilot Rover stand-in on loopback that enforces the external-nav rules.

It plays what ../shared/docs/ardupilot-external-nav.md says the autopilot does, and records every
breach instead of silently misbehaving like the real one:
- ODOMETRY with frame_id != LOCAL_FRD (20) or child_frame_id != BODY_FRD (12) is dropped and counted;
- samples closer than 20 ms (by usec) are dropped and counted; gaps over 300 ms are recorded;
- an origin sent before its EKF is "initialised" (`ekf_init_s` after start, announced with
  STATUSTEXT "EKF3 IMU0 initialised") is ignored; one origin per boot, answered with GPS_GLOBAL_ORIGIN;
  with a GPS it sets the origin itself from its first fix at EKF initialisation;
- a position jump over `jump_m` is accepted only with a new reset_counter, and flagged otherwise;
- signatures are verified when a key is given, unsigned traffic refused when required;
- GPS_RAW_INT / GLOBAL_POSITION_INT / EKF_STATUS_REPORT are emulated from a truth callable; the GPS
  can be switched off and on (`set_gps`), and MAV_CMD_SET_EKF_SOURCE_SET selects the source set;
- SYSTEM_TIME (1 Hz, and on MAV_CMD_REQUEST_MESSAGE) and GLOBAL_POSITION_INT carry the time since
  boot; after a reboot its HEARTBEAT comes at once, every other stream one period later (the worst
  phase: a new boot's first EKF_STATUS_REPORT is 0.5 s after it).

`AutopilotRules` is the pure part (messages and times in, messages out); `AutopilotEmulator` runs it
in a thread on a UDP socket.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.frames import GeodeticOrigin, ardupilot_ned_m
from companion.output.mavlink import (
    EKF3_READY_TEXT,
    MAV_CMD_DO_SET_GLOBAL_ORIGIN,
    MAV_FRAME_BODY_FRD,
    MAV_FRAME_LOCAL_FRD,
    MAX_GAP_S,
    MIN_INTERVAL_S,
)

log = logging.getLogger(__name__)


STREAM_PERIOD_S = {"heartbeat": 1.0, "ekf": 0.5, "gps": 0.2, "origin": 1.0, "system_time": 1.0}


@dataclass(frozen=True)
class Truth:
    """Where the emulated vehicle really is (its GPS reads this)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0
    heading_deg: float = 0.0
    speed_mps: float = 0.0


TruthFn = Callable[[float], Truth]  # monotonic seconds -> truth


@dataclass
class ExternalNavSample:
    arrival_s: float
    usec: int
    p_ned_m: np.ndarray
    q_wxyz: np.ndarray
    v_body_frd_mps: np.ndarray
    reset_counter: int
    quality: int
    pos_var_m2: float


def _rotation_from_q(q_wxyz) -> np.ndarray:
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


@dataclass
class AutopilotRules:
    """The emulated autopilot's behaviour and its record of rule breaches."""

    home: GeodeticOrigin
    truth: TruthFn | None = None
    ekf_init_s: float = 2.0
    gps_enabled: bool = True
    gps_glitching: bool = False  # EKF_STATUS_REPORT's GPS glitch flag, set by tests
    attitude_lost: bool = False  # EKF_STATUS_REPORT without the attitude flag (same boot), set by tests
    gps_settle_s: float = 10.0  # EKF3 also flags it this long after the first fix and each switch to set 1
    jump_m: float = 2.0
    system_id: int = 1
    start_s: float = 0.0
    violations: collections.Counter = field(default_factory=collections.Counter)
    counters: collections.Counter = field(default_factory=collections.Counter)
    events: list = field(default_factory=list)  # (now_s, kind, detail)
    samples: list[ExternalNavSample] = field(default_factory=list)
    gaps: list = field(default_factory=list)  # (start_s, end_s) of gaps over MAX_GAP_S between samples
    origin: GeodeticOrigin | None = None
    origin_set_s: float | None = None
    ekf_ready_s: float | None = None
    source_set: int = 1
    resets_accepted: int = 0
    statustexts: list = field(default_factory=list)  # (now_s, text) received from the companion

    def __post_init__(self):
        self._next = collections.defaultdict(lambda: -math.inf)
        self._out: list = []
        self._gps_settle_from_s: float | None = None  # first fix, then each switch back to set 1
        self._boot_first_sample = 0  # index in samples of this boot's first one

    def reboot(self, now_s: float) -> None:
        """A new boot: the EKF uninitialised for ekf_init_s, origin and source set lost. The record
        (samples, gaps, counters) is kept; this boot's first sample is not compared with the last."""
        self.start_s, self.ekf_ready_s, self.origin, self.origin_set_s, self.source_set = now_s, None, None, None, 1
        self._next.clear()
        self._next.update({name: now_s + period_s for name, period_s in STREAM_PERIOD_S.items() if name != "heartbeat"})
        self._gps_settle_from_s, self._boot_first_sample = None, len(self.samples)
        self.events.append((now_s, "reboot", None))

    # ----- inputs ---------------------------------------------------------------------------------

    def handle(self, msg, now_s: float) -> None:
        kind = msg.get_type()
        self.counters[f"rx_{kind}"] += 1
        if kind == "ODOMETRY":
            self._on_odometry(msg, now_s)
        elif kind == "VISION_POSITION_ESTIMATE":
            self._on_vision_position(msg, now_s)
        elif kind == "SET_GPS_GLOBAL_ORIGIN":
            self._offer_origin(GeodeticOrigin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3), now_s)
        elif kind == "COMMAND_INT" and msg.command == MAV_CMD_DO_SET_GLOBAL_ORIGIN:
            ok = self._offer_origin(GeodeticOrigin(msg.x * 1e-7, msg.y * 1e-7, msg.z), now_s)
            self._ack(msg.command, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED)
        elif kind == "COMMAND_LONG":
            self._on_command(msg, now_s)
        elif kind == "STATUSTEXT":
            self.statustexts.append((now_s, str(msg.text)))

    def set_gps(self, enabled: bool, now_s: float) -> None:
        self.gps_enabled = enabled
        self.events.append((now_s, "gps", enabled))

    # ----- queries --------------------------------------------------------------------------------

    @property
    def ekf_ready(self) -> bool:
        return self.ekf_ready_s is not None

    def ekf_position_ned_m(self, now_s: float) -> np.ndarray | None:
        """The emulated EKF's position: the newest external-nav sample on set 2/3 or without GPS."""
        if self.origin is None:
            return None
        on_external = self.source_set != 1 or not self.gps_enabled
        if on_external:
            return self.samples[-1].p_ned_m if self.samples else None
        t = self.truth(now_s) if self.truth else None
        return None if t is None else ardupilot_ned_m(t.lat_deg, t.lon_deg, self.origin.alt_m, self.origin)

    # ----- outputs --------------------------------------------------------------------------------

    def tick(self, now_s: float) -> list:
        """Messages the autopilot sends at now_s."""
        out, self._out = self._out, []
        if now_s - self.start_s >= self.ekf_init_s and not self.ekf_ready:
            self.ekf_ready_s = now_s
            out.append(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, EKF3_READY_TEXT.encode()))
            truth = self.truth(now_s) if self.truth else None
            if self.gps_enabled and truth is not None:
                origin = GeodeticOrigin(float(truth.lat_deg), float(truth.lon_deg), float(truth.alt_m))
                self._accept_origin(origin, now_s, "gps")
        if self._every("heartbeat", now_s):
            out.append(
                mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_SURFACE_BOAT,
                    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                    0,
                    0,
                    mavlink.MAV_STATE_STANDBY,
                    3,
                )
            )
        if self._every("ekf", now_s):
            out.append(self._ekf_status(now_s))
        if self._every("gps", now_s):
            out += self._gps_messages(now_s)
        if self.origin is not None and self._every("origin", now_s):
            out.append(self._origin_message())
        if self._every("system_time", now_s):
            out.append(self._system_time(now_s))
        self._check_gap(now_s)
        return out + self._out

    # ----- internals ------------------------------------------------------------------------------

    def _every(self, name: str, now_s: float) -> bool:
        if now_s < self._next[name]:
            return False
        self._next[name] = now_s + STREAM_PERIOD_S[name]
        return True

    def _system_time(self, now_s: float):
        return mavlink.MAVLink_system_time_message(0, self._boot_ms(now_s))

    def _boot_ms(self, now_s: float) -> int:
        return int((now_s - self.start_s) * 1e3) & 0xFFFFFFFF

    def _ack(self, command: int, result: int) -> None:
        self._out.append(mavlink.MAVLink_command_ack_message(command, result))

    def _on_command(self, msg, now_s: float) -> None:
        if msg.command == mavlink.MAV_CMD_SET_EKF_SOURCE_SET:
            if int(msg.param1) == 1 and self.source_set != 1:
                self._gps_settle_from_s = now_s
            self.source_set = int(msg.param1)
            self.events.append((now_s, "source_set", self.source_set))
            self._ack(msg.command, mavlink.MAV_RESULT_ACCEPTED)
        elif msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if int(msg.param1) == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and self.origin is not None:
                self._out.append(self._origin_message())
            elif int(msg.param1) == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
                self._out.append(self._system_time(now_s))
            self._ack(msg.command, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self._ack(msg.command, mavlink.MAV_RESULT_ACCEPTED)

    def _offer_origin(self, origin: GeodeticOrigin, now_s: float) -> bool:
        if not self.ekf_ready:
            self.violations["origin_before_ekf"] += 1  # ArduPilot discards it silently
            return False
        if self.origin is not None:
            self.counters["origin_ignored_already_set"] += 1
            return False
        self._accept_origin(origin, now_s, "companion")
        return True

    def _accept_origin(self, origin: GeodeticOrigin, now_s: float, by: str) -> None:
        self.origin, self.origin_set_s = origin, now_s
        self.events.append((now_s, "origin", by))
        self._out.append(self._origin_message())

    def _origin_message(self):
        o = self.origin
        return mavlink.MAVLink_gps_global_origin_message(
            round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1e3), 0
        )

    def _on_odometry(self, msg, now_s: float) -> None:
        if msg.frame_id != MAV_FRAME_LOCAL_FRD or msg.child_frame_id != MAV_FRAME_BODY_FRD:
            self.violations["odometry_bad_frame"] += 1  # ArduPilot drops it silently
            return
        self._accept_sample(
            ExternalNavSample(
                now_s,
                msg.time_usec,
                np.array([msg.x, msg.y, msg.z]),
                np.array(msg.q),
                np.array([msg.vx, msg.vy, msg.vz]),
                msg.reset_counter,
                msg.quality,
                msg.pose_covariance[0],
            ),
            now_s,
        )

    def _on_vision_position(self, msg, now_s: float) -> None:
        x, y, z, w = Rotation.from_euler("ZYX", [msg.yaw, msg.pitch, msg.roll]).as_quat()
        self._accept_sample(
            ExternalNavSample(
                now_s,
                msg.usec,
                np.array([msg.x, msg.y, msg.z]),
                np.array([w, x, y, z]),
                np.zeros(3),
                msg.reset_counter,
                100,
                msg.covariance[0],
            ),
            now_s,
        )

    def _accept_sample(self, s: ExternalNavSample, now_s: float) -> None:
        if s.quality < 0:
            self.counters["quality_failed_dropped"] += 1
            return
        if self.origin is None:
            self.counters["sample_without_origin"] += 1  # the EKF cannot place it yet
        prev = self.samples[-1] if len(self.samples) > self._boot_first_sample else None
        if prev is not None:
            if (s.usec - prev.usec) * 1e-6 < MIN_INTERVAL_S:
                self.violations["sample_under_20ms"] += 1  # EKF3 drops it
                return
            dt = (s.usec - prev.usec) * 1e-6
            predicted = prev.p_ned_m + _rotation_from_q(prev.q_wxyz) @ prev.v_body_frd_mps * dt
            jump_m = float(np.linalg.norm((s.p_ned_m - predicted)[:2]))
            if s.reset_counter != prev.reset_counter:
                self.resets_accepted += 1
                self.events.append((now_s, "reset", s.reset_counter))
            elif jump_m > self.jump_m:
                self.violations["jump_without_reset"] += 1
                self.events.append((now_s, "jump_without_reset", jump_m))
        self.samples.append(s)

    def _check_gap(self, now_s: float) -> None:
        if self.samples and now_s - self.samples[-1].arrival_s > MAX_GAP_S:
            start = self.samples[-1].arrival_s
            if not self.gaps or self.gaps[-1][0] != start:
                self.gaps.append((start, None))

    def close_gaps(self) -> list:
        """Gaps as (start_s, end_s), end None while still open."""
        arrivals = np.array([s.arrival_s for s in self.samples])
        out = []
        for start, _ in self.gaps:
            later = arrivals[arrivals > start]
            out.append((start, float(later[0]) if later.size else None))
        return out

    def _ekf_status(self, now_s: float):
        flags = 0
        if self.ekf_ready:
            flags |= mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL
            flags |= 0 if self.attitude_lost else mavlink.EKF_ATTITUDE
            if self.origin is not None and (self.gps_enabled or self._external_recent(now_s)):
                flags |= mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_PRED_POS_HORIZ_ABS
        else:
            flags = mavlink.EKF_UNINITIALIZED
        settling = (
            self.source_set == 1
            and self._gps_settle_from_s is not None
            and now_s - self._gps_settle_from_s < self.gps_settle_s
        )
        if self.gps_glitching or settling:
            flags |= mavlink.EKF_GPS_GLITCHING
        return mavlink.MAVLink_ekf_status_report_message(flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0)

    def _external_recent(self, now_s: float) -> bool:
        return bool(self.samples) and now_s - self.samples[-1].arrival_s < 7.0

    def _gps_messages(self, now_s: float) -> list:
        t = self.truth(now_s) if self.truth else None
        if not self.gps_enabled or t is None:
            return [mavlink.MAVLink_gps_raw_int_message(int(now_s * 1e6), 0, 0, 0, 0, 65535, 65535, 65535, 65535, 0)]
        if self._gps_settle_from_s is None:
            self._gps_settle_from_s = now_s
        lat, lon = round(t.lat_deg * 1e7), round(t.lon_deg * 1e7)
        cdeg = round(t.heading_deg % 360.0 * 100) % 36000
        return [
            mavlink.MAVLink_gps_raw_int_message(
                int(now_s * 1e6), 3, lat, lon, round(t.alt_m * 1e3), 80, 120, round(t.speed_mps * 100), cdeg, 12
            ),
            mavlink.MAVLink_global_position_int_message(
                self._boot_ms(now_s), lat, lon, round(t.alt_m * 1e3), 0, 0, 0, 0, cdeg
            ),
        ]


class AutopilotEmulator:
    """AutopilotRules served on a loopback UDP port from a background thread."""

    def __init__(
        self,
        rules: AutopilotRules,
        port: int = 0,
        signing_key: bytes | None = None,
        require_signed: bool = False,
        host: str = "127.0.0.1",
    ):
        self.rules = rules
        self.conn = mavutil.mavlink_connection(
            f"udpin:{host}:{port}",
            source_system=rules.system_id,
            source_component=mavlink.MAV_COMP_ID_AUTOPILOT1,
            dialect="ardupilotmega",
        )
        self.port = self.conn.port.getsockname()[1]
        self.endpoint = f"udpout:{host}:{self.port}"
        if signing_key is not None:
            allow = None if require_signed else (lambda mav, msg_id: True)
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=allow, link_id=1)
        self.rejected = collections.Counter()
        self._down_until_s = -math.inf  # link down (and then a reboot, if _reboot_after) until then
        self._reboot_after = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="autopilot-emulator", daemon=True)

    def __enter__(self) -> AutopilotEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        self.rules.start_s = time.monotonic()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()

    def set_gps(self, enabled: bool) -> None:
        with self._lock:
            self.rules.set_gps(enabled, time.monotonic())

    def link_down(self, duration_s: float, reboot: bool = False) -> None:
        """Drop everything both ways for duration_s (a cable out, a radio fade; a power cycle when
        reboot: the autopilot then comes back with a new boot, see AutopilotRules.reboot)."""
        with self._lock:
            self._down_until_s, self._reboot_after = time.monotonic() + duration_s, reboot

    @property
    def signing(self):
        return self.conn.mav.signing

    def _run(self) -> None:
        while not self._stop.is_set():
            self.conn.select(0.005)
            if self._is_down():
                continue
            while (msg := self._recv()) is not None:
                with self._lock:
                    if msg.get_type() == "BAD_DATA":
                        self.rejected[str(getattr(msg, "reason", "bad"))] += 1
                    else:
                        self.rules.handle(msg, time.monotonic())
            try:
                with self._lock:
                    out = self.rules.tick(time.monotonic())
            except Exception:  # a faulty truth callable must not kill the autopilot
                log.exception("emulator tick failed")
                self.rejected["tick_error"] += 1
                out = []
            for m in out:
                if self.conn.clients:
                    self.conn.mav.send(m)

    def _is_down(self) -> bool:
        """While the link is down whatever arrives is dropped; at its end a pending reboot happens."""
        with self._lock:
            now_s = time.monotonic()
            if now_s < self._down_until_s:
                while self._recv() is not None:
                    self.rules.counters["rx_while_down"] += 1
                self.rules._check_gap(now_s)  # tick() does not run while down: the gap is seen here
                return True
            if self._reboot_after:
                self._reboot_after = False
                self.rules.reboot(now_s)
            return False

    def _recv(self):
        try:
            return self.conn.recv_match(blocking=False)
        except (OSError, mavlink.MAVError):
            self.rejected["error"] += 1
            return None
