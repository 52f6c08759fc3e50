"""Shoreline reconstruction: coastline pixels -> points on the water plane in the vehicle frame.

Each undistorted pixel ray is rotated into a gravity-aligned frame with the vehicle's roll and pitch
(yaw of the vehicle kept) and intersected with the water plane `camera_height_m` below the camera.
The horizontal distance d = h / tan(depression) = h tan(alpha) grows fast as the ray flattens, and
so does its uncertainty: sigma_d^2 = (h / sin^2 eps)^2 sigma_eps^2 + (sigma_h / tan eps)^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.config import ShorelineConfig
from companion.frames import rot_from_rpy, rpy_from_rot
from companion.vision.camera_model import R_FLU_OPTICAL, undistort_normalized
from drivers.camera import CameraModel


@dataclass(frozen=True)
class ShorelinePoints:
    uv: np.ndarray  # (N, 2) source pixels
    p_vehicle_m: np.ndarray  # (N, 3) in the vehicle body frame (FLU)
    p_level_m: np.ndarray  # (N, 2) x forward, y left in the gravity-aligned frame at the vehicle origin
    range_m: np.ndarray  # (N,) horizontal distance from the camera
    range_sigma_m: np.ndarray  # (N,) 1-sigma of range_m

    def __len__(self) -> int:
        return len(self.range_m)


def vehicle_attitude_from_camera(
    roll_cam_rad: float, pitch_cam_rad: float, R_vehicle_optical: np.ndarray
) -> tuple[float, float]:
    """Vehicle (roll, pitch) from the camera body's horizon attitude (horizon.py convention) and the
    rotation of the camera's optical frame in the vehicle frame."""
    R_vehicle_body = np.asarray(R_vehicle_optical) @ R_FLU_OPTICAL.T
    R_level_vehicle = rot_from_rpy(roll_cam_rad, pitch_cam_rad, 0.0) @ R_vehicle_body.T
    roll, pitch, _ = rpy_from_rot(R_level_vehicle)
    return float(roll), float(pitch)


class ShorelineProjector:
    """T_vehicle_optical: pose of the camera's optical frame (x right, y down, z ahead) in the vehicle
    frame, as recordings (T_vehicle_sensor) and Kalibr give it; camera_height_m: of the camera centre
    above the water (default: config, else the translation's z, i.e. vehicle origin at the waterline)."""

    def __init__(
        self,
        config: ShorelineConfig,
        camera: CameraModel,
        T_vehicle_optical: np.ndarray,
        camera_height_m: float | None = None,
    ):
        self.config = config
        self.camera = camera
        self.R_vehicle_optical = np.asarray(T_vehicle_optical, dtype=float)[:3, :3]
        self.t_vehicle_camera = np.asarray(T_vehicle_optical, dtype=float)[:3, 3]
        height = camera_height_m if camera_height_m is not None else config.camera_height_m
        self.camera_height_m = float(height if height is not None else self.t_vehicle_camera[2])
        if self.camera_height_m <= 0:
            raise ValueError(f"camera height above the water must be > 0, got {self.camera_height_m}")

    def project(
        self,
        uv: np.ndarray,
        roll_rad: float,
        pitch_rad: float,
        attitude_sigma_rad: float = 0.0,
        heave_sigma_m: float = 0.0,
    ) -> ShorelinePoints:
        """Pixels (N, 2) with the vehicle's roll/pitch (frames.rot_from_rpy convention) -> water-plane
        points; rays above the horizon, flatter than min_depression_deg or beyond max_range_m are dropped.
        The range sigma takes the attitude's sigma and the boat's heave (added to the camera's height
        sigma) when given."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        xy = undistort_normalized(self.camera, uv)
        rays_optical = np.column_stack([xy, np.ones(len(xy))])
        R_level_vehicle = rot_from_rpy(roll_rad, pitch_rad, 0.0)
        rays = rays_optical @ (R_level_vehicle @ self.R_vehicle_optical).T
        horizontal = np.hypot(rays[:, 0], rays[:, 1])
        depression = np.arctan2(-rays[:, 2], horizontal)
        h = self.camera_height_m
        with np.errstate(divide="ignore", invalid="ignore"):
            range_m = h / np.tan(depression)
        keep = (depression > np.radians(self.config.min_depression_deg)) & (range_m <= self.config.max_range_m)
        rays, depression, range_m, uv = rays[keep], depression[keep], range_m[keep], uv[keep]
        scale = h / -rays[:, 2]
        p_level3 = (R_level_vehicle @ self.t_vehicle_camera)[None, :] + scale[:, None] * rays
        p_vehicle = p_level3 @ R_level_vehicle  # R^T applied to each row
        f = 0.5 * (self.camera.K[0, 0] + self.camera.K[1, 1])
        var_eps = (self.config.pixel_sigma_px / f) ** 2 + attitude_sigma_rad**2
        var_h = self.config.camera_height_sigma_m**2 + heave_sigma_m**2
        sigma = np.sqrt((h / np.sin(depression) ** 2) ** 2 * var_eps + var_h / np.tan(depression) ** 2)
        return ShorelinePoints(uv, p_vehicle, p_level3[:, :2], range_m, sigma)
