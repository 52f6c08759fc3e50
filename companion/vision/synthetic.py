"""Analytic scenes of known geometry for tests and benchmarks: a sea horizon at the dip angle and
optionally a land wall across the view, seen by a drivers.camera.CameraModel at a given roll, pitch and height."""

from __future__ import annotations

import cv2
import numpy as np

from companion.frames import rot_from_rpy
from companion.vision.camera_model import R_FLU_OPTICAL, undistort_normalized
from companion.vision.horizon import horizon_dip_rad
from companion.vision.segment.base import LAND, SKY, WATER
from drivers.camera import CameraModel

SKY_BGR, WATER_BGR, LAND_BGR = np.array([235, 200, 160]), np.array([110, 80, 40]), np.array([40, 110, 60])


def level_rays(camera: CameraModel, roll_rad: float, pitch_rad: float) -> np.ndarray:
    """(H, W, 3) ray of every (distorted) pixel in the gravity-aligned frame (x ahead, z up) of a
    camera body at this roll and pitch (frames.rot_from_rpy convention)."""
    width, height = camera.size
    v, u = np.mgrid[0:height, 0:width]
    xy = undistort_normalized(camera, np.column_stack([u.ravel(), v.ravel()]))
    R = rot_from_rpy(roll_rad, pitch_rad, 0.0) @ R_FLU_OPTICAL
    return (np.column_stack([xy, np.ones(len(xy))]) @ R.T).reshape(height, width, 3)


def render_scene(
    camera: CameraModel,
    roll_rad: float,
    pitch_rad: float,
    height_m: float,
    wall_x_m: float | None = None,
    wall_top_m: float = 15.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sky (vertical gradient), textured water below the sea horizon and, optionally, a textured
    land wall standing on the water at x = wall_x_m ahead. Returns (image BGR uint8, labels)."""
    rng = np.random.default_rng(seed)
    rays = level_rays(camera, roll_rad, pitch_rad)
    elevation = np.arctan2(rays[..., 2], np.hypot(rays[..., 0], rays[..., 1]))
    labels = np.where(elevation > -horizon_dip_rad(height_m), SKY, WATER).astype(np.uint8)
    if wall_x_m is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            z_at_wall = height_m + wall_x_m * rays[..., 2] / rays[..., 0]
        labels[(rays[..., 0] > 0) & (z_at_wall >= 0) & (z_at_wall <= wall_top_m)] = LAND
    width, height = camera.size
    rows = np.linspace(0, 1, height)[:, None, None]
    sky = SKY_BGR * (0.85 + 0.15 * rows)
    water = WATER_BGR + rng.normal(0, 12, (height, width, 1)) * np.array([1.0, 1.0, 0.8])
    land = LAND_BGR + rng.normal(0, 25, (height, width, 3))
    image = np.select([labels[..., None] == SKY, labels[..., None] == WATER], [sky, water], land)
    return cv2.GaussianBlur(np.clip(image, 0, 255).astype(np.uint8), (3, 3), 0.7), labels
