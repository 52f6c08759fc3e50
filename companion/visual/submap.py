"""Shoreline submaps: the last window_s of shoreline points, through the local trajectory, in one frame.

Each observation is the shoreline of one camera frame in the level vehicle frame at its capture time
(x forward, y left, gravity-aligned; companion/vision/shoreline.py) with each point's range sigma.
`build` places every observation with the planar pose (x, y, yaw) of its time in the odometry frame,
bins the points into a histogram of cell_m cells (each point weighted 1 / sigma^2), drops the
occupied cells under the density_percentile-th percentile and fits a PCA line to the rest.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.config import VisualSubmapConfig


@dataclass(frozen=True)
class Submap:
    t_s: float  # the reference time (the newest keyframe's)
    points_xy_m: np.ndarray  # (M, 2) the points to register, odometry frame
    points_sigma_m: np.ndarray  # (M,) each one's sigma: its cell's points' (RMS-harmonic) range sigma
    cells_xy_m: np.ndarray  # (K, 2) centres of the kept cells
    centroid_xy_m: np.ndarray  # (2,) of the PCA line
    direction_xy: np.ndarray  # (2,) unit vector along it
    length_m: float  # the kept cells' extent along the line
    width_m: float  # their RMS distance from it


class SubmapBuilder:
    def __init__(self, config: VisualSubmapConfig):
        self.config = config
        self._observations: collections.deque = collections.deque()  # (t_s, p_level_xy_m, weight)

    def add(self, t_s: float, p_level_xy_m: np.ndarray, range_sigma_m: np.ndarray) -> int:
        """One frame's shoreline points; returns how many were kept (finite, sigma <= max_point_sigma_m)."""
        p = np.asarray(p_level_xy_m, dtype=float).reshape(-1, 2)
        sigma = np.asarray(range_sigma_m, dtype=float).reshape(-1)
        keep = np.isfinite(p).all(axis=1) & np.isfinite(sigma) & (sigma <= self.config.max_point_sigma_m)
        if keep.any():
            weight = 1.0 / np.maximum(sigma[keep], self.config.cell_m) ** 2
            self._observations.append((float(t_s), p[keep], weight))
        return int(keep.sum())

    def forget_before(self, t_s: float) -> None:
        while self._observations and self._observations[0][0] < t_s:
            self._observations.popleft()

    @property
    def oldest_s(self) -> float | None:
        return self._observations[0][0] if self._observations else None

    def build(self, t_s: float, pose_at: Callable[[float], np.ndarray | None]) -> Submap | None:
        """The submap of the observations in (t_s - window_s, t_s]; pose_at(t) gives the odometry-frame
        (x, y, yaw) of the vehicle at t, or None where unknown. None when too few cells remain."""
        c = self.config
        self.forget_before(t_s - c.window_s)
        placed, weights = [], []
        for t_obs, p, w in self._observations:
            pose = pose_at(t_obs) if t_obs <= t_s else None
            if pose is None:
                continue
            cos, sin = np.cos(pose[2]), np.sin(pose[2])
            placed.append(p @ np.array([[cos, sin], [-sin, cos]]) + pose[:2])
            weights.append(w)
        if not placed:
            return None
        return _filtered_line(t_s, np.concatenate(placed), np.concatenate(weights), c)


def _filtered_line(t_s: float, xy: np.ndarray, weight: np.ndarray, c: VisualSubmapConfig) -> Submap | None:
    cell = np.floor(xy / c.cell_m).astype(np.int64)
    cells, inverse = np.unique(cell, axis=0, return_inverse=True)
    density = np.bincount(inverse.reshape(-1), weights=weight)
    keep = density >= np.percentile(density, c.density_percentile)
    if keep.sum() < c.min_cells:
        return None
    centres, w = (cells[keep] + 0.5) * c.cell_m, density[keep]
    sigma = np.sqrt(np.bincount(inverse.reshape(-1))[keep] / w)
    centroid = np.average(centres, axis=0, weights=w)
    d = centres - centroid
    eigval, eigvec = np.linalg.eigh((d * w[:, None]).T @ d / w.sum())
    direction = eigvec[:, 1]
    along = d @ direction
    if c.points == "line":
        s = np.arange(along.min(), along.max() + 0.5 * c.cell_m, c.cell_m)
        points = centroid + s[:, None] * direction
        points_sigma = np.full(len(points), np.sqrt(len(w) / w.sum()))
    else:
        points, points_sigma = centres, sigma
    width = float(np.sqrt(max(eigval[0], 0.0)))
    return Submap(t_s, points, points_sigma, centres, centroid, direction, float(np.ptp(along)), width)
