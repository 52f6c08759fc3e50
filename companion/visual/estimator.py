"""The visual hierarchy estimator: camera shoreline + IMU -> T_map_vehicle, no LiDAR.

Inputs in time order: `add_imu` (every IMU sample; a local keyframe every 1 / local.keyframe_rate_hz),
`add_attitude` (the IMU's own heading), `add_labels` (one camera's label image, from a segmenter or
ground truth). The odometry frame of the local smoother starts at the initial map pose.

Modes (config.mode):
- odom-only: the local smoother alone (IMU, heading, horizon roll/pitch, weak priors);
- fixed-lag: each submap registration is an XY factor in the local smoother (lost once marginalised);
- hierarchy: global keyframes in a sparse iSAM2 graph take the registrations at their capture time;
  the output is the global estimate composed with the local smoother's motion since;
- full-history: as fixed-lag with nothing marginalised (one batch graph, for comparison).
"""

from __future__ import annotations

import bisect
import collections

import gtsam
import numpy as np

from companion.config import VisionConfig, VisualConfig
from companion.frames import R_enu_vehicle_from_imu_euler, rot_from_rpy, rpy_from_rot
from companion.types import AttitudeSample, ImuSample, PoseEstimate
from companion.visual.correlative import CorrelativeMatcher
from companion.visual.front_end import CameraFrontEnd
from companion.visual.global_graph import GlobalGraph
from companion.visual.local_smoother import LocalSmoother
from companion.visual.submap import SubmapBuilder

MAX_IMU_GAP_S = 0.5  # a longer gap between IMU samples is counted and integrated over 1 / rate only
GYRO_LOG_S = 2.0  # how late a camera frame may arrive and still be seen at its own attitude


class VisualEstimator:
    def __init__(
        self,
        config: VisualConfig,
        vision: VisionConfig,
        coastline_map,
        cameras: dict,
        T_vehicle_imu: np.ndarray | None,
    ):
        """cameras: name -> (drivers.camera.CameraModel, T_vehicle_optical (4, 4))."""
        self.config = config
        self.mode = config.mode
        heave_m = config.local.heave_sigma_m
        self.front_ends = {name: CameraFrontEnd(vision, model, T, heave_m) for name, (model, T) in cameras.items()}
        self.R_vehicle_imu = np.diag([1.0, -1.0, -1.0]) if T_vehicle_imu is None else np.asarray(T_vehicle_imu)[:3, :3]
        self.local = LocalSmoother(config.local, None if self.mode == "full-history" else config.local.lag_s)
        self.submaps = SubmapBuilder(config.submap)
        register = self.mode != "odom-only" and coastline_map is not None
        self.matcher = CorrelativeMatcher(config.correlative, coastline_map) if register else None
        self.graph = GlobalGraph(config.global_graph) if self.mode == "hierarchy" else None
        self.per_global = max(1, round(config.local.keyframe_rate_hz / config.global_graph.keyframe_rate_hz))
        # submaps overlap: each frame's points are in window_s / (registration period) of them, so each
        # registration's covariance is scaled by that, not to count the same points that many times
        period_s = config.global_graph.register_every / config.global_graph.keyframe_rate_hz
        self._overlap = max(1.0, config.submap.window_s / period_s)
        self.stats: dict = dict.fromkeys(
            ("imu", "imu_out_of_order", "imu_gaps", "attitude", "frames", "frames_before_initialize", "horizons"), 0
        )
        self.stats.update(dict.fromkeys(("keyframes", "registrations", "no_submap", "matches_rejected"), 0))
        self.initialized = False
        self.registrations: list[tuple[float, list, list]] = []  # accepted: t_s, xy_map_m, cov (2x2)
        self._global_k: list[int] = []  # the local keyframe of each global keyframe
        self._local_cov_at_global = np.zeros((6, 6))
        self._yaw: tuple[float, float] | None = None  # latest heading (ENU yaw, sigma) [rad]
        # R_odom_vehicle of the latest keyframe as a horizon since it measured it, and its roll/pitch sigma
        self._horizon_attitude: tuple[np.ndarray, float] | None = None
        # the gyro's rotation since the start at each IMU sample (t_s, G) over GYRO_LOG_S, and at the
        # latest keyframe: a frame that arrives late is seen with the attitude of its capture time
        self._gyro_log: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._G_keyframe = np.eye(3)

    # ----- inputs -------------------------------------------------------------------------------

    def initialize(self, t_s: float, T_map_vehicle: np.ndarray, v_map_mps: np.ndarray | None = None) -> None:
        """Start at a known map pose (and velocity; default: the configured forward speed)."""
        T = np.asarray(T_map_vehicle, dtype=float)
        if v_map_mps is None:
            v_map_mps = T[:3, :3] @ np.array([self.config.local.forward_speed_mps, 0.0, 0.0])
        self.local.start(t_s, T, np.asarray(v_map_mps, dtype=float))
        self.local.update()
        self._pim, self._t_imu_s, self._t_keyframe_s = self.local.preintegrator(), float(t_s), float(t_s)
        self.initialized = True
        if self.graph is not None:
            self._add_global(self.graph, 0)

    def add_attitude(self, sample: AttitudeSample) -> None:
        R = R_enu_vehicle_from_imu_euler(sample.roll_rad, sample.pitch_rad, sample.yaw_ned_rad, self.R_vehicle_imu)
        self._yaw = (float(np.arctan2(R[1, 0], R[0, 0])), float(sample.std_rad[2]))
        self.stats["attitude"] += 1

    def add_imu(self, sample: ImuSample) -> list[PoseEstimate]:
        """Integrate one sample; returns the estimate of a keyframe when this sample closes one."""
        if not self.initialized or sample.t_s <= self._t_imu_s:
            self.stats["imu_out_of_order"] += int(self.initialized)
            return []
        self.stats["imu"] += 1
        dt = sample.t_s - self._t_imu_s
        if dt > MAX_IMU_GAP_S:
            self.stats["imu_gaps"] += 1
            dt = 1.0 / self.config.local.keyframe_rate_hz
        acc = self.R_vehicle_imu @ np.asarray(sample.accel_frd_mps2, dtype=float)
        gyro = self.R_vehicle_imu @ np.asarray(sample.gyro_frd_radps, dtype=float)
        self._pim.integrateMeasurement(acc, gyro, dt)
        self._t_imu_s = float(sample.t_s)
        self._log_gyro(self._t_imu_s, self._G_keyframe @ self._pim.deltaRij().matrix())
        if self._t_imu_s - self._t_keyframe_s < 1.0 / self.config.local.keyframe_rate_hz - 1e-9:
            return []
        self._G_keyframe = self._gyro_log[-1][1]
        return [self._keyframe(self._t_imu_s)]

    def _log_gyro(self, t_s: float, G: np.ndarray) -> None:
        self._gyro_log.append((t_s, G))
        while self._gyro_log[0][0] < t_s - GYRO_LOG_S:
            self._gyro_log.popleft()

    def _since_keyframe(self, t_s: float) -> np.ndarray:
        """The gyro's rotation from the latest keyframe to t_s (before it, for a frame captured
        earlier): interpolated in the log, the latest sample's for t_s beyond it."""
        log = self._gyro_log
        if not log or t_s >= log[-1][0]:
            return self._pim.deltaRij().matrix()
        i = bisect.bisect_left([t for t, _ in log], t_s)
        if i == 0:
            G = log[0][1]
        else:
            (t0, G0), (t1, G1) = log[i - 1], log[i]
            w = (t_s - t0) / max(t1 - t0, 1e-9)
            G = G0 @ gtsam.Rot3.Expmap(w * gtsam.Rot3.Logmap(gtsam.Rot3(G0.T @ G1))).matrix()
        return self._G_keyframe.T @ G

    def add_labels(self, t_s: float, camera: str, labels: np.ndarray) -> int:
        """One camera's label image at its capture time; returns the shoreline points it kept."""
        if not self.initialized:
            self.stats["frames_before_initialize"] += 1
            return 0
        self.stats["frames"] += 1
        since_keyframe = self._since_keyframe(t_s)  # the gyro's rotation from the latest keyframe
        R_keyframe, sigma = self._horizon_attitude or (
            self.local.pose(self.local.k).rotation().matrix(),
            self.config.local.attitude_sigma_rad,
        )
        roll, pitch, yaw = rpy_from_rot(R_keyframe @ since_keyframe)
        obs = self.front_ends[camera].observe(labels, float(roll), float(pitch), sigma)
        if obs.roll_pitch_rad is not None:
            self.stats["horizons"] += 1
            R_keyframe = rot_from_rpy(*obs.roll_pitch_rad, yaw) @ since_keyframe.T
            self._horizon_attitude = (R_keyframe, obs.roll_pitch_sigma_rad)
            roll_k, pitch_k, _ = rpy_from_rot(R_keyframe)
            self.local.add_roll_pitch(float(roll_k), float(pitch_k), obs.roll_pitch_sigma_rad)
        return self.submaps.add(t_s, obs.p_level_xy_m, obs.range_sigma_m)

    def correct(self, t_s: float, xy_map_m: np.ndarray, cov_2x2: np.ndarray) -> bool:
        """An XY measurement of the vehicle at t_s (a registration): into the global graph at its
        keyframe (hierarchy), else into the local smoother while t_s is still inside its lag."""
        if self.graph is not None:
            i = self.graph.keyframe_at(t_s)
            if i is None:
                return False
            self.graph.add_xy(i, xy_map_m, cov_2x2)
            self.graph.update()
            return True
        k = self.local.keyframe_at(t_s)
        if k is None or not self.local.add_xy(k, xy_map_m, cov_2x2, self.config.local.huber_k):
            return False
        self.local.update()
        return True

    # ----- outputs ------------------------------------------------------------------------------

    def keyframe_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_s (N,), T_map_vehicle (N, 4, 4)) of the keyframes as now estimated: the global graph's in
        hierarchy mode, else the local smoother's kept keyframes (frozen once marginalised)."""
        if self.graph is not None:
            poses = [self.graph.pose(i).matrix() for i in range(len(self.graph))]
            return np.array(self.graph.t_s), np.array(poses).reshape(-1, 4, 4)
        ks = sorted(self.local.t_s)
        return np.array([self.local.t_s[k] for k in ks]), np.array([self.local.pose(k).matrix() for k in ks])

    # ----- stages -------------------------------------------------------------------------------

    def _keyframe(self, t_s: float) -> PoseEstimate:
        k = self.local.add_keyframe(t_s, self._pim)
        if self._yaw is not None:
            self.local.add_heading(*self._yaw)
        self._horizon_attitude = None
        self.local.update()
        self._pim, self._t_keyframe_s = self.local.preintegrator(), t_s
        self.stats["keyframes"] += 1
        if k % self.per_global == 0:
            i = self._add_global(self.graph, k) if self.graph is not None else k // self.per_global
            if self.matcher is not None and i % self.config.global_graph.register_every == 0:
                self._register(self.matcher, k)
        self.local.forget_before(t_s - self.config.submap.window_s - 1.0)
        return self._estimate(k)

    def _add_global(self, graph: GlobalGraph, k: int) -> int:
        c = self.config
        pose = self.local.pose(k)
        if not graph:
            i = graph.add_keyframe(self.local.t_s[k], pose, None, np.diag(np.square(c.local.prior_sigmas)))
        else:
            relative, cov = self.local.relative(self._global_k[-1], k, c.global_graph.relative_sigma_floor)
            i = graph.add_keyframe(self.local.t_s[k], graph.pose(len(graph) - 1).compose(relative), relative, cov)
        self._global_k.append(k)
        roll, pitch, yaw = rpy_from_rot(pose.rotation().matrix())
        yaw_sigma = c.local.heading_sigma_rad
        if self._yaw is not None:
            yaw, yaw_sigma = self._yaw[0], max(self._yaw[1], yaw_sigma)
        rp_sigma = c.global_graph.roll_pitch_sigma_rad
        rpz = np.array([roll, pitch, self.local.height_m])
        graph.add_attitude(i, float(yaw), yaw_sigma, rpz, np.array([rp_sigma, rp_sigma, c.local.height_sigma_m]))
        graph.update()
        self._local_cov_at_global = self.local.latest_cov_6x6()
        self.stats["relative_fallbacks"] = self.local.relative_fallbacks
        return i

    def _T_map_odom(self) -> gtsam.Pose3:
        if self.graph is None:
            return gtsam.Pose3()
        i = len(self.graph) - 1
        return self.graph.pose(i).compose(self.local.pose(self._global_k[i]).inverse())

    def _register(self, matcher: CorrelativeMatcher, k: int) -> None:
        """Build the submap ending at keyframe k, match it against the map, correct at its time."""
        t_s = self.local.t_s[k]
        submap = self.submaps.build(t_s, self._planar_trajectory())
        if submap is None:
            self.stats["no_submap"] += 1
            return
        T_map_odom = self._T_map_odom().matrix()
        R2, t2 = T_map_odom[:2, :2], T_map_odom[:2, 3]
        vehicle_xy = R2 @ np.asarray(self.local.pose(k).translation())[:2] + t2
        match = matcher.match(submap.points_xy_m @ R2.T + t2, vehicle_xy, submap.points_sigma_m)
        self.stats["registrations"] += 1
        if match is None or match.fitness < self.config.correlative.min_fitness:
            self.stats["matches_rejected"] += 1
            return
        self.stats["last_match"] = {"offset_xy_m": match.offset_xy_m.round(2).tolist(), "fitness": match.fitness}
        xy, cov = vehicle_xy + match.offset_xy_m, match.cov_xy_m2 * self._overlap
        self.registrations.append((t_s, xy.tolist(), cov.tolist()))
        self.correct(t_s, xy, cov)

    def _planar_trajectory(self):
        """pose_at(t) -> odometry-frame (x, y, yaw) interpolated between the kept keyframes."""
        ks = sorted(self.local.t_s)
        t = np.array([self.local.t_s[k] for k in ks])
        T = np.array([self.local.pose(k).matrix() for k in ks])
        yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))

        def pose_at(t_s: float) -> np.ndarray | None:
            if t_s < t[0] - 0.5:
                return None
            return np.array([np.interp(t_s, t, T[:, 0, 3]), np.interp(t_s, t, T[:, 1, 3]), np.interp(t_s, t, yaw)])

        return pose_at

    def _estimate(self, k: int) -> PoseEstimate:
        local = self.local.pose(k)
        cov = self.local.latest_cov_6x6()
        T_map_odom = self._T_map_odom()
        if self.graph is not None:
            i = len(self.graph) - 1
            since = np.clip(np.diag(cov - self._local_cov_at_global), 0.0, None)
            cov = self.graph.cov_6x6(i) + np.diag(since)
        T = T_map_odom.compose(local).matrix()
        velocity = T_map_odom.rotation().matrix() @ self.local.latest_velocity_mps()
        sigma_xy = float(np.sqrt(max(np.linalg.eigvalsh(cov[:2, :2]).max(), 0.0)))
        quality = int(np.clip(100.0 - 2.0 * sigma_xy, 0, 100))
        return PoseEstimate(
            self.local.t_s[k], T, velocity, cov, quality, 0, "visual", {"sigma_xy_m": sigma_xy, "mode": self.mode}
        )


def get_estimator(
    config: VisualConfig, vision: VisionConfig, coastline_map, cameras: dict, T_vehicle_imu: np.ndarray | None
) -> VisualEstimator:
    return VisualEstimator(config, vision, coastline_map, cameras, T_vehicle_imu)
