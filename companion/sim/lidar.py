"""Ouster OS1-128 model: rays of `ray_lut(simulated_sensor_info())` cast into the World.

Per pixel the ray leaves from the sensor pose at that pixel's own measurement time (motion during
the sweep). What comes back:
- terrain and canopy: range + N(0, range_noise) (+ an exponential penetration into foliage),
  reflectivity by material, detected up to max_range * sqrt(reflectivity / 80 %), random dropout;
- water: no return (range 0), except aerated wake behind the boat, sparse breaking crests near the
  boat and white water in the surf zone along the waterline;
- calm water (`specular`): the ray reflected at the water surface may hit the shore; the sensor
  reports the unfolded range, i.e. a mirror image below the water plane, weakened by Fresnel.

Speed: rays that cannot reach land (distance field at the sensor vs. their reach before the water)
are never marched; the rest sphere-trace the 2-D distance field to the solid footprint, step over
land in coarse 8 m blocks while above the local maximum height and in fine steps otherwise, and
only then test heights (bilinear ground, nearest canopy) and refine hits by bisection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from ouster.sdk import core
from scipy import ndimage

from companion.sim.config import LidarModel
from companion.sim.vessel import Vessel
from companion.sim.world import CLIFF, ROCK, SAND, VEGETATION, WATER, World
from drivers.ouster import ray_lut, simulated_sensor_info

# returned `kind` of each pixel
NONE, GROUND, CANOPY, MIRROR, WAKE, CREST, SURF = range(7)
REFLECTIVITY_PCT = {WATER: 12.0, SAND: 35.0, ROCK: 20.0, VEGETATION: 45.0, CLIFF: 25.0}
_REFLECTIVITY_LUT = np.array([REFLECTIVITY_PCT[m] for m in range(5)])
FOAM_REFLECTIVITY_PCT = 12.0
FINE_STEP_M = 0.5
BLOCK_M = 8.0
CREST_FRACTION_HS = 0.35  # a crest is where eta > this * Hs


@dataclass(frozen=True)
class LidarFrame:
    frame_id: int
    column_t_s: np.ndarray  # (W,) host time of each measurement column
    range_m: np.ndarray  # (H, W) destaggered, 0 = no return
    reflectivity: np.ndarray  # (H, W) uint8, calibrated percent
    kind: np.ndarray  # (H, W) uint8, NONE .. SURF (ground truth of what was hit)


class LidarSimulator:
    def __init__(self, world: World, vessel: Vessel, config: LidarModel, seed: int):
        self.world, self.vessel, self.config, self.seed = world, vessel, config, seed
        self.info = simulated_sensor_info(columns=config.columns, fps=config.fps, profile=config.profile)
        origins, dirs = ray_lut(self.info)
        H, W = dirs.shape[:2]
        self.shape = (H, W)
        self.origins_sensor, self.dirs_sensor = origins.reshape(-1, 3), dirs.reshape(-1, 3)
        stagger_col = core.destagger(self.info, np.tile(np.arange(W, dtype=np.int64), (H, 1)))
        self.measurement_col = stagger_col.reshape(-1)  # destaggered pixel -> its measurement column
        # pixels grouped by measurement column, (W, H) blocks, for one batched rotation per column
        self._by_col = np.argsort(self.measurement_col, kind="stable")
        self._unsort = np.argsort(self._by_col)
        self._dirs_by_col = self.dirs_sensor[self._by_col].reshape(W, H, 3)
        self._origins_by_col = self.origins_sensor[self._by_col].reshape(W, H, 3)
        self.T_vehicle_sensor = config.T_vehicle_sensor.matrix()
        self._grid = _Grid(world)

    def column_times_s(self, frame_id: int) -> np.ndarray:
        """(W,) host times of the measurement columns of a sweep (frame 0 starts at the mission start)."""
        W = self.shape[1]
        return self.vessel.t0_s + (frame_id + np.arange(W) / W) / self.config.fps

    def scan(self, frame_id: int) -> LidarFrame:
        cfg, H, W = self.config, *self.shape
        rng = np.random.default_rng([self.seed, 0x11DA, frame_id])
        t_col = self.column_times_s(frame_id)
        state = self.vessel.state(t_col)
        T_ms = state.T_map_vehicle @ self.T_vehicle_sensor
        R_t = T_ms[:, :3, :3].transpose(0, 2, 1)
        d = np.matmul(self._dirs_by_col, R_t).reshape(-1, 3)[self._unsort]
        o = (np.matmul(self._origins_by_col, R_t) + T_ms[:, None, :3, 3]).reshape(-1, 3)[self._unsort]
        t_pix = t_col[self.measurement_col]
        n = len(d)
        rng_m = np.zeros(n)
        refl = np.zeros(n)
        kind = np.zeros(n, np.uint8)

        # --- land (and mirror images) ---
        self._cast_land(o, d, t_pix, rng_m, refl, kind, rng)
        # --- water returns near the boat: wake and crests ---
        self._water_returns(o, d, t_pix, state, rng_m, refl, kind, rng)

        # --- sensor: noise, detection range by reflectivity, dropout ---
        hit = np.nonzero(kind != NONE)[0]
        r_hit = rng_m[hit] + rng.standard_normal(len(hit)) * cfg.range_noise_m
        refl_hit = (refl[hit] * (1.0 + 0.15 * rng.standard_normal(len(hit)))).clip(0.0, 255.0)
        detect_range = cfg.max_range_m * np.sqrt(np.clip(refl_hit, 1e-3, None) / 80.0).clip(None, 1.0)
        lost = (r_hit > detect_range) | (r_hit < cfg.min_range_m) | (rng.random(len(hit)) < cfg.dropout)
        r_hit[lost], refl_hit[lost] = 0.0, 0.0
        kind[hit[lost]] = NONE
        rng_m[hit], refl[hit] = r_hit, refl_hit
        return LidarFrame(
            frame_id,
            t_col,
            rng_m.reshape(H, W).astype(np.float32),
            np.rint(refl).astype(np.uint8).reshape(H, W),
            kind.reshape(H, W),
        )

    # ----- land ---------------------------------------------------------------------------------
    def _cast_land(self, o, d, t_pix, rng_m, refl, kind, rng):
        cfg, g, waves = self.config, self._grid, self.world.waves
        H, W = self.shape
        dh = np.hypot(d[:, 0], d[:, 1])
        down = d[:, 2] < 0
        sigma = waves.hs_m / 4.0
        a_bound = min(waves.max_elevation_m, 3.5 * sigma)
        depth_rate = np.maximum(-d[:, 2], 1e-9)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_water_max = np.where(down, (o[:, 2] + a_bound) / depth_rate, np.inf)
            t_water_min = np.where(down, np.maximum(o[:, 2] - a_bound, 0.0) / depth_rate, np.inf)
            t_flat = np.where(down, o[:, 2] / depth_rate, np.inf)
        # nothing returns from beyond the detection range of the brightest material (noise included)
        detect_t = cfg.max_range_m * np.sqrt(min(1.0, 1.45 * _REFLECTIVITY_LUT.max() / 80.0))
        if cfg.specular:  # mirror images: only a share returns, weakened by Fresnel
            mirror_t = detect_t * np.sqrt(_schlick(np.abs(d[:, 2])))
            marched = rng.random(len(d)) < cfg.specular_return_prob
            reach_t = np.where(down, np.minimum(t_flat, detect_t), detect_t)
            reach_t = np.where(down & marched, np.maximum(reach_t, mirror_t), reach_t)
        else:
            reach_t = np.minimum(t_water_max, detect_t)
        entry_h = g.column_entry_m(o.reshape(H, W, 3), d.reshape(H, W, 3), cfg.max_range_m).ravel()
        cand = np.nonzero(reach_t * dh >= entry_h)[0]
        if cand.size == 0:
            return
        t_start = entry_h[cand] / np.maximum(dh[cand], 1e-3)
        t_hit, surface = g.march(
            o[cand], d[cand], dh[cand], t_start, t_flat[cand], reach_t[cand], cfg.specular, self.world.surface_top_max_m
        )
        ok = np.isfinite(t_hit)
        idx, t_hit, surface = cand[ok], t_hit[ok], surface[ok]
        mirrored = cfg.specular & (t_hit > t_flat[idx])
        if not cfg.specular:  # waves may cover what the flat water would not: exact surface check
            z_hit = o[idx, 2] + t_hit * d[idx, 2]  # a downward ray above the highest crest at its hit
            check = np.nonzero((t_hit > t_water_min[idx]) & (z_hit < a_bound))[0]  # never crossed water
            if check.size:
                t_w = _water_hit_t(waves, o[idx[check]], d[idx[check]], t_pix[idx[check]])
                visible = np.ones(len(idx), bool)
                visible[check] = t_w >= t_hit[check]
                idx, t_hit, surface, mirrored = idx[visible], t_hit[visible], surface[visible], mirrored[visible]
        p = o[idx] + t_hit[:, None] * d[idx]
        mat = np.where(surface == CANOPY, VEGETATION, g.ground_material(p[:, :2]))
        r = _REFLECTIVITY_LUT[mat]
        depth = np.where(surface == CANOPY, rng.exponential(cfg.canopy_penetration_m + 1e-9, len(idx)), 0.0)
        rng_m[idx] = t_hit + depth
        refl[idx] = np.where(mirrored, r * _schlick(np.abs(d[idx, 2])), r)
        kind[idx] = np.where(mirrored, MIRROR, surface)
        # surf: white water where the ray meets the sea within surf_width of the waterline
        if cfg.surf_width_m > 0 and cfg.surf_return_prob > 0:
            sel = cand[(kind[cand] == NONE) & down[cand] & (t_flat[cand] < cfg.max_range_m)]
            sel = sel[rng.random(len(sel)) < cfg.surf_return_prob]
            pw = o[sel, :2] + t_flat[sel, None] * d[sel, :2]
            s_shore = g.shore_distance_m(pw)
            sel = sel[(s_shore > -cfg.surf_width_m) & (s_shore < 0.5)]  # on the water side of the waterline
            if sel.size:
                t_w = _water_hit_t(waves, o[sel], d[sel], t_pix[sel])
                rng_m[sel] = t_w - rng.exponential(0.1, len(sel))
                refl[sel] = FOAM_REFLECTIVITY_PCT * 1.5
                kind[sel] = SURF

    # ----- wake and crests ------------------------------------------------------------------------
    def _water_returns(self, o, d, t_pix, state, rng_m, refl, kind, rng):
        cfg, waves = self.config, self.world.waves
        free = (kind == NONE) & (d[:, 2] < 0)
        t_flat = np.where(free, o[:, 2] / np.maximum(-d[:, 2], 1e-9), np.inf)
        near = np.nonzero(
            free & (t_flat * np.hypot(d[:, 0], d[:, 1]) < max(cfg.crest_radius_m, cfg.wake_length_m + 3))
        )[0]
        if near.size == 0:
            return
        p0 = o[near] + t_flat[near, None] * d[near]
        # wake: in the vehicle frame of the column, behind the stern, two hull tracks spreading
        col = np.searchsorted(state.t_s, t_pix[near], side="right") - 1
        T = state.T_map_vehicle[col]
        p_v = np.einsum("nji,nj->ni", T[:, :3, :3], p0 - T[:, :3, 3])
        behind = -p_v[:, 0] - 0.5 * self.vessel.motion.hull_length_m
        half_width = 0.35 + 0.12 * np.maximum(behind, 0)
        in_track = np.minimum(np.abs(p_v[:, 1] - 0.6), np.abs(p_v[:, 1] + 0.6)) < half_width
        speed = np.linalg.norm(state.velocity_map_mps[col, :2], axis=1)
        p_wake = (
            cfg.wake_return_prob
            * np.clip(speed / 2.0, 0, 1)
            * np.exp(-np.maximum(behind, 0) / max(cfg.wake_length_m / 2, 1e-3))
        )
        wake = (behind > 0) & (behind < cfg.wake_length_m) & in_track & (rng.random(len(near)) < p_wake)
        crest = (
            ~wake
            & (rng.random(len(near)) < cfg.crest_return_prob)
            & (np.hypot(p_v[:, 0], p_v[:, 1]) < cfg.crest_radius_m)
        )
        sel = near[wake | crest]
        if sel.size == 0:
            return
        t_w = _water_hit_t(waves, o[sel], d[sel], t_pix[sel])
        eta = waves.eta_m(o[sel, :2] + t_w[:, None] * d[sel, :2], t_pix[sel])
        is_wake = wake[wake | crest]
        ok = is_wake | (eta > CREST_FRACTION_HS * waves.hs_m)
        j = sel[ok]
        rng_m[j] = t_w[ok] - rng.exponential(0.05, ok.sum())
        refl[j] = FOAM_REFLECTIVITY_PCT
        kind[j] = np.where(is_wake[ok], WAKE, CREST)


def _water_hit_t(waves, o, d, t_s, iterations: int = 3) -> np.ndarray:
    """Range where rays (going down) meet the wave surface: damped fixed point of z(t) = eta(xy(t))."""
    t_s = np.broadcast_to(np.asarray(t_s, dtype=float), (len(o),))
    return _wave_hit_kernel(
        np.ascontiguousarray(o),
        np.ascontiguousarray(d),
        np.ascontiguousarray(t_s - waves.t0_s),
        waves.amplitude_m,
        np.ascontiguousarray(waves.k_radpm[:, 0]),
        np.ascontiguousarray(waves.k_radpm[:, 1]),
        waves.omega_radps,
        waves.phase_rad,
        iterations,
    )


@numba.njit(cache=True, parallel=True)
def _wave_hit_kernel(o, d, t_rel, amp, kx, ky, omega, phase, iterations):  # pragma: no cover (compiled)
    out = np.empty(len(o))
    for n in numba.prange(len(o)):
        down = max(-d[n, 2], 1e-6)
        t = o[n, 2] / down
        for _ in range(iterations):
            x, y = o[n, 0] + t * d[n, 0], o[n, 1] + t * d[n, 1]
            eta = 0.0
            for k in range(len(amp)):
                eta += amp[k] * np.cos(kx[k] * x + ky[k] * y - omega[k] * t_rel[n] + phase[k])
            t = 0.5 * t + 0.5 * max((o[n, 2] - eta) / down, 0.0)
        out[n] = t
    return out


def _schlick(cos_incidence: np.ndarray, r0: float = 0.02) -> np.ndarray:
    return r0 + (1.0 - r0) * (1.0 - np.clip(cos_incidence, 0.0, 1.0)) ** 5


class _Grid:
    """Flat lookups on the world grid for the ray marcher."""

    def __init__(self, world: World):
        self.world = world
        res = world.resolution_m
        self.res, self.rows, self.cols = res, *world.shape
        self.x0, self.y1 = world.waterline_map.x0_m, world.waterline_map.y1_m
        top = np.fmax(world.ground_m, np.nan_to_num(world.canopy_top_m, nan=-np.inf))
        solid = (world.ground_m > 0) | np.isfinite(world.canopy_top_m)
        self.df = np.maximum(ndimage.distance_transform_edt(~solid) * res - 0.75 * res, 0.0).astype(np.float32).ravel()
        self.ground = world.ground_m.ravel()
        self.cb = np.nan_to_num(world.canopy_bottom_m, nan=np.inf).ravel()
        self.ct = np.nan_to_num(world.canopy_top_m, nan=-np.inf).ravel()
        block = max(1, int(round(BLOCK_M / res)))
        self.block_max = ndimage.maximum_filter(top, size=2 * block + 1, mode="nearest").astype(np.float32).ravel()
        self.gmat = world.ground_material.ravel()
        self.shore = world.shore_distance_m.ravel()

    def _rc(self, xy):
        c = (xy[:, 0] - self.x0) / self.res
        r = (self.y1 - xy[:, 1]) / self.res
        inside = (c >= 0) & (c < self.cols) & (r >= 0) & (r < self.rows)
        return r, c, inside

    def _flat(self, r, c):
        """Flat cell index; points outside the map get some valid index (callers check `inside`)."""
        return r.astype(np.int64) * self.cols + c.astype(np.int64)

    def clearance_m(self, xy):
        r, c, inside = self._rc(xy)
        return np.where(inside, self.df.take(self._flat(r, c), mode="clip"), 0.0)

    def ground_material(self, xy):
        r, c, _ = self._rc(xy)
        return self.gmat.take(self._flat(r, c), mode="clip")

    def shore_distance_m(self, xy):
        r, c, _ = self._rc(xy)
        return self.shore.take(self._flat(r, c), mode="clip")

    def column_entry_m(self, o, d, max_range_m: float, margin_m: float = 0.3) -> np.ndarray:
        """(H, W) horizontal distance each ray of a column can travel before any solid cell may be
        near: conservative 2-D sphere tracing of the column's mean direction, widened by the
        angular spread of its rays (inf where the column meets nothing within max_range_m)."""
        H = d.shape[0]
        rows = np.r_[0:4, H // 2 - 2 : H // 2 + 2, H - 4 : H]  # extreme elevations bound the spread
        dx, dy = d[rows, :, 0], d[rows, :, 1]
        dh = np.maximum(np.hypot(dx, dy), 1e-9)
        ux, uy = dx / dh, dy / dh
        cx, cy = ux.mean(axis=0), uy.mean(axis=0)
        norm = np.hypot(cx, cy)
        cx, cy = cx / norm, cy / norm
        u_c = np.stack([cx, cy], 1)
        spread = 1.05 * np.hypot(ux - cx, uy - cy).max(axis=0) + 2e-3
        o_c = o[rows, :, :2].mean(axis=0)
        margin = margin_m + np.hypot(*(o[rows, :, :2] - o_c).transpose(2, 0, 1)).max(axis=0)
        t = np.zeros(len(u_c))
        active = np.arange(len(u_c))
        entry = np.full(len(u_c), np.inf)
        for _ in range(60):
            if active.size == 0:
                break
            q = o_c[active] + t[active, None] * u_c[active]
            step = self.clearance_m(q) - t[active] * spread[active] - margin[active]
            stop = step < FINE_STEP_M
            entry[active[stop]] = t[active[stop]]
            t[active] += np.maximum(step, 0.0)
            active = active[~stop & (t[active] < max_range_m)]
        entry[active] = t[active]  # slow convergence: start there, conservatively
        return np.broadcast_to(entry, d.shape[:2])

    def march(self, o, d, dh, t_start, t_w, t_end, specular: bool, top_max_m: float, max_iterations: int = 400):
        """First hit range of each ray with terrain/canopy in [t_start, t_end] (inf if none) and its
        kind; beyond t_w (specular) the ray continues mirrored about the water plane z = 0."""
        n = len(o)
        t_hit = np.full(n, np.inf)
        surface = np.zeros(n, np.uint8)
        _march_rays(
            np.ascontiguousarray(o),
            np.ascontiguousarray(d),
            np.maximum(dh, 1e-3),
            t_start,
            t_w,
            t_end,
            bool(specular),
            float(top_max_m),
            self.df,
            self.ground,
            self.cb,
            self.ct,
            self.block_max,
            self.rows,
            self.cols,
            self.x0,
            self.y1,
            self.res,
            max_iterations,
            t_hit,
            surface,
        )
        return t_hit, surface


@numba.njit(cache=True, parallel=True)
def _march_rays(
    o,
    d,
    dh,
    t_start,
    t_w,
    t_end,
    specular,
    top_max,
    df,
    ground,
    cb,
    ct,
    block_max,
    rows,
    cols,
    x0,
    y1,
    res,
    max_iterations,
    t_hit,
    surface,
):  # pragma: no cover (compiled)
    """Per ray: sphere-trace the clearance field, step 8 m blocks while above their maximum height,
    0.5 m otherwise with a height test; bisect the first hit on bilinear ground."""
    for n in numba.prange(len(o)):
        t = t_start[n]
        for _ in range(max_iterations):
            z, dz, clear, above, hit, kind = _probe(
                o, d, n, t, t_w[n], specular, df, ground, cb, ct, block_max, rows, cols, x0, y1, res
            )
            if clear < 0.0:  # off the map
                break
            if hit:
                lo, hi = max(t - FINE_STEP_M / dh[n], t_start[n]), t
                for _ in range(6):
                    mid = 0.5 * (lo + hi)
                    h = _probe(o, d, n, mid, t_w[n], specular, df, ground, cb, ct, block_max, rows, cols, x0, y1, res)
                    if h[4]:
                        hi, kind = mid, h[5]
                    else:
                        lo = mid
                t_hit[n], surface[n] = hi, kind
                break
            step = clear if clear > 0.0 else (BLOCK_M if above else FINE_STEP_M)
            t += step / dh[n]
            if t > t_end[n] or (z > top_max and dz >= 0.0):
                break


@numba.njit(cache=True, inline="always")
def _probe(o, d, n, t, t_w, specular, df, ground, cb, ct, block_max, rows, cols, x0, y1, res):
    """(z, dz, clearance (-1 off the map), above block max, solid hit, kind) at range t of ray n."""
    px, py, z, dz = o[n, 0] + t * d[n, 0], o[n, 1] + t * d[n, 1], o[n, 2] + t * d[n, 2], d[n, 2]
    if specular and t > t_w:
        z, dz = -z, -dz
    c, r = (px - x0) / res, (y1 - py) / res
    if c < 0.0 or r < 0.0 or c >= cols or r >= rows:
        return z, dz, -1.0, False, False, 0
    i = int(r) * cols + int(c)
    clear = df[i]
    above = z > block_max[i]
    if clear > 0.0 or above:
        return z, dz, clear, above, False, 0
    rf, cf = min(max(r - 0.5, 0.0), rows - 1.001), min(max(c - 0.5, 0.0), cols - 1.001)
    r0, c0 = int(rf), int(cf)
    fr, fc = rf - r0, cf - c0
    j = r0 * cols + c0
    g = (
        ground[j] * (1 - fr) * (1 - fc)
        + ground[j + 1] * (1 - fr) * fc
        + ground[j + cols] * fr * (1 - fc)
        + ground[j + cols + 1] * fr * fc
    )
    if z <= g:
        return z, dz, clear, above, True, GROUND
    if cb[i] <= z <= ct[i]:
        return z, dz, clear, above, True, CANOPY
    return z, dz, clear, above, False, 0
