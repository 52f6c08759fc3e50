"""Water-plane estimation from one Ouster range image: the vehicle's roll, pitch and height above water.

Pipeline (paper, LiDAR ground plane on water): optional rejection of specular mirror returns below the
previous water plane; morphological filtering of the return mask (erosion then dilation: an opening of
the valid-return mask, i.e. a closing of the no-return mask, which deletes small isolated returns);
bottom-up first valid return per column; 1-D circular median filter of that boundary along the
columns; back-projection through the scan's xyz; RANSAC plane fit (deterministic) and a Gauss-Newton
refinement in (roll, pitch, height) whose covariance comes from the inlier residuals.

The plane is fitted in the VEHICLE frame (FLU), so roll/pitch/height are the vehicle's. With the unit
normal n (vehicle frame, up), n = R_map_vehicle^T e_z = (-sin(pitch), sin(roll)cos(pitch),
cos(roll)cos(pitch)), hence roll = atan2(n_y, n_z), pitch = asin(-n_x), and the height of the vehicle
origin above the water is the perpendicular distance h; the paper's z = d cos(roll) cos(pitch), with d
the plane's intercept along the body z axis, is the same quantity.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import median_filter

from companion.config import WaterPlaneConfig
from companion.frames import transform_points
from companion.types import LidarScan


@dataclass(frozen=True)
class WaterPlane:
    """Roll, pitch [rad] and height of the vehicle origin above the water [m], covariance in that order."""

    roll_rad: float
    pitch_rad: float
    height_m: float
    cov_3x3: np.ndarray
    n_inliers: int
    n_candidates: int
    rms_m: float

    @property
    def normal_vehicle(self) -> np.ndarray:
        return plane_normal(self.roll_rad, self.pitch_rad)

    def signed_height_m(self, p_vehicle_m: np.ndarray) -> np.ndarray:
        """Height of vehicle-frame points (N,3) above this water plane [m]."""
        return p_vehicle_m @ self.normal_vehicle + self.height_m


def plane_normal(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """Up vector of the map expressed in the vehicle frame for a vehicle at (roll, pitch)."""
    sr, cr, sp, cp = np.sin(roll_rad), np.cos(roll_rad), np.sin(pitch_rad), np.cos(pitch_rad)
    return np.array([-sp, sr * cp, cr * cp])


class WaterPlaneEstimator:
    """Per-scan water-plane fit; deterministic, no state besides its parameters."""

    def __init__(self, params: WaterPlaneConfig, T_vehicle_lidar: np.ndarray):
        self.params = params
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=float)
        self._kernel = np.ones((params.morph_kernel_px, params.morph_kernel_px), np.uint8)

    def estimate(self, scan: LidarScan, prior: WaterPlane | None = None) -> WaterPlane | None:
        """The plane of this scan, or None when too few consistent water/shore returns are found.

        With a prior (the previous plane or the smoother's prediction), a column holding returns more
        than mirror_margin_m below it sees specular mirror images of the shore off calm water: its
        waterline cannot be told from its mirror image, so the whole column is dropped."""
        candidates = self.boundary_points_vehicle(scan, prior)
        p = self.params
        if len(candidates) < p.min_inliers:
            return None
        model = self._ransac(candidates)
        if model is None:
            return None
        n, h = model
        inliers = candidates[np.abs(candidates @ n + h) < p.ransac_threshold_m]
        if len(inliers) < max(p.min_inliers, p.min_inlier_ratio * len(candidates)):
            return None
        return self._refine(inliers, n, h, len(candidates))

    # ----- stages ---------------------------------------------------------------------------------

    def valid_mask(self, scan: LidarScan, prior: WaterPlane | None = None) -> np.ndarray:
        """(H,W) bool: returns in range, opened, and (with a prior) not in a column with mirror returns."""
        p = self.params
        valid = (scan.range_m > p.min_range_m) & (scan.range_m < p.max_range_m)
        if prior is not None:
            rows, cols = np.nonzero(valid)
            xyz_v = transform_points(self.T_vehicle_lidar, scan.xyz_lidar_m[rows, cols].astype(float))
            mirror_cols = np.unique(cols[prior.signed_height_m(xyz_v) < -p.mirror_margin_m])
            valid[:, mirror_cols] = False
        opened = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_OPEN, self._kernel)
        return opened.astype(bool) & valid

    def boundary_rows(self, valid: np.ndarray) -> np.ndarray:
        """(W,) row of the bottom-most valid return per column (-1 where the column has none),
        median-filtered along the columns; columns that disagree with the median are dropped (-1)."""
        H = valid.shape[0]
        any_valid = valid.any(axis=0)
        raw = np.where(any_valid, H - 1 - np.argmax(valid[::-1], axis=0), -1)
        smooth = median_filter(raw, size=self.params.median_window_cols, mode="wrap")
        keep = any_valid & (np.abs(raw - smooth) <= self.params.max_boundary_jump_rows)
        return np.where(keep, raw, -1)

    def boundary_points_vehicle(self, scan: LidarScan, prior: WaterPlane | None = None) -> np.ndarray:
        """(N,3) vehicle-frame points of the filtered first-return boundary."""
        rows = self.boundary_rows(self.valid_mask(scan, prior))
        cols = np.flatnonzero(rows >= 0)
        xyz_l = scan.xyz_lidar_m[rows[cols], cols].astype(float)
        return transform_points(self.T_vehicle_lidar, xyz_l)

    def _ransac(self, pts: np.ndarray) -> tuple[np.ndarray, float] | None:
        """Best (unit up normal, height) of random 3-point planes; a fixed seed makes it repeatable."""
        p = self.params
        rng = np.random.default_rng(p.ransac_seed)
        idx = np.stack([rng.choice(len(pts), 3, replace=False) for _ in range(p.ransac_iterations)])
        a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-6
        n = n[ok] / norm[ok, None]
        n *= np.sign(n[:, 2:3] + 1e-12)
        a = a[ok]
        level = n[:, 2] > np.cos(np.radians(p.max_tilt_deg))
        if not level.any():
            return None
        n, a = n[level], a[level]
        h = -np.einsum("ij,ij->i", n, a)
        counts = (np.abs(pts @ n.T + h) < p.ransac_threshold_m).sum(axis=0)
        best = int(np.argmax(counts))
        return n[best], float(h[best])

    def _refine(self, pts: np.ndarray, n: np.ndarray, h: float, n_candidates: int) -> WaterPlane:
        """Gauss-Newton on r_i = n(roll, pitch) . p_i + h; covariance sigma^2 (J^T J)^-1."""
        x = np.array([np.arctan2(n[1], n[2]), np.arcsin(np.clip(-n[0], -1, 1)), h])
        for _ in range(self.params.gauss_newton_iterations):
            r, J = _residuals_and_jacobian(pts, x)
            x = x - np.linalg.solve(J.T @ J, J.T @ r)
        r, J = _residuals_and_jacobian(pts, x)
        dof = max(len(pts) - 3, 1)
        sigma2 = float(r @ r) / dof
        cov = sigma2 * np.linalg.inv(J.T @ J)
        return WaterPlane(float(x[0]), float(x[1]), float(x[2]), cov, len(pts), n_candidates,
                          float(np.sqrt(sigma2)))


def _residuals_and_jacobian(pts: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    roll, pitch, h = x
    sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    n = np.array([-sp, sr * cp, cr * cp])
    dn_droll = np.array([0.0, cr * cp, -sr * cp])
    dn_dpitch = np.array([-cp, -sr * sp, -cr * sp])
    r = pts @ n + h
    J = np.column_stack([pts @ dn_droll, pts @ dn_dpitch, np.ones(len(pts))])
    return r, J
