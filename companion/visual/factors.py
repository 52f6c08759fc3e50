"""gtsam unary factors of the visual estimator, with analytic Jacobians in Pose3's local coordinates
(rotation as a right perturbation, then the translation in the body frame), and its ISAM2 settings."""

from __future__ import annotations

import gtsam
import numpy as np

from companion.frames import wrap_angle_rad
from companion.lidar.smoother import huber


def heading_error_and_jacobian(pose: gtsam.Pose3, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """e = yaw(pose) - yaw_rad (wrapped), yaw of the body x axis from the frame's x axis; J (1x6)."""
    R = pose.rotation().matrix()
    n2 = max(R[0, 0] ** 2 + R[1, 0] ** 2, 1e-12)
    J = np.zeros((1, 6))
    # d R[:, 0] = R[:, 1] w_z - R[:, 2] w_y for R -> R exp([w]x)
    J[0, 1] = -(R[0, 0] * R[1, 2] - R[1, 0] * R[0, 2]) / n2
    J[0, 2] = (R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]) / n2
    return np.array([wrap_angle_rad(np.arctan2(R[1, 0], R[0, 0]) - yaw_rad)]), J


def heading_factor(key: int, yaw_rad: float, sigma_rad: float, huber_k: float) -> gtsam.CustomFactor:
    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        e, J = heading_error_and_jacobian(values.atPose3(this.keys()[0]), float(yaw_rad))
        if H is not None:
            H[0] = J
        return e

    return gtsam.CustomFactor(huber(gtsam.noiseModel.Isotropic.Sigma(1, sigma_rad), huber_k), [key], error)  # type: ignore[arg-type]  # stub: JacobianVector


def position_factor(
    key: int, axes: tuple[int, ...], measured_m: np.ndarray, cov: np.ndarray, huber_k: float
) -> gtsam.CustomFactor:
    """Prior on some axes of the position in the frame (XY: (0, 1), height: (2,)); cov over them [m^2]."""
    idx = list(axes)
    measured = np.asarray(measured_m, dtype=float).reshape(len(idx))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        if H is not None:
            J = np.zeros((len(idx), 6))
            J[:, 3:] = pose.rotation().matrix()[idx, :]
            H[0] = J
        return np.asarray(pose.translation())[idx] - measured

    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float).reshape(len(idx), len(idx)))
    return gtsam.CustomFactor(huber(noise, huber_k), [key], error)  # type: ignore[arg-type]  # stub: JacobianVector


def body_velocity_factor(
    pose_key: int, velocity_key: int, v_body_mps: np.ndarray, sigmas_mps: np.ndarray
) -> gtsam.CustomFactor:
    """Prior on the velocity in the body frame, R^T v (a boat moves forward and does not slip)."""
    measured = np.asarray(v_body_mps, dtype=float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        R = values.atPose3(this.keys()[0]).rotation().matrix()
        v_body = R.T @ values.atVector(this.keys()[1])
        if H is not None:
            J = np.zeros((3, 6))
            J[:, :3] = np.array(
                [[0.0, -v_body[2], v_body[1]], [v_body[2], 0.0, -v_body[0]], [-v_body[1], v_body[0], 0.0]]
            )
            H[0], H[1] = J, R.T
        return v_body - measured

    noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas_mps, dtype=float))
    return gtsam.CustomFactor(noise, [pose_key, velocity_key], error)  # type: ignore[arg-type]  # stub: JacobianVector
