"""Simulated satellite view: the shoreline a satellite would see, from one gravity-rectified scan.

The cloud is rotated by the water plane's roll/pitch into the LEVEL frame (vehicle-centred, z up,
x along the vehicle's heading), collapsed to a 1 m occupancy grid, the wake is gated out by radius
(a small radius all round, a longer one in a sector astern where the wake trails),
gaps in sparse canopy are closed (dilate then erode) and specks removed by connected-component area
(an erosion of a 1 m grid would delete the one-cell-thick trace of a distant shore), the exterior
contours are traced (cv2.findContours) and along radial rays from the sensor only the first contour
cell is kept. Output: (N,2) shoreline points in the level frame [m].
"""
from __future__ import annotations


import cv2
import numpy as np

from companion.config import SatelliteViewConfig
from companion.frames import rot_from_rpy, transform_points


def level_points_m(xyz_vehicle_m: np.ndarray, roll_rad: float, pitch_rad: float, height_m: float) -> np.ndarray:
    """Vehicle-frame points (N,3) in the level frame; z is the height above the water [m]."""
    R_level_vehicle = rot_from_rpy(roll_rad, pitch_rad, 0.0)
    p = xyz_vehicle_m @ R_level_vehicle.T
    p[:, 2] += height_m
    return p


class SatelliteView:
    def __init__(self, params: SatelliteViewConfig, T_vehicle_lidar: np.ndarray):
        self.params = params
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=float)
        self._half_cells = int(np.ceil(params.max_range_m / params.cell_m))
        self._close_kernel = np.ones((params.close_px, params.close_px), np.uint8)

    def shoreline_level_m(self, xyz_lidar_m: np.ndarray, roll_rad: float, pitch_rad: float,
                          height_m: float) -> np.ndarray:
        """(N,2) first-hit shoreline points [m] in the level frame from sensor-frame returns (..., 3)
        (best the water-plane stage's opened returns mask: isolated crest and spray hits removed)."""
        pts = xyz_lidar_m.reshape(-1, 3).astype(float)
        pts = pts[np.any(pts != 0.0, axis=1)]
        level = level_points_m(transform_points(self.T_vehicle_lidar, pts), roll_rad, pitch_rad, height_m)
        grid = self.occupancy(level)
        return self.first_hits_m(self.contour_cells(grid))

    def occupancy(self, level_m: np.ndarray) -> np.ndarray:
        """Square uint8 grid centred on the vehicle, row = +x cells, col = +y cells (index half = 0)."""
        p = self.params
        r = np.hypot(level_m[:, 0], level_m[:, 1])
        astern = np.abs(np.arctan2(level_m[:, 1], -level_m[:, 0])) < np.radians(p.wake_rear_half_angle_deg)
        keep = (r > p.wake_radius_m) & (r < p.max_range_m) & ~(astern & (r < p.wake_rear_radius_m))
        keep &= (level_m[:, 2] > p.min_height_m) & (level_m[:, 2] < p.max_height_m)
        n = 2 * self._half_cells + 1
        ij = np.floor(level_m[keep, :2] / p.cell_m + 0.5).astype(int) + self._half_cells
        ij = ij[np.all((ij >= 0) & (ij < n), axis=1)]
        grid = np.zeros((n, n), np.uint8)
        grid[ij[:, 0], ij[:, 1]] = 1
        grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, self._close_kernel)
        count, labels, stats, _ = cv2.connectedComponentsWithStats(grid, connectivity=8)
        big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= p.min_blob_cells)
        big = big[big != 0]
        return np.isin(labels, big).astype(np.uint8)

    def contour_cells(self, grid: np.ndarray) -> np.ndarray:
        """(M,2) cell offsets (x, y) from the vehicle of the exterior contours of the grid."""
        contours, _ = cv2.findContours(grid, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return np.zeros((0, 2))
        # OpenCV contour points are (col, row) = (y index, x index)
        cells = np.concatenate([c.reshape(-1, 2) for c in contours])[:, ::-1]
        return (cells - self._half_cells).astype(float)

    def first_hits_m(self, cells: np.ndarray) -> np.ndarray:
        """Keep the nearest contour cell on each radial ray; (N,2) metres in the level frame."""
        if len(cells) == 0:
            return np.zeros((0, 2))
        xy = cells * self.params.cell_m
        r = np.hypot(xy[:, 0], xy[:, 1])
        bins = np.floor((np.arctan2(xy[:, 1], xy[:, 0]) + np.pi) / (2 * np.pi) * self.params.ray_bins).astype(int)
        order = np.lexsort((r, bins))
        first = order[np.r_[True, np.diff(bins[order]) != 0]]
        return xy[first]
