"""Water-plane estimation from one Ouster range image: the vehicle's roll, pitch and height above water.

Pipeline (paper, LiDAR ground plane on water): morphological filtering of the return mask that deletes
small isolated returns (a neighbour-count erosion: a plain 3x3 opening would also erase the sparse
wake); with a previous plane, rejection of the specular mirror returns below it;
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
from companion.lidar.deskew import deskew_to_end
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
        self._kernel = np.ones((3, 3), np.int16)

    def estimate(
        self,
        scan: LidarScan,
        prior: WaterPlane | None = None,
        returns: np.ndarray | None = None,
        motion: tuple[np.ndarray, float] | None = None,
    ) -> WaterPlane | None:
        """The plane of this scan, or None when too few consistent water/shore returns are found.

        returns: the scan's returns_mask() when the caller already has it. motion: the sensor's last
        motion (T_prev_curr_lidar over dt_s): the boundary points are moved with it to the end of the
        sweep, so the plane is the end-of-sweep plane (without it, a mixture of the columns' times:
        the fused attitude lagged the truth by 75 ms, 0.3-0.4 deg std on kaneohe's chop). With a
        prior (the previous plane or the smoother's prediction), returns more than mirror_margin_m
        below it are specular mirror images of the shore off calm water and are skipped, so the
        bottom-up search stops at the first return near or above the surface; a column whose images
        lie far away is dropped whole (see mirror_returns)."""
        mask = self.returns_mask(scan) if returns is None else returns.copy()
        if prior is not None:
            mask &= ~self.mirror_returns(scan, mask, prior)
        candidates = self.boundary_points_vehicle(scan, mask, motion)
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

    def returns_mask(self, scan: LidarScan) -> np.ndarray:
        """(H,W) bool: returns in range with at least min_neighbours returns among their 8 neighbours
        in the range image: isolated returns (spray, single crest hits) go, while the sparse but
        contiguous wake and the shore stay (a full opening would erase a wake of 50 % returns)."""
        p = self.params
        valid = (scan.range_m > p.min_range_m) & (scan.range_m < p.max_range_m)
        v = valid.astype(np.uint8)
        neighbours = cv2.filter2D(v, cv2.CV_16S, self._kernel, borderType=cv2.BORDER_CONSTANT) - v
        return valid & (neighbours >= p.min_neighbours)

    def mirror_returns(self, scan: LidarScan, mask: np.ndarray, prior: WaterPlane) -> np.ndarray:
        """(H,W) bool to drop: returns more than mirror_margin_m below the prior plane (mirror images),
        and every return of a column whose mirror images start beyond mirror_near_m: there the
        prior's angular error exceeds the margin, so the waterline cannot be told from its image."""
        p = self.params
        xyz = scan.xyz_lidar_m
        n_v = prior.normal_vehicle  # height above the plane = p_v . n_v + h, with p_v = R p_l + t
        R, t = self.T_vehicle_lidar[:3, :3], self.T_vehicle_lidar[:3, 3]
        # whole-image arithmetic in the scan's own precision: cheaper than gathering the ~90k
        # returns of a river scan, or than float64 (0.65 -> 0.24 ms per kaneohe scan)
        n_l = (R.T @ n_v).astype(xyz.dtype)
        drop = mask & (xyz @ n_l < xyz.dtype.type(-p.mirror_margin_m - (t @ n_v + prior.height_m)))
        if p.mirror_near_m > 0:
            nearest_m2 = np.where(drop, xyz[..., 0] ** 2 + xyz[..., 1] ** 2, np.inf).min(axis=0)
            drop[:, np.isfinite(nearest_m2) & (nearest_m2 > p.mirror_near_m**2)] = True
        else:  # every column with an image goes
            drop[:, drop.any(axis=0)] = True
        return drop

    def boundary_rows(self, valid: np.ndarray) -> np.ndarray:
        """(W,) row of the bottom-most valid return per column (-1 where the column has none),
        median-filtered along the columns; columns that disagree with the median are dropped (-1)."""
        H = valid.shape[0]
        any_valid = valid.any(axis=0)
        raw = np.where(any_valid, H - 1 - np.argmax(valid[::-1], axis=0), -1)
        smooth = median_filter(raw, size=self.params.median_window_cols, mode="wrap")
        keep = any_valid & (np.abs(raw - smooth) <= self.params.max_boundary_jump_rows)
        return np.where(keep, raw, -1)

    def boundary_points_vehicle(
        self, scan: LidarScan, mask: np.ndarray, motion: tuple[np.ndarray, float] | None = None
    ) -> np.ndarray:
        """(N,3) vehicle-frame points of the filtered first-return boundary of a returns mask, at the
        end of the sweep when the sensor's motion (T_prev_curr_lidar, dt_s) is given."""
        rows = self.boundary_rows(mask)
        cols = np.flatnonzero(rows >= 0)
        xyz_l = scan.xyz_lidar_m[rows[cols], cols].astype(float)
        lowered_m = self._half_step_m(scan, mask, rows[cols], cols, xyz_l) if self.params.half_step_correction else 0.0
        if motion is not None:
            t_col = np.asarray(scan.column_t_s, dtype=float)
            xyz_l = deskew_to_end(xyz_l[None], t_col[cols], *motion, end_s=float(t_col[-1]))[0]
        pts = transform_points(self.T_vehicle_lidar, xyz_l)
        pts[:, 2] -= lowered_m
        return pts

    def _half_step_m(
        self, scan: LidarScan, mask: np.ndarray, rows: np.ndarray, cols: np.ndarray, first_l: np.ndarray
    ) -> np.ndarray:
        """(N,) expected height [m] of each first return above the surface crossing below it.

        The beam under a first return passed over water, so the crossing lies between the two beams'
        hits, on average half a step below the return. On a shore that step is the rise to the next
        beam's return in the column (a beach's first hits sat 0.10-0.15 m above the water at 30-80 m
        on kaneohe, and tilted the plane towards the shore by 0.13 deg); it is at most one beam step
        r * beam_step, and nothing where the beam above has no return (water). first_l: the first
        returns (N,3) in the sensor frame as captured; both returns of a column share its capture
        time, so the rise needs no deskew."""
        above = np.maximum(rows - 1, 0)
        ok = (rows > 0) & mask[above, cols]
        first_v = transform_points(self.T_vehicle_lidar, first_l)
        up_v = transform_points(self.T_vehicle_lidar, scan.xyz_lidar_m[above, cols].astype(float))
        step_max = np.hypot(first_v[:, 0], first_v[:, 1]) * np.radians(self.params.beam_step_deg)
        rise = np.clip(up_v[:, 2] - first_v[:, 2], 0.0, step_max)
        return np.where(ok, 0.5 * rise, 0.0)

    def _ransac(self, pts: np.ndarray) -> tuple[np.ndarray, float] | None:
        """Best (unit up normal, height) of random 3-point planes; a fixed seed makes it repeatable."""
        p = self.params
        rng = np.random.default_rng(p.ransac_seed)
        idx = rng.integers(0, len(pts), size=(p.ransac_iterations, 3))  # repeats give a null normal: dropped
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
        """Weighted Gauss-Newton on r_i = n(roll, pitch) . p_i + h; covariance s^2 (J^T W J)^-1.

        A first return lies somewhere within one beam step above the waterline, so a point at
        distance r carries a quantisation variance (r * beam_step)^2 / 12 on top of the surface noise:
        near water returns (wake) weigh more than the far shore's."""
        p = self.params
        dist = np.hypot(pts[:, 0], pts[:, 1])
        w = 1.0 / (p.surface_sigma_m**2 + (dist * np.radians(p.beam_step_deg)) ** 2 / 12.0)
        x = np.array([np.arctan2(n[1], n[2]), np.arcsin(np.clip(-n[0], -1, 1)), h])
        for _ in range(p.gauss_newton_iterations):
            r, J = _residuals_and_jacobian(pts, x)
            x = x - np.linalg.solve(J.T @ (w[:, None] * J), J.T @ (w * r))
        r, J = _residuals_and_jacobian(pts, x)
        dof = max(len(pts) - 3, 1)
        scale2 = float(np.sum(w * r**2)) / dof  # about 1 when the noise model fits
        cov = max(scale2, 1.0) * np.linalg.inv(J.T @ (w[:, None] * J))
        return WaterPlane(
            float(x[0]), float(x[1]), float(x[2]), cov, len(pts), n_candidates, float(np.sqrt(np.mean(r**2)))
        )


def _residuals_and_jacobian(pts: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    roll, pitch, h = x
    sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    n = np.array([-sp, sr * cp, cr * cp])
    dn_droll = np.array([0.0, cr * cp, -sr * cp])
    dn_dpitch = np.array([-cp, -sr * sp, -cr * sp])
    r = pts @ n + h
    J = np.column_stack([pts @ dn_droll, pts @ dn_dpitch, np.ones(len(pts))])
    return r, J
