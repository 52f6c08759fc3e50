"""The simulated cameras themselves: the pinhole + radtan (Kalibr) lens, the mount, the frame rate,
the rig a mission gets, the render style, and where map points and the sea horizon fall in the
image. companion/sim/camera.py renders a World through them. Frames: map ENU, vehicle FLU, camera
optical (x right, y down, z ahead)."""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from companion.config import Extrinsics, Section
from companion.frames import invert_T, make_T

EARTH_RADIUS_M = 6_371_000.0
# Columns: the optical axes (x right, y down, z ahead) in the camera's FLU body frame.
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
LONG_MISSION_S = 300.0  # missions longer than this get the reduced camera setting
# ----- configuration ------------------------------------------------------------------------------
PRESET_STYLES: dict[str, dict] = {
    "makalii": dict(breaking_waves=True, significant_wave_height_m=1.2, ripple_slope=0.09, cloud_cover=0.3),
    "kaneohe": dict(breaking_waves=True, significant_wave_height_m=0.5, ripple_slope=0.06, cloud_cover=0.5),
    "anahulu": dict(
        calm_mirror=True, significant_wave_height_m=0.05, ripple_slope=0.012, cloud_cover=0.6, sun_elevation_deg=50.0
    ),
}


def horizon_dip_rad(height_m: float) -> float:
    """Angle of the sea horizon below the horizontal for an eye `height_m` above mean sea level."""
    h = max(float(height_m), 0.0)
    return float(np.arccos(EARTH_RADIUS_M / (EARTH_RADIUS_M + h)))


class PinholeRadtan(Section):
    """Kalibr `pinhole` + `radtan`: intrinsics [fu fv pu pv] px, distortion [k1 k2 p1 p2]."""

    width: int = Field(960, gt=0)
    height: int = Field(600, gt=0)
    intrinsics: tuple[float, float, float, float] = (560.0, 560.0, 481.3, 297.8)
    distortion_coeffs: tuple[float, float, float, float] = (-0.22, 0.05, 1.0e-4, -2.0e-4)

    def K(self) -> np.ndarray:
        fu, fv, pu, pv = self.intrinsics
        return np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of points (N, 3) in the optical frame (z > 0), via OpenCV."""
        p = np.asarray(p_cam, dtype=np.float64).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K(), np.asarray(self.distortion_coeffs))
        return uv.reshape(-1, 2)

    def pixel_rays(self) -> np.ndarray:
        """Unit rays (H, W, 3) in the optical frame whose projection is each pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        uv = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        dist = np.asarray(self.distortion_coeffs)
        xy = cv2.undistortPoints(uv, self.K(), dist, R=None, P=None, criteria=criteria)
        rays = np.concatenate([xy.reshape(-1, 2), np.ones((xy.shape[0], 1))], axis=1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays.reshape(self.height, self.width, 3)

    def scaled(self, factor: float) -> PinholeRadtan:
        """The same lens at another resolution (pixel centres at integer coordinates)."""
        fu, fv, pu, pv = self.intrinsics
        return self.model_copy(
            update=dict(
                width=int(round(self.width * factor)),
                height=int(round(self.height * factor)),
                intrinsics=(fu * factor, fv * factor, (pu + 0.5) * factor - 0.5, (pv + 0.5) * factor - 0.5),
            )
        )


class Box(Section):
    """An axis-aligned box of the own boat in the vehicle frame (FLU) [m]; pixels seeing it are background."""

    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]


class SimCamera(Section):
    """One simulated camera: lens, mount (pose of the camera's FLU body in the vehicle frame), rate."""

    name: str
    model: PinholeRadtan = PinholeRadtan()
    mount: Extrinsics = Extrinsics(xyz_m=(1.2, 0.0, 1.9), rpy_deg=(0.0, 3.0, 0.0))
    fps: float = Field(15.0, gt=0)
    own_boat: list[Box] = []

    def T_vehicle_cam(self) -> np.ndarray:
        """Pose of the OPTICAL frame (x right, y down, z ahead) in the vehicle frame."""
        return self.mount.matrix() @ make_T(R_BODY_OPTICAL, np.zeros(3))


class RenderStyle(Section):
    """Scene appearance and renderer settings (colours BGR in 0..1)."""

    sun_azimuth_enu_deg: float = 120.0  # from east, counter-clockwise
    sun_elevation_deg: float = Field(35.0, gt=0, le=90)
    cloud_cover: float = Field(0.35, ge=0, le=1)
    visibility_m: float = Field(6000.0, gt=0)
    ripple_slope: float = Field(0.06, ge=0)  # rms slope of unresolved capillary ripples
    breaking_waves: bool = False  # white foam where the water depth is below Hs
    significant_wave_height_m: float = Field(0.5, ge=0)  # used when world.waves has no hs_m
    calm_mirror: bool = False  # trace reflections of the shore on the water
    exposure_variation: float = Field(0.18, ge=0, le=1)  # amplitude of the log-gain drift
    noise_dn: float = Field(1.5, ge=0)  # sensor noise std [8-bit counts]
    range_max_m: float = Field(1500.0, gt=10)
    step_ratio: float = Field(0.02, gt=0.001, le=0.2)  # sample spacing / distance along each ray
    # canopy samples a ray may pass under before trunks (on land) stop it
    canopy_samples: int = Field(32, ge=2, le=256)
    # rays per pixel, stacked in rows and averaged (odd: the middle one gives the labels); what
    # the footprint averaging of the waves and ripples approximates within a row (1: off)
    supersample_rows: Literal[1, 3, 5, 7, 9] = 1


def get_render_style(preset: str | None = None, **overrides) -> RenderStyle:
    """The appearance of a preset (its base name, e.g. 'makalii' for 'makalii-short')."""
    base = next((dict(v) for k, v in PRESET_STYLES.items() if preset and preset.startswith(k)), {})
    return RenderStyle(**{**base, **overrides})


def default_cameras(count: int = 3, scale: float = 1.0, fps: float = 15.0) -> list[SimCamera]:
    """Forward, port and starboard cameras on a 1.9 m mast, pitched 3 deg down."""
    model = PinholeRadtan().scaled(scale) if scale != 1.0 else PinholeRadtan()
    mounts = [((1.2, 0.0, 1.9), 0.0), ((0.2, 0.5, 1.9), 90.0), ((0.2, -0.5, 1.9), -90.0)]
    return [
        SimCamera(name=f"cam{i}", model=model, fps=fps, mount=Extrinsics(xyz_m=xyz, rpy_deg=(0.0, 3.0, yaw)))
        for i, (xyz, yaw) in enumerate(mounts[:count])
    ]


def get_cameras(duration_s: float, count: int = 3) -> list[SimCamera]:
    """The rig for a mission: 960 x 600 at 15 Hz up to LONG_MISSION_S, else 480 x 300 at 3.75 Hz (one
    frame in four of 15 Hz, the rate the paper's segmentation consumes), to keep 15-18 minute presets
    within the generation budget."""
    if duration_s <= LONG_MISSION_S:
        return default_cameras(count)
    return default_cameras(count, scale=0.5, fps=3.75)


def project_map_points(camera: SimCamera, T_map_vehicle: np.ndarray, p_map: np.ndarray):
    """Pixels (N, 2) of map points (N, 3) through the camera model and a mask (N,) of the points in
    front of the camera (uv of the others is NaN)."""
    T_cam_map = invert_T(np.asarray(T_map_vehicle, float) @ camera.T_vehicle_cam())
    p_cam = np.asarray(p_map, float) @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]
    front = p_cam[:, 2] > 1e-6 * np.linalg.norm(p_cam, axis=1)
    uv = np.full((len(p_cam), 2), np.nan)
    if front.any():
        uv[front] = camera.model.project(p_cam[front])
    return uv, front


def horizon_pixels(camera: SimCamera, T_map_vehicle: np.ndarray, count: int = 7200) -> np.ndarray:
    """The analytic sea horizon (dip included, no refraction) as pixels (M, 2) inside the image."""
    T = np.asarray(T_map_vehicle, float) @ camera.T_vehicle_cam()
    dip = horizon_dip_rad(T[2, 3])
    az = np.linspace(-np.pi, np.pi, count, endpoint=False)
    dirs = np.stack([np.cos(az) * np.cos(dip), np.sin(az) * np.cos(dip), np.full_like(az, -np.sin(dip))], 1)
    uv, front = project_map_points(camera, T_map_vehicle, T[:3, 3] + 1e7 * dirs)
    m = camera.model
    inside = (
        front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= m.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= m.height - 0.5)
    )
    return uv[inside]
