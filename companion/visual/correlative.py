"""Correlative XY matching (Olson 2009) of a shoreline submap against the coastline map.

Yaw is held (the heading comes from the magnetometer / the IMU's EKF); the search is exhaustive over
XY offsets of the map's cell within +-search_m, around the current estimate, in a window_m square of
the map. Each point scores the log-likelihood of its distance d to the map's coast,
max(-d^2 / 2 sigma^2, outlier_loglik). A coarse level of blocks of coarse_factor^2 offsets scores
each point at the maximum over the block (an upper bound, as max-pooled likelihood grids), and only
blocks whose bound reaches the high-scoring region are scored at the fine level (branch and bound).
The scores, scaled to at most independent_points points, form a heatmap; its high-scoring region
(within region_loglik of the best) weighted by likelihood gives the offset and the 2x2 covariance,
whose principal axes are tight across the shore and loose along a straight one. A region that
reaches the edge of the search is unbounded along its major axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.coastline_map import CoastlineMap
from companion.config import VisualCorrelativeConfig


@dataclass(frozen=True)
class Match:
    offset_xy_m: np.ndarray  # (2,) map minus estimate: add it to the estimated position
    cov_xy_m2: np.ndarray  # (2, 2)
    fitness: float  # share of points within 2 sigma of the coast at the best offset
    heatmap: np.ndarray  # (n, n) scaled score per offset (rows: +y north first), -inf where not scored
    step_m: float  # between heatmap offsets
    blocks_scored: int  # fine-level blocks evaluated (of blocks_total)
    blocks_total: int


class CorrelativeMatcher:
    def __init__(self, config: VisualCorrelativeConfig, coastline_map: CoastlineMap):
        self.config = config
        self.map = coastline_map

    def match(
        self, points_xy_m: np.ndarray, center_xy_m: np.ndarray, sigma_m: np.ndarray | None = None
    ) -> Match | None:
        """The XY offset that best lays the map-frame points (each of across-shore sigma sigma_m,
        floored at min_point_sigma_m; default: the floor) on the map's coast; None without a coast
        or points."""
        c = self.config
        points = np.asarray(points_xy_m, dtype=float).reshape(-1, 2)
        sigma = np.full(len(points), c.min_point_sigma_m) if sigma_m is None else np.asarray(sigma_m, float).ravel()
        keep = np.isfinite(points).all(axis=1) & np.isfinite(sigma)
        points, sigma = points[keep], np.maximum(sigma[keep], c.min_point_sigma_m)
        try:
            window = self.map.window(center_xy_m, c.window_m)
        except ValueError:
            return None
        off_band = self._off_band_m(window.signed_distance_m)
        if len(points) == 0 or not np.isfinite(off_band).all():
            return None
        res, f = window.resolution_m, c.coarse_factor
        blocks = int(np.ceil((2 * int(np.ceil(c.search_m / res)) + 1) / f))
        n = blocks * f  # offsets per axis, from -half to n - 1 - half cells
        half = n // 2
        pad = 2 * n + f  # a point clipped into the padding stays there over every offset
        grid = np.full((off_band.shape[0] + 2 * pad, off_band.shape[1] + 2 * pad), np.inf)
        grid[pad:-pad, pad:-pad] = off_band
        rc = np.clip(window.world_to_cell(points) + pad, n, np.array(grid.shape) - 1 - n)  # far: outliers
        row0, col0 = rc[:, 0] + half, rc[:, 1] - half  # offset index (0, 0): dx = dy = -half cells
        pooled = _min_pooled(grid, f)
        inv_2var = 0.5 / sigma**2

        def loglik(d_m: np.ndarray) -> np.ndarray:  # (..., N) distances off the band -> summed over points
            return np.maximum(-(d_m**2) * inv_2var, c.outlier_loglik).sum(axis=-1)

        scale = min(len(points), c.independent_points) / len(points)
        region = c.region_loglik / scale
        bi, bj = np.meshgrid(np.arange(blocks), np.arange(blocks), indexing="ij")
        bounds = loglik(pooled[row0[None, :] - f * bi.reshape(-1, 1), col0[None, :] + f * bj.reshape(-1, 1)])
        raw = np.full((n, n), -np.inf)  # [i over dy, j over dx]
        best, scored = -np.inf, 0
        for flat in np.argsort(-bounds):
            if bounds[flat] < best - region:
                break
            b_i, b_j = divmod(int(flat), blocks)
            di, dj = np.meshgrid(np.arange(f) + b_i * f, np.arange(f) + b_j * f, indexing="ij")
            scores = loglik(grid[row0[None, :] - di.reshape(-1, 1), col0[None, :] + dj.reshape(-1, 1)])
            raw[di, dj] = scores.reshape(f, f)
            best, scored = max(best, float(scores.max())), scored + 1
        return self._result(raw, best, region, scale, res, half, points, sigma, window, scored, blocks**2)

    def _off_band_m(self, signed_distance_m: np.ndarray) -> np.ndarray:
        """How far each cell lies outside the band where the waterline may be [m]: the map's edge
        itself, or on an overhead map from it to overhang_m inland (canopy over the water)."""
        band = self.config.overhang_m if self.map.edge == "overhead" else 0.0
        return np.maximum(signed_distance_m, 0.0) + np.maximum(-signed_distance_m - band, 0.0)

    def _result(self, raw, best, region, scale, res, half, points, sigma, window, scored, total) -> Match:
        c = self.config
        n = raw.shape[0]
        i, j = np.nonzero(raw >= best - region)
        w = np.exp(scale * (raw[i, j] - best))
        offsets = np.column_stack([(j - half) * res, (i - half) * res])  # (dx, dy)
        mean = np.average(offsets, axis=0, weights=w)
        d = offsets - mean
        cov = (d * w[:, None]).T @ d / w.sum() + np.eye(2) * (res**2 / 12.0)
        eigval, eigvec = np.linalg.eigh(cov)
        eigval = np.maximum(eigval, c.min_sigma_m**2)
        if np.any((i == 0) | (i == n - 1) | (j == 0) | (j == n - 1)):
            eigval[1] = max(eigval[1], c.unbounded_sigma_m**2)
        ibest, jbest = np.unravel_index(int(np.argmax(raw)), raw.shape)
        at_best = points + np.array([(jbest - half) * res, (ibest - half) * res])
        off_band = self._off_band_m(window.signed_distance_at(at_best))
        fitness = float(np.mean(off_band <= 2.0 * sigma))
        heatmap = (scale * raw)[::-1]  # north (largest dy) first, as a map image
        return Match(mean, eigvec @ np.diag(eigval) @ eigvec.T, fitness, heatmap, res, scored, total)


def _min_pooled(grid: np.ndarray, f: int) -> np.ndarray:
    """P[r, q] = min of grid over rows r - f + 1 .. r and columns q .. q + f - 1: the least distance a
    point in cell (r, q) reaches over one block of f x f offsets (dy moves it up, dx right)."""
    pooled = grid.copy()
    for a in range(f):
        for b in range(f):
            pooled[a:, : grid.shape[1] - b] = np.minimum(pooled[a:, : grid.shape[1] - b], grid[: grid.shape[0] - a, b:])
    return pooled
