"""Local fixed-lag smoother (gtsam.IncrementalFixedLagSmoother, iSAM2 underneath) in the odometry frame.

State per keyframe: X = T_odom_vehicle (Pose3), V = velocity in the odometry frame [m/s], B = IMU bias.
The odometry frame is z up (gravity along -z); the estimator starts it at the initial map pose.
Factors: priors on the first keyframe; between keyframes a preintegrated IMU factor and a bias random
walk; on every keyframe a weak height prior (with the horizon's roll/pitch when one was accepted),
a weak body-frame velocity prior (the cruise speed forward, no side slip) and the heading when
one arrived; XY factors (correlative registrations) where the mode puts them here.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from companion.config import VisualLocalConfig
from companion.lidar.smoother import cov_6x6_from_tangent, water_factor
from companion.lidar.smoother import isam2_params
from companion.visual.factors import body_velocity_factor, heading_factor, position_factor

G_MPS2 = 9.80665
MIN_MOVING_MPS = 0.3  # a slower start is taken as at rest


def imu_params(config: VisualLocalConfig) -> gtsam.PreintegrationParams:
    params = gtsam.PreintegrationParams.MakeSharedU(G_MPS2)
    params.setAccelerometerCovariance(np.eye(3) * config.accel_noise_mps2**2)
    params.setGyroscopeCovariance(np.eye(3) * config.gyro_noise_radps**2)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    return params


def start_forward_speed_mps(config: VisualLocalConfig, R_odom_vehicle: np.ndarray, v_odom_mps: np.ndarray) -> float:
    """The forward-velocity prior's centre [m/s]: the start velocity's forward component when
    forward_speed_source is start and the boat moves forward at least MIN_MOVING_MPS, else the
    configured cruise speed (a start at rest says nothing of the speed to come)."""
    forward_mps = float((np.asarray(R_odom_vehicle).T @ np.asarray(v_odom_mps, dtype=float))[0])
    if config.forward_speed_source == "start" and forward_mps >= MIN_MOVING_MPS:
        return forward_mps
    return config.forward_speed_mps


class LocalSmoother:
    """One keyframe per `add_keyframe`; lag_s None keeps every keyframe (full-history: a plain ISAM2,
    as the fixed-lag smoother's ordering constraints re-eliminate its whole graph on every update)."""

    def __init__(self, config: VisualLocalConfig, lag_s: float | None):
        self.config = config
        isam = isam2_params(config.relinearize_threshold, "QR")  # Cholesky: indeterminate after ~30 s of IMU data
        self.lag_s = lag_s
        # both have calculateEstimate / marginalCovariance; update's arguments differ (see update)
        self.smoother: Any = gtsam.ISAM2(isam) if lag_s is None else gtsam.IncrementalFixedLagSmoother(lag_s, isam)
        self.params = imu_params(config)
        walk = np.r_[[config.accel_bias_walk_mps2] * 3, [config.gyro_bias_walk_radps] * 3]
        self._bias_walk = gtsam.noiseModel.Diagonal.Sigmas(walk)
        self._velocity_sigmas = np.array(
            [config.forward_speed_sigma_mps, config.lateral_speed_sigma_mps, config.vertical_speed_sigma_mps]
        )
        self.k = -1
        self.relative_fallbacks = 0
        self._relative_cov_per_s: np.ndarray | None = None  # the latest joint-marginal relative cov / dt
        self.t_s: dict[int, float] = {}
        self.poses: dict[int, gtsam.Pose3] = {}  # each keyframe's latest estimate (frozen once marginalised)
        self.height_m = 0.0
        self.estimate = gtsam.Values()
        self._new()

    def _new(self) -> None:
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps = gtsam.FixedLagSmootherKeyTimestampMap()

    def start(self, t_s: float, T_odom_vehicle: np.ndarray, v_odom_mps: np.ndarray) -> None:
        c = self.config
        pose, v = gtsam.Pose3(np.asarray(T_odom_vehicle, dtype=float)), np.asarray(v_odom_mps, dtype=float)
        self.k, self.height_m = 0, float(pose.translation()[2])
        self.forward_speed_mps = start_forward_speed_mps(c, pose.rotation().matrix(), v)
        self._insert(t_s, pose, v, gtsam.imuBias.ConstantBias())
        self._graph.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Diagonal.Sigmas(np.array(c.prior_sigmas))))
        self._graph.add(
            gtsam.PriorFactorVector(V(0), v, gtsam.noiseModel.Isotropic.Sigma(3, c.velocity_prior_sigma_mps))
        )
        bias_sigmas = np.r_[[c.bias_prior_sigmas[0]] * 3, [c.bias_prior_sigmas[1]] * 3]
        self._graph.add(
            gtsam.PriorFactorConstantBias(
                B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas)
            )
        )
        self._add_priors()

    def preintegrator(self) -> gtsam.PreintegratedImuMeasurements:
        """An empty preintegration at the latest bias estimate, for the samples up to the next keyframe."""
        return gtsam.PreintegratedImuMeasurements(self.params, self._latest(B(self.k), "bias"))

    def add_keyframe(self, t_s: float, pim: gtsam.PreintegratedImuMeasurements) -> int:
        """A new keyframe at t_s joined to the last by the IMU samples in `pim`; returns its index."""
        state = gtsam.NavState(self._latest(X(self.k), "pose"), self._latest(V(self.k), "vector"))
        bias = self._latest(B(self.k), "bias")
        predicted = pim.predict(state, bias)
        self.k += 1
        k = self.k
        self._insert(t_s, predicted.pose(), predicted.velocity(), bias)
        self._graph.add(gtsam.ImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), pim))
        self._graph.add(gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(), self._bias_walk))
        self._add_priors()
        return k

    def add_heading(self, yaw_rad: float, sigma_rad: float) -> None:
        self._graph.add(
            heading_factor(X(self.k), yaw_rad, max(sigma_rad, self.config.heading_sigma_rad), self.config.huber_k)
        )

    def add_roll_pitch(self, roll_rad: float, pitch_rad: float, sigma_rad: float) -> None:
        """The horizon's attitude, on the latest keyframe, with the height prior it replaces."""
        cov = np.diag([sigma_rad**2, sigma_rad**2, 1e6])  # the height is in _add_priors already
        self._graph.add(
            water_factor(X(self.k), np.array([roll_rad, pitch_rad, self.height_m]), cov, self.config.huber_k)
        )

    def add_xy(self, k: int, xy_odom_m: np.ndarray, cov_2x2: np.ndarray, huber_k: float) -> bool:
        """An XY factor on keyframe k; False (nothing added) when k has been marginalised."""
        if not (self.estimate.exists(X(k)) or self._values.exists(X(k))):
            return False
        self._graph.add(position_factor(X(k), (0, 1), xy_odom_m, cov_2x2, huber_k))
        return True

    def update(self) -> None:
        if self.lag_s is None:
            self.smoother.update(self._graph, self._values)
        else:
            self.smoother.update(self._graph, self._values, self._stamps)
        self.estimate = self.smoother.calculateEstimate()
        self._new()
        k = self.k
        while k >= 0 and self.estimate.exists(X(k)):
            self.poses[k] = self.estimate.atPose3(X(k))
            k -= 1

    def forget_before(self, t_s: float) -> None:
        """Drop the frozen poses of keyframes older than t_s (they are not needed any more)."""
        for k in [k for k, t in self.t_s.items() if t < t_s and not self.estimate.exists(X(k))]:
            del self.t_s[k], self.poses[k]

    def pose(self, k: int) -> gtsam.Pose3:
        return self.poses[k]

    def keyframe_at(self, t_s: float) -> int | None:
        """The kept keyframe nearest to t_s."""
        if not self.t_s:
            return None
        return min(self.t_s, key=lambda k: abs(self.t_s[k] - t_s))

    def latest_cov_6x6(self) -> np.ndarray:
        return cov_6x6_from_tangent(self.poses[self.k], self.smoother.marginalCovariance(X(self.k)))

    def latest_velocity_mps(self) -> np.ndarray:
        return np.asarray(self.estimate.atVector(V(self.k)))

    def relative(self, k0: int, k1: int, floor: tuple[float, float]) -> tuple[gtsam.Pose3, np.ndarray]:
        """T_k0_k1 and its 6x6 covariance (gtsam tangent) from the smoother's joint marginal of both
        keyframes, floored per axis (rotation [rad], translation [m]). Where gtsam.Marginals (Cholesky)
        finds the system indeterminate, the last relative covariance computed, scaled by the time
        between the keyframes; before any, the two marginals without their correlation (as loose as
        the odometry frame's whole drift). Either is counted in relative_fallbacks."""
        p0, p1 = self.estimate.atPose3(X(k0)), self.estimate.atPose3(X(k1))
        relative = p0.between(p1)
        dt_s = self.t_s[k1] - self.t_s[k0]
        try:
            marginals = gtsam.Marginals(self.smoother.getFactors(), self.estimate)
            joint = marginals.jointMarginalCovariance(gtsam.KeyVector([X(k0), X(k1)])).fullMatrix()
        except RuntimeError:
            self.relative_fallbacks += 1
            if self._relative_cov_per_s is not None:
                return relative, self._relative_cov_per_s * dt_s
            joint = np.zeros((12, 12))
            joint[:6, :6] = self.smoother.marginalCovariance(X(k0))
            joint[6:, 6:] = self.smoother.marginalCovariance(X(k1))
            return relative, self._tangent_cov(relative, joint, floor)
        cov = self._tangent_cov(relative, joint, floor)
        self._relative_cov_per_s = cov / max(dt_s, 1e-9)
        return relative, cov

    @staticmethod
    def _tangent_cov(relative: gtsam.Pose3, joint: np.ndarray, floor: tuple[float, float]) -> np.ndarray:
        """The 6x6 covariance of log(T01) from the 12x12 joint of both poses, floored per axis."""
        J = np.hstack([-relative.inverse().AdjointMap(), np.eye(6)])  # d log(T01) / d (xi0, xi1)
        cov = J @ joint @ J.T
        return 0.5 * (cov + cov.T) + np.diag(np.r_[[floor[0] ** 2] * 3, [floor[1] ** 2] * 3])

    def _add_priors(self) -> None:
        c = self.config
        k = self.k
        self._graph.add(
            position_factor(X(k), (2,), np.array([self.height_m]), np.array([[c.height_sigma_m**2]]), c.huber_k)
        )
        v_body = np.array([self.forward_speed_mps, 0.0, 0.0])
        self._graph.add(body_velocity_factor(X(k), V(k), v_body, self._velocity_sigmas))

    def _insert(self, t_s: float, pose: gtsam.Pose3, v: np.ndarray, bias: gtsam.imuBias.ConstantBias) -> None:
        k = self.k
        for key, value in ((X(k), pose), (V(k), v), (B(k), bias)):
            self._values.insert(key, value)
            self._stamps.insert((key, t_s))
        self.t_s[k], self.poses[k] = float(t_s), pose

    def _latest(self, key: int, kind: str):
        values = self._values if self._values.exists(key) else self.estimate
        return {"pose": values.atPose3, "vector": values.atVector, "bias": values.atConstantBias}[kind](key)
