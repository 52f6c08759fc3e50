"""The simulated world: terrain, canopy and materials on the map grid, and the wave field.

Heights are metres above the mean water level z = 0 of the map frame (local ENU). The terrain is a
profile of the signed distance `s` to the TRUE waterline (positive inland): the sea floor slopes
down, the shore rises as a beach, rock or cliff, and vegetation grows behind it; where a shore type
says so its canopy overhangs the water by a few metres. `map` is the overhead (satellite) view,
land or canopy, so it differs from `waterline_map` exactly as a satellite coastline does. Both maps
are drawn at the datum; a tide (terrain.tide_m) lowers the land under the water, so on a beach the
true waterline then lies inland of the maps', as a chart's does at high water.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np
from scipy import ndimage

from companion.coastline_map import CoastlineMap
from companion.sim.config import ShoreType, TerrainConfig, WaveConfig

GRAVITY_MPS2 = 9.80665
WATER, SAND, ROCK, VEGETATION, CLIFF = 0, 1, 2, 3, 4
_GROUND_MATERIAL = {"sand": SAND, "rock": ROCK, "cliff": CLIFF, "bank": SAND}


# ----- waves --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WaveField:
    """Linear deep-water waves: eta(x, t) = sum_i a_i cos(k_i . x - w_i (t - t0) + phi_i), mean level 0.

    Times are host (recording) seconds; t0_s is the mission start.
    """

    amplitude_m: np.ndarray  # (K,)
    k_radpm: np.ndarray  # (K, 2) wave vectors in the map frame
    omega_radps: np.ndarray  # (K,)
    phase_rad: np.ndarray  # (K,)
    t0_s: float = 0.0

    @classmethod
    def from_config(cls, config: WaveConfig, seed: int, t0_s: float = 0.0) -> WaveField:
        rng = np.random.default_rng([seed, 0x3A7E])
        parts = [_jonswap_components(s, config.components_per_system, rng) for s in config.systems if s.hs_m > 0]
        if not parts:
            return cls(*(np.zeros((0,) + shape) for shape in ((), (2,), (), ())), t0_s=t0_s)
        return cls(*(np.concatenate(p) for p in zip(*parts)), t0_s=t0_s)

    @classmethod
    def ripples(
        cls,
        rms_slope: float,
        rng: np.random.Generator,
        count: int = 24,
        shortest_m: float = 0.3,
        longest_m: float = 3.0,
        t0_s: float = 0.0,
    ) -> WaveField:
        """Short wind ripples: `count` components of equal slope amplitude, wavelengths log-uniform in
        [shortest_m, longest_m], directions uniform, deep-water dispersion; rms slope `rms_slope` along
        any horizontal direction."""
        k = 2.0 * np.pi / np.exp(rng.uniform(np.log(shortest_m), np.log(longest_m), count))
        theta = rng.uniform(0.0, 2.0 * np.pi, count)
        a = (2.0 * rms_slope / np.sqrt(count)) / k  # sum of (a k)^2 / 4 over directions = rms_slope^2
        k_xy = np.stack([k * np.cos(theta), k * np.sin(theta)], axis=1)
        return cls(a, k_xy, np.sqrt(GRAVITY_MPS2 * k), rng.uniform(0.0, 2.0 * np.pi, count), t0_s=t0_s)

    @property
    def hs_m(self) -> float:
        """Significant wave height 4 sqrt(m0)."""
        return float(4.0 * np.sqrt(np.sum(self.amplitude_m**2) / 2.0))

    @property
    def max_elevation_m(self) -> float:
        """Bound on |eta|."""
        return float(np.sum(np.abs(self.amplitude_m)))

    def _phase(self, xy_m: np.ndarray, t_s) -> np.ndarray:
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        t = np.asarray(t_s, dtype=float).reshape(-1, 1) - self.t0_s
        return xy @ self.k_radpm.T - t * self.omega_radps + self.phase_rad

    def eta_m(self, xy_m: np.ndarray, t_s) -> np.ndarray:
        """(N,) water surface elevation at points (N, 2) and times (scalar or (N,)) [s]."""
        return np.cos(self._phase(xy_m, t_s)) @ self.amplitude_m

    def gradient(self, xy_m: np.ndarray, t_s) -> np.ndarray:
        """(N, 2) surface slope d(eta)/d(x, y)."""
        return -np.sin(self._phase(xy_m, t_s)) @ (self.amplitude_m[:, None] * self.k_radpm)

    def footprint_gradient(
        self, xy_m: np.ndarray, t_s, along_xy: np.ndarray, sigma_along_m: np.ndarray, sigma_across_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The slope a camera pixel sees: the surface slope (N, 2) averaged over a Gaussian footprint
        of std sigma_along_m (N,) along the unit vectors along_xy (N, 2) and sigma_across_m (N,) across
        them (each component's amplitude times exp(-(k sigma)^2 / 2)), and (N,) the mean-square slope
        along along_xy that the averaging removed (phase-averaged), which blurs the reflection."""
        xy = np.ascontiguousarray(np.asarray(xy_m, dtype=float).reshape(-1, 2))
        t = float(np.asarray(t_s, dtype=float)) - self.t0_s
        return _footprint_gradient(
            xy,
            np.ascontiguousarray(along_xy, dtype=float),
            np.ascontiguousarray(sigma_along_m, dtype=float),
            np.ascontiguousarray(sigma_across_m, dtype=float),
            self.amplitude_m,
            np.ascontiguousarray(self.k_radpm),
            self.phase_rad - self.omega_radps * t,
        )


@numba.njit(cache=True, fastmath=True, inline="always")
def branchless_sin(x):
    """sin(x) for any float64 x, branch-free so loops of it vectorise: x = k pi + r, |r| <= pi / 2,
    (-1)^k times a degree-15 Taylor polynomial of r (error < 1e-9 at |r| = pi / 2)."""
    k = np.rint(x * (1.0 / np.pi))
    r = x - np.pi * k
    sign = 1.0 - 2.0 * (k - 2.0 * np.floor(0.5 * k))
    r2 = r * r
    p = -7.647163731819816e-13
    for c in (1.6059043836821613e-10, -2.505210838544172e-08, 2.7557319223985893e-06, -1.984126984126984e-04):
        p = p * r2 + c
    p = (p * r2 + 8.333333333333333e-03) * r2 - 1.6666666666666666e-01
    return sign * (r + r * r2 * p)


@numba.njit(cache=True, fastmath=True, inline="always")
def branchless_exp_neg(e):
    """exp(-e) for e >= 0 (clamped at 40: 4e-18), branch-free: a degree-10 Taylor polynomial of
    exp(-e / 64), squared six times (relative error < 1e-10)."""
    f = -min(e, 40.0) * (1.0 / 64.0)
    p = 1.0 / 3628800.0
    for c in (1.0 / 362880.0, 1.0 / 40320.0, 1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5):
        p = p * f + c
    p = (p * f + 1.0) * f + 1.0
    for _ in range(6):
        p = p * p
    return p


@numba.njit(cache=True, fastmath=True)
def _footprint_gradient(xy, along, sigma_along, sigma_across, amp, k_xy, phase0):
    """WaveField.footprint_gradient for one time: phase0 = phase - omega t per component. One core:
    components outer, points inner (contiguous columns), so the inner loop vectorises."""
    x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    ax, ay = np.ascontiguousarray(along[:, 0]), np.ascontiguousarray(along[:, 1])
    sx, sy, lost_sq = np.zeros(len(xy)), np.zeros(len(xy)), np.zeros(len(xy))
    for i in range(len(amp)):
        kx, ky, a = k_xy[i, 0], k_xy[i, 1], amp[i]
        for n in range(len(xy)):
            k_along, k_across = ax[n] * kx + ay[n] * ky, ax[n] * ky - ay[n] * kx
            kept = branchless_exp_neg(0.5 * ((k_along * sigma_along[n]) ** 2 + (k_across * sigma_across[n]) ** 2))
            s = -a * kept * branchless_sin(kx * x[n] + ky * y[n] + phase0[i])
            sx[n] += s * kx
            sy[n] += s * ky
            lost_sq[n] += 0.5 * (a * k_along) ** 2 * (1.0 - kept * kept)
    return np.stack((sx, sy), axis=1), lost_sq


def _jonswap_components(sea, count: int, rng: np.random.Generator):
    """`count` components of one JONSWAP system, scaled to exactly its Hs."""
    wp = 2.0 * np.pi / sea.tp_s
    edges = np.linspace(0.75 * wp, 2.8 * wp, count + 1)
    w = edges[:-1] + rng.uniform(0.2, 0.8, count) * np.diff(edges)
    sigma = np.where(w <= wp, 0.07, 0.09)
    peak = sea.gamma ** np.exp(-((w - wp) ** 2) / (2.0 * sigma**2 * wp**2))
    spectrum = w**-5.0 * np.exp(-1.25 * (wp / w) ** 4) * peak
    a = np.sqrt(2.0 * spectrum * np.diff(edges))
    a *= (sea.hs_m / 4.0) / np.sqrt(np.sum(a**2) / 2.0)
    theta = np.radians(sea.direction_deg + sea.spread_deg * np.clip(rng.standard_normal(count), -2, 2))
    k = w**2 / GRAVITY_MPS2
    k_xy = np.stack([k * np.cos(theta), k * np.sin(theta)], axis=1)
    return a, k_xy, w, rng.uniform(0.0, 2.0 * np.pi, count)


# ----- terrain ------------------------------------------------------------------------------------


@dataclass
class World:
    map: CoastlineMap  # overhead (satellite-like) coastline: land or canopy
    waterline_map: CoastlineMap  # true waterline: ground crosses z = 0
    ground_m: np.ndarray  # (rows, cols) float32 terrain height; < 0 under water
    canopy_bottom_m: np.ndarray  # NaN where no canopy
    canopy_top_m: np.ndarray
    material: np.ndarray  # uint8 material seen from above (WATER .. CLIFF)
    ground_material: np.ndarray  # uint8 material of the ground surface itself
    shore_distance_m: np.ndarray  # signed distance to the true waterline, + inland
    waves: WaveField = field(repr=False)

    @property
    def resolution_m(self) -> float:
        return self.waterline_map.resolution_m

    @property
    def shape(self) -> tuple[int, int]:
        return self.ground_m.shape

    def fractional_cell(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) as floats, integer values at cell centres."""
        xy = np.asarray(xy_m, dtype=float)
        res = self.resolution_m
        col = (xy[..., 0] - self.waterline_map.x0_m) / res - 0.5
        row = (self.waterline_map.y1_m - xy[..., 1]) / res - 0.5
        return row, col

    def cell_centres_m(self) -> tuple[np.ndarray, np.ndarray]:
        """x (cols,) and y (rows,) of the cell centres."""
        rows, cols = self.shape
        res = self.resolution_m
        return (
            self.waterline_map.x0_m + (np.arange(cols) + 0.5) * res,
            self.waterline_map.y1_m - (np.arange(rows) + 0.5) * res,
        )

    def sample(self, xy_m: np.ndarray) -> dict[str, np.ndarray]:
        """The layers at points (N, 2): heights bilinear (NaN canopy where a neighbour has none),
        materials from the nearest cell."""
        row, col = self.fractional_cell(np.asarray(xy_m, dtype=float).reshape(-1, 2))
        coords = np.stack([row, col])
        out = {
            name: ndimage.map_coordinates(getattr(self, name), coords, order=1, mode="nearest")
            for name in ("ground_m", "canopy_bottom_m", "canopy_top_m", "shore_distance_m")
        }
        r = np.clip(np.rint(row).astype(int), 0, self.shape[0] - 1)
        c = np.clip(np.rint(col).astype(int), 0, self.shape[1] - 1)
        out["material"] = self.material[r, c]
        out["ground_material"] = self.ground_material[r, c]
        return out

    @cached_property
    def surface_top_max_m(self) -> float:
        """Highest point of terrain or canopy."""
        return float(max(np.nanmax(self.ground_m), np.nanmax(np.nan_to_num(self.canopy_top_m, nan=-1e9))))


def build_world(
    waterline_map: CoastlineMap, terrain: TerrainConfig, waves: WaveConfig, seed: int, t0_s: float = 0.0
) -> World:
    """Terrain, canopy and waves (times: host seconds, mission start t0_s) around a true-waterline
    map; deterministic for a seed."""
    rng = np.random.default_rng([seed, 0x7E22])
    res = waterline_map.resolution_m
    land = waterline_map.land.astype(bool)
    s = np.where(land, ndimage.distance_transform_edt(land) - 0.5, 0.5 - ndimage.distance_transform_edt(~land))
    s = (s * res).astype(np.float32)
    weights = _shore_weights(terrain, land.shape, res, rng)
    ground = sum(w * _ground_profile(s, shore, terrain.max_depth_m) for w, shore in zip(weights, terrain.shores))
    relief = _smooth_noise(rng, land.shape, 150.0 / res) * 0.5 + 0.5
    ground = ground + terrain.inland_relief_m * relief * np.clip(s / 150.0, 0.0, 1.0)
    bottom, top = _canopy(s, ground, weights, terrain, res, rng)
    overhead = _map_like(waterline_map, (ground > 0) | np.isfinite(top))  # both drawn at the datum
    waterline_map = _map_like(waterline_map, waterline_map.land, edge="waterline")
    ground, bottom, top = ground - terrain.tide_m, bottom - terrain.tide_m, top - terrain.tide_m
    ground = np.maximum(ground, _moorings(s, res, terrain.unmapped_moorings_per_km, rng))
    dominant = np.argmax(np.stack(weights), axis=0)
    lut = np.array([_GROUND_MATERIAL[sh.name] for sh in terrain.shores], dtype=np.uint8)
    ground_material = np.where(ground <= 0, WATER, lut[dominant]).astype(np.uint8)
    material = np.where(np.isfinite(top), VEGETATION, ground_material).astype(np.uint8)
    return World(
        map=overhead,
        waterline_map=waterline_map,
        ground_m=ground.astype(np.float32),
        canopy_bottom_m=bottom.astype(np.float32),
        canopy_top_m=top.astype(np.float32),
        material=material,
        ground_material=ground_material,
        shore_distance_m=s,
        waves=WaveField.from_config(waves, seed, t0_s),
    )


def _smooth_noise(rng: np.random.Generator, shape, scale_cells: float) -> np.ndarray:
    """Smooth noise in about [-1, 1] with features of `scale_cells`: coarse white noise, upsampled."""
    coarse_shape = tuple(int(np.ceil(n / scale_cells)) + 4 for n in shape)
    coarse = ndimage.gaussian_filter(rng.standard_normal(coarse_shape), 0.8)
    coarse /= 2.5 * coarse.std() + 1e-12
    rows = np.arange(shape[0], dtype=np.float32) / scale_cells + 1.5
    cols = np.arange(shape[1], dtype=np.float32) / scale_cells + 1.5
    # separable cubic upsampling: rows, then columns
    tmp = ndimage.map_coordinates(coarse, np.meshgrid(rows, np.arange(coarse_shape[1]), indexing="ij"), order=3)
    out = ndimage.map_coordinates(tmp, np.meshgrid(np.arange(shape[0]), cols, indexing="ij"), order=3)
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def _shore_weights(terrain: TerrainConfig, shape, res: float, rng) -> list[np.ndarray]:
    """Soft partition of the plane into shore types with the configured fractions."""
    u = _smooth_noise(rng, shape, terrain.shore_scale_m / res)
    ranks = np.sort(u.ravel()[:: max(1, u.size // 200_000)])
    fractions = np.array([sh.fraction for sh in terrain.shores], dtype=float)
    bounds = np.quantile(ranks, np.concatenate([[0.0], np.cumsum(fractions) / fractions.sum()]))
    width = 0.08 * np.min(np.diff(bounds)[fractions > 0]) + 1e-9
    bounds[0], bounds[-1] = -np.inf, np.inf
    sig = [1.0 / (1.0 + np.exp(-np.clip((u - b) / width, -50, 50))) for b in bounds]
    weights = [sig[i] - sig[i + 1] for i in range(len(fractions))]
    total = sum(weights) + 1e-12
    return [(w / total).astype(np.float32) for w in weights]


def _ground_profile(s: np.ndarray, shore: ShoreType, max_depth_m: float) -> np.ndarray:
    land = shore.height_m * np.tanh(shore.slope * np.maximum(s, 0) / shore.height_m)
    sea = -max_depth_m * np.tanh(shore.seafloor_slope * np.maximum(-s, 0) / max_depth_m)
    return np.where(s >= 0, land, sea)


def _canopy(s, ground, weights, terrain: TerrainConfig, res: float, rng):
    """(bottom, top) of the vegetation, NaN where none; overhangs the water where the start is < 0."""
    start = sum(w * sh.vegetation_start_m for w, sh in zip(weights, terrain.shores))
    height = sum(w * sh.tree_height_m for w, sh in zip(weights, terrain.shores))
    clearance = sum(w * sh.canopy_clearance_m for w, sh in zip(weights, terrain.shores))
    gaps = _smooth_noise(rng, s.shape, 12.0 / res)
    height = np.where(gaps < np.quantile(gaps[::7, ::7], terrain.canopy_gap_fraction), 0.15 * height, height)
    texture = _smooth_noise(rng, s.shape, 3.0 / res)
    base = np.maximum(ground, 0.0)
    ramp = np.clip(0.4 + 0.6 * (s - start) / 4.0, 0.4, 1.0)
    top = base + height * ramp * (1.0 + 0.2 * texture)
    trunk_line = np.maximum(start, 0.0) + 2.0
    underside = base + clearance + 0.4 * np.maximum(s - start, 0.0)
    bottom = np.where(s < trunk_line, underside, ground)
    present = (s >= start) & (height > 0.5) & (top > bottom + 0.5) & (start > -6.0)
    return np.where(present, bottom, np.nan), np.where(present, top, np.nan)


PIER_WIDTH_M, PIER_LENGTH_M, PIER_DECK_M = 2.5, (10.0, 25.0), 1.2  # deck height above the water
BOAT_BEAM_M, BOAT_LENGTH_M, BOAT_TOP_M, BOAT_OFF_M = 3.0, (6.0, 12.0), 1.5, (4.0, 15.0)


def _moorings(s: np.ndarray, res: float, per_km: float, rng) -> np.ndarray:
    """Heights [m above the water] of piers (from the waterline straight out to sea) and moored
    boats (along the shore, BOAT_OFF_M off it), -inf elsewhere; `per_km` of waterline, half each."""
    out = np.full(s.shape, -np.inf, np.float32)
    waterline = np.argwhere((s < 0) & (s >= -res))  # the first water cells
    count = int(rng.poisson(per_km * len(waterline) * res / 1000.0)) if per_km > 0 else 0
    if not count:
        return out
    g_row, g_col = np.gradient(s)  # inland, per cell
    for k in rng.choice(len(waterline), size=count, replace=False):
        r, c = waterline[k]
        n = -np.array([g_col[r, c], -g_row[r, c]])  # seaward, (x east, y north) per cell
        n /= max(np.linalg.norm(n), 1e-9)
        if k % 2:  # a pier
            length_m, width_m, top_m, off_m = rng.uniform(*PIER_LENGTH_M), PIER_WIDTH_M, PIER_DECK_M, 0.0
            along = n
        else:  # a boat, lying along the shore
            length_m, width_m, top_m = rng.uniform(*BOAT_LENGTH_M), BOAT_BEAM_M, BOAT_TOP_M
            off_m, along = rng.uniform(*BOAT_OFF_M), np.array([-n[1], n[0]])
        centre = np.array([c, -r], float) + n * (off_m + (0.5 * length_m if k % 2 else 0.5 * width_m)) / res
        reach = int(np.ceil((length_m + width_m) / res)) + 1
        rows, cols = s.shape
        win = (slice(max(r - reach, 0), min(r + reach + 1, rows)), slice(max(c - reach, 0), min(c + reach + 1, cols)))
        win_rows, win_cols = np.mgrid[win]
        d = np.stack([win_cols - centre[0], -win_rows - centre[1]], axis=-1) * res
        inside = (np.abs(d @ along) <= 0.5 * length_m) & (np.abs(d @ np.array([-along[1], along[0]])) <= 0.5 * width_m)
        out[win] = np.where(inside, np.maximum(out[win], top_m), out[win])
    return out


def _map_like(template: CoastlineMap, land: np.ndarray, edge: str = "overhead") -> CoastlineMap:
    """A CoastlineMap on the template's grid with another land mask."""
    return CoastlineMap(
        land.astype(np.uint8), template.resolution_m, template.x0_m, template.y1_m, template.origin, edge
    )
