"""Horizon attitude: RANSAC line through undistorted water-sky boundary points -> camera roll, pitch.

Attitude convention: R_level_camera = Ry(pitch) Rx(roll) (companion.frames.rot_from_rpy with yaw 0)
of the camera body FLU frame in a gravity-aligned frame with the camera's heading: roll > 0 is the
right side down, pitch > 0 the nose (optical axis) down. The visible sea horizon lies the dip angle
below the true horizontal (spherical Earth), which the pitch accounts for.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.config import HorizonConfig
from companion.vision.boundary import COASTLINE, HORIZON, Boundary
from companion.vision.camera_model import R_FLU_OPTICAL, undistort_pixels
from drivers.camera import CameraModel

EARTH_RADIUS_M = 6_371_000.0


def horizon_dip_rad(camera_height_m: float) -> float:
    """Angle of the sea horizon below the horizontal for an eye `camera_height_m` above the water."""
    return float(np.arccos(EARTH_RADIUS_M / (EARTH_RADIUS_M + max(0.0, camera_height_m))))


@dataclass(frozen=True)
class LineFit:
    """Line n . p = rho through 2-D points (pixels), n unit normal with n[1] > 0 (points 'down')."""

    normal: np.ndarray  # (2,)
    rho: float
    inliers: np.ndarray  # (N,) bool over the input points
    rms_px: float  # inlier RMS distance
    span_px: float  # extent of the inliers along the line
    sagitta_px: float  # bow of a quadratic through the inliers over their span
    centroid: np.ndarray  # (2,) of the inliers

    def row_at(self, u: np.ndarray) -> np.ndarray:
        """Row v of the line at columns u."""
        return (self.rho - self.normal[0] * np.asarray(u, dtype=float)) / self.normal[1]

    @property
    def angle_rad(self) -> float:
        """Image-plane inclination of the line: atan(dv/du), > 0 when it falls to the right."""
        return float(np.arctan2(-self.normal[0], self.normal[1]))


def _tls_line(points: np.ndarray) -> tuple[np.ndarray, float]:
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1] if vt[-1][1] >= 0 else -vt[-1]
    return normal, float(normal @ centroid)


def fit_line_ransac(points: np.ndarray, threshold_px: float, iterations: int, seed: int = 0) -> LineFit | None:
    """Robust line through points (N, 2): RANSAC over point pairs, then total least squares on the
    inliers (twice). None with fewer than 2 points or no non-degenerate hypothesis."""
    points = np.asarray(points, dtype=float)
    if len(points) < 2:
        return None
    rng = np.random.default_rng(seed)
    pairs = rng.integers(0, len(points), size=(iterations, 2))
    d = points[pairs[:, 1]] - points[pairs[:, 0]]
    length = np.hypot(d[:, 0], d[:, 1])
    ok = length > 1e-9
    if not ok.any():
        return None
    normals = np.column_stack([-d[ok, 1], d[ok, 0]]) / length[ok, None]
    rho = np.einsum("ij,ij->i", normals, points[pairs[ok, 0]])
    counts = (np.abs(points @ normals.T - rho) < threshold_px).sum(axis=0)
    best = np.argmax(counts)
    inliers = np.abs(points @ normals[best] - rho[best]) < threshold_px
    for _ in range(2):
        if inliers.sum() < 2:
            return None
        normal, rho_fit = _tls_line(points[inliers])
        inliers = np.abs(points @ normal - rho_fit) < threshold_px
    if inliers.sum() < 2:
        return None
    normal, rho_fit = _tls_line(points[inliers])
    p = points[inliers]
    resid = p @ normal - rho_fit
    t = p @ np.array([normal[1], -normal[0]])
    span = float(t.max() - t.min())
    sagitta = 0.0
    if len(p) >= 5 and span > 0:
        c2 = np.polyfit(t - t.mean(), resid, 2)[0]
        sagitta = abs(c2) * (span / 2.0) ** 2
    return LineFit(normal, rho_fit, inliers, float(np.sqrt(np.mean(resid**2))), span, sagitta, p.mean(axis=0))


def check_fit(fit: LineFit | None, n_points: int, image_width: int, config: HorizonConfig) -> str:
    """Why a line fit is not a horizon ('' when it is acceptable)."""
    if fit is None:
        return "no line"
    n_in = int(fit.inliers.sum())
    if n_in < config.min_inliers:
        return f"too few inliers ({n_in} < {config.min_inliers})"
    if n_in < config.min_inlier_fraction * n_points:
        return f"inlier fraction {n_in / n_points:.2f} < {config.min_inlier_fraction}"
    if fit.span_px < config.min_span_fraction * image_width:
        return f"inliers span {fit.span_px:.0f} px < {config.min_span_fraction:.2f} of the width"
    if fit.rms_px > config.max_rms_px:
        return f"rms {fit.rms_px:.2f} px > {config.max_rms_px}"
    if fit.sagitta_px > config.max_sagitta_px:
        return f"curved: sagitta {fit.sagitta_px:.1f} px > {config.max_sagitta_px}"
    return ""


@dataclass(frozen=True)
class HorizonEstimate:
    valid: bool
    reason: str = ""  # why not valid
    roll_rad: float = float("nan")
    pitch_rad: float = float("nan")
    cov_rp_rad2: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))  # (roll, pitch)
    line: LineFit | None = None  # in undistorted (ideal) pixel coordinates
    n_points: int = 0


def attitude_from_line(normal: np.ndarray, rho: float, camera: CameraModel, dip_rad: float) -> tuple[float, float]:
    """(roll, pitch) of the camera from the horizon line n . p = rho in ideal pixel coordinates."""
    line_px = np.array([normal[0], normal[1], -rho])
    up_optical = camera.K.T @ line_px  # plane normal through the camera centre and the line
    up_optical = -up_optical / np.linalg.norm(up_optical)  # towards the sky: rows above the line
    up = R_FLU_OPTICAL @ up_optical
    roll = np.arctan2(up[1], up[2])
    pitch = np.arctan2(-up[0], np.hypot(up[1], up[2]))
    return float(roll), float(pitch + dip_rad)


class HorizonEstimator:
    """Boundary points -> camera roll/pitch with a covariance, or a rejection with its reason."""

    def __init__(self, config: HorizonConfig, camera: CameraModel, camera_height_m: float):
        self.config = config
        self.camera = camera
        self.dip_rad = horizon_dip_rad(camera_height_m)
        self.counters = {"estimates": 0, "rejected": 0}

    def estimate(self, boundary: Boundary) -> HorizonEstimate:
        keep = boundary.kind == HORIZON
        if self.config.use_coastline_points:
            keep |= boundary.kind == COASTLINE
        uv = undistort_pixels(self.camera, boundary.uv[keep])
        if len(uv) < 2:
            return self._reject(f"{len(uv)} horizon points", len(uv))
        cfg = self.config
        fit = fit_line_ransac(uv, cfg.ransac_threshold_px, cfg.ransac_iterations)
        reason = check_fit(fit, len(uv), self.camera.size[0], cfg)
        if reason:
            return self._reject(reason, len(uv), fit)
        roll, pitch = attitude_from_line(fit.normal, fit.rho, self.camera, self.dip_rad)
        self.counters["estimates"] += 1
        return HorizonEstimate(True, "", roll, pitch, self._covariance(fit, uv), fit, len(uv))

    def _reject(self, reason: str, n: int, fit: LineFit | None = None) -> HorizonEstimate:
        self.counters["rejected"] += 1
        return HorizonEstimate(False, reason, line=fit, n_points=n)

    def _covariance(self, fit: LineFit, uv: np.ndarray) -> np.ndarray:
        """Line-parameter noise (angle, offset at the inlier centroid) propagated to roll and pitch."""
        p = uv[fit.inliers]
        sigma = max(fit.rms_px, self.config.pixel_sigma_px)
        t = (p - fit.centroid) @ np.array([fit.normal[1], -fit.normal[0]])
        # boundary errors of neighbouring columns are correlated: count one point per correlation length
        inflation = len(p) / max(2.0, min(len(p), fit.span_px / self.config.correlation_px))
        var = inflation * np.array([sigma**2 / max(t @ t, 1e-9), sigma**2 / len(p)])  # angle [rad^2], offset [px^2]
        theta0 = np.arctan2(fit.normal[1], fit.normal[0])

        def rp(theta: float, offset: float) -> np.ndarray:
            n = np.array([np.cos(theta), np.sin(theta)])
            return np.array(attitude_from_line(n, n @ fit.centroid + offset, self.camera, self.dip_rad))

        base = rp(theta0, 0.0)
        steps = np.array([1e-4, 1e-2])
        jac = np.column_stack(
            [(rp(theta0 + steps[0], 0.0) - base) / steps[0], (rp(theta0, steps[1]) - base) / steps[1]]
        )
        return jac @ np.diag(var) @ jac.T
