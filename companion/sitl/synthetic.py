"""A synthetic mission for exercising the daemon without the simulator or a real estimator.

Truth is a constant-speed arc; the IMU (FRD, 1 rad about x from the vehicle FLU, like the config
default) reads its exact specific force and rate; "scans" are tiny LidarScan markers at 10 Hz; and
`TruthEstimator` stands in for an estimator: it answers each scan with the true pose after a fixed
compute time, and can be told to get lost or to jump its frame. The tests and bench/bench_daemon.py
use it to measure the output layer (propagation, rate, latency, protocol) in isolation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from collections.abc import Callable, Iterator

import numpy as np

from companion.frames import GeodeticOrigin, LocalFrame, T_from_xyz_rpy, make_T, rot_from_rpy
from companion.sitl.emulator import Truth
from companion.types import ImuSample, LidarScan, PoseEstimate

G = 9.80665
T_VEHICLE_IMU = T_from_xyz_rpy(0.0, 0.0, 0.0, math.pi, 0.0, 0.0)


@dataclass(frozen=True)
class Arc:
    """Vehicle FLU in map ENU on a circle arc from `start_enu` heading east, turning left."""

    speed_mps: float = 2.0
    yaw_rate_radps: float = 0.05
    start_enu: tuple[float, float] = (50.0, -30.0)

    def T_map_vehicle(self, t_s: float) -> np.ndarray:
        yaw = self.yaw_rate_radps * t_s
        r = self.speed_mps / self.yaw_rate_radps
        x0, y0 = self.start_enu
        return make_T(rot_from_rpy(0, 0, yaw), np.array([x0 + r * math.sin(yaw), y0 + r * (1 - math.cos(yaw)), 0.0]))

    def velocity_map_mps(self, t_s: float) -> np.ndarray:
        yaw = self.yaw_rate_radps * t_s
        return self.speed_mps * np.array([math.cos(yaw), math.sin(yaw), 0.0])

    def measurements(self, duration_s: float, imu_rate_hz: int = 100, scan_rate_hz: int = 10) -> Iterator:
        """IMU samples (FRD) and scan markers in time order, data clock from 0."""
        a_flu = np.array([0.0, self.speed_mps * self.yaw_rate_radps, G])  # centripetal + gravity reaction
        accel_frd = T_VEHICLE_IMU[:3, :3].T @ a_flu
        gyro_frd = T_VEHICLE_IMU[:3, :3].T @ np.array([0.0, 0.0, self.yaw_rate_radps])
        per_scan = imu_rate_hz // scan_rate_hz
        for k in range(int(duration_s * imu_rate_hz)):
            t = k / imu_rate_hz
            yield ImuSample(t, k * 1_000_000 // imu_rate_hz, accel_frd.copy(), gyro_frd.copy())
            if k % per_scan == 0:
                yield LidarScan(
                    t, int(t * 1e9), np.zeros((2, 4), np.float32), np.zeros((2, 4, 3), np.float32), np.full(4, t)
                )

    def gps(self, origin: GeodeticOrigin, data_time):
        """A Truth callable for the emulated autopilot's GPS; data_time() maps monotonic -> data time."""
        frame = LocalFrame(origin)

        def at(now_s: float) -> Truth:
            T = self.T_map_vehicle(max(data_time(now_s), 0.0))
            lat, lon, _ = frame.enu_to_geodetic(T[:3, 3])
            heading = math.degrees(math.pi / 2 - math.atan2(T[1, 0], T[0, 0])) % 360.0
            return Truth(float(lat), float(lon), 0.0, heading_deg=heading, speed_mps=self.speed_mps)

        return at


class TruthEstimator:
    """Answers each scan with the true pose (`T_map_vehicle_at(t_s)`) after `compute_s`, plus
    time-correlated position noise of `noise_m` (AR(1), 5 s); quality 0 in [lost_from_s, lost_to_s);
    its frame is shifted by jump_m east from jump_at_s."""

    sensor = "LidarScan"  # whatever its name, it answers scans

    def __init__(
        self,
        T_map_vehicle_at: Callable[[float], np.ndarray | None],
        name: str = "coastal-kiss",
        compute_s: float = 0.03,
        lost_from_s: float = math.inf,
        lost_to_s: float = math.inf,
        jump_at_s: float = math.inf,
        jump_m: float = 0.0,
        sigma_m: float = 0.5,
        noise_m: float = 0.0,
        seed: int = 0,
    ):
        self.truth, self.name, self.compute_s = T_map_vehicle_at, name, compute_s
        self.lost = (lost_from_s, lost_to_s)
        self.jump_at_s, self.jump_m, self.sigma_m, self.noise_m = jump_at_s, jump_m, sigma_m, noise_m
        self.rng = np.random.default_rng(seed)
        self.noise = np.zeros(2)
        self.initialized_at: tuple[float, np.ndarray] | None = None
        self.initialized_cov: np.ndarray | None = None  # the covariance the daemon started it with
        self.imu_seen = 0

    def initialize(
        self, t_s: float, T_map_vehicle: np.ndarray, velocity_map_mps: np.ndarray | None = None, cov_6x6=None
    ) -> None:
        self.initialized_at, self.initialized_cov = (t_s, T_map_vehicle), cov_6x6

    def add_imu(self, sample: ImuSample) -> None:
        self.imu_seen += 1

    def add_scan(self, scan: LidarScan) -> list[PoseEstimate]:
        time.sleep(self.compute_s)
        T, before, after = (self.truth(scan.t_s + dt) for dt in (0.0, -0.05, 0.05))
        if T is None or before is None or after is None:
            return []
        T = np.array(T, dtype=float, copy=True)
        velocity = (after[:3, 3] - before[:3, 3]) / 0.1
        a = math.exp(-0.1 / 5.0)
        self.noise = a * self.noise + math.sqrt(1 - a * a) * self.noise_m * self.rng.standard_normal(2)
        T[:2, 3] += self.noise
        if scan.t_s >= self.jump_at_s:
            T[0, 3] += self.jump_m
        quality = 0 if self.lost[0] <= scan.t_s < self.lost[1] else 70
        cov = np.diag([self.sigma_m**2, self.sigma_m**2, 1.0, 1e-3, 1e-3, 1e-2])
        return [PoseEstimate(scan.t_s, T, velocity, cov, quality, 0, self.name)]
