"""KISS-ICP LiDAR odometry (the kiss-icp package), expressed for the vehicle frame.

Each scan's valid points go to kiss_icp.kiss_icp.KissICP with per-point timestamps from the scan's
per-column times, normalised to [0, 1] over the sweep. With `deskew` on, KISS-ICP deskews them to the
END of the sweep (kiss-icp >= 1.0 deskews to the last stamp); it is off by default (see
LidarOdometryConfig), and the pose is then stamped at the sweep's end all the same.
Poses are turned from the sensor's odometry frame to the vehicle's: T_odom_vehicle(k) =
T_vehicle_lidar T_lidar0_lidar(k) T_vehicle_lidar^-1, so the odometry frame is the vehicle frame at the
first scan.
"""
from __future__ import annotations


import gtsam
import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
from kiss_icp.kiss_icp import KissICP

from companion.config import LidarOdometryConfig
from companion.frames import invert_T
from companion.types import LidarScan


class LidarOdometry:
    """Feeds scans to KISS-ICP; returns T_odom_vehicle at the end of each sweep."""

    def __init__(self, params: LidarOdometryConfig, T_vehicle_lidar: np.ndarray):
        self.params = params
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=float)
        self._T_lidar_vehicle = invert_T(self.T_vehicle_lidar)
        self.kiss = KissICP(kiss_config(params))
        self.last_n_points = 0
        self._t_end_s: float | None = None  # end of the last registered sweep
        self._dt_last_s: float | None = None  # time KISS-ICP's last_delta spans

    def register(self, scan: LidarScan) -> np.ndarray:
        """Register one scan; returns T_odom_vehicle (4x4) at the scan's last column time."""
        points, stamps = self.points_and_stamps(scan)
        self.last_n_points = len(points)
        t_end_s = float(scan.column_t_s[-1])
        self._rescale_motion(t_end_s)
        self.kiss.register_frame(points, stamps)
        self._dt_last_s = None if self._t_end_s is None else t_end_s - self._t_end_s
        self._t_end_s = t_end_s
        return self.T_vehicle_lidar @ self.kiss.last_pose @ self._T_lidar_vehicle

    def _rescale_motion(self, t_end_s: float) -> None:
        """KISS-ICP predicts (and deskews) with the motion between its last two registered sweeps as if
        sweeps were consecutive; after skipped scans (a busy estimator) that motion spans a different
        time than the one to predict, so it is scaled (in se(3)) to the actual gap."""
        if self._t_end_s is None or not self._dt_last_s or self._dt_last_s <= 0:
            return
        ratio = (t_end_s - self._t_end_s) / self._dt_last_s
        if abs(ratio - 1.0) > 0.05:
            self.kiss.last_delta = gtsam.Pose3.Expmap(ratio * gtsam.Pose3.Logmap(gtsam.Pose3(self.kiss.last_delta))).matrix()

    def points_and_stamps(self, scan: LidarScan) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) float64 sensor points with a return and their normalised times in [0, 1]."""
        stride = self.params.column_stride
        rng = scan.range_m[:, ::stride]
        xyz = scan.xyz_lidar_m[:, ::stride]
        t_col = np.asarray(scan.column_t_s, dtype=float)[::stride]
        span = t_col[-1] - t_col[0]
        t_norm = (t_col - t_col[0]) / span if span > 0 else np.zeros_like(t_col)
        valid = rng > 0
        stamps = np.broadcast_to(t_norm[None, :], rng.shape)[valid]
        return np.ascontiguousarray(xyz[valid], dtype=np.float64), np.ascontiguousarray(stamps)


def kiss_config(params: LidarOdometryConfig) -> KISSConfig:
    return KISSConfig(
        data=DataConfig(max_range=params.max_range_m, min_range=params.min_range_m, deskew=params.deskew),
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

    @property
    def last_n_points(self) -> int:
        return self.owner.last_n_points

    def register(self, scan: LidarScan) -> np.ndarray:
        return self.owner.T_vehicle_lidar @ self.owner.kiss.last_pose @ self.owner._T_lidar_vehicle
