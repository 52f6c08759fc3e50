"""Degeneracy along a smooth shore: seen (the scan's horizontal information), survived (the motion
along the unconstrained direction predicted, its variance inflated) and gated (registrations far
from the prediction dropped). On synthetic scans (tests/lidar_scenes.py)."""

from __future__ import annotations

import numpy as np
import pytest
from lidar_scenes import T_VEHICLE_LIDAR, make_scan, raster_coastline_points, shore_walls_curved, transform_walls

from companion.config import CoastalKissConfig, LidarOdometryConfig, SmootherConfig
from companion.frames import T2_from_se2, T_from_xyz_rpy
from companion.lidar.coastal_kiss import get_estimator
from companion.lidar.degeneracy import horizontal_information
from companion.lidar.odometry import LidarOdometry
from companion.lidar.smoother import PoseSmoother

WALL = [((-400.0, 35.0), (400.0, 35.0), 10.0)]  # a seawall 35 m to port, 800 m long
CORNER = WALL + [((60.0, -100.0), (60.0, 35.0), 10.0)]  # and a breakwater across the bow
SPEED_MPS = 2.0


def _scan(k: int, walls, speed_mps: float = SPEED_MPS):
    return make_scan(0.0, 0.0, 0.0, walls, x_m=0.1 * k * speed_mps, t_s=0.1 * k, seed=k)


def _points_sensor(scan):
    return scan.xyz_lidar_m[scan.range_m > 5.0].astype(float)


def test_a_seawall_leaves_the_direction_along_it_unconstrained():
    deg = horizontal_information(_points_sensor(_scan(0, WALL)), T_VEHICLE_LIDAR[:3, :3])
    assert deg.ratio < 0.01
    assert abs(deg.weak_dir_vehicle[0]) > 0.99  # along the wall: the vehicle's x
    corner = horizontal_information(_points_sensor(_scan(0, CORNER)), T_VEHICLE_LIDAR[:3, :3])
    assert corner.ratio > 0.2
    assert deg.icp_weight((0.03, 0.08)) == 0.0 and corner.icp_weight((0.03, 0.08)) == 1.0


@pytest.mark.parametrize("prediction", [True, False])
def test_odometry_along_a_seawall_keeps_the_boat_moving(prediction):
    """KISS-ICP alone stops dead along a smooth wall (0.0 of 5.8 m); the prediction keeps the seeded speed."""
    odometry = LidarOdometry(LidarOdometryConfig(degeneracy_prediction=prediction), T_VEHICLE_LIDAR)
    odometry.seed_velocity(np.array([SPEED_MPS, 0.0, 0.0]))
    for k in range(30):
        T = odometry.register(_scan(k, WALL))
    truth_x = 0.1 * 29 * SPEED_MPS
    if prediction:
        assert abs(T[0, 3] - truth_x) < 0.05 * truth_x
        assert odometry.degenerate == 29 and odometry.icp_weight == 0.0
    else:
        assert T[0, 3] < 0.5 * truth_x
    assert abs(T[1, 3]) < 0.1  # across the wall ICP holds either way


def test_odometry_partly_constrained_along_a_seawall_keeps_its_speed():
    """A ratio band that keeps part of ICP's stalled motion along the wall (a quarter here): each sweep
    still advances by the predicted share of the seeded speed, sweep after sweep, instead of a
    remembered blend that decays geometrically to the stall (0.09 m in the last second before the fix)."""
    odometry = LidarOdometry(LidarOdometryConfig(degenerate_ratio=(0.0, 4e-5)), T_VEHICLE_LIDAR)
    odometry.seed_velocity(np.array([SPEED_MPS, 0.0, 0.0]))
    x_m, weights = [], []
    for k in range(30):
        x_m.append(odometry.register(_scan(k, WALL))[0, 3])
        weights.append(odometry.icp_weight)
    kept = 1.0 - np.mean(weights[20:])
    assert 0.3 < kept < 0.9
    assert x_m[-1] - x_m[19] > 0.8 * kept * SPEED_MPS * 1.0


def test_odometry_off_a_corner_is_icp_s_own():
    """Where the scan constrains both directions nothing is predicted: a wrong seed is corrected."""
    odometry = LidarOdometry(LidarOdometryConfig(), T_VEHICLE_LIDAR)
    odometry.seed_velocity(np.array([1.0, 0.0, 0.0]))  # half the true speed
    for k in range(15):
        T = odometry.register(_scan(k, CORNER))
    assert odometry.degenerate == 0
    assert abs(T[0, 3] - 0.1 * 14 * SPEED_MPS) < 0.15


def test_smoother_variance_grows_only_along_the_weak_direction():
    sm = PoseSmoother(SmootherConfig())
    sm.start(0.0, np.eye(4))
    step = T_from_xyz_rpy(0.2, 0.0, 0.0, 0.0, 0.0, 0.0)
    for k in range(1, 30):
        sm.add_odometry(0.1 * k, step, np.diag([0.05**2, 0.0, 0.0]))
        sm.update()
    cov = sm.latest_cov_6x6()
    assert np.sqrt(cov[0, 0]) > 0.25  # 29 steps of 5 cm: 0.27 m (plus the prior's 0.1)
    assert np.sqrt(cov[1, 1]) < 0.25


def test_coastal_kiss_along_a_seawall_says_it_is_unsure_along_it():
    """Seeded with the true velocity: the estimate keeps up with the boat and its along-wall sigma
    grows with the time spent degenerate, at least degenerate_speed_sigma_mps x t."""
    config = CoastalKissConfig(mode="water-plane")
    est = get_estimator(config, None, T_VEHICLE_LIDAR)
    est.initialize(float(_scan(0, WALL).column_t_s[-1]), np.eye(4), np.array([SPEED_MPS, 0.0, 0.0]))
    out = []
    for k in range(30):
        out += est.add_scan(_scan(k, WALL))
    last = out[-1]
    t_deg = last.t_s - out[1].t_s
    assert abs(last.T_map_vehicle[0, 3] - 0.1 * 29 * SPEED_MPS) < 0.3
    assert np.sqrt(last.cov_6x6[0, 0]) >= 0.9 * config.smoother.degenerate_speed_sigma_mps * t_deg
    assert np.sqrt(last.cov_6x6[1, 1]) < 0.5 * np.sqrt(last.cov_6x6[0, 0])
    assert est.stats["odometry_degenerate"] == 29


class _MapOf:
    def __init__(self, walls):
        self._points = raster_coastline_points(walls)

    def coastline_points_m(self):
        return self._points


def test_a_registration_far_from_the_prediction_is_dropped_and_counted(caplog):
    """A map 4 m off the world (a misplaced map, a false match): with a tight prediction every
    registration is > 4 sigma away; they are dropped, counted, logged once, and the estimate stays."""
    curved = shore_walls_curved()
    shifted = transform_walls(curved, T2_from_se2(0.0, 4.0, 0.0))
    config = CoastalKissConfig(pose_factor_every=2)
    est = get_estimator(config, _MapOf(shifted), T_VEHICLE_LIDAR)
    T0 = T_from_xyz_rpy(-20.0, -10.0, 0.0, 0.0, 0.0, 0.3)
    est.initialize(0.0999, T0)
    out = []
    with caplog.at_level("WARNING"):
        for k in range(12):
            scan = make_scan(0.0, 0.0, 0.0, curved, x_m=-20.0, y_m=-10.0, yaw_rad=0.3, seed=k, t_s=0.1 * k)
            out += est.add_scan(scan)
    assert est.stats["registrations_gated"] >= 4 and est.stats["registrations_accepted"] == 0
    assert sum("registration dropped" in r.message for r in caplog.records) == 1
    assert np.linalg.norm(out[-1].T_map_vehicle[:2, 3] - T0[:2, 3]) < 0.3
    # the same map in the right place: nothing dropped
    est = get_estimator(config, _MapOf(curved), T_VEHICLE_LIDAR)
    est.initialize(0.0999, T0)
    for k in range(12):
        est.add_scan(make_scan(0.0, 0.0, 0.0, curved, x_m=-20.0, y_m=-10.0, yaw_rad=0.3, seed=k, t_s=0.1 * k))
    assert est.stats["registrations_gated"] == 0 and est.stats["registrations_accepted"] >= 4


def test_a_map_fused_position_never_claims_more_than_the_map_can_give():
    """Many registrations against one map average their noise down, not the map's own errors: the
    reported horizontal sigma of a coastal-kiss position stays at or above systematic_sigma_m while
    the smoother's alone drops below it; the water-plane mode (no map) adds nothing."""
    curved = shore_walls_curved()
    T0 = T_from_xyz_rpy(-20.0, -10.0, 0.0, 0.0, 0.0, 0.3)
    sigmas = {}
    for mode, floor in (("coastal-kiss", 0.5), ("coastal-kiss", 0.0), ("water-plane", 0.5)):
        est = get_estimator(
            CoastalKissConfig(mode=mode, pose_factor_every=2, systematic_sigma_m=floor), _MapOf(curved), T_VEHICLE_LIDAR
        )
        est.initialize(0.0999, T0)
        for k in range(12):
            out = est.add_scan(make_scan(0.0, 0.0, 0.0, curved, x_m=-20.0, y_m=-10.0, yaw_rad=0.3, seed=k, t_s=0.1 * k))
        sigmas[mode, floor] = out[-1].diagnostics["sigma_xy_m"]
    assert sigmas["coastal-kiss", 0.0] < 0.4
    assert sigmas["coastal-kiss", 0.5] == pytest.approx(np.hypot(sigmas["coastal-kiss", 0.0], 0.5), rel=0.05)
    assert sigmas["water-plane", 0.5] < 0.4


def _smooth_noise(seed: int, n: int, amplitude_m: float, length: int) -> np.ndarray:
    """(n,) Gaussian-smoothed noise of std amplitude_m, correlated over about `length` samples."""
    w = np.random.default_rng(seed).normal(0.0, 1.0, n + 4 * length)
    k = np.exp(-0.5 * (np.arange(-2 * length, 2 * length + 1) / (0.5 * length)) ** 2)
    return amplitude_m * np.convolve(w, k / np.sqrt(np.sum(k**2)), "valid")[:n]


def _arc_shore(headland: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(map, seen) coastline points every 0.5 m of a gentle arc (radius 400 m, 40 m to port): the map's
    waterline wanders 0.7 m; what the LiDAR sees is a canopy 1.5 m out over it whose overhang varies
    by 1 m (std), so the two shapes differ a little everywhere, as a vector waterline and a vegetated
    bank do. With a headland (20 m wide, 15 m out) at x = 0 when asked."""
    a = np.arange(-0.6, 0.6, 0.5 / 400.0)
    arc = np.column_stack([400.0 * np.sin(a), 400.0 * (1.0 - np.cos(a)) + 40.0])
    normal = np.column_stack([np.sin(a), -np.cos(a)])  # towards the water
    mapped = arc + normal * _smooth_noise(0, len(arc), 0.7, 40)[:, None]
    seen = mapped + normal * (1.5 + _smooth_noise(1, len(arc), 1.0, 20))[:, None]
    if not headland:
        return mapped, seen
    keep = np.abs(arc[:, 0]) > 10.0
    y = np.arange(40.0, 25.0, -0.5)
    cape = np.vstack(
        [
            np.column_stack([np.full_like(y, -10.0), y]),
            np.column_stack([np.arange(-10.0, 10.0, 0.5), np.full(40, 25.0)]),
            np.column_stack([np.full_like(y, 10.0), y]),
        ]
    )
    return np.vstack([mapped[keep], cape]), np.vstack([seen[keep], cape])


def _seen_from(shore_map: np.ndarray, x_m: float, seed: int = 0) -> np.ndarray:
    """The shore within 70 m of a boat at (x_m, 0) heading +x, in its level frame, 0.1 m noise."""
    rng = np.random.default_rng(seed)
    local = shore_map - [x_m, 0.0]
    local = local[np.hypot(*local.T) < 70.0]
    return local + rng.normal(0.0, 0.1, local.shape)


def test_a_registration_far_along_a_smooth_shore_does_not_claim_to_know_where_along_it_is():
    """The prior 20 m behind the boat along a gentle arc, with the 12 m sigma a long smooth spell gives:
    ICP from the prior alone locks onto the small differences between the map's waterline and the
    canopy it sees, 15 m off, and is sure of it; from the starts that cover the prior, the equally good
    solutions spread along the shore and the registration says so."""
    from companion.config import ShoreRegistrationConfig
    from companion.lidar.registration import CoastlineMatcher

    mapped, seen_shore = _arc_shore()
    matcher = CoastlineMatcher(ShoreRegistrationConfig(), mapped)
    seen, prior = _seen_from(seen_shore, 0.0), np.array([-20.0, 0.0, 0.0])
    alone = matcher.register(seen, prior)
    assert alone.accepted and abs(alone.xy_yaw[0]) > 10.0
    assert abs(alone.xy_yaw[0]) > 3.0 * np.sqrt(alone.cov_3x3[0, 0])  # more than 3 of its sigma off
    covered = matcher.register(seen, prior, np.diag([12.0**2, 1.0]))
    assert covered.ambiguity_m >= 8.0
    assert abs(covered.xy_yaw[0]) < np.sqrt(covered.cov_3x3[0, 0])  # now within 1 sigma
    assert np.sqrt(covered.cov_3x3[1, 1]) < 0.5  # across the shore it is as sure as before


def test_a_registration_near_a_headland_finds_it_from_a_prior_that_has_drifted():
    from companion.config import ShoreRegistrationConfig
    from companion.lidar.registration import CoastlineMatcher

    mapped, seen_shore = _arc_shore(headland=True)
    matcher = CoastlineMatcher(ShoreRegistrationConfig(), mapped)
    seen, prior = _seen_from(seen_shore, 0.0, seed=1), np.array([-9.0, 0.0, 0.0])
    covered = matcher.register(seen, prior, np.diag([6.0**2, 1.0]))
    assert covered.accepted and covered.relocalised
    assert np.hypot(*covered.xy_yaw[:2]) < 1.5  # from 9 m off; the canopy stands 1.5 m out
    assert covered.ambiguity_m < 1.0
    tight = matcher.register(seen, np.array([-1.0, 0.0, 0.0]), np.diag([0.5**2, 0.5**2]))
    assert tight.ambiguity_m == 0.0 and not tight.relocalised  # a narrow prior: one ICP, as before


def _yaw_after_rolling(odom_sigmas=None) -> float:
    """Yaw [deg] after 180 s of a boat rolling 6 deg (std 4.2) and pitching 3 deg in phase, heading
    fixed, whose odometry sees 60 % of the rolling while the water plane sees all of it."""
    from companion.frames import invert_T, rpy_from_rot

    config = SmootherConfig() if odom_sigmas is None else SmootherConfig(odom_sigmas=odom_sigmas)
    smoother, rng = PoseSmoother(config), np.random.default_rng(0)

    def attitude_rad(t_s: float) -> np.ndarray:
        return np.radians([6.0, 3.0]) * np.sin(2.0 * np.pi * t_s / 6.0)

    smoother.start(0.0, T_from_xyz_rpy(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    seen_prev = T_from_xyz_rpy(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for k in range(1, 1800):
        t_s = 0.1 * k
        roll, pitch = attitude_rad(t_s)
        seen = T_from_xyz_rpy(2.0 * t_s, 0.0, 0.0, 0.6 * roll, 0.6 * pitch, 0.0)
        smoother.add_odometry(t_s, invert_T(seen_prev) @ seen)
        seen_prev = seen
        water = np.array([roll, pitch, 0.0]) + rng.normal(0.0, [0.002, 0.002, 0.02])
        smoother.add_water(water, np.diag([0.005, 0.005, 0.05]) ** 2)
        smoother.update()
    return float(np.degrees(rpy_from_rot(smoother.latest_pose().matrix()[:3, :3])[2]))


def test_water_plane_corrections_do_not_turn_the_heading_in_a_rolling_sea():
    """Each roll/pitch correction the water plane makes is a rotation about a level axis; with a
    looser yaw than roll/pitch in the odometry's noise, the cheapest such correction of a rolled
    body leaks into its heading (kaneohe-beam-short, water-plane mode: +1.34 deg in 180 s against
    KISS-ICP's own -0.74). With the odometry's rotation noise the same about every axis, none does."""
    assert abs(_yaw_after_rolling((0.002, 0.002, 0.004, 0.03, 0.03, 0.03))) > 0.1  # the coupling
    assert abs(_yaw_after_rolling()) < 0.05
