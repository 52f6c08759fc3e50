"""Synthetic OS1-128-like scans for the LiDAR tests: a ray caster over a flat sea with a wake patch and
vertical shore walls, with optional specular (mirror) returns off calm water."""

from __future__ import annotations

import numpy as np

from companion.frames import T_from_xyz_rpy, transform_points
from companion.types import LidarScan

BEAMS, COLUMNS, VFOV_DEG = 128, 1024, 45.0
T_VEHICLE_LIDAR = T_from_xyz_rpy(0.4, 0.0, 1.6, 0.0, 0.0, np.radians(3.0))


def beam_directions_lidar() -> np.ndarray:
    """(H,W,3) unit rays in the sensor frame; row 0 is the highest beam, column 0 looks forward."""
    el = np.radians(np.linspace(VFOV_DEG / 2, -VFOV_DEG / 2, BEAMS))[:, None]
    az = (2 * np.pi * np.arange(COLUMNS) / COLUMNS)[None, :]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)


def _wall_hits(o, u, walls):
    """Nearest range along rays (N,3) from o to vertical wall segments [(p0, p1, top_m)], inf if none."""
    best = np.full(len(u), np.inf)
    for p0, p1, top in walls:
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        d = p1 - p0
        # o_xy + t u_xy = p0 + s d
        A = np.stack([np.broadcast_to(u[:, 0], len(u)), np.broadcast_to(u[:, 1], len(u))], -1)
        det = A[:, 0] * (-d[1]) - A[:, 1] * (-d[0])
        rhs = p0 - o[..., :2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (rhs[..., 0] * (-d[1]) - rhs[..., 1] * (-d[0])) / det
            s = (A[:, 0] * rhs[..., 1] - A[:, 1] * rhs[..., 0]) / det
        z = o[..., 2] + t * u[:, 2]
        ok = (t > 0) & (s >= 0) & (s <= 1) & (z >= 0) & (z <= top)
        best = np.where(ok & (t < best), t, best)
    return best


def make_scan(
    roll_rad,
    pitch_rad,
    height_m,
    walls,
    x_m=0.0,
    y_m=0.0,
    yaw_rad=0.0,
    calm=False,
    wake_radius_m=12.0,
    noise_m=0.02,
    seed=0,
    t_s=0.0,
    T_vehicle_lidar=T_VEHICLE_LIDAR,
):
    """Scan of vehicle pose (x, y, height, roll, pitch, yaw) in the map ENU; water at z = 0.

    Water returns only in the wake (a V astern, within wake_radius_m); with calm=True rays that
    hit water elsewhere reflect specularly and may return from a wall (a mirror image below water)."""
    rng = np.random.default_rng(seed)
    T_map_lidar = T_from_xyz_rpy(x_m, y_m, height_m, roll_rad, pitch_rad, yaw_rad) @ T_vehicle_lidar
    dirs_l = beam_directions_lidar().reshape(-1, 3)
    u = dirs_l @ T_map_lidar[:3, :3].T
    o = T_map_lidar[:3, 3]
    t_wall = _wall_hits(o[None, :], u, walls)
    with np.errstate(divide="ignore"):
        t_water = np.where(u[:, 2] < 0, -o[2] / u[:, 2], np.inf)
    p_water = o + t_water[:, None] * u
    rng_m = np.where(t_wall < t_water, t_wall, 0.0)
    water_first = t_water < t_wall
    R_v = T_from_xyz_rpy(0, 0, 0, 0, 0, yaw_rad)[:3, :3]
    rel = (np.where(np.isfinite(p_water), p_water, 1e9) - np.array([x_m, y_m, 0.0])) @ R_v
    in_wake = water_first & (np.hypot(rel[:, 0], rel[:, 1]) < wake_radius_m) & (rel[:, 0] < -1.0)
    in_wake &= np.abs(rel[:, 1]) < 1.5 + 0.3 * np.abs(rel[:, 0])  # a V astern
    rng_m = np.where(in_wake, t_water, rng_m)
    if calm:
        u_m = u * np.array([1.0, 1.0, -1.0])
        t2 = _wall_hits(np.where(np.isfinite(p_water), p_water, 0.0), u_m, walls)
        mirror = water_first & ~in_wake & np.isfinite(t2)
        rng_m = np.where(mirror, t_water + t2, rng_m)
    rng_m = np.where(rng_m > 0, rng_m + rng.normal(0, noise_m, rng_m.shape), 0.0).astype(np.float32)
    xyz = (dirs_l * rng_m[:, None]).astype(np.float32)
    W = COLUMNS
    return LidarScan(
        t_s=t_s,
        t_source_ns=int(t_s * 1e9),
        range_m=rng_m.reshape(BEAMS, W),
        xyz_lidar_m=xyz.reshape(BEAMS, W, 3),
        column_t_s=t_s + np.arange(W) * 0.1 / W,
    )


def shore_walls_curved(radius_m=70.0, ripple_m=15.0, top_m=12.0, arc_deg=(-110, 110), segments=80):
    """An irregular bay around the origin (ENU): a wall at radius r(a) = radius + ripple sin(3a)."""
    a = np.radians(np.linspace(*arc_deg, segments + 1))
    r = radius_m + ripple_m * np.sin(3 * a)
    pts = r[:, None] * np.stack([np.cos(a), np.sin(a)], -1)
    return [(pts[i], pts[i + 1], top_m) for i in range(segments)]


def transform_walls(walls, T2):
    return [(transform_points(T2, np.asarray(p0)), transform_points(T2, np.asarray(p1)), top) for p0, p1, top in walls]


def raster_coastline_points(walls, cell_m=1.0):
    """Cell centres (M,2) a 1 m land raster would give on the walls' trace (the map's coastline)."""
    pts = []
    for p0, p1, _ in walls:
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        n = int(np.ceil(np.linalg.norm(p1 - p0) / (0.25 * cell_m))) + 1
        pts.append(p0 + np.linspace(0, 1, n)[:, None] * (p1 - p0))
    cells = np.unique(np.floor(np.concatenate(pts) / cell_m).astype(int), axis=0)
    return (cells + 0.5) * cell_m
