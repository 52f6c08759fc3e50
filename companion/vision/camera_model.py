"""Camera helpers of the vision front-end on top of drivers.camera.CameraModel (Kalibr pinhole)."""

from __future__ import annotations

import numpy as np

from drivers.camera import CameraModel

# p_flu = R_FLU_OPTICAL @ p_optical: optical frame x right, y down, z forward; camera body FLU.
R_FLU_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def T_vehicle_optical_from_body(T_vehicle_body: np.ndarray) -> np.ndarray:
    """Pose of the optical frame from the pose of the camera's FLU body (both in the vehicle frame);
    recordings and Kalibr camchains give the optical one."""
    T = np.array(T_vehicle_body, dtype=float)
    T[:3, :3] = T[:3, :3] @ R_FLU_OPTICAL
    return T


def pinhole_camera(width: int, height: int, fx: float, dist=(0.0, 0.0, 0.0, 0.0), name: str = "cam0") -> CameraModel:
    """Square-pixel radtan camera with the principal point at the image centre."""
    K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return CameraModel(name=name, K=K, dist=np.asarray(dist, dtype=float), size=(int(width), int(height)))


def undistort_pixels(camera: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) -> pixels of the ideal distortion-free camera with the same K."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return camera.undistort_points(uv) if len(uv) else np.zeros((0, 2))


def undistort_normalized(camera: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) -> undistorted normalised image coordinates (x/z, y/z) (N, 2)."""
    K = camera.K
    return (undistort_pixels(camera, uv) - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
