"""Maps declare what their edge is (waterline or overhead), and the LiDAR's shoreline is extracted to
match: against a waterline map the bank's toe under overhanging trees, not the canopy's face
(issue #18: every registration on a vector waterline map was pulled ~3 m toward land)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from companion.coastline_map import CoastlineMap, with_edge
from companion.config import SatelliteViewConfig
from companion.frames import GeodeticOrigin
from companion.lidar.satellite_view import SatelliteView

ORIGIN = GeodeticOrigin(21.45, -157.80, 0.0)


def _bank(canopy_face_x_m: float, toe_x_m: float, toe_visible: bool = True, seed: int = 0) -> np.ndarray:
    """Level-frame returns (N,3) of a straight shore along y: trees from canopy_face_x_m (2.5-8 m up)
    over the water, the bank's toe at toe_x_m (0.4-1.2 m up), the ground rising behind it."""
    rng = np.random.default_rng(seed)
    y = np.arange(-40.0, 40.0, 0.25)
    canopy = [(x, yy, z) for x in np.arange(canopy_face_x_m, toe_x_m + 8, 0.5) for yy in y[::2] for z in (2.5, 5, 8)]
    toe = [(toe_x_m + rng.uniform(0, 0.3), yy, z) for yy in y for z in (0.4, 0.8, 1.2)] if toe_visible else []
    ground = [(x, yy, 1.3) for x in np.arange(toe_x_m + 1, toe_x_m + 6, 1.0) for yy in y[::2]] if toe_visible else []
    return np.array(canopy + toe + ground, dtype=float)


def _shore_x_m(view: SatelliteView, pts: np.ndarray, edge: str) -> float:
    hits = view.shoreline_level_m(pts, 0.0, 0.0, 0.0, edge=edge)
    ahead = hits[(np.abs(hits[:, 1]) < 20) & (hits[:, 0] > 0)]
    return float(np.median(ahead[:, 0]))


@pytest.mark.parametrize("overhang_m", [0.0, 2.0, 4.0])
def test_a_waterline_map_gets_the_toe_under_the_canopy(overhang_m):
    view = SatelliteView(SatelliteViewConfig(ramp_max_shift_m=0.0), np.eye(4))
    pts = _bank(40.0 - overhang_m, 40.0)
    assert _shore_x_m(view, pts, "overhead") == pytest.approx(40.0 - overhang_m, abs=1.0)  # the canopy's face
    assert _shore_x_m(view, pts, "waterline") == pytest.approx(40.0, abs=1.0)  # the water's edge
    assert view.counters["scans_toe_hidden"] == 0 and view.counters["toe_points"] > 20


def test_where_the_canopy_hides_the_toe_the_first_hits_are_kept_and_counted():
    view = SatelliteView(SatelliteViewConfig(ramp_max_shift_m=0.0), np.eye(4))
    pts = _bank(37.0, 40.0, toe_visible=False)
    assert _shore_x_m(view, pts, "waterline") == pytest.approx(37.0, abs=1.0)
    assert view.counters["scans_toe_hidden"] == 1


def test_vector_maps_are_waterline_rasters_overhead_and_the_tag_round_trips(tmp_path):
    land = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {},
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [[[-157.80, 21.451], [-157.79, 21.451], [-157.79, 21.46], [-157.80, 21.46]]],
                },
            }
        ],
    }
    (tmp_path / "land.geojson").write_text(json.dumps(land))
    vector = CoastlineMap.from_vector(tmp_path / "land.geojson", ORIGIN, resolution_m=2.0)
    assert vector.edge == "waterline"
    vector.to_geotiff(tmp_path / "built.tif")
    assert CoastlineMap.from_geotiff(tmp_path / "built.tif", ORIGIN).edge == "waterline"
    raster = CoastlineMap(vector.land, 2.0, vector.x0_m, vector.y1_m, ORIGIN)  # e.g. a labelled mask
    raster.to_geotiff(tmp_path / "mask.tif")
    assert CoastlineMap.from_geotiff(tmp_path / "mask.tif", ORIGIN).edge == "overhead"
    assert with_edge(CoastlineMap.from_geotiff(tmp_path / "mask.tif", ORIGIN), "waterline").edge == "waterline"
    assert with_edge(vector, "auto").edge == "waterline"
    with pytest.raises(ValueError, match="map edge must be one of waterline, overhead"):
        CoastlineMap(vector.land, 2.0, 0.0, 0.0, ORIGIN, edge="shoreline")


@pytest.mark.parametrize("content", [b"", b"\x00" * 99, b"\x00\x00'\n" + b"\xff" * 200])
def test_a_corrupt_shapefile_is_a_clear_error(tmp_path, content):
    (tmp_path / "land.shp").write_bytes(content)
    with pytest.raises(ValueError, match=r"land.shp: not a readable shapefile"):
        CoastlineMap.from_vector(tmp_path / "land.shp", ORIGIN)
