"""Per-camera front-end of the visual estimator: a label image -> horizon attitude and shoreline points.

Everything after segmentation: the water boundary (companion/vision/boundary.py), the horizon's
roll/pitch of the vehicle when the fit is accepted, and the water-land boundary's points on the
water plane in the level vehicle frame with their range sigmas.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.config import VisionConfig
from companion.vision.boundary import COASTLINE, extract_boundary
from companion.vision.horizon import HorizonEstimator
from companion.vision.shoreline import ShorelineProjector, vehicle_attitude_from_camera
from drivers.camera import CameraModel


@dataclass(frozen=True)
class FrameObservation:
    p_level_xy_m: np.ndarray  # (N, 2) shoreline points, x forward / y left, gravity-aligned
    range_sigma_m: np.ndarray  # (N,)
    roll_pitch_rad: tuple[float, float] | None  # the vehicle's, from an accepted horizon
    roll_pitch_sigma_rad: float


class CameraFrontEnd:
    def __init__(self, config: VisionConfig, camera: CameraModel, T_vehicle_optical: np.ndarray, heave_sigma_m: float):
        self.heave_sigma_m = heave_sigma_m  # of the boat in waves: the camera's height above the water varies
        self.projector = ShorelineProjector(config.shoreline, camera, T_vehicle_optical)
        self.horizon = HorizonEstimator(config.horizon, camera, self.projector.camera_height_m)

    def observe(self, labels: np.ndarray, roll_rad: float, pitch_rad: float, sigma_rad: float) -> FrameObservation:
        """One label image, with the vehicle's roll/pitch at its capture time (and their sigma) for the
        shoreline rays, replaced by this frame's own horizon when it has one."""
        boundary = extract_boundary(np.asarray(labels))
        horizon = self.horizon.estimate(boundary)
        attitude, sigma = None, float("nan")
        if horizon.valid:
            attitude = vehicle_attitude_from_camera(
                horizon.roll_rad, horizon.pitch_rad, self.projector.R_vehicle_optical
            )
            sigma = float(np.sqrt(np.max(np.linalg.eigvalsh(horizon.cov_rp_rad2))))
            roll_rad, pitch_rad, sigma_rad = *attitude, sigma
        coast = boundary.select(COASTLINE)
        points = self.projector.project(coast.uv, roll_rad, pitch_rad, sigma_rad, self.heave_sigma_m)
        return FrameObservation(points.p_level_m, points.range_sigma_m, attitude, sigma)
