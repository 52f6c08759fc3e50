"""KISS-ICP LiDAR odometry (the kiss-icp package), expressed for the vehicle frame.

Each scan's valid points go to kiss_icp.kiss_icp.KissICP. With `deskew` on, they are first moved to the
END of the sweep with KISS-ICP's predicted motion (its constant-velocity last_delta) over the time
since each column's capture (companion/lidar/deskew.py); KISS-ICP's own deskew is never used (it
normalises the stamps to one sweep whatever time last_delta spans). Deskew is off by default (see
LidarOdometryConfig), and the pose is then stamped at the sweep's end all the same.
Poses are turned from the sensor's odometry frame to the vehicle's: T_odom_vehicle(k) =
T_vehicle_lidar T_lidar0_lidar(k) T_vehicle_lidar^-1, so the odometry frame is the vehicle frame at the
first scan.

Along a smooth shore ICP does not constrain the motion along it (companion/lidar/degeneracy.py):
there, the registered motion along the scan's weakest horizontal direction is replaced by the
prediction's (blended by the information ratio, degenerate_ratio), once the prediction knows the
boat's velocity (seed_velocity at start, or a well-constrained sweep). The last sweep's verdict is
kept in `degeneracy` for the fusion to inflate its odometry noise (`icp_weight`: what was applied).
"""

from __future__ import annotations


import gtsam
import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
from kiss_icp.kiss_icp import KissICP

from companion.config import LidarOdometryConfig
from companion.frames import invert_T
from companion.lidar.degeneracy import Degeneracy, horizontal_information
from companion.lidar.deskew import deskew_to_end
from companion.lidar.inertial import ImuHistory
from companion.types import LidarScan


class LidarOdometry:
    """Feeds scans to KISS-ICP; returns T_odom_vehicle at the end of each sweep."""

    def __init__(self, params: LidarOdometryConfig, T_vehicle_lidar: np.ndarray):
        self.params = params
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=float)
        self._T_lidar_vehicle = invert_T(self.T_vehicle_lidar)
        self.kiss = KissICP(kiss_config(params))
        self.last_n_points = 0
        self.gyro_predictions = 0  # sweeps predicted with the gyro's rotation
        self.gyro_fallbacks = 0  # sweeps with a gyro that did not cover the interval
        self.speed_capped = 0  # sweeps whose predicted motion was cut to max_speed_mps
        self.thinned = 0  # sweeps thinned to max_points
        self.degenerate = 0  # sweeps whose weak direction was (partly) the prediction's
        self.degeneracy: Degeneracy | None = None  # the last sweep's horizontal information
        self.icp_weight = 1.0  # the share of ICP's motion kept along it in the last sweep
        self._velocity_known = False  # a seed or a well-constrained sweep has set the prediction
        self._t_end_s: float | None = None  # end of the last registered sweep
        self._dt_last_s: float | None = None  # time KISS-ICP's last_delta spans
        self._recent_velocities: list[
            np.ndarray
        ] = []  # KISS-ICP's last registered steps / their spans [m/s], sensor frame

    def register(self, scan: LidarScan, gyro: ImuHistory | None = None) -> np.ndarray:
        """Register one scan; returns T_odom_vehicle (4x4) at the scan's last column time. With a gyro
        that covers the time since the last registered sweep, the predicted rotation is the gyro's."""
        t_end_s = float(scan.column_t_s[-1])
        self._smooth_translation()
        delta_span_s = self._rescale_motion(t_end_s) or self._seeded_motion(t_end_s)
        if delta_span_s:
            self._cap_speed(delta_span_s)
        if gyro is not None and gyro.has_samples and delta_span_s:
            self._predict_rotation(gyro.rotation(self._t_end_s, t_end_s))
        points = self.points(scan, delta_span_s if self.params.deskew else None)
        self.last_n_points = len(points)
        self._register_frame(points)
        self._dt_last_s = None if self._t_end_s is None else t_end_s - self._t_end_s
        self._t_end_s = t_end_s
        self._remember_velocity()
        return self.T_vehicle_lidar @ self.kiss.last_pose @ self._T_lidar_vehicle

    def seed_velocity(self, v_vehicle_mps: np.ndarray) -> None:
        """The vehicle's velocity [m/s, vehicle frame] at the first sweep (e.g. GPS at start): the
        prediction of the second sweep, and of the weak direction from then on."""
        v_lidar = self._T_lidar_vehicle[:3, :3] @ np.asarray(v_vehicle_mps, dtype=float)
        self._recent_velocities = [v_lidar, v_lidar]
        self._velocity_known = True

    def _seeded_motion(self, t_end_s: float) -> float | None:
        """The second sweep's predicted motion from the seeded velocity; the time it spans [s]."""
        if self._t_end_s is None or self._dt_last_s is not None or not self._recent_velocities:
            return None
        gap_s = t_end_s - self._t_end_s
        self.kiss.last_delta = np.eye(4)
        self.kiss.last_delta[:3, 3] = np.mean(self._recent_velocities, axis=0) * gap_s
        return gap_s

    def _register_frame(self, points: np.ndarray) -> None:
        """KISS-ICP's register_frame, with the motion along a degenerate direction taken from the
        prediction before the scan enters the local map."""
        kiss = self.kiss
        frame = kiss.preprocessor.preprocess(points, np.zeros(len(points)), kiss.last_delta)
        source, frame_downsample = kiss.voxelize(frame)
        sigma = kiss.adaptive_threshold.get_threshold()
        guess = kiss.last_pose @ kiss.last_delta
        new_pose = kiss.registration.align_points_to_map(
            points=source,
            voxel_map=kiss.local_map,
            initial_guess=guess,
            max_correspondance_distance=3 * sigma,
            kernel=sigma,
        )
        new_pose = self._predict_weak_direction(source, guess, new_pose)
        kiss.adaptive_threshold.update_model_deviation(np.linalg.inv(guess) @ new_pose)
        kiss.local_map.update(frame_downsample, new_pose)
        kiss.last_delta = np.linalg.inv(kiss.last_pose) @ new_pose
        kiss.last_pose = new_pose

    def _predict_weak_direction(self, source: np.ndarray, guess: np.ndarray, new_pose: np.ndarray) -> np.ndarray:
        """new_pose with (1 - icp_weight) of its translation from guess along the weak direction
        undone; unchanged while the prediction's velocity is unknown or the option is off."""
        p = self.params
        self.icp_weight = 1.0
        if not p.degeneracy_prediction or self._t_end_s is None:
            self.degeneracy = None
            return new_pose
        self.degeneracy = horizontal_information(source, self.T_vehicle_lidar[:3, :3])
        w = self.degeneracy.icp_weight(p.degenerate_ratio)
        if w >= 1.0:
            self._velocity_known = True
        if w >= 1.0 or not self._velocity_known:
            return new_pose
        self.icp_weight = w
        self.degenerate += 1
        d_odom = new_pose[:3, :3] @ self._weak_dir_lidar()
        corrected = np.array(new_pose, dtype=float)
        corrected[:3, 3] -= (1.0 - w) * float(d_odom @ (new_pose[:3, 3] - guess[:3, 3])) * d_odom
        return corrected

    def _weak_dir_lidar(self) -> np.ndarray:
        """The last sweep's weak horizontal direction (unit, sensor frame)."""
        assert self.degeneracy is not None  # set by the sweep's _predict_weak_direction
        return self._T_lidar_vehicle[:3, :3] @ np.append(self.degeneracy.weak_dir_vehicle, 0.0)

    def _rescale_motion(self, t_end_s: float) -> float | None:
        """KISS-ICP predicts with the motion between its last two registered sweeps as if sweeps were
        consecutive; after skipped scans (a busy estimator) that motion spans a different time than
        the one to predict, so it is scaled (in se(3)) to the actual gap. Returns the time [s] the
        motion now spans (None before two sweeps are registered)."""
        if self._t_end_s is None or not self._dt_last_s or self._dt_last_s <= 0:
            return None
        gap_s = t_end_s - self._t_end_s
        ratio = gap_s / self._dt_last_s
        if abs(ratio - 1.0) <= 0.05:
            return self._dt_last_s
        self.kiss.last_delta = gtsam.Pose3.Expmap(
            ratio * gtsam.Pose3.Logmap(gtsam.Pose3(self.kiss.last_delta))
        ).matrix()
        return gap_s

    def _remember_velocity(self) -> None:
        """Keep the last prediction_window registered translational velocities [m/s]; after a
        degenerate sweep, with the prediction's velocity along its weak direction. ICP's motion along
        a smooth wall is not noise but a stall (its correspondences follow the scan pattern, which moves
        with the sensor): remembered, a blend of it decays the prediction sweep by sweep (smooth-shore:
        1.7 -> 0.4 m/s within 2 s of the start)."""
        if self._dt_last_s and self._dt_last_s > 0:
            v_mps = np.array(self.kiss.last_delta[:3, 3], dtype=float) / self._dt_last_s
            if self.icp_weight < 1.0 and self._recent_velocities:
                d = self._weak_dir_lidar()
                v_mps += float(d @ (np.mean(self._recent_velocities, axis=0) - v_mps)) * d
            self._recent_velocities = (self._recent_velocities + [v_mps])[-self.params.prediction_window :]

    def _smooth_translation(self) -> None:
        """Predict the translation with the mean velocity of the last prediction_window sweeps over the
        time last_delta spans. Along a straight shore the along-shore fix is weak, and KISS-ICP's
        constant-velocity loop (each step predicts the next) oscillated +-1.5 m at ~1.7 s period in
        simulation; the mean damps that loop and leaves a boat's slow changes of speed."""
        if len(self._recent_velocities) < 2 or not self._dt_last_s:
            return
        delta = np.array(self.kiss.last_delta, dtype=float)
        delta[:3, 3] = np.mean(self._recent_velocities, axis=0) * self._dt_last_s
        self.kiss.last_delta = delta

    def _cap_speed(self, delta_span_s: float) -> None:
        """A predicted motion faster than max_speed_mps is a registration gone wrong (a false lock in a
        fast turn): predicting the next sweep with it would feed the error forward, sweep after sweep
        (in SITL KISS-ICP ran away to 165 m/s within 6 s), so its translation is cut to that speed."""
        delta = np.array(self.kiss.last_delta, dtype=float)
        speed_mps = float(np.linalg.norm(delta[:3, 3])) / delta_span_s
        if speed_mps > self.params.max_speed_mps:
            delta[:3, 3] *= self.params.max_speed_mps / speed_mps
            self.kiss.last_delta = delta
            self.speed_capped += 1

    def _predict_rotation(self, R_prev_curr_vehicle: np.ndarray | None) -> None:
        """Replace the rotation of KISS-ICP's predicted motion (its translation stays constant velocity)."""
        if R_prev_curr_vehicle is None:
            self.gyro_fallbacks += 1
            return
        R_vehicle_lidar = self.T_vehicle_lidar[:3, :3]
        delta = np.array(self.kiss.last_delta, dtype=float)
        delta[:3, :3] = R_vehicle_lidar.T @ R_prev_curr_vehicle @ R_vehicle_lidar
        self.kiss.last_delta = delta
        self.gyro_predictions += 1

    def points(self, scan: LidarScan, delta_span_s: float | None = None) -> np.ndarray:
        """(N,3) float64 sensor points with a return, every column_stride-th column (and every n-th
        beam and column more where the scan is dense, see thinning). With delta_span_s (the time
        KISS-ICP's predicted motion last_delta spans), each point is deskewed to the end of the sweep
        by that motion over the time since its own column's capture. KISS-ICP's own deskew would
        spread last_delta over one sweep whatever time it spans, over-correcting by the number of
        sweeps after skipped scans."""
        thin = self.thinning(scan.range_m)
        self.thinned += thin > 1
        stride = self.params.column_stride * thin
        rng = scan.range_m[::thin, ::stride]
        xyz = scan.xyz_lidar_m[::thin, ::stride]
        if delta_span_s:
            t_col = np.asarray(scan.column_t_s, dtype=float)[::stride]
            xyz = deskew_to_end(xyz, t_col, self.kiss.last_delta, delta_span_s, end_s=float(scan.column_t_s[-1]))
        return np.ascontiguousarray(xyz[rng > 0], dtype=np.float64)

    def thinning(self, range_m: np.ndarray) -> int:
        """The smallest stride n (every n-th beam and column) that brings the returns within KISS-ICP's
        range down to max_points: KISS-ICP's cost grows with them (a river corridor: ~90k)."""
        p = self.params
        kept = range_m[:, :: p.column_stride]
        n = int(np.count_nonzero((kept > p.min_range_m) & (kept < p.max_range_m)))
        return max(1, int(np.ceil(np.sqrt(n / p.max_points))))


def kiss_config(params: LidarOdometryConfig) -> KISSConfig:
    return KISSConfig(
        data=DataConfig(max_range=params.max_range_m, min_range=params.min_range_m, deskew=False),
        mapping=MappingConfig(voxel_size=params.voxel_size_m, max_points_per_voxel=params.max_points_per_voxel),
        registration=RegistrationConfig(max_num_iterations=params.max_iterations, max_num_threads=params.max_threads),
        adaptive_threshold=AdaptiveThresholdConfig(),
    )


class SharedOdometry:
    """Another LidarOdometry's result for the same scan, registered once: lets a second fusion mode
    run beside the first over a single KISS-ICP (benchmarks compare modes in one pass). The owner
    must register each scan before this one is asked."""

    def __init__(self, owner: LidarOdometry):
        self.owner = owner

    def __getattr__(self, name: str):
        """last_n_points and the counters (gyro_predictions, ...): the owner's."""
        return getattr(self.owner, name)

    def register(self, scan: LidarScan, gyro: ImuHistory | None = None) -> np.ndarray:
        """The owner's pose for this scan (the owner's own gyro, if any, predicted it)."""
        return self.owner.T_vehicle_lidar @ self.owner.kiss.last_pose @ self.owner._T_lidar_vehicle
