"""Simulated satellite view: the shoreline a satellite would see, from one gravity-rectified scan.

The cloud is rotated by the water plane's roll/pitch into the LEVEL frame (vehicle-centred, z up,
x along the vehicle's heading), collapsed to a 1 m occupancy grid, the wake is gated out by radius
(a small radius all round, a longer one in a sector astern where the wake trails),
gaps in sparse canopy are closed (dilate then erode) and specks removed by connected-component area
(an erosion of a 1 m grid would delete the one-cell-thick trace of a distant shore), the exterior
contours are traced (cv2.findContours) and along radial rays from the sensor only the first contour
cell is kept. Against a waterline map (a vector shoreline) the first cell must be the water's edge,
not trees overhanging it by metres: each ray then takes its first LOW cell (toe_max_height_m: the
bank's toe, roots and trunks under the canopy, a wall's foot) within toe_reach_m behind its first hit
of any height, and rays where only the canopy is seen are left out (all rays are kept when too few
low ones remain). On a flat beach that first cell lies min_height_m / slope inland of the waterline (4 m
for 0.3 m on a 1:14 beach, more where the beams are metres apart), so a hit on a ramp of low returns
is moved down the ramp's line fit to z = 0. Output: (N,2) shoreline points in the level frame [m].
"""

from __future__ import annotations


import collections

import cv2
import numpy as np

from companion.config import SatelliteViewConfig
from companion.frames import rot_from_rpy, transform_points


def T_level_vehicle(roll_rad: float, pitch_rad: float, height_m: float) -> np.ndarray:
    """4x4 from the vehicle frame to the level frame, whose z is the height above the water [m]."""
    T = np.eye(4)
    T[:3, :3] = rot_from_rpy(roll_rad, pitch_rad, 0.0)
    T[2, 3] = height_m
    return T


class SatelliteView:
    def __init__(self, params: SatelliteViewConfig, T_vehicle_lidar: np.ndarray):
        self.params = params
        self.T_vehicle_lidar = np.asarray(T_vehicle_lidar, dtype=float)
        self._half_cells = int(np.ceil(params.max_range_m / params.cell_m))
        self._close_kernel = np.ones((params.close_px, params.close_px), np.uint8)
        self.counters: collections.Counter = collections.Counter()  # waterline rays: toe / canopy only

    def shoreline_level_m(
        self, xyz_lidar_m: np.ndarray, roll_rad: float, pitch_rad: float, height_m: float, edge: str = "overhead"
    ) -> np.ndarray:
        """(N,2) first-hit shoreline points [m] in the level frame from sensor-frame returns (..., 3)
        (best the water-plane stage's opened returns mask: isolated crest and spray hits removed),
        matching a map whose edge is `edge` (coastline_map.MAP_EDGES)."""
        pts = np.asarray(xyz_lidar_m, dtype=float).reshape(-1, 3)
        pts = pts[(pts[:, 0] != 0.0) | (pts[:, 1] != 0.0) | (pts[:, 2] != 0.0)]
        level = transform_points(T_level_vehicle(roll_rad, pitch_rad, height_m) @ self.T_vehicle_lidar, pts)
        hits = self.first_hits_m(self.contour_cells(self.occupancy(level)))
        if edge == "waterline":
            hits = self.toe_hits_m(hits, level)
        return self.down_the_ramp_m(hits, level)

    def toe_hits_m(self, first_hits_m: np.ndarray, level_m: np.ndarray) -> np.ndarray:
        """Per ray, the first low-return cell within toe_reach_m behind the ray's first hit (the
        water's edge under overhanging trees); first_hits_m itself when fewer than min_points rays
        have one."""
        p = self.params
        low = self.first_hits_m(self.contour_cells(self.occupancy(level_m, p.toe_max_height_m, p.toe_min_height_m)))
        if len(first_hits_m) == 0 or len(low) == 0:
            self.counters["scans_toe_hidden"] += 1
            return first_hits_m
        nearest_r = np.full(p.ray_bins, np.inf)
        np.minimum.at(nearest_r, self._ray_bin(first_hits_m), np.hypot(first_hits_m[:, 0], first_hits_m[:, 1]))
        behind_m = np.hypot(low[:, 0], low[:, 1]) - nearest_r[self._ray_bin(low)]
        toe = low[behind_m <= p.toe_reach_m + p.cell_m]
        self.counters["toe_points"] += len(toe)
        self.counters["first_hit_points"] += len(first_hits_m)
        if len(toe) < p.min_points:
            self.counters["scans_toe_hidden"] += 1
            return first_hits_m
        return toe

    def occupancy(
        self, level_m: np.ndarray, max_height_m: float | None = None, min_height_m: float | None = None
    ) -> np.ndarray:
        """Square uint8 grid centred on the vehicle, row = +x cells, col = +y cells (index half = 0), of
        the returns between min_height_m and max_height_m (default: params') above the water."""
        p = self.params
        x, y, z = level_m[:, 0], level_m[:, 1], level_m[:, 2]
        r = np.hypot(x, y)
        astern = -x > r * np.cos(np.radians(p.wake_rear_half_angle_deg))  # within the half angle of -x
        keep = (r > p.wake_radius_m) & (r < p.max_range_m) & ~(astern & (r < p.wake_rear_radius_m))
        lo_m = p.min_height_m if min_height_m is None else min_height_m
        keep &= (z > lo_m) & (z < (p.max_height_m if max_height_m is None else max_height_m))
        n = 2 * self._half_cells + 1
        # r < max_range_m <= half_cells * cell_m keeps every index in [0, n)
        i = np.floor(x[keep] / p.cell_m + 0.5).astype(np.intp) + self._half_cells
        j = np.floor(y[keep] / p.cell_m + 0.5).astype(np.intp) + self._half_cells
        grid = np.zeros((n, n), np.uint8)
        grid[i, j] = 1
        grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, self._close_kernel)
        _, labels, stats, _ = cv2.connectedComponentsWithStats(grid, connectivity=8)
        big = (stats[:, cv2.CC_STAT_AREA] >= p.min_blob_cells).astype(np.uint8)
        big[0] = 0  # the background
        return big[labels]

    def contour_cells(self, grid: np.ndarray) -> np.ndarray:
        """(M,2) cell offsets (x, y) from the vehicle of the exterior contours of the grid."""
        contours, _ = cv2.findContours(grid, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return np.zeros((0, 2))
        # OpenCV contour points are (col, row) = (y index, x index)
        cells = np.concatenate([c.reshape(-1, 2) for c in contours])[:, ::-1]
        return (cells - self._half_cells).astype(float)

    def first_hits_m(self, cells: np.ndarray) -> np.ndarray:
        """The nearest contour cell on each radial ray; (N,2) metres in the level frame, one per cell.

        A cell covers every ray within its angular width (1 m at 30 m spans four 0.5 deg rays), so
        rays between the centres of a near shore's cells find that shore, not a cell behind it."""
        if len(cells) == 0:
            return np.zeros((0, 2))
        p = self.params
        xy = cells * p.cell_m
        r = np.hypot(xy[:, 0], xy[:, 1])
        bin_rad = 2 * np.pi / p.ray_bins
        half_rad = np.arctan2(0.5 * p.cell_m, r)
        azimuth = np.arctan2(xy[:, 1], xy[:, 0]) + np.pi
        lo = np.floor((azimuth - half_rad) / bin_rad).astype(int)
        count = np.floor((azimuth + half_rad) / bin_rad).astype(int) - lo + 1
        cell = np.repeat(np.arange(len(xy)), count)
        bins = (lo[cell] + np.arange(len(cell)) - np.repeat(np.cumsum(count) - count, count)) % p.ray_bins
        order = np.lexsort((r[cell], bins))
        first = cell[order[np.r_[True, np.diff(bins[order]) != 0]]]
        return xy[np.unique(first)]

    def down_the_ramp_m(self, hits_m: np.ndarray, level_m: np.ndarray) -> np.ndarray:
        """First hits (N,2) moved along their ray to where the ground under them meets the water.

        Per ray bin (and its two neighbours), the level-frame returns in ramp_band_m heights and
        ramp_window_m of the bin's nearest hit are fitted with z = a (r - r0); a hit moves to r0 when
        the fit is a beach (ramp_min_points, slope in ramp_slope, rms under ramp_max_rms_m) and the
        shift is seawards and under ramp_max_shift_m. Banks, cliffs and scattered waves stay put."""
        p = self.params
        if len(hits_m) == 0 or p.ramp_max_shift_m <= 0:
            return hits_m
        hit_bin, hit_r = self._ray_bin(hits_m), np.hypot(hits_m[:, 0], hits_m[:, 1])
        nearest_r = np.full(p.ray_bins, np.inf)
        np.minimum.at(nearest_r, hit_bin, hit_r)
        z = level_m[:, 2]
        band = level_m[(z > p.ramp_band_m[0]) & (z < p.ramp_band_m[1])]
        r0, ok = self._ramp_fits(band, nearest_r)
        shift = np.where(ok, nearest_r - r0, 0.0)
        shift = np.where((shift > 0) & (shift < p.ramp_max_shift_m), shift, 0.0)[hit_bin]
        return hits_m * ((hit_r - shift) / np.maximum(hit_r, 1e-9))[:, None]

    def _ray_bin(self, xy_m: np.ndarray) -> np.ndarray:
        bins = self.params.ray_bins
        return np.floor((np.arctan2(xy_m[:, 1], xy_m[:, 0]) + np.pi) * bins / (2 * np.pi)).astype(int) % bins

    def _ramp_fits(self, band_m: np.ndarray, nearest_r: np.ndarray):
        """Per ray bin: the least-squares line's zero crossing r0 [m] and whether the fit is a beach."""
        p = self.params
        r, z, b = np.hypot(band_m[:, 0], band_m[:, 1]), band_m[:, 2], self._ray_bin(band_m)
        sums = np.zeros((6, p.ray_bins))  # n, sum r, z, r^2, r z, z^2
        for db in (-1, 0, 1):
            bb = (b + db) % p.ray_bins
            m = (r > nearest_r[bb] - p.ramp_window_m[0]) & (r < nearest_r[bb] + p.ramp_window_m[1])
            rm, zm, bm = r[m], z[m], bb[m]
            for i, v in enumerate((np.ones_like(rm), rm, zm, rm * rm, rm * zm, zm * zm)):
                sums[i] += np.bincount(bm, v, p.ray_bins)
        n, sr, sz, srr, srz, szz = sums
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = (n * srz - sr * sz) / (n * srr - sr**2)
            icpt = (sz - slope * sr) / n
            sse = szz - 2 * slope * srz - 2 * icpt * sz + slope**2 * srr + 2 * slope * icpt * sr + n * icpt**2
            rms = np.sqrt(np.maximum(sse, 0.0) / n)
            r0 = -icpt / slope
        ok = (n >= p.ramp_min_points) & (slope > p.ramp_slope[0]) & (slope < p.ramp_slope[1])
        return r0, ok & (rms < p.ramp_max_rms_m)
