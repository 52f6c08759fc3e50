"""GTSAM fixed-lag smoother (gtsam.IncrementalFixedLagSmoother, iSAM2 underneath) over vehicle poses.

Factors: a prior on the first pose; KISS-ICP between factors; a water-surface factor on roll, pitch
and height (a gtsam.CustomFactor with analytic Jacobians); a full SE(3) coastal pose factor (water
plane + shoreline registration) on every n-th scan. All measurement factors use robust (Huber) noise.
Covariances leave the smoother as PoseEstimate.cov_6x6: (x_e, y_n, z_u) in the map frame, then the
rotation as a right perturbation.
"""

from __future__ import annotations


import gtsam
import numpy as np

from companion.config import SmootherConfig
from companion.frames import T_from_xyz_rpy

X = gtsam.symbol_shorthand.X


def huber(base: gtsam.noiseModel.Base, k: float) -> gtsam.noiseModel.Robust:
    """The base noise model made robust with a Huber loss of threshold k (in sigmas)."""
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)


def isam2_params(relinearize_threshold: float, factorization: str = "CHOLESKY") -> gtsam.ISAM2Params:
    """iSAM2 settings: relinearise every update, past relinearize_threshold."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = 1
    params.setFactorization(factorization)
    return params


def water_error_and_jacobian(pose: gtsam.Pose3, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """e = (roll, pitch, z)(pose) - measured; J (3x6) wrt gtsam's Pose3 local coordinates (rot, trans)."""
    R = pose.rotation().matrix()
    u = R[2, :]  # map up in the body frame: R^T e_z
    roll, pitch = np.arctan2(u[1], u[2]), np.arcsin(np.clip(-u[0], -1.0, 1.0))
    du_dw = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])  # [u]_x: du = u x w
    droll_du = np.array([0.0, u[2], -u[1]]) / max(u[1] ** 2 + u[2] ** 2, 1e-12)
    dpitch_du = np.array([-1.0 / np.sqrt(max(1.0 - u[0] ** 2, 1e-12)), 0.0, 0.0])
    J = np.zeros((3, 6))
    J[0, :3] = droll_du @ du_dw
    J[1, :3] = dpitch_du @ du_dw
    J[2, 3:] = R[2, :]
    e = np.array([roll, pitch, pose.translation()[2]]) - measured
    e[:2] = (e[:2] + np.pi) % (2 * np.pi) - np.pi
    return e, J


def water_factor(key: int, roll_pitch_z: np.ndarray, cov_3x3: np.ndarray, huber_k: float) -> gtsam.CustomFactor:
    measured = np.asarray(roll_pitch_z, dtype=float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        e, J = water_error_and_jacobian(values.atPose3(this.keys()[0]), measured)
        if H is not None:
            H[0] = J
        return e

    noise = huber(gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov_3x3, dtype=float)), huber_k)
    return gtsam.CustomFactor(noise, [key], error)


def pose_factor(key: int, xyz_rpy: np.ndarray, cov_xyz_rpy: np.ndarray, huber_k: float) -> gtsam.PriorFactorPose3:
    """Full SE(3) prior from (x, y, z, roll, pitch, yaw) and its covariance in that order; the covariance
    is carried into gtsam's tangent space through the numerical Jacobian of Logmap."""
    T0 = T_from_xyz_rpy(*xyz_rpy)
    pose0 = gtsam.Pose3(T0)
    J = np.zeros((6, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-6
        J[:, i] = gtsam.Pose3.Logmap(pose0.between(gtsam.Pose3(T_from_xyz_rpy(*(xyz_rpy + d))))) / 1e-6
    cov = J @ cov_xyz_rpy @ J.T
    noise = huber(gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T)), huber_k)
    return gtsam.PriorFactorPose3(key, pose0, noise)


def cov_6x6_from_tangent(pose: gtsam.Pose3, cov_tangent: np.ndarray) -> np.ndarray:
    """A Pose3 marginal (gtsam tangent: rotation, then translation in the body frame) in the
    PoseEstimate ordering: (x_e, y_n, z_u) position in the map frame, then rotation (right perturbation)."""
    A = np.zeros((6, 6))
    A[:3, 3:] = pose.rotation().matrix()  # d p_map = R d v
    A[3:, :3] = np.eye(3)
    return A @ cov_tangent @ A.T


class PoseSmoother:
    """Owns the fixed-lag smoother; one pose key per scan."""

    def __init__(self, params: SmootherConfig):
        self.params = params
        self.smoother = gtsam.IncrementalFixedLagSmoother(params.lag_s, isam2_params(params.relinearize_threshold))
        self.k = -1
        self._odom_noise = huber(gtsam.noiseModel.Diagonal.Sigmas(np.array(params.odom_sigmas)), params.huber_k)
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        self.estimate = gtsam.Values()

    def start(self, t_s: float, T_map_vehicle: np.ndarray, prior_sigmas: np.ndarray | None = None) -> None:
        """The first pose key, with a prior of prior_sigmas (rot [rad], trans [m]; default the config's)."""
        self.k = 0
        sigmas = self.params.prior_sigmas if prior_sigmas is None else prior_sigmas
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(sigmas, dtype=float))
        self._new_key(t_s, gtsam.Pose3(T_map_vehicle))
        self._graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T_map_vehicle), noise))

    def add_odometry(self, t_s: float, T_prev_curr: np.ndarray, weak_cov_3x3: np.ndarray | None = None) -> None:
        """A new pose key at t_s, linked to the previous by the odometry increment; weak_cov_3x3 [m^2]
        is added to its translation covariance (body frame): the unconstrained direction of a
        degenerate sweep."""
        delta = gtsam.Pose3(T_prev_curr)
        guess = self.latest_pose().compose(delta)
        self.k += 1
        self._new_key(t_s, guess)
        noise = self._odom_noise
        if weak_cov_3x3 is not None:
            cov = np.diag(np.square(self.params.odom_sigmas))
            cov[3:, 3:] += weak_cov_3x3
            noise = huber(gtsam.noiseModel.Gaussian.Covariance(cov), self.params.huber_k)
        self._graph.add(gtsam.BetweenFactorPose3(X(self.k - 1), X(self.k), delta, noise))

    def add_water(self, roll_pitch_z: np.ndarray, cov_3x3: np.ndarray) -> None:
        self._graph.add(water_factor(X(self.k), roll_pitch_z, cov_3x3, self.params.huber_k))

    def add_pose(self, xyz_rpy: np.ndarray, cov_xyz_rpy: np.ndarray) -> None:
        self._graph.add(pose_factor(X(self.k), np.asarray(xyz_rpy, float), cov_xyz_rpy, self.params.huber_k))

    def update(self) -> None:
        self.smoother.update(self._graph, self._values, self._stamps)
        self.estimate = self.smoother.calculateEstimate()
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps = gtsam.FixedLagSmootherKeyTimestampMap()

    def latest_pose(self) -> gtsam.Pose3:
        key = X(self.k)
        return self._values.atPose3(key) if self._values.exists(key) else self.estimate.atPose3(key)

    def latest_cov_6x6(self) -> np.ndarray:
        """Contract ordering: (x_e, y_n, z_u) position in the map frame, then rotation (right perturbation)."""
        return cov_6x6_from_tangent(self.latest_pose(), self.smoother.marginalCovariance(X(self.k)))

    def _new_key(self, t_s: float, guess: gtsam.Pose3) -> None:
        self._values.insert(X(self.k), guess)
        self._stamps.insert((X(self.k), t_s))
