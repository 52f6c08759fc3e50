"""Coastal-KISS: KISS-ICP odometry bounded by the water plane and by shoreline-to-map registration.

Modes (CoastalKissConfig.mode):
- "kiss-icp": plain KISS-ICP odometry composed onto the initial pose (the baseline);
- "water-plane": odometry between factors plus a roll/pitch/height factor every scan;
- "coastal-kiss": additionally, every `pose_factor_every`-th scan, the water plane and the shoreline
  registration form one full SE(3) pose factor (it replaces that scan's water factor).

The satellite view is levelled by the IMU's own roll/pitch (vertical_reference) where its attitude
samples arrive, otherwise by the scan's water plane's or the prediction's, always at the smoother's
height.

Poses are stamped at the end of each sweep (the shoreline input is deskewed to it). Heights are above
the local water surface, taken as map z = 0 (mean water level; tide is not modelled).
time.perf_counter() / process_time() are read only to fill stats["timing_ms"] / stats["cpu_ms"]; no
result depends on them.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from contextlib import contextmanager

import numpy as np

from companion.config import CoastalKissConfig
from companion.frames import invert_T, rpy_from_rot, se2_from_T, wrap_angle_rad
from companion.lidar.deskew import deskew_to_end
from companion.lidar.inertial import ImuHistory
from companion.lidar.odometry import LidarOdometry
from companion.lidar.registration import CoastlineMatcher, Registration
from companion.lidar.satellite_view import SatelliteView
from companion.lidar.shore_offset import get_shore_offset
from companion.lidar.smoother import PoseSmoother
from companion.lidar.vertical import VerticalReference
from companion.lidar.velocity import InertialVelocity, WindowVelocity
from companion.lidar.water_plane import WaterPlane, WaterPlaneEstimator
from companion.types import AttitudeSample, ImuSample, LidarScan, PoseEstimate

log = logging.getLogger(__name__)

ODOM_DRIFT_PER_M = 0.03  # kiss-icp mode: horizontal 1-sigma grows by this fraction of the distance


class CoastalKiss:
    def __init__(
        self,
        config: CoastalKissConfig,
        coastline_map,
        T_vehicle_lidar: np.ndarray,
        T_vehicle_imu: np.ndarray | None = None,
    ):
        self.config = config
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=float)
        self.odometry = LidarOdometry(config.odometry, self.T_vehicle_lidar)
        self.water_plane = WaterPlaneEstimator(config.water_plane, self.T_vehicle_lidar)
        self.satellite_view = SatelliteView(config.satellite_view, self.T_vehicle_lidar)
        self.matcher = None
        self.map_edge = getattr(coastline_map, "edge", "overhead")  # which shoreline the map draws
        if config.mode == "coastal-kiss":
            if coastline_map is None:
                raise ValueError("mode 'coastal-kiss' needs a coastline map")
            self.matcher = CoastlineMatcher(config.registration, coastline_map.coastline_points_m())
        self.smoother = PoseSmoother(config.smoother)
        self.shore_offset = get_shore_offset(config.shore_offset)
        self._offset_cov_xy = np.zeros((2, 2))  # the offset's variance in the last registration's x, y [m^2]
        self._odometry_xy_m = np.zeros(2)  # KISS-ICP alone, this scan [m, map frame]
        self.imu = ImuHistory(T_vehicle_imu)
        self.vertical = VerticalReference(config.vertical_reference, T_vehicle_imu)
        self.stats: dict = {"timing_ms": {}, "cpu_ms": {}}
        self._count_keys = (
            "scans",
            "scans_bad",
            "scans_before_initialize",
            "imu",
            "water_fits",
            "water_missing",
            "water_gated",
            "water_reacquired",
            "registrations",
            "registrations_accepted",
            "registrations_degenerate",
            "registrations_gated",
            "registrations_ambiguous",
            "registrations_relocalised",
            "odometry_degenerate",
            "velocity_imu",
            "attitude",
            "attitude_rejected",
            "levelled_by_imu",
        )
        self.stats.update(dict.fromkeys(self._count_keys, 0))
        self._offset_stats()
        self.reset_counter = 0
        self._initial: tuple[float, np.ndarray] | None = None
        self._started = False
        self._plane: WaterPlane | None = None  # this scan's accepted water plane, for diagnostics
        self._T_map_odom: np.ndarray | None = None
        self._T_prev_odom: np.ndarray | None = None
        self._step: tuple[np.ndarray, float] | None = None  # last odometry increment (T_prev_curr, dt_s)
        self._t_prev_s = 0.0
        self._last_output: tuple[float, np.ndarray] | None = None
        self._odometry_velocity = WindowVelocity(config.velocity_window_s)
        self._inertial_velocity = InertialVelocity(self.imu, *config.velocity_filter_sigmas)
        self._distance_m = 0.0
        self._innovation_var = np.array(config.water_min_sigmas) ** 2  # roll, pitch, z of the water plane
        self._n_scan = 0
        self._water_misses = 0  # scans in a row without an accepted plane
        self._float_height_m = 0.0  # the vehicle origin's mean height above the water
        self._degenerate_s = 0.0  # time the odometry has been degenerate (weighted), this spell
        self._cov_prev = self._start_cov(None)

    # ----- contract F -------------------------------------------------------------------------------

    def initialize(
        self,
        t_s: float,
        T_map_vehicle: np.ndarray,
        velocity_map_mps: np.ndarray | None = None,
        cov_6x6: np.ndarray | None = None,
    ) -> None:
        """Initial pose of the vehicle (e.g. GPS at start), taken as the pose at the next scan, and its
        velocity [m/s, map frame] where known: before the first scan, it seeds the odometry's
        prediction (which a smooth shore leaves unconstrained, companion/lidar/degeneracy.py). cov_6x6
        (contract order) widens the smoother's start prior where the pose is less certain than that
        (a restart from the cameras' estimate): the registration's gate and search follow it."""
        if self._initial is not None or self._started:
            self.reset_counter += 1
        elif velocity_map_mps is not None:
            R_map_vehicle = np.asarray(T_map_vehicle, dtype=float)[:3, :3]
            self.odometry.seed_velocity(R_map_vehicle.T @ np.asarray(velocity_map_mps, dtype=float))
        self._initial = (float(t_s), np.asarray(T_map_vehicle, dtype=float).copy())
        self._float_height_m = float(self._initial[1][2, 3])
        self._cov_prev = self._start_cov(cov_6x6)

    def _start_cov(self, cov_6x6: np.ndarray | None) -> np.ndarray:
        """The smoother's start prior (contract order), each variance widened to cov_6x6's where larger."""
        var = np.square(np.array(self.config.smoother.prior_sigmas)[[3, 4, 5, 0, 1, 2]])
        if cov_6x6 is not None:
            var = np.fmax(var, np.diag(np.asarray(cov_6x6, dtype=float)))  # fmax: a NaN never narrows it
        return np.diag(var)

    def add_imu(self, sample: ImuSample) -> None:
        """The gyro predicts KISS-ICP's rotation between sweeps (odometry.gyro_prediction); gyro and
        accelerometer filter the reported velocity (velocity_imu)."""
        self.stats["imu"] += 1
        self.imu.add(sample)

    def add_attitude(self, sample: AttitudeSample) -> None:
        """The IMU's own attitude (SBG EKF): its roll/pitch level the satellite view (vertical_reference)."""
        self.stats["attitude"] += 1
        if not self.vertical.add(sample):
            self.stats["attitude_rejected"] += 1

    def add_scan(self, scan: LidarScan) -> list[PoseEstimate]:
        self.stats["timing_ms"], self.stats["cpu_ms"] = {}, {}
        if not _scan_ok(scan):
            self.stats["scans_bad"] += 1
            log.warning("dropping scan at t=%.3f: incomplete or non-finite", scan.t_s)
            return []
        if self._initial is None and not self._started:
            self.stats["scans_before_initialize"] += 1
            return []
        self._started = True
        self.stats["scans"] += 1
        self._plane = None
        t_s = float(scan.column_t_s[-1])
        with self._timed("total"):
            with self._timed("odometry"):
                T_odom_vehicle = self.odometry.register(
                    scan, self.imu if self.config.odometry.gyro_prediction else None
                )
            self.stats["gyro_predictions"] = self.odometry.gyro_predictions
            self.stats["gyro_fallbacks"] = self.odometry.gyro_fallbacks
            self.stats["odometry_speed_capped"] = self.odometry.speed_capped
            self.stats["odometry_thinned"] = self.odometry.thinned
            self.stats["odometry_degenerate"] = self.odometry.degenerate
            self.stats["imu_rejected"] = self.imu.rejected
            if self._initial is not None:
                self._T_map_odom = self._initial[1] @ invert_T(T_odom_vehicle)
            T_odometry = self._T_map_odom @ T_odom_vehicle
            self._odometry_xy_m = T_odometry[:2, 3]
            if self.config.mode == "kiss-icp":
                self._initial = None
                T, cov = T_odometry, self._odometry_cov(T_odometry)
            else:
                T, cov = self._fused(t_s, scan, T_odom_vehicle)
                cov = self._reported_cov(cov)
        self._n_scan += 1
        estimate = self._estimate(t_s, T, cov, self._velocity_map(t_s, T_odom_vehicle, T[:3, :3]))
        estimate.diagnostics["T_map_vehicle_odometry"] = T_odometry  # KISS-ICP alone, same run
        if self._plane is not None:
            # the plane's time: the sweep's end once it is deskewed (from the second scan), else its middle
            plane_s = t_s if self._step is not None else 0.5 * float(scan.column_t_s[0] + scan.column_t_s[-1])
            estimate.diagnostics["water_plane"] = {
                "t_s": plane_s,
                "roll_rad": self._plane.roll_rad,
                "pitch_rad": self._plane.pitch_rad,
                "height_m": self._plane.height_m,
            }
        return [estimate]

    # ----- modes ------------------------------------------------------------------------------------

    def _odometry_cov(self, T: np.ndarray) -> np.ndarray:
        """kiss-icp mode: a horizontal sigma that grows with the distance travelled."""
        if self._last_output is not None:
            self._distance_m += float(np.linalg.norm(T[:3, 3] - self._last_output[1][:3, 3]))
        s = 0.1 + ODOM_DRIFT_PER_M * self._distance_m
        return np.diag([s**2, s**2, s**2, 1e-4, 1e-4, (s / 100.0) ** 2])

    def _fused(self, t_s: float, scan: LidarScan, T_odom_vehicle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sm = self.smoother
        with self._timed("smoother"):
            if self._initial is not None:
                self.smoother = sm = PoseSmoother(self.config.smoother)
                sm.start(t_s, self._initial[1], np.sqrt(np.diag(self._cov_prev))[[3, 4, 5, 0, 1, 2]])
                self.shore_offset.restart()
                self._initial = None
                self._step = None
            else:
                T_prev_curr = invert_T(self._T_prev_odom) @ T_odom_vehicle
                sm.add_odometry(t_s, T_prev_curr, self._weak_cov(t_s - self._t_prev_s))
                self._step = (T_prev_curr, t_s - self._t_prev_s)
            self._T_prev_odom, self._t_prev_s = T_odom_vehicle, t_s
        T_pred = sm.latest_pose().matrix()
        with self._timed("water_plane"):
            returns = self.water_plane.returns_mask(scan)
            plane = self._plane = self._water_plane(scan, returns, T_pred)
        registration = None
        if self.matcher is not None and self._n_scan % self.config.pose_factor_every == 0:
            registration = self._register(self._deskewed_xyz(scan)[returns], self._level(t_s, plane, T_pred), T_pred)
        with self._timed("smoother"):
            if registration is not None:
                sm.add_pose(*self._pose_measurement(registration, plane))
            elif plane is not None:
                sm.add_water(np.array([plane.roll_rad, plane.pitch_rad, plane.height_m]), self._water_cov(plane))
            sm.update()
            self._cov_prev = sm.latest_cov_6x6()
            return sm.latest_pose().matrix(), self._cov_prev

    def _reported_cov(self, cov: np.ndarray) -> np.ndarray:
        """The smoother's covariance with the map's systematic horizontal variance added (coastal-kiss
        mode): independent registrations average their noise down, not the map's own errors, nor the
        error of the cross-shore offset that every registration shares."""
        if self.matcher is None:
            return cov
        out = np.array(cov, dtype=float)
        out[:2, :2] += self.config.systematic_sigma_m**2 * np.eye(2) + self._offset_cov_xy
        return out

    def _degenerate_amount(self) -> float:
        """How degenerate the last sweep was: 0 (ICP constrains every direction) to 1."""
        deg = self.odometry.degeneracy
        return 0.0 if deg is None else 1.0 - deg.icp_weight(self.config.odometry.degenerate_ratio)

    def _weak_cov(self, dt_s: float) -> np.ndarray | None:
        """Translation covariance [m^2, vehicle frame] to add to a degenerate sweep's odometry factor:
        along its weak direction, a persistent speed error of degenerate_speed_sigma_mps, so that the
        sigma grows linearly with the time spent degenerate T: sigma_v^2 ((T)^2 - (T - dt)^2). A
        well-constrained sweep takes dt off T: one such sweep among degenerate ones (the ratio is
        noisy) does not make the speed known again (smooth-shore 600 s: resetting T to 0 there left
        687 trusted positions beyond 3 sigma)."""
        deg, g = self.odometry.degeneracy, self._degenerate_amount()
        if deg is None or dt_s <= 0.0:
            return None
        if g <= 0.0:
            self._degenerate_s = max(self._degenerate_s - dt_s, 0.0)
            return None
        self._degenerate_s += g * dt_s
        T = self._degenerate_s
        var = g * self.config.smoother.degenerate_speed_sigma_mps**2 * dt_s * (2.0 * T - dt_s)
        d = np.append(deg.weak_dir_vehicle, 0.0)
        return var * np.outer(d, d)

    # ----- stages -----------------------------------------------------------------------------------

    def _water_plane(self, scan: LidarScan, returns: np.ndarray, T_pred: np.ndarray) -> WaterPlane | None:
        """The scan's plane, with the smoother's prediction as the mirror-rejection prior and gate."""
        roll, pitch, _ = rpy_from_rot(T_pred[:3, :3])
        prior = WaterPlane(roll, pitch, float(T_pred[2, 3]), np.eye(3), 0, 0, 0.0)
        motion = self._motion_lidar()  # the plane at the end of the sweep, the time of its factor
        plane = self._gated(self.water_plane.estimate(scan, prior, returns, motion), prior)
        if plane is not None:
            self._water_misses = 0
        else:
            self._water_misses += 1
            if self._water_misses >= self.config.water_reacquire_after:  # independent of the prediction
                plane = self._plausible(self.water_plane.estimate(scan, None, returns, motion))
                self.stats["water_reacquired"] += int(plane is not None)
            if plane is None:
                return None
        dev = _innovation(plane, prior)
        a = self.config.water_innovation_alpha
        self._innovation_var = (1 - a) * self._innovation_var + a * dev**2
        self._float_height_m += a * (plane.height_m - self._float_height_m)
        self.stats["water_fits"] += 1
        return plane

    def _motion_lidar(self) -> tuple[np.ndarray, float] | None:
        """The sensor's last odometry step (T_prev_curr_lidar, dt_s); None before the second scan."""
        if self._step is None:
            return None
        T_lidar_vehicle = invert_T(self.T_vehicle_lidar)
        return T_lidar_vehicle @ self._step[0] @ self.T_vehicle_lidar, self._step[1]

    def _deskewed_xyz(self, scan: LidarScan) -> np.ndarray:
        """The scan's points in the sensor frame at its last column, moved with the last odometry step."""
        motion = self._motion_lidar()
        if motion is None:
            return scan.xyz_lidar_m
        with self._timed("satellite_view"):
            return deskew_to_end(scan.xyz_lidar_m, scan.column_t_s, *motion)

    def _plausible(self, plane: WaterPlane | None) -> WaterPlane | None:
        """The plane if a boat could be so tilted and so high above the water, else None."""
        c = self.config
        if plane is None or abs(plane.height_m) > c.water_reacquire_max_height_m:
            return None
        tilt_rad = np.arccos(np.clip(plane.normal_vehicle[2], -1.0, 1.0))
        return plane if tilt_rad <= np.radians(c.water_reacquire_max_tilt_deg) else None

    def _gated(self, plane: WaterPlane | None, predicted: WaterPlane) -> WaterPlane | None:
        """The plane, unless missing or more than water_gate_sigma off the prediction (counted)."""
        if plane is None:
            self.stats["water_missing"] += 1
            return None
        dev = _innovation(plane, predicted)
        sig = np.sqrt(np.diag(self._water_cov(plane)) + np.array([0.02, 0.02, 0.3]) ** 2)
        if np.any(np.abs(dev) > self.config.water_gate_sigma * sig):
            self.stats["water_gated"] += 1
            return None
        return plane

    def _level(self, t_s: float, plane: WaterPlane | None, T_pred: np.ndarray) -> tuple[float, float, float]:
        """Roll, pitch [rad] and height [m] that level the satellite view at t_s: the IMU's roll/pitch
        where the IMU has them, else the scan's water plane's, else the prediction's; the height is
        always the smoother's. On a 1:12 beach a height error moves the shoreline 12 times as far,
        and the fused height is steadier than one plane's (makalii 600-700 s: 0.14 vs 0.23 m RMS;
        600-900 s T_xy 2.28 -> 1.63 m). The prediction's roll/pitch are not: its KISS-ICP rotations
        jitter (kaneohe 150-450 s: 0.39 -> 1.25 m)."""
        height_m = float(T_pred[2, 3])
        roll_pitch = self.vertical.roll_pitch_at(t_s) if self.config.vertical_reference.enabled else None
        if roll_pitch is not None:
            self.stats["levelled_by_imu"] += 1
            return (*roll_pitch, height_m)
        if plane is not None:
            return plane.roll_rad, plane.pitch_rad, height_m
        roll, pitch, _ = rpy_from_rot(T_pred[:3, :3])
        return roll, pitch, height_m

    def _register(
        self, xyz_lidar_m: np.ndarray, level: tuple[float, float, float], T_pred: np.ndarray
    ) -> Registration | None:
        """Shoreline registration of the scan's (opened) returns, levelled by (roll, pitch, height),
        the shoreline taken the estimated cross-shore offset inland of the map's edge."""
        with self._timed("satellite_view"):
            shore = self.satellite_view.shoreline_level_m(xyz_lidar_m, *level, edge=self.map_edge)
        with self._timed("registration"):
            offset_m = self.shore_offset.offset_m
            reg = self.matcher.register(shore, se2_from_T(T_pred), self._cov_prev[:2, :2], offset_m)
        self.stats["registrations"] += 1
        self.stats["registrations_degenerate"] += int(reg.degenerate)
        self.stats["registrations_ambiguous"] += int(reg.ambiguity_m > 0.0)
        self.stats["registrations_relocalised"] += int(reg.relocalised)
        self.stats["last_registration"] = {
            "fitness": reg.fitness,
            "rmse_m": reg.rmse_m,
            "n": reg.n_points,
            "degenerate": reg.degenerate,
            "ambiguity_m": reg.ambiguity_m,
            "reason": reg.reason,
        }
        if not reg.accepted or self._gated_registration(reg, T_pred):
            return None
        self.stats["registrations_accepted"] += 1
        return self._offset_updated(reg)

    def _innovation(self, reg: Registration, T_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The registration minus the prediction (x, y, yaw) and their covariances together."""
        nu = reg.xy_yaw - se2_from_T(T_pred)
        nu[2] = wrap_angle_rad(nu[2])
        idx = [0, 1, 5]
        return nu, self._cov_prev[np.ix_(idx, idx)] + self._registration_cov(reg)

    def _offset_updated(self, reg: Registration) -> Registration:
        """The registration moved by the cross-shore offset's correction, its covariance grown by the
        offset's variance (shore_offset.py); the offset in stats["shore_offset"]."""
        so, g = self.shore_offset, reg.offset_gain
        cov_xy = self._registration_cov(reg)[:2, :2]
        delta_m = so.update(self._t_prev_s, self._odometry_xy_m, reg.xy_yaw[:2], cov_xy, g)
        self._offset_cov_xy = so.var_m2 * np.outer(g[:2], g[:2])
        reg = dataclasses.replace(reg, xy_yaw=reg.xy_yaw + delta_m * g, cov_3x3=so.innovation_cov(g, reg.cov_3x3))
        self._offset_stats()
        return reg

    def _offset_stats(self) -> None:
        so = self.shore_offset
        self.stats["shore_offset"] = {"offset_m": so.offset_m, "sigma_m": so.sigma_m, "updates": so.updates}

    def _gated_registration(self, reg: Registration, T_pred: np.ndarray) -> bool:
        """True (counted, logged) when the registration is more than registration_gate_sigma from the
        prediction, with the last fused covariance, the registration's own (floored) and what the
        cross-shore offset's variance adds together."""
        nu, S = self._innovation(reg, T_pred)
        S = self.shore_offset.innovation_cov(reg.offset_gain, S)
        m = float(np.sqrt(nu @ np.linalg.solve(S, nu)))
        self.stats["last_registration"]["mahalanobis"] = m
        if m <= self.config.registration_gate_sigma:
            return False
        self.stats["registrations_gated"] += 1
        n = self.stats["registrations_gated"]
        if n == 1 or n % 100 == 0:
            log.warning(
                "registration dropped: %.1f sigma from the prediction (%.1f m, limit %.1f sigma; %d dropped so far)",
                m,
                float(np.hypot(*nu[:2])),
                self.config.registration_gate_sigma,
                n,
            )
        return True

    def _pose_measurement(self, reg: Registration, plane: WaterPlane | None):
        """(x, y, z, roll, pitch, yaw) and its 6x6 covariance from a registration and a plane."""
        x, y, yaw = reg.xy_yaw
        cov = np.zeros((6, 6))
        idx = [0, 1, 5]
        cov[np.ix_(idx, idx)] = self._registration_cov(reg)
        if plane is not None:
            cov[np.ix_([3, 4, 2], [3, 4, 2])] = self._water_cov(plane)
            roll, pitch, z = plane.roll_rad, plane.pitch_rad, plane.height_m
        else:  # registration only: level, floating at its usual height, within the vessel's motion
            roll, pitch, z = 0.0, 0.0, self._float_height_m
            cov[np.ix_([3, 4, 2], [3, 4, 2])] = np.diag(np.array(self.config.level_sigmas) ** 2)
        return np.array([x, y, z, roll, pitch, yaw]), cov

    def _registration_cov(self, reg: Registration) -> np.ndarray:
        """(x, y, yaw) covariance of a registration: its own, floored, and loose along the odometry's
        weak direction while the scan is degenerate. The shoreline seen from a smooth shore is as
        straight as its surfaces, and half such registrations pass the registration's own degeneracy
        test with an along-shore sigma it cannot stand behind (smooth-shore 600 s: the odometry's
        honest along-shore variance let them drag the estimate 94 m RMS over a minute)."""
        cov = reg.cov_3x3 + np.diag(np.square(self.config.registration_min_sigmas))
        deg, g = self.odometry.degeneracy, self._degenerate_amount()
        if deg is not None and g > 0.0:
            c, s = np.cos(reg.xy_yaw[2]), np.sin(reg.xy_yaw[2])
            d_map = np.array([[c, -s], [s, c]]) @ deg.weak_dir_vehicle
            sigma_m = g * self.config.registration_weak_sigma_m
            cov[:2, :2] += sigma_m**2 * np.outer(d_map, d_map)
        return cov

    def _water_cov(self, plane: WaterPlane) -> np.ndarray:
        """Covariance of a water measurement. The plane is the LOCAL surface: wave slopes tilt it and
        waves lift it, errors that a single fit cannot see and that persist over many scans. So the
        variance is the larger of the floor (plus the fit rms for the height) and the running mean
        square of the innovations (measurement - prediction), inflated for that time correlation."""
        floor = np.array(self.config.water_min_sigmas) ** 2 + np.array([0.0, 0.0, plane.rms_m**2])
        seen = self.config.water_noise_inflation**2 * self._innovation_var
        return plane.cov_3x3 + np.diag(np.maximum(floor, seen))

    # ----- output -----------------------------------------------------------------------------------

    def _velocity_map(self, t_s: float, T_odom_vehicle: np.ndarray, R_map_vehicle: np.ndarray) -> np.ndarray:
        """Map-frame velocity [m/s] at t_s from KISS-ICP's positions, rotated from the odometry frame into
        the map with the fused attitude: filtered with the IMU where its samples arrive
        (companion/lidar/velocity.py, InertialVelocity), else a line through the last velocity_window_s
        turned to t_s by the fitted yaw rate. Scan-to-scan steps are too noisy (~0.1 m per 0.1 s) and
        differences of the fused pose carry the registration corrections; the output layer propagates
        this velocity between estimates."""
        fit = self._odometry_velocity.update(t_s, T_odom_vehicle)
        g_odom_mps2 = self._T_map_odom[:3, :3].T @ np.array([0.0, 0.0, -9.80665])
        v_odom = self._inertial_velocity.update(t_s, T_odom_vehicle, g_odom_mps2) if self.config.velocity_imu else None
        if v_odom is not None:
            self.stats["velocity_imu"] += 1
        elif fit is not None:
            v_odom = fit.turned_to(t_s)
        else:
            return np.zeros(3)
        return R_map_vehicle @ T_odom_vehicle[:3, :3].T @ v_odom

    def _estimate(self, t_s: float, T: np.ndarray, cov: np.ndarray, velocity: np.ndarray) -> PoseEstimate:
        self._last_output = (t_s, T)
        sigma_xy = float(np.sqrt(np.max(np.linalg.eigvalsh(cov[:2, :2]))))
        quality = int(np.clip(round(100.0 - 10.0 * sigma_xy), 0, 100))
        return PoseEstimate(
            t_s=t_s,
            T_map_vehicle=T,
            velocity_map_mps=velocity,
            cov_6x6=cov,
            quality=quality,
            reset_counter=self.reset_counter,
            source=f"coastal-kiss/{self.config.mode}",
            diagnostics={"sigma_xy_m": sigma_xy},
        )

    @contextmanager
    def _timed(self, stage: str):
        """Adds the stage's elapsed [ms] to stats["timing_ms"] and its process CPU time (all threads)
        to stats["cpu_ms"]: on a shared machine the CPU time is the cost, the elapsed time the latency."""
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            for key, dt in (("timing_ms", time.perf_counter() - t0), ("cpu_ms", time.process_time() - c0)):
                self.stats[key][stage] = self.stats[key].get(stage, 0.0) + 1e3 * dt


def _innovation(plane: WaterPlane, predicted: WaterPlane) -> np.ndarray:
    """(roll, pitch, height) of a measured plane minus the predicted one [rad, rad, m]."""
    return np.array(
        [
            plane.roll_rad - predicted.roll_rad,
            plane.pitch_rad - predicted.pitch_rad,
            plane.height_m - predicted.height_m,
        ]
    )


def _scan_ok(scan: LidarScan) -> bool:
    r = scan.range_m
    return (
        scan.complete
        and r.ndim == 2
        and scan.xyz_lidar_m.shape == (*r.shape, 3)
        and len(scan.column_t_s) == r.shape[1]
        and bool(np.isfinite(scan.column_t_s).all())
        and bool(np.isfinite(r).all())
    )


def get_estimator(
    config: CoastalKissConfig, coastline_map, T_vehicle_lidar: np.ndarray, T_vehicle_imu: np.ndarray | None = None
) -> CoastalKiss:
    return CoastalKiss(config, coastline_map, T_vehicle_lidar, T_vehicle_imu)
