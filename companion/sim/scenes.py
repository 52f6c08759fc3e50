"""Procedural coastlines for the presets (true waterline as shapely land polygons in map ENU) and
a nominal route along them; or a real coastline file.

- coast: an exposed shore with headlands and curves, land to the north (makalii).
- bay: a sheltered, gently curved shore on one side, open water on the other (kaneohe).
- river: a meandering channel 20-40 m wide with banks on both sides (anahulu).
- straight: a long, nearly straight shore, land to the north (smooth-shore, seawall): nothing along
  it for the odometry or the registration to hold on to.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio.features
import shapely
import shapely.geometry
from rasterio.transform import from_origin

from companion.coastline_map import CoastlineMap
from companion.frames import GeodeticOrigin
from companion.sim.config import SimConfig

MARGIN_M = 320.0  # map beyond the route: LiDAR range plus stand-off


@dataclass(frozen=True)
class Scene:
    waterline_map: CoastlineMap
    nominal_route_xy_m: np.ndarray  # (M, 2) polyline roughly parallel to the shore, start first
    map_ref: str  # 'builtin:<preset>' or the file path


def get_scene(config: SimConfig) -> Scene:
    origin = GeodeticOrigin(config.origin.lat_deg, config.origin.lon_deg, config.origin.alt_m)
    rng = np.random.default_rng([config.seed, 0x5CE7])
    if config.map.kind == "file":
        return _file_scene(config, origin)
    make = {"coast": _coast, "bay": _bay, "river": _river, "straight": _straight}[config.map.kind]
    length_m = min(config.route.length_m, config.route.speed_mps * config.duration_s) * 1.1 + 300.0
    land, route = make(length_m, rng)
    route = _trim_length(route, length_m)
    xmin, ymin = route.min(axis=0) - MARGIN_M
    xmax, ymax = route.max(axis=0) + MARGIN_M
    bounds = tuple(float(v) for v in (np.floor(xmin), np.floor(ymin), np.ceil(xmax), np.ceil(ymax)))
    land = land.intersection(shapely.box(*bounds))
    cmap = CoastlineMap.from_polygons(land, bounds, config.map.resolution_m, origin)
    return Scene(cmap, route, f"builtin:{config.preset}")


def _sines(x: np.ndarray, rng, wavelengths_m, amplitudes_m) -> np.ndarray:
    return sum(
        a * np.sin(2 * np.pi * x / lam + rng.uniform(0, 2 * np.pi)) for lam, a in zip(wavelengths_m, amplitudes_m)
    )


def _shore_and_offset(x, f, mean_offset_m):
    """Land north of y = f(x) and the seaward polyline at a distance (offset curve, loops removed)."""
    shore = shapely.LineString(np.stack([x, f], 1))
    top = f.max() + 2 * MARGIN_M + 1000
    land = shapely.Polygon(np.concatenate([np.stack([x, f], 1), [[x[-1], top], [x[0], top]]]))
    offset = shore.offset_curve(-mean_offset_m)
    if offset.geom_type != "LineString":
        offset = max(offset.geoms, key=lambda g: g.length)
    xy = np.asarray(offset.coords)
    return land, xy if xy[-1, 0] > xy[0, 0] else xy[::-1]


def _coast(length_m: float, rng):
    x = np.arange(-3 * MARGIN_M, 1.3 * length_m + 3 * MARGIN_M, 2.0)
    f = _sines(x, rng, (1100.0, 520.0, 260.0, 90.0), (70.0, 35.0, 14.0, 3.0))
    for x_h in rng.uniform(0.1, 0.95, 3) * length_m:  # headlands reaching seaward
        f -= rng.uniform(60.0, 110.0) * np.exp(-(((x - x_h) / rng.uniform(110.0, 160.0)) ** 2))
    land, route = _shore_and_offset(x, f, 25.0)
    return land, _trim_from(route, 0.0)


def _bay(length_m: float, rng):
    x = np.arange(-3 * MARGIN_M, 1.3 * length_m + 3 * MARGIN_M, 2.0)
    arc = 160.0 * ((x - 0.5 * length_m) / length_m) ** 2  # the bay curves round the route
    f = arc + _sines(x, rng, (400.0, 150.0, 60.0), (15.0, 6.0, 2.0))
    land, route = _shore_and_offset(x, f, 40.0)
    return land, _trim_from(route, 0.0)


def _straight(length_m: float, rng):
    x = np.arange(-3 * MARGIN_M, 1.3 * length_m + 3 * MARGIN_M, 2.0)
    f = _sines(x, rng, (4000.0, 1500.0), (8.0, 2.0))  # a few metres of bow over a kilometre
    land, route = _shore_and_offset(x, f, 40.0)
    return land, _trim_from(route, 0.0)


def _river(length_m: float, rng):
    x = np.arange(-3 * MARGIN_M, 1.3 * length_m + 3 * MARGIN_M, 2.0)
    centre = np.stack([x, _sines(x, rng, (420.0, 230.0, 110.0), (45.0, 15.0, 4.0))], 1)
    width = np.clip(30.0 + _sines(x, rng, (300.0, 130.0, 45.0), (6.0, 4.0, 1.5)), 20.0, 40.0)
    tangent = np.gradient(centre, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1) / np.linalg.norm(tangent, axis=1, keepdims=True)
    left, right = centre + normal * width[:, None] / 2, centre - normal * width[:, None] / 2
    water = shapely.Polygon(np.concatenate([left, right[::-1]])).buffer(0)
    box = shapely.box(x[0], centre[:, 1].min() - 2 * MARGIN_M, x[-1], centre[:, 1].max() + 2 * MARGIN_M)
    return box.difference(water), _trim_from(centre, 0.0)


def _trim_from(route_xy: np.ndarray, x_start_m: float) -> np.ndarray:
    return route_xy[route_xy[:, 0] >= x_start_m]


def _trim_length(route_xy: np.ndarray, length_m: float) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route_xy, axis=0), axis=1))])
    return route_xy[s <= length_m]


def _file_scene(config: SimConfig, origin: GeodeticOrigin) -> Scene:
    """A real coastline (GeoJSON land polygons or GeoTIFF mask) around the configured start."""
    path = Path(config.map.path)
    sx, sy = config.map.start_xy_m
    reach = config.route.length_m + MARGIN_M
    bounds = (sx - reach, sy - reach, sx + reach, sy + reach)
    if path.suffix.lower() in (".tif", ".tiff"):
        cmap = CoastlineMap.from_geotiff(path, origin)
    else:
        cmap = CoastlineMap.from_vector(path, origin, resolution_m=config.map.resolution_m, bounds_enu=bounds)
    route = _offset_ring_route(
        cmap, (sx, sy), config.route.mean_shore_distance_m, 1.3 * config.route.length_m, config.map.direction
    )
    return Scene(cmap, route, str(path))


def _offset_ring_route(cmap: CoastlineMap, start_xy, standoff_m: float, length_m: float, direction: int):
    """Walk the water polygon shrunk by the stand-off, from the point nearest `start_xy`."""
    res = cmap.resolution_m
    water = cmap.land == 0
    transform = from_origin(cmap.x0_m, cmap.y1_m, res, res)
    polygons = [
        shapely.geometry.shape(g)
        for g, v in rasterio.features.shapes(water.astype(np.uint8), mask=water, transform=transform)
        if v == 1
    ]
    shrunk = shapely.union_all(polygons).buffer(-standoff_m).simplify(res)
    rings = [r for p in getattr(shrunk, "geoms", [shrunk]) for r in [p.exterior, *p.interiors]]
    start = shapely.Point(start_xy)
    ring = min(rings, key=lambda r: r.distance(start))
    s0 = ring.project(start)
    s = (s0 + direction * np.arange(0.0, length_m, 2.0)) % ring.length
    return np.array([ring.interpolate(v).coords[0] for v in s])
