"""The visual hierarchy estimator (companion/visual): correlative matching, submaps, smoothers, replay."""

from __future__ import annotations

import numpy as np
import shapely

from companion.coastline_map import CoastlineMap
from companion.config import VisualCorrelativeConfig
from companion.frames import GeodeticOrigin
from companion.visual.correlative import CorrelativeMatcher

ORIGIN = GeodeticOrigin(21.5975, -158.1040, 3.0)


def coast_map(land) -> CoastlineMap:
    return CoastlineMap.from_polygons(land, (-300, -300, 300, 300), 1.0, ORIGIN)


def boundary_points(land, spacing_m: float, within) -> np.ndarray:
    """Points every spacing_m along the land's boundary, those inside the `within` geometry."""
    ring = shapely.intersection(land.boundary, within)
    s = np.arange(0.0, ring.length, spacing_m)
    return np.array([[p.x, p.y] for p in shapely.line_interpolate_point(ring, s)])


def test_correlative_recovers_a_known_offset_on_a_curved_shore():
    island = shapely.Point(0.0, 60.0).buffer(50.0, quad_segs=64)  # the boat south of a round island
    seen = boundary_points(island, 1.0, shapely.box(-60, -10, 60, 45))  # its southern half, a 100 m arc
    true_offset = np.array([7.3, -4.6])
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(island))
    match = matcher.match(seen - true_offset, center_xy_m=np.array([0.0, -20.0]))
    assert match is not None
    np.testing.assert_allclose(match.offset_xy_m, true_offset, atol=0.8)
    assert np.sqrt(np.linalg.eigvalsh(match.cov_xy_m2)).max() < 3.0  # a curve constrains both axes
    assert match.fitness > 0.9
    assert match.blocks_scored < match.blocks_total / 4  # the coarse level pruned most of the search


def test_correlative_covariance_is_elongated_along_a_straight_shore():
    land = shapely.box(-1e3, 20.0, 1e3, 1e3)  # a straight shore along x, 20 m north
    seen = boundary_points(land, 1.0, shapely.box(-40, 0, 40, 40))
    true_offset = np.array([5.0, 3.0])
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land))
    match = matcher.match(seen - true_offset, center_xy_m=np.zeros(2))
    assert match is not None
    assert abs(match.offset_xy_m[1] - true_offset[1]) < 0.8  # across the shore: recovered
    eigval, eigvec = np.linalg.eigh(match.cov_xy_m2)
    assert abs(eigvec[0, 1]) > 0.99  # the loose axis lies along the shore (x)
    assert np.sqrt(eigval[1]) >= 100.0  # never a tight along-shore constraint
    assert np.sqrt(eigval[0]) < 1.5  # tight across it
    assert np.sqrt(match.cov_xy_m2[1, 1]) < 1.5


def test_correlative_refuses_points_off_the_map_and_an_empty_scan():
    land = shapely.box(-1e3, 20.0, 1e3, 1e3)
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land))
    assert matcher.match(np.zeros((0, 2)), np.zeros(2)) is None
    assert matcher.match(np.array([[0.0, 20.0]]), np.array([5000.0, 0.0])) is None
