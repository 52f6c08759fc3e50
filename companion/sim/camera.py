"""Simulated cameras: pinhole + radtan (Kalibr) models rendering a World into images and labels.

Geometry first: every pixel owns its exact distorted ray (the inverse of the radtan model, solved
once per camera), rotated into the map frame with the ground-truth pose. Each ray is classified
against the world by a 2.5-D march: the layers of the World (ground, canopy slab [bottom, top]) are
sampled along a fan of horizontal azimuths through the camera (half-pixel spacing) at geometrically
growing distances, and a ray of slope s = dz/|dxy| hits the ground at the first sample where
(ground - h)/d >= s (a running maximum, binary search), refined linearly between samples. Water is
the sphere of mean sea level (z = 0 with Earth curvature), so the horizon lies exactly at the dip
angle arccos(R / (R + h)) below the horizontal (no refraction), see `horizon_dip_rad`.

Labels (0 water, 1 sky, 2 land, 3 background) come from the same ray hits as the colours.
Shading: sky gradient, sun and clouds; water with the normals of `world.waves` and ripples averaged
over each pixel's footprint (what they average away blurs the reflection), Fresnel reflection of the
sky (or, in calm mode, of the shore), sun glint and depth-limited breaking foam;
land albedo by material with texture noise, Lambert lighting and haze; exposure drift, vignetting
and sensor noise. Frames and units: map ENU, vehicle FLU, camera optical (x right, y down, z ahead).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Iterable

import cv2
import numpy as np
import yaml
from scipy import ndimage

from companion.frames import invert_T
from companion.sim.camera_model import (
    EARTH_RADIUS_M,
    Box,
    RenderStyle,
    SimCamera,
)
from companion.sim.camera_sky import HORIZON_BGR, clear_sky, clear_sky_spread, tilt_elevation
from companion.sim.world import WaveField

log = logging.getLogger(__name__)

WATER, SKY, LAND, BACKGROUND = 0, 1, 2, 3
# BGR albedo per World.material: 0 water, 1 sand, 2 rock, 3 vegetation, 4 cliff.
MATERIAL_BGR = np.array(
    [[0.35, 0.30, 0.20], [0.55, 0.72, 0.80], [0.38, 0.42, 0.45], [0.18, 0.42, 0.22], [0.30, 0.36, 0.45]],
    dtype=np.float32,
)
CANOPY_BGR = np.array([0.12, 0.34, 0.16], dtype=np.float32)
WATER_BGR = np.array([0.32, 0.24, 0.08], dtype=np.float32)
BACKGROUND_BGR = np.array([0.30, 0.30, 0.32], dtype=np.float32)
# a box pixel's footprint as a Gaussian: std = width / sqrt(12)
BOX_SIGMA = 1.0 / np.sqrt(12.0)
GLINT_LOBE_SQ = 1.0 / 1500.0  # [rad^2] the sun glint's angular variance on a resolved facet
# 5-node Gauss-Hermite rule for a standard normal (nodes, weights summing to 1): averages over the
# unresolved slopes (the reflected ray's elevation, the Fresnel factor)
NORMAL_NODES, NORMAL_WEIGHTS = np.polynomial.hermite_e.hermegauss(5)
NORMAL_WEIGHTS = NORMAL_WEIGHTS / NORMAL_WEIGHTS.sum()


# ----- world rasters ------------------------------------------------------------------------------


def _fractal_noise(rng: np.random.Generator, size: int, channels: int, beta: float = 1.8) -> np.ndarray:
    """Tileable 1/f^beta noise (size, size, channels) float32 in [0, 1]."""
    f = np.fft.fftfreq(size)
    radius = np.hypot(f[:, None], f[None, :])
    radius[0, 0] = 1.0
    amp = radius ** (-beta / 2.0 - 0.5)
    amp[0, 0] = 0.0
    out = np.empty((size, size, channels), np.float32)
    for c in range(channels):
        field = np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * amp).real
        out[..., c] = (field - field.min()) / (field.max() - field.min())
    return out


def _cycle(value: float, period: float) -> float:
    """value mod period in float64: time offsets (host seconds ~1e9) stay exact in float32 maths."""
    return float(np.mod(value, period))


def _remap(src: np.ndarray, col: np.ndarray, row: np.ndarray, border=cv2.BORDER_CONSTANT, value=0.0):
    """Bilinear samples of src at float (col, row) of any shape; returns shape + src channels.
    (cv2.remap wants 2-D maps under 32767 a side: the points are laid out 1024 a row, remainder apart.)"""
    shape, width, ch = col.shape, 1024, src.shape[2:]
    out = np.empty((col.size, *ch), src.dtype)
    c = np.ascontiguousarray(col, dtype=np.float32).ravel()
    r = np.ascontiguousarray(row, dtype=np.float32).ravel()
    split = c.size - c.size % width
    for sl, w in ((slice(0, split), width), (slice(split, c.size), 1)):
        if sl.stop > sl.start:
            dst = out[sl].reshape(-1, w, *ch)
            cv2.remap(
                src,
                c[sl].reshape(-1, w),
                r[sl].reshape(-1, w),
                cv2.INTER_LINEAR,
                dst=dst,
                borderMode=border,
                borderValue=value,
            )
    return out.reshape(*shape, *ch)


def _pixel_footprint_m(d_m, h_m: float, intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """What one pixel spans on the water at horizontal distance d_m [m]: along the view (a row,
    d^2 / (h fv)) and across it (a column, d / fu)."""
    fu, fv = intrinsics[:2]
    return d_m * d_m / (max(h_m, 0.1) * fv), d_m / fu


def _mean_fresnel(cos_i: np.ndarray, cos_i_std: np.ndarray) -> np.ndarray:
    """Schlick reflectance averaged over unresolved slopes: cos(incidence) ~ N(cos_i, cos_i_std^2)
    (a slope change ds along the view changes it by ds cos(grazing))."""
    q = 1.0 - np.clip(cos_i[None, :] + NORMAL_NODES[:, None] * cos_i_std[None, :], 0.02, 1.0)
    q2 = q * q
    return (NORMAL_WEIGHTS[:, None] * (0.02 + 0.98 * (q2 * q2 * q))).sum(axis=0)  # q^5 without pow


def _with_slope(dirs: np.ndarray, slope: np.ndarray) -> np.ndarray:
    """Unit rays with the azimuths of dirs (N, 3) and the slopes dz / |dxy| (N,)."""
    u = dirs[:, :2] / np.maximum(np.hypot(dirs[:, 0], dirs[:, 1]), 1e-9)[:, None]
    return (np.concatenate([u, slope[:, None]], axis=1) / np.sqrt(1.0 + slope**2)[:, None]).astype(dirs.dtype)


def _rows_supersampled(spec: SimCamera, k: int) -> SimCamera:
    """The camera with k rows of rays per pixel row, centred on the pixel's (row k // 2 on it)."""
    m = spec.model
    fu, fv, pu, pv = m.intrinsics
    model = m.model_copy(update=dict(height=m.height * k, intrinsics=(fu, fv * k, pu, k * pv + (k - 1) / 2)))
    return spec.model_copy(update=dict(model=model))


def _average_rows(shape, labels, range_m, colour):
    """Supersampled rows back to the pixel grid: colours averaged, labels and range of the middle row."""
    H, W = shape
    k = labels.size // (H * W)
    middle = lambda x: x.reshape(H, k, W)[:, k // 2].ravel()  # noqa: E731
    return middle(labels), middle(range_m), colour.reshape(H, k, W, 3).mean(axis=1).reshape(-1, 3)


def _from_nearest(hole: np.ndarray, *rasters: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each raster with its `hole` cells set to the value of the nearest cell outside the hole."""
    idx = ndimage.distance_transform_edt(hole, return_distances=False, return_indices=True)
    return tuple(r[idx[0], idx[1]] for r in rasters)


class _Terrain:
    """The World's layers as float32 rasters ready for bilinear sampling in map ENU metres."""

    def __init__(self, world):
        grid = world.map
        self.x0_m, self.y1_m, self.res_m = float(grid.x0_m), float(grid.y1_m), float(grid.resolution_m)
        ground = np.nan_to_num(np.asarray(world.ground_m, np.float32), nan=-10.0)
        bottom = np.asarray(world.canopy_bottom_m, np.float32)
        top = np.asarray(world.canopy_top_m, np.float32)
        has = np.isfinite(bottom) & np.isfinite(top) & (top > bottom)
        if has.any() and not has.all():  # fill holes with the nearest canopy so bilinear edges stay sane
            bottom, top = _from_nearest(~has, bottom, top)
        elif not has.any():
            bottom, top = np.full_like(ground, 1e4), np.full_like(ground, -1e4)
        self.ground = np.ascontiguousarray(ground)
        self.layers = np.ascontiguousarray(np.stack([ground, bottom, top, has.astype(np.float32)], axis=-1))
        self.border = (-10.0, 1e4, -1e4, 0.0)
        material = np.asarray(getattr(world, "ground_material", world.material))  # the ground, not its canopy
        under = ground <= 0.0
        if under.any() and not under.all():  # under water, the nearest land's: bilinear albedo of a
            # land pixel by the waterline would otherwise mix in the water material's blue
            (material,) = _from_nearest(under, material)
        albedo = MATERIAL_BGR[np.clip(material, 0, len(MATERIAL_BGR) - 1)]
        dz_drow, dz_dcol = np.gradient(ground, self.res_m)
        normal = np.stack([-dz_dcol, dz_drow, np.ones_like(ground)], axis=-1)  # rows run south
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        self.surface = np.ascontiguousarray(np.concatenate([albedo, normal], axis=-1), dtype=np.float32)

    def cell(self, x_m, y_m):
        return (x_m - self.x0_m) / self.res_m - 0.5, (self.y1_m - y_m) / self.res_m - 0.5

    def sample(self, src: np.ndarray, x_m, y_m, value=0.0, border=cv2.BORDER_CONSTANT) -> np.ndarray:
        col, row = self.cell(x_m, y_m)
        return _remap(src, col, row, border=border, value=value)


# ----- ray marching -------------------------------------------------------------------------------


@dataclass
class _Profiles:
    """Layers sampled along a fan of azimuths: heights (n_az, N) relative to the curved sea level."""

    d_m: np.ndarray  # (N,) sample distances
    solid_m: np.ndarray  # (n_az, N) ground, or canopy top where rays have gone past canopy_samples
    slope_max: np.ndarray  # (n_az, N) running max of (solid - h) / d
    from_canopy: np.ndarray  # (n_az, N) bool: solid_m there is canopy (trunks), not ground
    can_j: np.ndarray  # (n_az, K) indices of the first K canopy samples (N = none)
    can_lo: np.ndarray  # (n_az, K) slope of canopy bottom at them (+inf none)
    can_hi: np.ndarray  # (n_az, K) slope of canopy top


def _sample_distances(style: RenderStyle) -> np.ndarray:
    n = int(np.ceil(np.log(style.range_max_m / 0.5) / np.log1p(style.step_ratio))) + 1
    return (0.5 * (1.0 + style.step_ratio) ** np.arange(n)).astype(np.float64)


def _fan_layers(terrain: _Terrain, c_m, az_rad, d_m) -> np.ndarray:
    """(n_az, N, 4) ground, canopy bottom, canopy top, canopy occupancy along the fan from c."""
    x = c_m[0] + np.cos(az_rad)[:, None] * d_m[None, :]
    y = c_m[1] + np.sin(az_rad)[:, None] * d_m[None, :]
    return terrain.sample(terrain.layers, x, y, value=terrain.border)


def _profiles(lay: np.ndarray, h_m, d_m, style, above_water_only=False) -> _Profiles:
    """Slope profiles of fan layers for an eye at height h (the mirror eye: h < 0, above water only)."""
    d32 = d_m.astype(np.float32)
    drop = d32**2 / np.float32(2.0 * EARTH_RADIUS_M)
    ground, bottom, top = lay[..., 0] - drop, lay[..., 1] - drop, lay[..., 2] - drop
    if above_water_only:
        ground = np.where(lay[..., 0] > 0.0, ground, -1e3)
    occ = lay[..., 3] >= 0.5
    rank = np.cumsum(occ, axis=1)
    K = style.canopy_samples
    past = occ & (rank > K) & (lay[..., 0] > 0.0)  # trunks stand on land: solid from there on
    solid = np.where(past, np.maximum(ground, top), ground)
    h32 = np.float32(h_m)
    slope_max = np.maximum.accumulate((solid - h32) / d32, axis=1)
    rows, cols = np.nonzero(occ & (rank <= K))
    k = rank[rows, cols] - 1
    can_j = np.full((len(lay), K), len(d_m), np.int64)
    can_lo = np.full((len(lay), K), np.inf, np.float32)
    can_hi = np.full((len(lay), K), -np.inf, np.float32)
    can_j[rows, k] = cols
    can_lo[rows, k] = (bottom[rows, cols] - h32) / d32[cols]
    can_hi[rows, k] = (top[rows, cols] - h32) / d32[cols]
    return _Profiles(d_m, solid, slope_max, past & (top > ground), can_j, can_lo, can_hi)


def _first_hit(p: _Profiles, a: np.ndarray, s: np.ndarray, h_m: float, d_limit_m: np.ndarray):
    """Distance [m] to the first land hit of rays (bin a, slope s) from height h (inf: none, or
    beyond d_limit_m, e.g. where the ray meets the water) and whether it is canopy."""
    n = len(p.d_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        j_lim = np.ceil(np.log(np.maximum(d_limit_m, p.d_m[0]) / p.d_m[0]) / np.log(p.d_m[1] / p.d_m[0]))
    j_lim = np.clip(np.nan_to_num(j_lim, nan=n - 1, posinf=n - 1), 0, n - 1).astype(np.int64)
    d_hit, j_hit, canopy = _solid_hit(p, a, s, h_m, j_lim)
    _canopy_hit(p, a, s, np.minimum(j_lim, j_hit), d_hit, canopy)
    return d_hit.astype(np.float32), canopy


def _solid_hit(p: _Profiles, a, s, h_m, j_lim):
    """First crossing below the solid surface at or before sample j_lim: binary search on the running
    maximum of the slope, then linear refinement between samples. Returns (d_m, sample index, canopy)."""
    n = len(p.d_m)
    d_hit = np.full(s.shape, np.inf)
    j_hit = np.full(s.shape, n, np.int64)
    canopy = np.zeros(s.shape, bool)
    flat = p.slope_max.ravel()
    cand = np.nonzero(s <= flat[a * n + j_lim])[0]
    if cand.size == 0:
        return d_hit, j_hit, canopy
    ac, sc = a[cand] * n, s[cand]
    lo, hi = np.zeros(cand.size, np.int64), j_lim[cand]  # invariant: slope_max[hi] >= s
    for _ in range(int(np.ceil(np.log2(n))) + 1):
        mid = (lo + hi) >> 1
        up = flat[ac + mid] >= sc
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid + 1)
    j = hi
    jp = np.maximum(j - 1, 0)
    solid = p.solid_m.ravel()
    f1 = h_m + sc * p.d_m[j] - solid[ac + j]  # <= 0: ray at or below the surface
    f0 = h_m + sc * p.d_m[jp] - solid[ac + jp]  # > 0 before it
    t = np.where(j > 0, np.clip(f0 / np.maximum(f0 - f1, 1e-12), 0.0, 1.0), 0.0)
    d_hit[cand] = p.d_m[jp] + t * (p.d_m[j] - p.d_m[jp])
    j_hit[cand] = j
    canopy[cand] = p.from_canopy.ravel()[ac + j]
    return d_hit, j_hit, canopy


def _canopy_hit(p: _Profiles, a, s, j_before, d_hit, canopy) -> None:
    """Rays that enter the canopy slab at a sample before j_before: updates d_hit, canopy in place."""
    K = p.can_j.shape[1]
    lo_min, hi_max = p.can_lo.min(axis=1), p.can_hi.max(axis=1)
    rem = np.nonzero((p.can_j[a, 0] < j_before) & (s >= lo_min[a]) & (s <= hi_max[a]))[0]
    for k in range(K):
        if rem.size == 0:
            break
        ar, sr = a[rem], s[rem]
        jk = p.can_j[ar, k]
        valid = jk < j_before[rem]
        inside = valid & (p.can_lo[ar, k] <= sr) & (sr <= p.can_hi[ar, k])
        hit = rem[inside]
        d_hit[hit] = p.d_m[jk[inside]]
        canopy[hit] = True
        rem = rem[valid & ~inside]


def _water_distance(s: np.ndarray, h_m: float) -> np.ndarray:
    """Distance [m] at which rays of slope s from height h meet the sea sphere (inf: above horizon)."""
    k = 2.0 * h_m / EARTH_RADIUS_M
    disc = s * s - k
    with np.errstate(invalid="ignore", divide="ignore"):
        d = 2.0 * h_m / (-s + np.sqrt(disc))
    return np.where((s < 0) & (disc >= 0), d, np.inf)


def _box_hit(o: np.ndarray, dirs: np.ndarray, box: Box) -> np.ndarray:
    """Rays (o + t dirs, t > 0) that hit an axis-aligned box (slab test)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(box.min_m) - o) / dirs
        t2 = (np.asarray(box.max_m) - o) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return t_far >= np.maximum(t_near, 0.0)


@dataclass
class RenderedFrame:
    """One camera image: BGR uint8 (H, W, 3), labels uint8 (H, W) and the hit range [m] (inf: sky)."""

    camera: str
    t_s: float
    frame_index: int
    image_bgr: np.ndarray
    labels: np.ndarray
    range_m: np.ndarray


@dataclass
class _Rays:
    dirs: np.ndarray  # (P, 3) unit, map frame
    s: np.ndarray  # dz / |dxy|
    inv_rho: np.ndarray  # 1 / |dxy|: range along the ray per metre of horizontal distance

    def ground_xy(self, c_m: np.ndarray, idx: np.ndarray, d_m: np.ndarray):
        """Map x, y [m] at horizontal distance d_m from c along the rays idx."""
        k = d_m * self.inv_rho[idx]
        return c_m[0] + k * self.dirs[idx, 0], c_m[1] + k * self.dirs[idx, 1]


class _Camera:
    """Per-camera constants: rays, own-boat mask, vignetting, exposure phases."""

    def __init__(self, spec: SimCamera, rng: np.random.Generator):
        self.spec = spec
        self.T_vehicle_cam = spec.T_vehicle_cam()
        self.rays_cam = spec.model.pixel_rays().reshape(-1, 3).astype(np.float32)
        self.rays_cam_t = np.ascontiguousarray(self.rays_cam.T)  # (3, P) for a fast rotation
        self.shape = (spec.model.height, spec.model.width)
        self.az_step = 0.5 / max(spec.model.intrinsics[0], 1.0)
        index = np.arange(self.rays_cam.shape[0]).reshape(self.shape)
        # 2x2 lattice for the calm-water mirror: each pixel's representative, and the representatives
        self.mirror_rep = index[::2, ::2].repeat(2, 0).repeat(2, 1)[: self.shape[0], : self.shape[1]].ravel()
        self.is_mirror_rep = self.mirror_rep == index.ravel()
        rays_vehicle = self.rays_cam @ self.T_vehicle_cam[:3, :3].T
        o = self.T_vehicle_cam[:3, 3]
        self.own_boat = np.zeros(len(self.rays_cam), bool)
        for box in spec.own_boat:
            self.own_boat |= _box_hit(o, rays_vehicle, box)
        self.vignette = (0.55 + 0.45 * self.rays_cam[:, 2] ** 4).astype(np.float32)
        self.phases = rng.uniform(0, 2 * np.pi, 3)
        self.noise_bank = rng.standard_normal(2 * self.rays_cam.size).astype(np.float32)


class CameraRig:
    """Renders a set of SimCameras from a World; deterministic for a seed.

    `render(t_s, T_map_vehicle)` returns one RenderedFrame per camera. The frame index (used to seed the
    sensor noise) defaults to round(t_s * fps).
    """

    def __init__(self, world, cameras: Iterable[SimCamera], style: RenderStyle | None = None, seed: int = 0):
        self.world = world
        self.style = style or RenderStyle()
        self.seed = int(seed)
        self.counters: Counter = Counter()  # bad_pose: frames rendered black for a non-finite pose
        rng = np.random.default_rng([self.seed, 0x51CA])  # textures first: the same for any camera set
        self.noise = _fractal_noise(rng, 512, 4)
        self.detail = _fractal_noise(rng, 256, 4, beta=0.9)
        self.cameras = [_Camera(spec, rng) for spec in cameras]
        k = self.style.supersample_rows
        fine_rng = np.random.default_rng([self.seed, 0xF1])
        self.fine = [_Camera(_rows_supersampled(spec, k), fine_rng) if k > 1 else None for spec in cameras]
        self.terrain = _Terrain(world)
        self.ripples = WaveField.ripples(
            self.style.ripple_slope, np.random.default_rng([self.seed, 0x219]), t0_s=world.waves.t0_s
        )
        self.d_m = _sample_distances(self.style)
        az, el = np.radians([self.style.sun_azimuth_enu_deg, self.style.sun_elevation_deg])
        self.sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)
        hs = getattr(getattr(world, "waves", None), "hs_m", None)
        self.hs_m = float(hs) if hs is not None else self.style.significant_wave_height_m

    # -- public API --------------------------------------------------------------------------------

    def render(self, t_s: float, T_map_vehicle: np.ndarray, frame_index: int | None = None) -> list[RenderedFrame]:
        return [self.render_camera(i, t_s, T_map_vehicle, frame_index) for i in range(len(self.cameras))]

    def render_camera(
        self, index: int, t_s: float, T_map_vehicle: np.ndarray, frame_index: int | None = None
    ) -> RenderedFrame:
        cam = self.cameras[index]
        if frame_index is None:
            frame_index = int(round(t_s * cam.spec.fps))
        if not np.isfinite(np.asarray(T_map_vehicle, float)).all():
            self.counters["bad_pose"] += 1
            log.warning("camera %s: non-finite pose at t=%.3f s; writing a black frame", cam.spec.name, t_s)
            return RenderedFrame(
                cam.spec.name,
                float(t_s),
                frame_index,
                np.zeros((*cam.shape, 3), np.uint8),
                np.full(cam.shape, BACKGROUND, np.uint8),
                np.full(cam.shape, np.nan, np.float32),
            )
        T_map_cam = np.asarray(T_map_vehicle, float) @ cam.T_vehicle_cam
        fine = self.fine[index]
        labels, range_m, colour = self._trace_and_shade(fine or cam, T_map_cam, t_s)
        if fine is not None:
            labels, range_m, colour = _average_rows(cam.shape, labels, range_m, colour)
        rng = np.random.default_rng([self.seed, index, frame_index])
        gain = self._exposure_gain(cam, t_s)
        img = colour * (255.0 * gain) * cam.vignette[:, None]
        offset = int(rng.integers(0, cam.rays_cam.size))
        img += cam.noise_bank[offset : offset + img.size].reshape(img.shape) * np.float32(self.style.noise_dn)
        image = np.clip(img, 0, 255).astype(np.uint8).reshape(*cam.shape, 3)
        return RenderedFrame(
            cam.spec.name, float(t_s), frame_index, image, labels.reshape(cam.shape), range_m.reshape(cam.shape)
        )

    def below_horizon(self, index: int, T_map_vehicle: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels whose ray meets the sea sphere (below the dip horizon), land ignored."""
        cam = self.cameras[index]
        T_map_cam = np.asarray(T_map_vehicle, float) @ cam.T_vehicle_cam
        rays = self._rays(cam, T_map_cam[:3, :3])
        return np.isfinite(_water_distance(rays.s, max(float(T_map_cam[2, 3]), 0.05))).reshape(cam.shape)

    def write_camchain(self, path: str | Path, T_vehicle_imu: np.ndarray) -> None:
        """Kalibr camchain.yaml: intrinsics, radtan distortion and T_cam_imu per camera."""
        chain = {}
        for i, cam in enumerate(self.cameras):
            m = cam.spec.model
            T_cam_imu = invert_T(cam.T_vehicle_cam) @ np.asarray(T_vehicle_imu, float)
            chain[f"cam{i}"] = {
                "camera_model": "pinhole",
                "intrinsics": [float(v) for v in m.intrinsics],
                "distortion_model": "radtan",
                "distortion_coeffs": [float(v) for v in m.distortion_coeffs],
                "resolution": [m.width, m.height],
                "T_cam_imu": [[float(v) for v in row] for row in T_cam_imu],
                "timeshift_cam_imu": 0.0,
                "rostopic": f"/{cam.spec.name}/image_raw",
                "cam_overlaps": [],
            }
        Path(path).write_text(yaml.safe_dump(chain, sort_keys=False, default_flow_style=None))

    # -- geometry ----------------------------------------------------------------------------------

    def _rays(self, cam: _Camera, R_map_cam: np.ndarray) -> _Rays:
        dirs = (R_map_cam.astype(np.float32) @ cam.rays_cam_t).T
        rho = np.maximum(np.hypot(dirs[:, 0], dirs[:, 1]), np.float32(1e-9))
        inv_rho = 1.0 / rho
        return _Rays(dirs, np.clip(dirs[:, 2] * inv_rho, -1e4, 1e4), inv_rho)

    def _fan(self, cam: _Camera, rays: _Rays, R_map_cam: np.ndarray):
        """Azimuth bins (half a pixel apart) covering the rays, and each ray's bin."""
        az0 = np.arctan2(R_map_cam[1, 2], R_map_cam[0, 2])
        c0, s0 = np.float32(np.cos(az0)), np.float32(np.sin(az0))
        x, y = rays.dirs[:, 0], rays.dirs[:, 1]
        rel = np.arctan2(c0 * y - s0 * x, c0 * x + s0 * y)  # azimuth from the optical axis'
        lo = rel.min()
        a = np.rint((rel - lo) / cam.az_step).astype(np.int64)
        return az0 + lo + np.arange(a.max() + 1) * cam.az_step, a

    def _trace_and_shade(self, cam: _Camera, T_map_cam: np.ndarray, t_s: float):
        c = T_map_cam[:3, 3]
        h = max(float(c[2]), 0.05)
        rays = self._rays(cam, T_map_cam[:3, :3])
        bins, a = self._fan(cam, rays, T_map_cam[:3, :3])
        lay = _fan_layers(self.terrain, c, bins, self.d_m)
        prof = _profiles(lay, h, self.d_m, self.style)
        d_water = _water_distance(rays.s, h)
        d_land, canopy = _first_hit(prof, a, rays.s, h, d_water)
        water = np.isfinite(d_water)
        land = d_land < d_water
        water &= ~land
        labels = np.where(water, np.uint8(WATER), np.where(land, np.uint8(LAND), np.uint8(SKY)))
        labels[cam.own_boat] = BACKGROUND
        range_m = np.where(land, d_land, d_water) * rays.inv_rho  # along the ray
        range_m[cam.own_boat] = np.nan
        c = c.astype(np.float32)
        colour = np.empty((len(rays.s), 3), np.float32)
        sky = np.nonzero(labels == SKY)[0]
        colour[sky] = self._sky(rays.dirs[sky], c, t_s)
        colour[np.nonzero(land)[0]] = self._land(c, rays, land, d_land, canopy, h)
        if water.any():
            colour[np.nonzero(water)[0]] = self._water(cam, c, h, rays, water, d_water, t_s, lay, a)
        colour[cam.own_boat] = BACKGROUND_BGR
        return labels, range_m.astype(np.float32), colour

    # -- shading -----------------------------------------------------------------------------------

    def _tex(self, u, v, src=None) -> np.ndarray:
        src = self.noise if src is None else src
        size = np.float32(src.shape[0])
        return _remap(src, np.mod(u, size), np.mod(v, size), border=cv2.BORDER_WRAP)

    def _sky(self, dirs: np.ndarray, c: np.ndarray, t_s: float) -> np.ndarray:
        """Gradient from a pale horizon to a blue zenith, sun disc and halo, clouds on a 1 km deck
        drifting at 5 m/s."""
        col = clear_sky(dirs, self.sun)
        if self.style.cloud_cover > 0:
            up = np.maximum(dirs[:, 2], np.float32(0.02))
            reach = (np.float32(1000.0) - c[2]) / up
            n = self._tex(
                (c[0] + dirs[:, 0] * reach) / 6 + _cycle(4.0 * t_s / 6, 512),
                (c[1] + dirs[:, 1] * reach) / 6 + _cycle(3.0 * t_s / 6, 512),
            )
            density = np.clip((n[:, 0] - (0.9 - 0.75 * self.style.cloud_cover)) * 5, 0, 1)
            density *= np.sqrt(np.clip((dirs[:, 2] - 0.01) * 20, 0, 1))
            cloud = np.float32(0.78) + np.float32(0.25) * n[:, 1:2]
            col += (cloud - col) * density[:, None]
        return col

    def _haze(self, col: np.ndarray, dist_m: np.ndarray) -> np.ndarray:
        k = (1.0 - np.exp(dist_m.astype(np.float32) * np.float32(-1.0 / self.style.visibility_m)))[:, None]
        return col + (HORIZON_BGR - col) * k

    def _land(self, c, rays: _Rays, mask, d_land, canopy, h) -> np.ndarray:
        """Material albedo x texture x Lambert, canopy dark green with leaf noise, then haze."""
        idx = np.nonzero(mask)[0]
        if idx.size == 0:
            return np.zeros((0, 3), np.float32)
        d = d_land[idx].astype(np.float32)
        x, y = rays.ground_xy(c, idx, d)
        z = np.float32(h) + rays.s[idx] * d
        surface = self.terrain.sample(self.terrain.surface, x, y, border=cv2.BORDER_REPLICATE)
        albedo, normal = surface[:, :3], surface[:, 3:]
        n = self._tex(x / 0.35 + z / 0.5, y / 0.35 - z / 0.5)
        fine = self._tex(x / 0.05 + z / 0.07, y / 0.05 - z / 0.07, self.detail)
        n = 0.5 * n + 0.5 * fine
        coarse = 0.8 + 0.4 * self._tex(x / 4, y / 4)[:, 1:2]
        is_can = canopy[idx]
        albedo = np.where(is_can[:, None], CANOPY_BGR * (0.55 + 0.9 * n[:, 2:3]), albedo * (0.7 + 0.6 * n[:, 0:1]))
        lambert = np.where(is_can, 0.35 + 0.65 * n[:, 3], np.clip(normal @ self.sun, 0, 1))
        col = albedo * coarse * (0.45 + 0.75 * lambert[:, None])
        return self._haze(col, d)

    def _wave_slopes(self, cam: _Camera, c, h, rays: _Rays, idx, d_m, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Water slopes (N, 2) d(eta)/dx, d(eta)/dy that the pixels idx see, and (N,) the mean-square
        slope along the view that their footprint averages away: the world's waves and the ripples,
        each averaged over the pixel's footprint on the water (d^2 / (h fv) along the view, d / fu
        across it, as Gaussians of the same variance), so waves shorter than a pixel blur the
        reflection instead of being point-sampled into aliased blotches."""
        d = d_m.astype(np.float64)
        p = np.stack(rays.ground_xy(c.astype(np.float64), idx, d), axis=1)
        along = rays.dirs[idx, :2].astype(np.float64) * rays.inv_rho[idx, None]
        row_m, col_m = _pixel_footprint_m(d, h, cam.spec.model.intrinsics)
        slope, lost_sq = 0.0, 0.0
        for waves in (self.world.waves, self.ripples):
            s, lost = waves.footprint_gradient(p, t_s, along, BOX_SIGMA * row_m, BOX_SIGMA * col_m)
            slope, lost_sq = slope + s, lost_sq + lost
        return slope.astype(np.float32), lost_sq.astype(np.float32)

    def _water(self, cam, c, h, rays: _Rays, mask, d_water, t_s, lay, a) -> np.ndarray:
        """Fresnel mix of the water body and the reflected sky (or shore), both averaged over the
        slopes the pixel does not resolve; glint, foam, haze."""
        idx = np.nonzero(mask)[0]
        d = np.minimum(d_water[idx], self.style.range_max_m).astype(np.float32)
        xy = np.stack(rays.ground_xy(c, idx, d), axis=1)
        slopes, lost_sq = self._wave_slopes(cam, c, h, rays, idx, d, t_s)
        nz = 1.0 / np.sqrt(1.0 + slopes[:, 0] ** 2 + slopes[:, 1] ** 2)  # unit normal (-sx, -sy, 1) nz
        nx, ny = -slopes[:, 0] * nz, -slopes[:, 1] * nz
        v = rays.dirs[idx]
        cos_i = -(v[:, 0] * nx + v[:, 1] * ny + v[:, 2] * nz)
        fresnel = _mean_fresnel(cos_i, np.sqrt(lost_sq) / rays.inv_rho[idx])[:, None]
        two_cos = 2.0 * cos_i  # mirror reflection: a unit vector again
        refl = np.stack([v[:, 0] + two_cos * nx, v[:, 1] + two_cos * ny, np.abs(v[:, 2] + two_cos * nz)], 1)
        spread_sq = 4.0 * lost_sq  # variance of the reflected ray's elevation [rad^2]
        mirror = self._reflection(cam, c, h, idx, v, refl, d, lay, a[idx], t_s, np.sqrt(spread_sq))
        depth = -self.terrain.sample(self.terrain.ground, xy[:, 0], xy[:, 1], value=-10.0)
        shallow = np.exp(np.clip(depth, 0, None) / -2.5)[:, None]
        body = WATER_BGR * (0.7 + 0.3 * self.sun[2]) * (1 - 0.6 * shallow)
        body += (0.36 * shallow) * MATERIAL_BGR[1]  # sand shows through shallow water
        col = body + (mirror - body) * fresnel
        col += self._glint(refl, spread_sq)
        if self.style.breaking_waves and self.hs_m > 0:
            col = self._foam(col, xy, depth, t_s)
        return self._haze(col, d)

    def _reflection(self, cam, c, h, idx, v, refl, d_water, lay, a, t_s, spread_rad) -> np.ndarray:
        """What the reflected rays see (sky, or in calm mode the shore), averaged over their
        elevation spread (std spread_rad; Gauss-Hermite nodes, each ray traced again)."""
        if not self.style.calm_mirror:  # the clear sky: one fused kernel
            return clear_sky_spread(refl, spread_rad, self.sun, NORMAL_NODES, NORMAL_WEIGHTS)
        shore = self._shore_tracer(cam, h, idx, v, d_water, lay, a)
        out = np.zeros_like(refl)
        for x, w in zip(NORMAL_NODES, NORMAL_WEIGHTS):
            r = tilt_elevation(refl, x * spread_rad)
            out += np.float32(w) * shore(c, r, self._sky(r, c, t_s))
        return out

    def _shore_tracer(self, cam, h, idx, v, d_water, lay, a):
        """Calm water: a function (c, reflected rays, their sky colour) -> colour with the shore where
        the rays meet it. Rays are traced from the mirror camera (height -h) on every other pixel
        and row (spread 2x2), which is exact for the flat mirror ray; a tilted ray is traced as the
        mirror-camera ray that meets the bank behind the flat one at the same height as the ray
        leaving the pixel's own water point does (the bank is nearer to that point than to the
        mirror camera: the reflection just below a waterline stays the bank's foot)."""
        prof = _profiles(lay[::2], -h, self.d_m, self.style, above_water_only=True)
        on_water = np.zeros(cam.rays_cam.shape[0], bool)
        on_water[idx] = True
        own = cam.is_mirror_rep[idx] | ~on_water[cam.mirror_rep[idx]]  # these trace, the rest copy
        sel = np.nonzero(own)[0]
        pos = np.full(cam.rays_cam.shape[0], -1, np.int64)
        pos[idx[sel]] = np.arange(sel.size)
        source = pos[np.where(own, idx, cam.mirror_rep[idx])]  # row of sel whose trace a pixel takes (a
        # representative of a water pixel that copies is water and traces)
        bin_sel, d_sel = a[sel] // 2, d_water[sel]

        def trace(r):
            inv_rho = 1.0 / np.maximum(np.hypot(r[:, 0], r[:, 1]), np.float32(1e-9))
            rays = _Rays(r, r[:, 2] * inv_rho, inv_rho)
            d_hit, canopy = _first_hit(prof, bin_sel, rays.s, -h, np.full(sel.shape, np.inf))
            d_hit = np.where(np.isfinite(d_hit) & (d_hit > d_sel * 0.999), d_hit, np.inf)
            return rays, d_hit, canopy

        bank_m = trace((v[sel] * np.float32([1, 1, -1])).astype(np.float32))[1]  # the flat mirror ray's

        def shade(c, refl, sky_col):
            r = refl[sel]
            s_own = r[:, 2] / np.maximum(np.hypot(r[:, 0], r[:, 1]), np.float32(1e-9))
            with np.errstate(invalid="ignore"):
                s_eye = np.where(np.isfinite(bank_m), (s_own * (bank_m - d_sel) + h) / bank_m, s_own)
            rays, d_hit, canopy = trace(_with_slope(r, s_eye))
            hit = np.isfinite(d_hit)
            if not hit.any():
                return sky_col
            colour = np.zeros((sel.size, 3), np.float32)
            colour[hit] = self._land(c, rays, hit, d_hit, canopy, -h)
            got = hit[source]
            sky_col[got] = colour[source[got]]
            return sky_col

        return shade

    def _glint(self, refl: np.ndarray, spread_sq: np.ndarray) -> np.ndarray:
        """Sun glint: a lobe of about 1.5 deg std around the sun, widened in elevation by the
        unresolved slopes' spread of the reflected ray, its energy kept."""
        el_sq = (np.arcsin(np.clip(refl[:, 2], -1, 1)) - np.arcsin(self.sun[2])) ** 2
        off_sq = 2.0 * np.maximum(1.0 - refl @ self.sun, 0.0)  # angle^2 to the sun
        wide_sq = GLINT_LOBE_SQ + spread_sq
        expo = -0.5 * (np.maximum(off_sq - el_sq, 0.0) / GLINT_LOBE_SQ + el_sq / wide_sq)
        out = np.zeros_like(refl)
        hot = np.nonzero(expo > -12)[0]
        out[hot] = (1.6 * np.sqrt(GLINT_LOBE_SQ / wide_sq[hot]) * np.exp(expo[hot]))[:, None]
        return out

    def _foam(self, col, xy, depth, t_s) -> np.ndarray:
        """Depth-limited breakers where depth < Hs: narrow white bands along the isobaths moving
        shoreward (8 s period), broken up by streaky texture, plus residual foam behind them."""
        zone = np.clip(1.0 - depth / self.hs_m, 0, 1) * (depth > -0.05)
        idx = np.nonzero(zone > 0)[0]
        if idx.size:
            phase = (2 * np.pi) * (depth[idx] / (0.8 * self.hs_m) + _cycle(t_s / 8.0, 1.0))
            crest = (0.5 + 0.5 * np.sin(phase)) ** 3
            n = self._tex(xy[idx, 0] / 0.04, xy[idx, 1] / 0.12, self.detail)[:, 2]
            foam = np.clip(zone[idx] ** 0.7 * (1.6 * crest + 0.25) * (0.4 + 1.2 * n) - 0.25, 0, 1)
            col[idx] += (np.float32(0.95) - col[idx]) * foam[:, None].astype(np.float32)
        return col

    def _exposure_gain(self, cam: _Camera, t_s: float) -> float:
        p = cam.phases
        wobble = 0.6 * np.sin(2 * np.pi * t_s / 23.0 + p[0]) + 0.4 * np.sin(2 * np.pi * t_s / 7.1 + p[1])
        return float(np.exp(self.style.exposure_variation * wobble))


# ----- recording ----------------------------------------------------------------------------------


def frame_times_s(t0_s: float, duration_s: float, fps: float) -> np.ndarray:
    """Frame timestamps of a camera running at fps from t0 for duration (t0 included, end excluded)."""
    return t0_s + np.arange(int(np.floor(duration_s * fps + 1e-9))) / fps


def record_cameras(
    rig: CameraRig,
    T_map_vehicle_at: Callable[[float], np.ndarray],
    t0_s: float,
    duration_s: float,
    out_dir: str | Path,
    T_vehicle_imu: np.ndarray,
    *,
    video: str = "mp4",
    label_every: int = 1,
    progress: Callable[[int], None] | None = None,
) -> list[dict]:
    """Render every camera of the rig over [t0, t0 + duration) into out_dir.

    Frame k of a camera is exposed (global shutter, no motion blur) at t = t0 + k / fps, on the time
    base of T_map_vehicle_at(t) and world.waves (the recording's host time). Writes camchain.yaml and
    per camera camN.mp4 (mp4v; video='png' writes lossless camN/NNNNNN.png, entry file 'camN/%06d.png',
    which cv2.VideoCapture opens as well), camN_labels/NNNNNN.png
    (frames k with k % label_every == 0; NNNNNN = k) and camN_times.txt (t of each frame, in order).
    Returns the recording.yaml camera stream entries.
    """
    if video not in ("mp4", "png"):
        raise ValueError(f"video must be 'mp4' or 'png', got {video!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig.write_camchain(out / "camchain.yaml", T_vehicle_imu)
    entries = []
    for i, cam in enumerate(rig.cameras):
        name, (H, W) = cam.spec.name, cam.shape
        times = frame_times_s(t0_s, duration_s, cam.spec.fps)
        labels_dir = out / f"{name}_labels"
        labels_dir.mkdir(exist_ok=True)
        file = f"{name}.mp4" if video == "mp4" else f"{name}/%06d.png"  # both open with cv2.VideoCapture
        if video == "mp4":
            writer = cv2.VideoWriter(str(out / file), cv2.VideoWriter_fourcc(*"mp4v"), cam.spec.fps, (W, H))
        else:
            (out / name).mkdir(exist_ok=True)
        for k, t in enumerate(times):
            frame = rig.render_camera(i, float(t), T_map_vehicle_at(float(t)), frame_index=k)
            if video == "mp4":
                writer.write(frame.image_bgr)
            else:
                cv2.imwrite(str(out / (file % k)), frame.image_bgr)
            if k % label_every == 0:
                cv2.imwrite(str(labels_dir / f"{k:06d}.png"), frame.labels)
            if progress:
                progress(1)
        if video == "mp4":
            writer.release()
        (out / f"{name}_times.txt").write_text("".join(f"{t:.6f}\n" for t in times))
        entries.append(
            {
                "name": name,
                "file": file,
                "camchain": "camchain.yaml",
                "camchain_key": f"cam{i}",
                "labels_dir": labels_dir.name,
                "times": f"{name}_times.txt",
                "label_every": label_every,
                "T_vehicle_sensor": [[float(v) for v in row] for row in cam.T_vehicle_cam],
            }
        )
    return entries
