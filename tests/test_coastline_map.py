"""CoastlineMap: rasterisation, distance field, windows, GeoTIFF/GeoJSON I/O, the real O'ahu coast."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio
import shapefile
import shapely
from pyproj import CRS, Transformer
from rasterio.transform import Affine

from companion.coastline_map import CoastlineMap, get_coastline_map, load_coastline_map, read_land_polygons_enu
from companion.frames import GeodeticOrigin, LocalFrame

ORIGIN = GeodeticOrigin(21.5975, -158.1040, 3.0)
HALEIWA_HARBOUR_LONLAT = (-158.1040, 21.5975)
OAHU = "coastline/north_shore_haleiwa_waialua.geojson"


def disc_map(radius_m=50.0, resolution_m=0.5, half_size_m=200.0) -> CoastlineMap:
    island = shapely.Point(0.0, 0.0).buffer(radius_m, quad_segs=256)
    return CoastlineMap.from_polygons(
        island, (-half_size_m, -half_size_m, half_size_m, half_size_m), resolution_m, ORIGIN
    )


def test_half_plane_distance_is_exact_for_a_cell_aligned_coast():
    # land east of x = 10 m (on a cell edge at 1 m): distances are exact anywhere
    land = shapely.box(10.0, -1e3, 1e3, 1e3)
    m = CoastlineMap.from_polygons(land, (-50, -50, 50, 50), 1.0, ORIGIN)
    pts = np.array([[5.2, 3.7], [-30.0, 12.5], [9.9, 0.0], [12.25, -7.0], [40.0, 40.0]])
    np.testing.assert_allclose(m.distance_to_coast_m(pts), np.abs(pts[:, 0] - 10.0), atol=1e-4)
    np.testing.assert_allclose(m.signed_distance_at(pts), 10.0 - pts[:, 0], atol=1e-4)
    np.testing.assert_array_equal(m.is_land(pts), pts[:, 0] > 10.0)


def test_half_plane_off_lattice_within_half_a_cell():
    land = shapely.box(10.3, -1e3, 1e3, 1e3)
    m = CoastlineMap.from_polygons(land, (-50, -50, 50, 50), 1.0, ORIGIN)
    x = np.linspace(-40, 40, 161)
    pts = np.column_stack([x, np.full_like(x, 2.0)])
    assert np.abs(m.distance_to_coast_m(pts) - np.abs(x - 10.3)).max() <= 0.5 + 1e-6


def test_disc_island_distances():
    m = disc_map()
    assert m.shape == (800, 800) and m.bounds_enu == (-200.0, -200.0, 200.0, 200.0)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-190, 190, (5000, 2))
    true_m = np.hypot(pts[:, 0], pts[:, 1]) - 50.0  # + over water
    assert np.abs(m.distance_to_coast_m(pts) - np.abs(true_m)).max() < 0.5 * m.resolution_m
    sign_ok = np.sign(m.signed_distance_at(pts)) == np.sign(true_m)
    assert sign_ok[np.abs(true_m) > m.resolution_m].all()
    # a known point within a cell
    assert m.distance_to_coast_m([[80.3, 10.1]])[0] == pytest.approx(np.hypot(80.3, 10.1) - 50.0, abs=0.25)
    assert m.signed_distance_at([[10.0, 0.0]])[0] == pytest.approx(-40.0, abs=0.25)


def test_is_land_and_off_grid():
    m = disc_map()
    np.testing.assert_array_equal(m.is_land([[0, 0], [49, 0], [0, -51], [150, 150]]), [True, True, False, False])
    off = np.array([[500.0, 0.0], [0.0, -200.5]])
    assert not m.is_land(off).any() and not m.contains(off).any()
    assert np.isnan(m.distance_to_coast_m(off)).all()
    bad = np.array([[np.nan, 0.0], [np.inf, 0.0], [0.0, -1e300]])  # bad input: off the grid, no crash
    assert not m.is_land(bad).any() and np.isnan(m.distance_to_coast_m(bad)).all()


def test_uniform_maps_have_infinite_distance():
    water = CoastlineMap.from_polygons(shapely.Polygon(), (0, 0, 20, 20), 1.0, ORIGIN)
    land = CoastlineMap.from_polygons(shapely.box(-5, -5, 25, 25), (0, 0, 20, 20), 1.0, ORIGIN)
    assert water.distance_to_coast_m([[10, 10]])[0] == np.inf
    assert land.signed_distance_at([[10, 10]])[0] == -np.inf
    assert len(water.coastline_points_m()) == 0 and len(land.coastline_points_m()) == 0


def test_cell_world_round_trip_and_lattice():
    m = disc_map()
    rc = np.array([[0, 0], [799, 799], [400, 123]])
    np.testing.assert_array_equal(m.world_to_cell(m.cell_to_world(rc)), rc)
    np.testing.assert_allclose(m.cell_to_world([[0, 0]]), [[-199.75, 199.75]])
    np.testing.assert_array_equal(m.world_to_cell([[-200.0, 200.0], [-199.9, -199.9]]), [[0, 0], [799, 0]])
    # bounds snap outward to multiples of the resolution
    snapped = CoastlineMap.from_polygons(shapely.Polygon(), (-10.3, 0.2, 10.1, 5.0), 1.0, ORIGIN)
    assert snapped.bounds_enu == (-11.0, 0.0, 11.0, 5.0)


def test_coastline_points_lie_on_the_edge():
    m = disc_map()
    pts = m.coastline_points_m()
    r = np.hypot(*pts.T)
    # on the raster's land/water edges: within a cell of the true circle and not biased inland
    assert np.abs(r - 50.0).max() < m.resolution_m
    assert abs(r.mean() - 50.0) < 0.02
    np.testing.assert_allclose(m.signed_distance_at(pts), 0.0, atol=1e-6)
    # one point per land/water cell edge: a digital disc's 4-connected perimeter is 8 r / res edges
    assert len(r) == pytest.approx(8 * 50 / 0.5, rel=0.01)


def test_window_200m_shares_grid_and_distances():
    m = disc_map(resolution_m=1.0, half_size_m=400.0)
    w = m.window((120.0, -30.0), 200.0)
    assert w.shape == (200, 200) and w.bounds_enu == (20.0, -130.0, 220.0, 70.0)
    pts = np.random.default_rng(2).uniform([21, -129], [219, 69], (500, 2))
    np.testing.assert_array_equal(w.is_land(pts), m.is_land(pts))
    # the island lies mostly outside this window: distances still measure to it
    np.testing.assert_allclose(w.distance_to_coast_m(pts), m.distance_to_coast_m(pts), atol=1e-5)
    assert w.distance_to_coast_m([[150.0, 60.0]])[0] == pytest.approx(np.hypot(150, 60) - 50, abs=0.5)
    # clipped at the map edge; fully outside raises
    assert m.window((390.0, 0.0), 200.0).bounds_enu == (290.0, -100.0, 400.0, 100.0)
    with pytest.raises(ValueError):
        m.window((1000.0, 0.0), 200.0)


def test_too_large_grid_is_refused():
    with pytest.raises(ValueError, match="bounds_enu"):
        CoastlineMap.from_polygons(shapely.Polygon(), (0, 0, 20_000, 20_000), 1.0, ORIGIN)


def test_geotiff_round_trip(tmp_path):
    m = disc_map()
    path = tmp_path / "map.tif"
    m.to_geotiff(path)
    back = CoastlineMap.from_geotiff(path)
    np.testing.assert_array_equal(back.land, m.land)
    assert (back.resolution_m, back.x0_m, back.y1_m, back.origin) == (0.5, -200.0, 200.0, ORIGIN)
    # the file is georeferenced: a GIS reading its CRS finds a WGS84 point in the right pixel
    lla = LocalFrame(ORIGIN).enu_to_geodetic(np.array([30.2, -77.7, 0.0]))
    with rasterio.open(path) as src:
        x, y = Transformer.from_crs("EPSG:4326", src.crs, always_xy=True).transform(lla[1], lla[0])
        row, col = src.index(x, y)
    np.testing.assert_array_equal(m.world_to_cell([[30.2, -77.7]]), [[row, col]])


def test_geotiff_in_wgs84_is_resampled_to_enu(tmp_path):
    """A land mask labelled on lon/lat imagery loads into the ENU frame at a given origin."""
    step_deg = 1e-5  # ~1.1 m x 1.0 m
    lon0, lat0 = ORIGIN.lon_deg - 0.002, ORIGIN.lat_deg + 0.002
    cols = rows = 400
    lon = lon0 + (np.arange(cols) + 0.5) * step_deg
    lat = lat0 - (np.arange(rows) + 0.5) * step_deg
    lon_g, lat_g = np.meshgrid(lon, lat)
    enu = LocalFrame(ORIGIN).geodetic_to_enu(lat_g, lon_g, 0.0)
    island = (np.hypot(enu[..., 0] - 10.0, enu[..., 1] + 20.0) < 60.0).astype(np.uint8)
    path = tmp_path / "labelled_wgs84.tif"
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        height=rows,
        width=cols,
        count=1,
        dtype="uint8",
        crs="EPSG:4326",
        transform=Affine(step_deg, 0.0, lon0, 0.0, -step_deg, lat0),
    ) as dst:
        dst.write(island, 1)
    m = CoastlineMap.from_geotiff(path, origin=ORIGIN, resolution_m=0.5)
    assert m.origin == ORIGIN and m.resolution_m == 0.5
    pts = np.array([[10.0, -20.0], [100.0, -20.0], [10.0, 50.0], [-60.0, -80.0]])
    true_m = np.hypot(pts[:, 0] - 10.0, pts[:, 1] + 20.0) - 60.0
    np.testing.assert_array_equal(m.is_land(pts), true_m < 0)
    np.testing.assert_allclose(m.distance_to_coast_m(pts), np.abs(true_m), atol=1.2)  # source pixels ~1.1 m


def test_from_geojson_lonlat_polygon(tmp_path):
    frame = LocalFrame(ORIGIN)
    ring_enu = np.array(shapely.Point(100.0, 50.0).buffer(80.0, quad_segs=64).exterior.coords)
    ring_lla = frame.enu_to_geodetic(np.column_stack([ring_enu, np.zeros(len(ring_enu))]))
    doc = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {},
                "geometry": {"type": "Polygon", "coordinates": [ring_lla[:, [1, 0]].tolist()]},
            },
            {
                "type": "Feature",
                "properties": {},
                "geometry": {"type": "LineString", "coordinates": ring_lla[:3, [1, 0]].tolist()},
            },
        ],
    }
    path = tmp_path / "island.geojson"
    path.write_text(json.dumps(doc))
    m = CoastlineMap.from_vector(path, ORIGIN, resolution_m=1.0, margin_m=50.0)
    assert m.bounds_enu == pytest.approx((-30.0, -80.0, 230.0, 180.0), abs=1.0)
    assert m.is_land([[100.0, 50.0]])[0] and not m.is_land([[0.0, -60.0]])[0]
    assert m.distance_to_coast_m([[100.0, 180.0]])[0] == pytest.approx(50.0, abs=0.6)


@pytest.mark.parametrize("crs", ["lonlat-no-prj", "utm4n"])
def test_from_shapefile_matches_the_polygon(tmp_path, crs):
    """A shapefile island (pyshp-written, lon/lat without .prj or UTM 4N with its .prj) rasterises
    to the same disc as the polygon it came from."""
    frame = LocalFrame(ORIGIN)
    ring_enu = np.array(shapely.Point(100.0, 50.0).buffer(80.0, quad_segs=64).exterior.coords)
    lla = frame.enu_to_geodetic(np.column_stack([ring_enu, np.zeros(len(ring_enu))]))
    xy = lla[:, [1, 0]]
    if crs == "utm4n":
        utm = CRS.from_epsg(32604)
        xy = np.column_stack(Transformer.from_crs("OGC:CRS84", utm, always_xy=True).transform(xy[:, 0], xy[:, 1]))
        (tmp_path / "island.prj").write_text(utm.to_wkt("WKT1_ESRI"))
    with shapefile.Writer(str(tmp_path / "island"), shapeType=shapefile.POLYGON) as writer:
        writer.field("name", "C")
        writer.poly([xy[::-1].tolist()])  # shapefile outer rings are clockwise
        writer.record("island")
    m = load_coastline_map(tmp_path / "island.shp", ORIGIN, resolution_m=1.0, margin_m=50.0)
    assert m.is_land([[100.0, 50.0]])[0] and not m.is_land([[0.0, -60.0]])[0]
    assert m.distance_to_coast_m([[100.0, 180.0]])[0] == pytest.approx(50.0, abs=0.6)


def test_geojson_without_polygons_is_an_error(tmp_path):
    path = tmp_path / "lines.geojson"
    path.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]}}],
            }
        )
    )
    with pytest.raises(ValueError, match="no Polygon"):
        CoastlineMap.from_vector(path, ORIGIN)


# ----- real O'ahu north shore --------------------------------------------------------------------


@pytest.fixture(scope="module")
def haleiwa(shared_data):
    origin = GeodeticOrigin(21.5975, -158.1040, 0.0)
    return CoastlineMap.from_vector(shared_data / OAHU, origin, resolution_m=1.0, bounds_enu=(-1000, -1000, 1000, 1000))


def test_haleiwa_harbour_is_water_39m_from_coast(haleiwa, shared_data):
    harbour = LocalFrame(haleiwa.origin).geodetic_to_enu(HALEIWA_HARBOUR_LONLAT[1], HALEIWA_HARBOUR_LONLAT[0])
    xy = harbour[None, :2]
    assert not haleiwa.is_land(xy)[0]
    d = haleiwa.distance_to_coast_m(xy)[0]
    # the vector polygons give 39.4 m; the 1 m raster agrees within a cell
    vector_m = read_land_polygons_enu(shared_data / OAHU, haleiwa.frame).boundary.distance(shapely.Point(xy[0]))
    assert d == pytest.approx(39.0, abs=2.0)
    assert d == pytest.approx(vector_m, abs=1.0)


def test_haleiwa_inland_is_land(haleiwa):
    inland = LocalFrame(haleiwa.origin).geodetic_to_enu(21.590, -158.100)[None, :2]  # Haleiwa town, ~550 m in
    assert haleiwa.is_land(inland)[0]
    assert haleiwa.signed_distance_at(inland)[0] < -400.0
    w = haleiwa.window((0.0, 0.0), 200.0)
    assert w.shape == (200, 200) and 0.0 < w.land.mean() < 1.0 and len(w.coastline_points_m()) > 100


def test_load_by_suffix(tmp_path):
    m = disc_map()
    m.to_geotiff(tmp_path / "m.tif")
    moved = GeodeticOrigin(ORIGIN.lat_deg + 0.0005, ORIGIN.lon_deg, ORIGIN.alt_m)  # ~55 m north
    again = load_coastline_map(tmp_path / "m.tif", moved)
    assert again.origin == moved and again.resolution_m == pytest.approx(0.5)
    shift = LocalFrame(moved).geodetic_to_enu(ORIGIN.lat_deg, ORIGIN.lon_deg)[:2]  # old origin, new frame
    assert again.is_land([shift])[0] and again.distance_to_coast_m([shift + [80.0, 0.0]])[0] == pytest.approx(
        30.0, abs=0.5
    )
    with pytest.raises(ValueError, match="unknown map format '.kml'"):
        load_coastline_map(tmp_path / "land.kml", ORIGIN)


def write_island_geojson(path, origin: GeodeticOrigin, centre_enu_m, radius_m: float) -> None:
    """A round island in lon/lat degrees (GeoJSON's WGS84), centred centre_enu_m east/north of origin."""
    ring_enu = np.array(shapely.Point(*centre_enu_m).buffer(radius_m, quad_segs=64).exterior.coords)
    ring_lla = LocalFrame(origin).enu_to_geodetic(np.column_stack([ring_enu, np.zeros(len(ring_enu))]))
    geometry = {"type": "Polygon", "coordinates": [ring_lla[:, [1, 0]].tolist()]}
    path.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": geometry}))


# island (made here): 80 m radius, 100 m east and 50 m north of the origin, its coast 31.8 m away;
# haleiwa (../shared): the real north shore, the origin in the harbour 39 m from the coast, land 240 m
# inland at 300 m east, 300 m south
@pytest.mark.parametrize(
    "coast, land_enu_m, coast_distance_m, abs_m",
    [("island", (100.0, 50.0), float(np.hypot(100.0, 50.0) - 80.0), 0.6), ("haleiwa", (300.0, -300.0), 39.0, 2.0)],
    ids=["island", "haleiwa"],
)
def test_cli_build_and_show(tmp_path, request, coast, land_enu_m, coast_distance_m, abs_m):
    from companion.cli import main

    if coast == "island":
        vector = tmp_path / "island.geojson"
        write_island_geojson(vector, GeodeticOrigin(21.5975, -158.1040, 0.0), (100.0, 50.0), 80.0)
    else:
        vector = request.getfixturevalue("shared_data") / OAHU
    tif, png, tum = tmp_path / f"{coast}.tif", tmp_path / f"{coast}.png", tmp_path / "track.tum"
    tum.write_text("0 0 0 0 0 0 0 1\n10 -50 100 0 0 0 0 1\n")
    assert (
        main(
            [
                "map",
                "build",
                str(vector),
                "--out",
                str(tif),
                "--origin",
                "21.5975,-158.1040",
                "--bounds=-300,-300,300,300",
                "--margin",
                "100",
            ]
        )
        == 0
    )
    m = CoastlineMap.from_geotiff(tif)
    assert m.bounds_enu == (-400.0, -400.0, 400.0, 400.0) and m.resolution_m == 1.0
    assert m.distance_to_coast_m([[0.0, 0.0]])[0] == pytest.approx(coast_distance_m, abs=abs_m)
    assert not m.is_land([[0.0, 0.0]])[0] and m.is_land([land_enu_m])[0]
    assert main(["map", "show", str(tif), "--out", str(png), "--trajectory", str(tum)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_get_coastline_map_from_config(tmp_path):
    from companion.config import Config

    assert get_coastline_map(Config()) is None
    disc_map().to_geotiff(tmp_path / "m.tif")
    config = Config.model_validate(
        {
            "origin": {"lat_deg": ORIGIN.lat_deg, "lon_deg": ORIGIN.lon_deg, "alt_m": ORIGIN.alt_m},
            "map": {"path": str(tmp_path / "m.tif")},
        }
    )
    m = get_coastline_map(config)
    assert m.origin == ORIGIN and m.resolution_m == 0.5 and m.is_land([[0.0, 0.0]])[0]


def test_land_values_normalised():
    m = CoastlineMap(np.array([[0, 255], [7, 0]]), 1.0, 0.0, 2.0, ORIGIN)
    np.testing.assert_array_equal(m.land, [[0, 1], [1, 0]])
    with pytest.raises(ValueError):
        CoastlineMap(np.zeros((2, 2)), 0.0, 0.0, 0.0, ORIGIN)


def test_geojson_self_intersecting_polygon_is_repaired(tmp_path):
    frame = LocalFrame(ORIGIN)
    bowtie_enu = np.array([(0, 0), (100, 100), (100, 0), (0, 100), (0, 0)], dtype=float)
    lla = frame.enu_to_geodetic(np.column_stack([bowtie_enu, np.zeros(5)]))
    path = tmp_path / "bowtie.geojson"
    box_enu = np.array([(-50, 40), (20, 40), (20, 60), (-50, 60), (-50, 40)], dtype=float)  # overlaps it
    box = frame.enu_to_geodetic(np.column_stack([box_enu, np.zeros(5)]))
    path.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring[:, [1, 0]].tolist()]}}
                    for ring in (lla, box)
                ],
            }
        )
    )
    m = CoastlineMap.from_vector(path, ORIGIN, margin_m=10.0)
    np.testing.assert_array_equal(
        m.is_land([[10.0, 50.0], [90.0, 50.0], [50.0, 10.0], [50.0, 90.0], [-40, 50]]), [True, True, False, False, True]
    )
