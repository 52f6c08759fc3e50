"""Coastline map: a binary land mask on a regular grid in the local ENU map frame.

Grid: ``land[row, col]`` (uint8, water 0, land 1), row 0 is the NORTH edge (image convention).
Cell (row, col) covers x in [x0 + col*res, x0 + (col+1)*res], y in [y1 - (row+1)*res, y1 - row*res];
its centre is at ``cell_to_world``. Grid corners are snapped to multiples of the resolution, so
maps and windows at one resolution share one lattice.

Distance field: ``signed_distance_m`` at cell centres, POSITIVE over water (clearance to the
nearest land), NEGATIVE on land, zero on the water/land boundary (cell edges, not centres).
``distance_to_coast_m`` is its absolute value, bilinearly interpolated. Points outside the grid
are water with NaN distance.

GeoTIFF files written by ``to_geotiff`` use an ellipsoidal orthographic projection centred at the
map origin (``+proj=ortho +lat_0 +lon_0 +ellps=WGS84``): its easting/northing equal the local ENU
x/y of points on the ellipsoid (the tangent plane of ``companion.frames.LocalFrame``), so the grid
is stored without resampling and any GIS can display it. See maps/README.md.
"""

from __future__ import annotations

import json
import logging
import math
import pathlib
import struct
from dataclasses import dataclass, field

import cv2
import numpy as np
import rasterio
import rasterio.features
import shapefile
import shapely
from pyproj import CRS, Transformer
from rasterio.errors import RasterioError
from rasterio.transform import Affine
from scipy import ndimage

from companion.frames import GeodeticOrigin, LocalFrame

log = logging.getLogger(__name__)

MAX_CELLS = 100_000_000  # 100 km^2 at 1 m/px: land 100 MB, distance field 400 MB
ORIGIN_ALT_TAG = "COASTAL_ORIGIN_ALT_M"
EDGE_TAG = "COASTAL_MAP_EDGE"
# What a map's land/water edge is: the waterline (vector shorelines: OpenStreetMap land polygons,
# NOAA / national shoreline vectors), or what is seen from overhead (a satellite-labelled mask:
# trees overhanging the water are land). The LiDAR's shoreline is extracted to match (satellite_view).
MAP_EDGES = ("waterline", "overhead")
_CHUNK_CELLS = 2_000_000  # reprojection batch size


def ortho_crs(origin: GeodeticOrigin) -> CRS:
    """The projected CRS whose easting/northing are the local ENU x/y at `origin` (on the ellipsoid)."""
    return CRS.from_proj4(
        f"+proj=ortho +lat_0={float(origin.lat_deg)!r} +lon_0={float(origin.lon_deg)!r} "
        "+x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    )


def _snap_bounds(bounds_enu, resolution_m: float) -> tuple[float, float, int, int]:
    """(x0, y1, rows, cols) of the smallest lattice-aligned grid covering (xmin, ymin, xmax, ymax)."""
    xmin, ymin, xmax, ymax = (float(b) for b in bounds_enu)
    if not (xmax > xmin and ymax > ymin) or resolution_m <= 0:
        raise ValueError(f"empty map bounds {bounds_enu} or resolution {resolution_m}")
    c0, c1 = math.floor(xmin / resolution_m), math.ceil(xmax / resolution_m)
    r0, r1 = math.floor(ymin / resolution_m), math.ceil(ymax / resolution_m)
    rows, cols = r1 - r0, c1 - c0
    if rows * cols > MAX_CELLS:
        raise ValueError(
            f"map grid {rows} x {cols} at {resolution_m} m exceeds {MAX_CELLS} cells: "
            "give bounds_enu for the mission region or a coarser resolution"
        )
    return c0 * resolution_m, r1 * resolution_m, rows, cols


def _expand(bounds, margin_m: float) -> tuple[float, float, float, float]:
    xmin, ymin, xmax, ymax = bounds
    return xmin - margin_m, ymin - margin_m, xmax + margin_m, ymax + margin_m


@dataclass(eq=False)
class CoastlineMap:
    """Binary land mask on a regular grid in the local ENU map frame (water 0, land 1)."""

    land: np.ndarray  # (rows, cols) uint8, row 0 = north edge
    resolution_m: float
    x0_m: float  # ENU x of the west edge
    y1_m: float  # ENU y of the north edge
    origin: GeodeticOrigin
    edge: str = "overhead"  # one of MAP_EDGES
    _signed_distance_m: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.edge not in MAP_EDGES:
            raise ValueError(f"map edge must be one of {', '.join(MAP_EDGES)}, got {self.edge!r}")
        self.land = (np.asarray(self.land) != 0).astype(np.uint8)
        if self.land.ndim != 2 or self.land.size == 0:
            raise ValueError(f"land mask must be a non-empty 2-D array, got shape {self.land.shape}")
        if not self.resolution_m > 0:
            raise ValueError(f"resolution must be positive, got {self.resolution_m}")

    # ----- construction ------------------------------------------------------------------------

    @classmethod
    def from_polygons(cls, land_polygons_enu, bounds_enu, resolution_m: float, origin: GeodeticOrigin) -> CoastlineMap:
        """Rasterise shapely land geometry (ENU metres) over bounds (xmin, ymin, xmax, ymax).

        A cell is land when its centre lies inside the geometry.
        """
        x0, y1, rows, cols = _snap_bounds(bounds_enu, resolution_m)
        geometry = land_polygons_enu
        if not isinstance(geometry, shapely.Geometry):
            geometry = shapely.union_all(list(geometry))
        geometry = shapely.clip_by_rect(geometry, x0, y1 - rows * resolution_m, x0 + cols * resolution_m, y1)
        polygons = [(g, 1) for g in shapely.get_parts(geometry) if g.geom_type in ("Polygon", "MultiPolygon")]
        land = np.zeros((rows, cols), dtype=np.uint8)
        if polygons:
            rasterio.features.rasterize(
                polygons,
                out=land,
                transform=Affine(resolution_m, 0.0, x0, 0.0, -resolution_m, y1),
            )
        return cls(land, float(resolution_m), x0, y1, origin)

    @classmethod
    def from_vector(
        cls, path, origin: GeodeticOrigin, resolution_m: float = 1.0, bounds_enu=None, margin_m: float = 200.0
    ) -> CoastlineMap:
        """Rasterise the Polygon/MultiPolygon features of a GeoJSON file or shapefile (land polygons).

        bounds_enu: the region needed (xmin, ymin, xmax, ymax) in ENU metres, default the land
        polygons' extent; either is grown by margin_m.
        """
        land_enu = read_land_polygons_enu(path, LocalFrame(origin))
        bounds = bounds_enu if bounds_enu is not None else land_enu.bounds
        cmap = cls.from_polygons(land_enu, _expand(bounds, margin_m), resolution_m, origin)
        cmap.edge = "waterline"  # a vector coastline is drawn along the water's edge
        return cmap

    @classmethod
    def from_geotiff(
        cls, path, origin: GeodeticOrigin | None = None, resolution_m: float | None = None
    ) -> CoastlineMap:
        """Load a land raster (0 water, any other value land; nodata is water) in any CRS.

        A file written by `to_geotiff` (orthographic CRS at `origin`, or origin=None) loads as is.
        Any other CRS is resampled (nearest) onto an ENU grid at `origin` (default: the raster's
        centre) with `resolution_m` (default: the source pixel's ground size).
        """
        if not pathlib.Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such map file")
        try:
            with rasterio.open(path) as src:
                if src.crs is None:
                    raise ValueError(f"{path}: the raster has no CRS (not georeferenced)")
                data = src.read(1)
                land = (data != 0) if src.nodata is None else (data != 0) & (data != src.nodata)
                crs, transform = CRS.from_wkt(src.crs.to_wkt()), src.transform
                alt_m = float(src.tags().get(ORIGIN_ALT_TAG, origin.alt_m if origin else 0.0))
                edge = src.tags().get(EDGE_TAG, "overhead")  # a labelled raster is an overhead view
        except RasterioError as exc:
            raise ValueError(f"{path}: not a readable GeoTIFF ({exc})") from None
        if edge not in MAP_EDGES:
            raise ValueError(f"{path}: tag {EDGE_TAG}={edge!r} is not one of {', '.join(MAP_EDGES)}")
        cmap = cls._from_raster(land, crs, transform, alt_m, origin, resolution_m)
        cmap.edge = edge
        return cmap

    @classmethod
    def _from_raster(cls, land, crs, transform, alt_m: float, origin, resolution_m) -> CoastlineMap:
        native = _native_origin(crs, transform, alt_m)
        if (
            native is not None
            and (origin is None or _same_origin(native, origin))
            and (resolution_m is None or math.isclose(resolution_m, transform.a))
        ):
            return cls(
                land.astype(np.uint8), float(transform.a), float(transform.c), float(transform.f), origin or native
            )
        return _resample_to_enu(land, crs, transform, origin, resolution_m)

    def to_geotiff(self, path) -> None:
        """Write the land mask as a deflate-compressed uint8 GeoTIFF in the orthographic CRS."""
        rows, cols = self.land.shape
        with rasterio.open(
            path,
            "w",
            driver="GTiff",
            height=rows,
            width=cols,
            count=1,
            dtype="uint8",
            crs=rasterio.crs.CRS.from_wkt(ortho_crs(self.origin).to_wkt()),
            transform=self.transform,
            compress="deflate",
        ) as dst:
            dst.write(self.land, 1)
            dst.update_tags(
                **{ORIGIN_ALT_TAG: repr(float(self.origin.alt_m)), EDGE_TAG: self.edge}, CLASSES="0=water,1=land"
            )

    # ----- geometry of the grid ------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        return self.land.shape

    @property
    def transform(self) -> Affine:
        """Affine from (col, row) pixel corner coordinates to ENU (x, y) metres."""
        return Affine(self.resolution_m, 0.0, self.x0_m, 0.0, -self.resolution_m, self.y1_m)

    @property
    def bounds_enu(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the grid's outer edges, ENU metres."""
        rows, cols = self.land.shape
        return (self.x0_m, self.y1_m - rows * self.resolution_m, self.x0_m + cols * self.resolution_m, self.y1_m)

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(self.origin)

    def world_to_cell(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) int (row, col) of the cells containing ENU points (N, 2); may lie off the grid
        (non-finite points map to (-1, -1))."""
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.x0_m) / self.resolution_m)
        row = np.floor((self.y1_m - xy[:, 1]) / self.resolution_m)
        rc = np.stack([row, col], axis=-1)
        return np.where(np.isfinite(rc), np.clip(rc, -(2.0**62), 2.0**62), -1.0).astype(np.int64)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """(N, 2) ENU (x, y) of cell centres; fractional (row, col) are continuous pixel positions."""
        rc = np.asarray(rc, dtype=float).reshape(-1, 2)
        x = self.x0_m + (rc[:, 1] + 0.5) * self.resolution_m
        y = self.y1_m - (rc[:, 0] + 0.5) * self.resolution_m
        return np.stack([x, y], axis=-1)

    def contains(self, xy_m: np.ndarray) -> np.ndarray:
        """(N,) bool: the points lie on the grid."""
        rc = self.world_to_cell(xy_m)
        rows, cols = self.land.shape
        return (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)

    # ----- queries ---------------------------------------------------------------------------------

    def is_land(self, xy_m: np.ndarray) -> np.ndarray:
        """(N,) bool: the cell under each ENU point is land (False off the grid)."""
        rc = self.world_to_cell(xy_m)
        inside = self.contains(xy_m)
        out = np.zeros(len(rc), dtype=bool)
        out[inside] = self.land[rc[inside, 0], rc[inside, 1]] != 0
        return out

    @property
    def signed_distance_m(self) -> np.ndarray:
        """(rows, cols) float32 signed distance at cell centres: + water, - land, metres.

        +inf / -inf everywhere when the grid holds no coastline (all water / all land).
        """
        if self._signed_distance_m is None:
            self._signed_distance_m = _signed_distance(self.land, self.resolution_m)
        return self._signed_distance_m

    def signed_distance_at(self, xy_m: np.ndarray) -> np.ndarray:
        """(N,) signed distance [m] bilinearly interpolated at ENU points; NaN off the grid."""
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        field_m = self.signed_distance_m
        out = np.full(len(xy), np.nan)
        inside = self.contains(xy)
        if not np.isfinite(field_m.flat[0]):
            out[inside] = field_m.flat[0]
            return out
        col = (xy[inside, 0] - self.x0_m) / self.resolution_m - 0.5
        row = (self.y1_m - xy[inside, 1]) / self.resolution_m - 0.5
        out[inside] = ndimage.map_coordinates(field_m, [row, col], order=1, mode="nearest")
        return out

    def distance_to_coast_m(self, xy_m: np.ndarray) -> np.ndarray:
        """(N,) unsigned distance [m] from ENU points to the water/land boundary; NaN off the grid."""
        return np.abs(self.signed_distance_at(xy_m))

    def coastline_points_m(self) -> np.ndarray:
        """(M, 2) ENU midpoints of the edges between a land cell and a water 4-neighbour: points on
        the raster's waterline itself, not land-cell centres half a cell inland (the grid's edge is
        no coast)."""
        land = self.land.astype(bool)
        down = land[:-1, :] != land[1:, :]  # between row i and i + 1
        right = land[:, :-1] != land[:, 1:]  # between col j and j + 1
        rc = np.concatenate([np.argwhere(down) + [0.5, 0.0], np.argwhere(right) + [0.0, 0.5]])
        return self.cell_to_world(rc)

    def window(self, center_xy_m, size_m: float) -> CoastlineMap:
        """Sub-map of the cells within a size_m square around an ENU point, clipped to the grid.

        Shares the parent's lattice and distance field (distances stay true near the window edge).
        """
        cx, cy = (float(v) for v in np.asarray(center_xy_m, dtype=float).ravel()[:2])
        half = 0.5 * size_m
        res = self.resolution_m
        rows, cols = self.land.shape
        c0 = int(np.clip(math.floor((cx - half - self.x0_m) / res + 1e-9), 0, cols))
        c1 = int(np.clip(math.ceil((cx + half - self.x0_m) / res - 1e-9), 0, cols))
        r0 = int(np.clip(math.floor((self.y1_m - cy - half) / res + 1e-9), 0, rows))
        r1 = int(np.clip(math.ceil((self.y1_m - cy + half) / res - 1e-9), 0, rows))
        if r1 <= r0 or c1 <= c0:
            raise ValueError(f"window at {(cx, cy)} of {size_m} m lies outside the map {self.bounds_enu}")
        return CoastlineMap(
            self.land[r0:r1, c0:c1].copy(),
            res,
            self.x0_m + c0 * res,
            self.y1_m - r0 * res,
            self.origin,
            self.edge,
            self.signed_distance_m[r0:r1, c0:c1].copy(),
        )


# ----- helpers ---------------------------------------------------------------------------------


def _signed_distance(land: np.ndarray, resolution_m: float) -> np.ndarray:
    """Signed distance at cell centres to the cell-edge boundary (exact Euclidean transform)."""
    land_b = land.astype(bool)
    if land_b.all() or not land_b.any():
        return np.full(land.shape, -np.inf if land_b.all() else np.inf, dtype=np.float32)
    # cv2's DIST_MASK_PRECISE is the exact Euclidean transform (as scipy's edt), ~10x faster.
    to_land = cv2.distanceTransform((~land_b).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    to_water = cv2.distanceTransform(land_b.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    signed = to_land  # in place: float32, one extra grid of memory
    signed -= 0.5
    signed[land_b] = 0.5 - to_water[land_b]
    signed *= resolution_m
    return signed


def read_land_polygons_enu(path, frame: LocalFrame) -> shapely.Geometry:
    """Union of the polygon features of a GeoJSON file or shapefile, projected to ENU metres of `frame`.

    GeoJSON coordinates are lon/lat (RFC 7946), or in the CRS named by a legacy top-level "crs"
    member; a shapefile's CRS is its .prj (lon/lat WGS84 when there is none).
    """
    if pathlib.Path(path).suffix.lower() == ".shp":
        geometries, crs_name = _read_shapefile(path)
    else:
        geometries, crs_name = _read_geojson(path)
    polygons = [shapely.make_valid(g) for g in geometries if g.geom_type in ("Polygon", "MultiPolygon")]
    if len(polygons) < len(geometries):
        log.info(
            "%s: ignored %d non-polygon features (only polygons define land)", path, len(geometries) - len(polygons)
        )
    if not polygons:
        raise ValueError(f"{path}: no Polygon/MultiPolygon land features")
    to_lonlat = _to_lonlat(crs_name)

    def lonlat_to_enu(coords: np.ndarray) -> np.ndarray:
        lon, lat = to_lonlat(coords[:, 0], coords[:, 1])
        return frame.geodetic_to_enu(lat, lon, 0.0)[:, :2]

    return shapely.transform(shapely.union_all(polygons), lonlat_to_enu)


def _read_geojson(path) -> tuple[list[shapely.Geometry], str | None]:
    doc = json.loads(pathlib.Path(path).read_text())
    features = doc.get("features", [doc] if doc.get("type") == "Feature" else [{"geometry": doc}])
    geometries = [shapely.geometry.shape(f["geometry"]) for f in features if f.get("geometry")]
    return geometries, doc.get("crs", {}).get("properties", {}).get("name")


def _read_shapefile(path) -> tuple[list[shapely.Geometry], str | None]:
    """The shapes of a shapefile and its .prj text; a file pyshp cannot read is a ValueError naming it."""
    prj = pathlib.Path(path).with_suffix(".prj")
    try:
        with shapefile.Reader(str(path)) as reader:
            geometries = [
                shapely.geometry.shape(shape.__geo_interface__)
                for shape in reader.iterShapes()
                if shape.shapeType != shapefile.NULL
            ]
    except (shapefile.ShapefileException, struct.error, ValueError, IndexError, TypeError) as exc:
        raise ValueError(f"{path}: not a readable shapefile ({type(exc).__name__}: {exc})") from None
    return geometries, prj.read_text() if prj.is_file() else None


def _to_lonlat(crs_name: str | None):
    """A function (x, y) -> (lon, lat) from the GeoJSON's CRS."""
    if crs_name is None or CRS.from_user_input(crs_name) == CRS.from_user_input("OGC:CRS84"):
        return lambda x, y: (np.asarray(x), np.asarray(y))
    return Transformer.from_crs(CRS.from_user_input(crs_name), "OGC:CRS84", always_xy=True).transform


def _native_origin(crs: CRS, transform: Affine, alt_m: float) -> GeodeticOrigin | None:
    """The origin of an orthographic, north-up, square-pixel WGS84 grid (our own files), else None."""
    op = crs.coordinate_operation
    if op is None or op.method_name != "Orthographic" or crs.ellipsoid.name != "WGS 84":
        return None
    params = {p.name: p.value for p in op.params}
    if params.get("False easting") or params.get("False northing"):
        return None
    if transform.b != 0 or transform.d != 0 or not math.isclose(transform.a, -transform.e):
        return None
    return GeodeticOrigin(
        float(params["Latitude of natural origin"]), float(params["Longitude of natural origin"]), alt_m
    )


def _same_origin(a: GeodeticOrigin, b: GeodeticOrigin) -> bool:
    return abs(a.lat_deg - b.lat_deg) < 1e-12 and abs(a.lon_deg - b.lon_deg) < 1e-12


def _resample_to_enu(
    land: np.ndarray, crs: CRS, transform: Affine, origin: GeodeticOrigin | None, resolution_m: float | None
) -> CoastlineMap:
    """Nearest-neighbour resampling of a raster in any CRS onto an ENU grid at origin."""
    rows, cols = land.shape
    to_src = Transformer.from_crs("OGC:CRS84", crs, always_xy=True)
    to_lonlat = Transformer.from_crs(crs, "OGC:CRS84", always_xy=True)
    if origin is None:
        lon, lat = to_lonlat.transform(*(transform @ (cols / 2.0, rows / 2.0)))
        origin = GeodeticOrigin(float(lat), float(lon), 0.0)
    frame = LocalFrame(origin)

    def pixel_to_enu(col, row) -> np.ndarray:
        lon, lat = to_lonlat.transform(*(transform @ (np.asarray(col, float), np.asarray(row, float))))
        return frame.geodetic_to_enu(lat, lon, 0.0)[..., :2]

    if resolution_m is None:  # ground size of the centre pixel, the finer axis
        c = pixel_to_enu([cols / 2, cols / 2 + 1, cols / 2], [rows / 2, rows / 2, rows / 2 + 1])
        resolution_m = round(float(min(np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[2] - c[0]))), 6)
    edge = np.linspace(0.0, 1.0, 65)
    ring_c = np.concatenate([edge * cols, np.full(65, cols), edge[::-1] * cols, np.zeros(65)])
    ring_r = np.concatenate([np.zeros(65), edge * rows, np.full(65, rows), edge[::-1] * rows])
    footprint = pixel_to_enu(ring_c, ring_r)
    grid = CoastlineMap.from_polygons(
        shapely.Polygon(), (*footprint.min(axis=0), *footprint.max(axis=0)), resolution_m, origin
    )
    inverse = ~transform
    flat = grid.land.reshape(-1)
    for start in range(0, flat.size, _CHUNK_CELLS):
        idx = np.arange(start, min(start + _CHUNK_CELLS, flat.size))
        rc = np.stack(np.divmod(idx, grid.land.shape[1]), axis=-1)
        lat_lon = frame.enu_to_geodetic(np.column_stack([grid.cell_to_world(rc), np.zeros(len(idx))]))
        col, row = inverse @ to_src.transform(lat_lon[:, 1], lat_lon[:, 0])
        col, row = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
        ok = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        flat[idx[ok]] = land[row[ok], col[ok]]
    return grid


def load_coastline_map(
    path, origin: GeodeticOrigin, resolution_m: float = 1.0, bounds_enu=None, margin_m: float = 200.0
) -> CoastlineMap:
    """A map from a GeoTIFF land mask, or GeoJSON / shapefile land polygons, chosen by file suffix.

    A GeoTIFF loads at its own resolution (resampled onto `origin`'s ENU grid unless already on
    it); resolution_m, bounds_enu and margin_m apply to vector maps.
    """
    suffix = pathlib.Path(path).suffix.lower()
    if suffix in (".tif", ".tiff"):
        return CoastlineMap.from_geotiff(path, origin)
    if suffix in (".geojson", ".json", ".shp"):
        return CoastlineMap.from_vector(path, origin, resolution_m, bounds_enu, margin_m)
    raise ValueError(f"{path}: unknown map format {suffix!r} (GeoTIFF .tif, GeoJSON .geojson or shapefile .shp)")


def get_coastline_map(config, bounds_enu=None) -> CoastlineMap | None:
    """The map named by a companion Config (`map.path` at `origin`); None when no path is set."""
    if config.map.path is None:
        return None
    o = config.origin
    cmap = load_coastline_map(
        config.map.path, GeodeticOrigin(o.lat_deg, o.lon_deg, o.alt_m), config.map.resolution_m, bounds_enu
    )
    return with_edge(cmap, config.map.edge)


def with_edge(cmap: CoastlineMap | None, edge: str) -> CoastlineMap | None:
    """The map with its edge as configured (`map.edge`); 'auto' keeps what the file says."""
    if cmap is not None and edge != "auto":
        cmap.edge = edge
    return cmap
