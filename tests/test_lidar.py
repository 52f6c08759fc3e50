"""Coastal-KISS stages on synthetic scans (tests/lidar_scenes.py), and a short replay on a simulator
recording where the simulator is available."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from lidar_scenes import T_VEHICLE_LIDAR, make_scan, raster_coastline_points, shore_walls_curved

from companion.config import SatelliteViewConfig, ShoreRegistrationConfig, WaterPlaneConfig
from companion.lidar.deskew import deskew_to_end
from companion.lidar.registration import CoastlineMatcher
from companion.lidar.satellite_view import SatelliteView
from companion.lidar.water_plane import WaterPlane, WaterPlaneEstimator

CURVED = shore_walls_curved()
STRAIGHT = [((60.5, -150.0), (60.5, 150.0), 10.0)]


@pytest.fixture(scope="module")
def water_plane():
    return WaterPlaneEstimator(WaterPlaneConfig(), T_VEHICLE_LIDAR)


@pytest.mark.parametrize("roll_deg, pitch_deg, height_m", [(0.0, 0.0, 0.0), (3.0, -2.0, 0.3), (-5.0, 4.0, -0.2)])
def test_water_plane_recovers_roll_pitch_heave(water_plane, roll_deg, pitch_deg, height_m):
    scan = make_scan(np.radians(roll_deg), np.radians(pitch_deg), height_m, CURVED, seed=int(10 * roll_deg) % 7)
    plane = water_plane.estimate(scan)
    assert plane is not None
    assert abs(np.degrees(plane.roll_rad) - roll_deg) < 0.3
    assert abs(np.degrees(plane.pitch_rad) - pitch_deg) < 0.3
    assert abs(plane.height_m - height_m) < 0.05
    assert plane.cov_3x3.shape == (3, 3) and np.all(np.linalg.eigvalsh(plane.cov_3x3) > 0)


def test_water_plane_of_a_rolling_sweep_is_the_plane_at_its_end(water_plane):
    """A boat rolling at 10 deg/s turns 1 deg during the 0.1 s sweep. Moved to the sweep's end with
    that motion, the boundary points give the end-of-sweep roll (the time of the plane's factor and of
    the deskewed satellite view); without it the plane is the columns' mixture (measured 0.91 deg
    behind)."""
    from companion.frames import T_from_xyz_rpy, invert_T

    rate_rad_s, roll_end_rad, blocks = np.radians(10.0), np.radians(2.0), 32
    base = make_scan(roll_end_rad, 0.0, 0.1, CURVED, seed=5)
    xyz, rng_m, width = base.xyz_lidar_m.copy(), base.range_m.copy(), base.xyz_lidar_m.shape[1]
    for b in range(blocks):  # each block of columns seen at the roll of its own capture time
        cols = slice(b * width // blocks, (b + 1) * width // blocks)
        age_s = base.column_t_s[-1] - base.column_t_s[cols].mean()
        part = make_scan(roll_end_rad - rate_rad_s * age_s, 0.0, 0.1, CURVED, seed=5)
        xyz[:, cols], rng_m[:, cols] = part.xyz_lidar_m[:, cols], part.range_m[:, cols]
    scan = dataclasses.replace(base, xyz_lidar_m=xyz, range_m=rng_m)
    dt_s = 0.1
    T_prev_curr_lidar = invert_T(T_VEHICLE_LIDAR) @ T_from_xyz_rpy(0, 0, 0, rate_rad_s * dt_s, 0, 0) @ T_VEHICLE_LIDAR
    at_end = water_plane.estimate(scan, motion=(T_prev_curr_lidar, dt_s))
    mixed = water_plane.estimate(scan)
    assert abs(np.degrees(at_end.roll_rad - roll_end_rad)) < 0.1
    assert np.degrees(roll_end_rad - mixed.roll_rad) > 0.5


def test_water_plane_is_not_tilted_towards_a_shore_on_one_side():
    """A shore 40 m to port only: its first returns sit up to a beam step (0.25 m there) above the
    waterline, all on one side, and tilt the plane (measured 0.25 deg). Lowered by half the step to
    the beam above, they give the roll within 0.06 deg (measured 0.05)."""
    shore = [((-150.0, 40.0), (150.0, 40.0), 10.0)]
    scans = [make_scan(0.0, 0.0, 0.0, shore, seed=s, noise_m=0.005) for s in range(3)]

    def mean_roll_deg(corrected: bool) -> float:
        est = WaterPlaneEstimator(WaterPlaneConfig(half_step_correction=corrected), T_VEHICLE_LIDAR)
        return float(np.mean([np.degrees(est.estimate(scan).roll_rad) for scan in scans]))

    assert abs(mean_roll_deg(False)) > 0.2  # the bias this corrects
    assert abs(mean_roll_deg(True)) < 0.06


def test_water_plane_is_deterministic(water_plane):
    scan = make_scan(0.05, -0.02, 0.1, CURVED, seed=3)
    a, b = water_plane.estimate(scan), water_plane.estimate(scan)
    assert (a.roll_rad, a.pitch_rad, a.height_m) == (b.roll_rad, b.pitch_rad, b.height_m)


def test_water_plane_rejects_scan_without_water_returns(water_plane):
    scan = make_scan(0.0, 0.0, 0.0, [], wake_radius_m=0.0)  # open sea, no wake, no shore: no returns
    assert water_plane.estimate(scan) is None


def test_mirror_returns_on_calm_water_rejected_with_previous_plane(water_plane):
    roll, pitch, height = np.radians(2.0), np.radians(1.0), 0.1
    scan = make_scan(roll, pitch, height, CURVED, calm=True, seed=1)
    blind = water_plane.estimate(scan)
    # without a prior the mirror image of the shore corrupts the plane (the paper's river failure)
    assert blind is None or abs(blind.height_m - height) > 0.5 or abs(blind.pitch_rad - pitch) > np.radians(1)
    prior = WaterPlane(roll + np.radians(1.0), pitch - np.radians(1.0), height + 0.15, np.eye(3), 0, 0, 0.0)
    plane = water_plane.estimate(scan, prior)
    assert abs(np.degrees(plane.roll_rad - roll)) < 0.3
    assert abs(np.degrees(plane.pitch_rad - pitch)) < 0.3
    assert abs(plane.height_m - height) < 0.05


def _register(walls, x_m, y_m, yaw_rad):
    scan = make_scan(np.radians(2.0), np.radians(-1.0), 0.1, walls, x_m=x_m, y_m=y_m, yaw_rad=yaw_rad, seed=5)
    water = WaterPlaneEstimator(WaterPlaneConfig(), T_VEHICLE_LIDAR)
    returns = water.returns_mask(scan)
    plane = water.estimate(scan, returns=returns)
    shore = SatelliteView(SatelliteViewConfig(), T_VEHICLE_LIDAR).shoreline_level_m(
        scan.xyz_lidar_m[returns], plane.roll_rad, plane.pitch_rad, plane.height_m
    )
    matcher = CoastlineMatcher(ShoreRegistrationConfig(), raster_coastline_points(walls))
    return shore, matcher.register(shore, np.zeros(3))


def test_satellite_view_points_lie_on_the_shore():
    shore, _ = _register(CURVED, 0.0, 0.0, 0.0)
    assert len(shore) > 100
    d = np.min(np.linalg.norm(shore[:, None, :] - raster_coastline_points(CURVED)[None], axis=2), axis=1)
    assert np.percentile(d, 90) < 1.5


def test_first_hits_keep_the_near_shore_between_its_cell_centres():
    """A land block 20..60 m ahead: at 20 m one 1 m cell spans ~6 rays of 0.5 deg, so a ray between the
    front cells' centres must still stop at the front face, never at the block's back 40 m behind."""
    view = SatelliteView(SatelliteViewConfig(), T_VEHICLE_LIDAR)
    grid = np.zeros((2 * view._half_cells + 1,) * 2, np.uint8)
    h = view._half_cells
    grid[h + 20 : h + 61, h - 40 : h + 41] = 1  # rows = +x, cols = +y
    hits = view.first_hits_m(view.contour_cells(grid))
    assert np.all(hits[:, 0] == 20.0)  # the front face only
    assert len(hits) == 81  # every front cell, once


SHORE_X_M = np.arange(5.0, 80.0, 1.5)


def _shore_ahead(ground_z, x_m=SHORE_X_M, seed: int = 3) -> np.ndarray:
    """Level-frame returns (N,3) of ground z = ground_z(x) ahead, 40 m wide, beams 1.5 m apart in x."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(x_m, np.arange(-20.0, 20.0, 0.25))
    x, y = x.ravel() + rng.uniform(-0.3, 0.3, x.size), y.ravel()
    z = ground_z(x) + rng.normal(0.0, 0.02, x.size)
    keep = z > -0.05  # the water itself returns nothing at grazing incidence
    return np.column_stack([x, y, z])[keep]


def _hits_ahead(view, level_m):
    hits = view.first_hits_m(view.contour_cells(view.occupancy(level_m)))
    return hits[np.abs(np.arctan2(hits[:, 1], hits[:, 0])) < np.radians(15)]  # the shore ahead, not its ends


def test_first_hits_on_a_flat_beach_move_down_its_ramp_to_the_waterline():
    """A 1:14 beach rising from the waterline at x = 40 m: the first return above 0.3 m is 4-6 m
    inland; the ramp's line fit brings the hits back to within 0.5 m of the waterline."""
    view = SatelliteView(SatelliteViewConfig(), T_VEHICLE_LIDAR)
    level = _shore_ahead(lambda x: np.minimum((x - 40.0) / 14.0, 2.5))
    raw = _hits_ahead(view, level)
    assert np.median(raw[:, 0]) >= 44.0  # the bias this corrects
    hits = view.down_the_ramp_m(raw, level)
    assert abs(np.median(hits[:, 0]) - 40.0) < 0.5
    assert np.percentile(np.abs(hits[:, 0] - 40.0), 90) < 1.5


def test_first_hits_on_a_bank_or_behind_scattered_waves_stay_put():
    view = SatelliteView(SatelliteViewConfig(), T_VEHICLE_LIDAR)
    bank = _shore_ahead(lambda x: np.where(x > 40.0, 3.0, -1.0))  # a 3 m bank at x = 40 m
    rng = np.random.default_rng(4)
    waves = np.column_stack([rng.uniform(25.0, 40.0, 600), rng.uniform(-20.0, 20.0, 600), rng.uniform(-0.05, 0.3, 600)])
    for level in (bank, np.vstack([bank, waves])):
        raw = _hits_ahead(view, level)
        assert np.allclose(view.down_the_ramp_m(raw, level), raw)


def test_registration_recovers_offset_on_curved_shore():
    _, reg = _register(CURVED, 3.0, 2.0, np.radians(3.0))
    assert reg.accepted and not reg.degenerate
    assert np.hypot(reg.xy_yaw[0] - 3.0, reg.xy_yaw[1] - 2.0) < 0.3
    assert abs(np.degrees(reg.xy_yaw[2]) - 3.0) < 0.5


def test_registration_covariance_does_not_shrink_with_the_ray_count():
    """The same shore seen by every ray or by every other ray: the shoreline's errors are correlated
    along the shore, so half the rays must not report twice the certainty (they do when every ray
    counts as independent)."""
    shore, _ = _register(CURVED, 3.0, 2.0, np.radians(3.0))
    assert len(shore) > 100
    for independent, ratio in ((5, (0.8, 1.25)), (1_000_000, (1.6, 2.5))):
        matcher = CoastlineMatcher(
            ShoreRegistrationConfig(independent_points=independent), raster_coastline_points(CURVED)
        )
        every, other = (matcher.register(pts, np.zeros(3)) for pts in (shore, shore[::2]))
        got = np.trace(other.cov_3x3[:2, :2]) / np.trace(every.cov_3x3[:2, :2])
        assert ratio[0] < got < ratio[1], (independent, got)


def test_registration_takes_the_shoreline_the_offset_inland_and_reports_its_gain():
    """The bay seen at its true radius 70 m against a map drawn 5 m seaward (radius 65 m): taken as
    it is, the map drags the pose metres off; with the points taken 4.5 m inland (the normal offset
    of a 5 m radial one on the rippled shore) the pose comes back, and offset_gain predicts how the
    solution moves with the offset."""
    shore, _ = _register(CURVED, 3.0, 2.0, np.radians(3.0))
    matcher = CoastlineMatcher(ShoreRegistrationConfig(), raster_coastline_points(shore_walls_curved(radius_m=65.0)))
    prior = np.array([3.0, 2.0, np.radians(3.0)])
    as_is, offset, nudged = (matcher.register(shore, prior, offset_m=b) for b in (0.0, 4.5, 4.7))
    assert np.hypot(*(as_is.xy_yaw[:2] - prior[:2])) > 2.0
    assert offset.accepted and np.hypot(*(offset.xy_yaw[:2] - prior[:2])) < 0.5
    moved = (nudged.xy_yaw - offset.xy_yaw) / 0.2
    assert np.linalg.norm(offset.offset_gain[:2]) > 0.5
    assert np.linalg.norm(moved[:2] - offset.offset_gain[:2]) < 0.25 * np.linalg.norm(offset.offset_gain[:2])


def test_registration_reports_degeneracy_on_straight_shore():
    _, reg = _register(STRAIGHT, 3.0, 2.0, np.radians(3.0))
    assert reg.degenerate
    std_cross, std_along = np.sqrt(reg.cov_3x3[0, 0]), np.sqrt(reg.cov_3x3[1, 1])  # shore runs along y
    assert abs(reg.xy_yaw[0] - 3.0) < 0.3 and std_cross < 0.5
    assert std_along > 100 * std_cross


def test_deskew_moves_every_column_to_the_end_of_the_sweep():
    """A turning, moving sensor (2 m/s, 10 deg/s) sweeps fixed points; deskewed, each lands where the
    end-of-sweep sensor sees it, to millimetres (raw, the first columns are 0.2 m and 1 deg off)."""
    import gtsam

    rng = np.random.default_rng(3)
    W, dt = 64, 0.1
    column_t_s = 100.0 + np.linspace(0.0, dt, W, endpoint=False) + dt / W
    xi = np.array([0.0, 0.0, np.radians(10.0), 2.0, 0.1, 0.0])  # body twist per second (rot, trans)
    p_end = rng.uniform(-60, 60, size=(4, W, 3))  # points in the end-of-sweep sensor frame
    p_end[0, 5] = 0.0  # a missing return
    raw = np.empty_like(p_end)
    for c, t in enumerate(column_t_s):
        T_end_c = gtsam.Pose3.Expmap(xi * (t - column_t_s[-1])).matrix()  # pose at t_c in the end frame
        raw[:, c] = (p_end[:, c] - T_end_c[:3, 3]) @ T_end_c[:3, :3]
    raw[0, 5] = 0.0
    T_prev_curr = gtsam.Pose3.Expmap(xi * dt).matrix()
    out = deskew_to_end(raw, column_t_s, T_prev_curr, dt)
    assert np.abs(raw - p_end).max() > 0.2
    assert np.abs(out - p_end).max() < 0.005
    assert np.all(out[0, 5] == 0.0)


def test_odometry_prediction_spans_the_time_since_the_last_registered_sweep():
    """After a skipped scan KISS-ICP's constant-velocity step (measured over 0.1 s) must cover 0.2 s."""
    import gtsam

    from companion.config import LidarOdometryConfig
    from companion.lidar.odometry import LidarOdometry

    odometry = LidarOdometry(LidarOdometryConfig(), T_VEHICLE_LIDAR)
    xi = np.array([0.0, 0.0, 0.02, 0.18, 0.01, 0.0])  # one 0.1 s sweep: 0.18 m forward, 1.1 deg of yaw
    odometry.kiss.last_delta = gtsam.Pose3.Expmap(xi).matrix()
    odometry._t_end_s, odometry._dt_last_s = 10.1, 0.1
    odometry._rescale_motion(10.3)  # the sweep ending at 10.2 was skipped
    np.testing.assert_allclose(gtsam.Pose3.Logmap(gtsam.Pose3(odometry.kiss.last_delta)), 2.0 * xi, atol=1e-9)
    odometry._t_end_s, odometry._dt_last_s = 10.3, 0.2
    odometry._rescale_motion(10.4)  # consecutive again: back to one sweep's motion
    np.testing.assert_allclose(gtsam.Pose3.Logmap(gtsam.Pose3(odometry.kiss.last_delta)), xi, atol=1e-9)


def test_odometry_deskew_moves_each_column_by_its_age_after_a_skipped_scan():
    """Deskew moves a column captured tau before the sweep's end by the predicted motion over tau, also
    when that motion spans two sweeps (KISS-ICP's own deskew would spread it over one: 2 x too far)."""
    import gtsam

    from companion.config import LidarOdometryConfig
    from companion.lidar.odometry import LidarOdometry
    from companion.types import LidarScan

    odometry = LidarOdometry(LidarOdometryConfig(deskew=True, column_stride=2), T_VEHICLE_LIDAR)
    odometry.kiss.last_delta = gtsam.Pose3.Expmap(np.array([0.0, 0.0, 0.0, 0.36, 0.0, 0.0])).matrix()  # 0.2 s
    W = 8
    column_t_s = 20.0 + 0.1 * np.arange(W) / W  # sweep ends at 20.0875
    xyz = np.zeros((2, W, 3), dtype=np.float32)
    xyz[:, :, 1] = 30.0  # a wall 30 m to the left
    scan = LidarScan(
        t_s=20.0, t_source_ns=0, range_m=np.full((2, W), 30.0, np.float32), xyz_lidar_m=xyz, column_t_s=column_t_s
    )
    points = odometry.points(scan, delta_span_s=0.2).reshape(2, W // 2, 3)
    tau_s = column_t_s[-1] - column_t_s[::2]
    np.testing.assert_allclose(points[0, :, 0], -1.8 * tau_s, atol=1e-6)  # 1.8 m/s forward
    np.testing.assert_allclose(points[:, :, 1], 30.0, atol=1e-6)
    assert np.all(odometry.points(scan)[:, 0] == 0.0)  # no motion given, no deskew


def test_water_factor_jacobian_matches_numerical():
    import gtsam

    from companion.frames import T_from_xyz_rpy
    from companion.lidar.smoother import water_error_and_jacobian

    pose = gtsam.Pose3(T_from_xyz_rpy(3.0, -2.0, 0.4, 0.1, -0.05, 1.2))
    measured = np.array([0.08, -0.04, 0.3])
    e0, J = water_error_and_jacobian(pose, measured)
    np.testing.assert_allclose(e0, [0.02, -0.01, 0.1], atol=1e-9)
    J_num = np.zeros((3, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-7
        J_num[:, i] = (water_error_and_jacobian(pose.retract(d), measured)[0] - e0) / 1e-7
    np.testing.assert_allclose(J, J_num, atol=1e-5)


def test_smoother_pulls_drifting_odometry_to_water_plane():
    """Odometry that drifts 0.1 deg of roll and 2 cm of height per scan; water factors hold it."""
    from companion.config import SmootherConfig
    from companion.frames import T_from_xyz_rpy, rpy_from_rot
    from companion.lidar.smoother import PoseSmoother

    sm = PoseSmoother(SmootherConfig())
    sm.start(0.0, np.eye(4))
    drift = T_from_xyz_rpy(1.0, 0.0, 0.02, np.radians(0.1), 0.0, 0.0)
    for k in range(1, 40):
        sm.add_odometry(0.1 * k, drift)
        sm.add_water(np.zeros(3), np.diag([1e-5, 1e-5, 1e-3]))
        sm.update()
    T = sm.latest_pose().matrix()
    assert abs(np.degrees(rpy_from_rot(T[:3, :3])[0])) < 0.5  # odometry alone: 3.9 deg
    assert abs(T[2, 3]) < 0.1  # odometry alone: 0.78 m
    cov = sm.latest_cov_6x6()
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert cov[0, 0] > cov[2, 2]  # x unobserved by the water plane, z observed


def test_registrations_without_water_planes_hold_the_boat_level():
    """On the river nearly no water plane is accepted (3 of 9,600 scans, mirror images); one that is
    1.2 deg off in pitch tilted every later pose, and 1 km of travel took z 4-13 m deep. Registration-only
    pose factors take the boat as level at its usual floating height (level_sigmas), which pulls it back."""
    from companion.config import CoastalKissConfig, SmootherConfig
    from companion.frames import T_from_xyz_rpy, rpy_from_rot
    from companion.lidar.coastal_kiss import get_estimator
    from companion.lidar.registration import Registration
    from companion.lidar.smoother import PoseSmoother

    est = get_estimator(CoastalKissConfig(), _MapOf(CURVED), T_VEHICLE_LIDAR)
    start = T_from_xyz_rpy(0.0, 0.0, 0.4, 0.0, 0.0, 0.0)  # the vehicle origin floats 0.4 m above the water
    est.initialize(0.0, start)
    sm = PoseSmoother(SmootherConfig())
    sm.start(0.0, start)
    for k in range(1, 301):
        sm.add_odometry(0.1 * k, T_from_xyz_rpy(1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        if k == 1:  # the one wrong plane
            sm.add_water(np.array([0.0, np.radians(1.2), 0.4]), np.diag([1e-6, 1e-6, 1e-4]))
        if k % 10 == 0:
            reg = Registration(
                np.array([float(k), 0.0, 0.0]), np.diag([0.01, 0.01, 1e-4]), 1.0, 0.1, 100, np.ones(3), False, True
            )
            sm.add_pose(*est._pose_measurement(reg, None))
        sm.update()
    T = sm.latest_pose().matrix()
    assert abs(np.degrees(rpy_from_rot(T[:3, :3])[1])) < 0.3  # tilt kept: 1.2 deg
    assert abs(T[2, 3] - 0.4) < 0.1  # tilt kept: 6 m deep after 300 m; a prior at z = 0: 0.4 m low


class _MapOf:
    """The slice of CoastlineMap that the estimator uses."""

    def __init__(self, walls):
        self._points = raster_coastline_points(walls)

    def coastline_points_m(self):
        return self._points


@pytest.fixture(scope="module")
def drive():
    """12 scans (1.2 s) of a boat rolling past the curved shore, with its true poses."""
    from companion.frames import T_from_xyz_rpy

    scans, truth = [], []
    for k in range(12):
        t = 0.1 * k
        x, y, yaw = -20.0 + 3.0 * t, -10.0 + t, 0.3
        roll, pitch, z = np.radians(3 * np.sin(1.3 * t)), np.radians(2 * np.sin(0.9 * t + 1)), 0.2 * np.sin(0.7 * t)
        scans.append(make_scan(roll, pitch, z, CURVED, x_m=x, y_m=y, yaw_rad=yaw, seed=k, t_s=t))
        truth.append(T_from_xyz_rpy(x, y, z, roll, pitch, yaw))
    return scans, truth


def test_coastal_kiss_estimates_with_bad_input(drive):
    from companion.config import CoastalKissConfig
    from companion.lidar.coastal_kiss import get_estimator

    scans, truth = drive
    est = get_estimator(CoastalKissConfig(pose_factor_every=5), _MapOf(CURVED), T_VEHICLE_LIDAR)
    assert est.add_scan(scans[0]) == [] and est.stats["scans_before_initialize"] == 1
    est.initialize(scans[0].t_s, truth[0])
    broken = dataclasses.replace(scans[1], range_m=np.full_like(scans[1].range_m, np.nan))
    outputs = []
    for k, scan in enumerate(scans):
        outputs += est.add_scan(scan)
        if k == 1:
            assert est.add_scan(broken) == []
    assert est.stats["scans_bad"] == 1 and len(outputs) == len(scans)
    assert est.stats["registrations_accepted"] >= 2 and est.stats["water_fits"] >= 10
    for e, T in zip(outputs, truth):
        assert np.linalg.norm(e.T_map_vehicle[:3, 3] - T[:3, 3]) < 0.5
        assert abs(e.T_map_vehicle[2, 3] - T[2, 3]) < 0.15
        assert e.cov_6x6.shape == (6, 6) and np.all(np.linalg.eigvalsh(e.cov_6x6) > 0)
        assert 0 <= e.quality <= 100
    assert set(est.stats["timing_ms"]) >= {"total", "odometry", "water_plane", "smoother"}


def _drive_errors(drive, walls, **config):
    from companion.config import CoastalKissConfig
    from companion.lidar.coastal_kiss import get_estimator

    scans, truth = drive
    est = get_estimator(CoastalKissConfig(pose_factor_every=2, **config), _MapOf(walls), T_VEHICLE_LIDAR)
    est.initialize(scans[0].t_s, truth[0])
    err = [np.hypot(*(est.add_scan(s)[0].T_map_vehicle[:2, 3] - T[:2, 3])) for s, T in zip(scans, truth)]
    return np.array(err), est


def test_cross_shore_offset_of_a_map_drawn_seaward_is_recovered(drive):
    """A map drawn 5 m seaward of the bay's shore: without the offset its registrations are all gated
    (5 m, 8.8 sigma off the prediction); with it the offset is recovered from the start's
    registrations, they are all used and the position error is lower than without."""
    from companion.config import ShoreOffsetConfig

    seaward = shore_walls_curved(radius_m=65.0)
    err_off, est_off = _drive_errors(drive, seaward, shore_offset=ShoreOffsetConfig(prior_sigma_m=0.0))
    assert est_off.stats["registrations_accepted"] == 0 and est_off.stats["registrations_gated"] == 6
    err, est = _drive_errors(drive, seaward, shore_offset=ShoreOffsetConfig(prior_sigma_m=3.0))
    offset = est.stats["shore_offset"]
    assert 3.5 < offset["offset_m"] < 5.5 and offset["sigma_m"] < 0.5 and offset["updates"] == 6
    assert est.stats["registrations_accepted"] == 6
    assert err[-1] < err_off[-1] and err.max() < 0.35


def test_cross_shore_offset_at_mean_level_stays_near_zero_and_costs_nothing(drive):
    """The map drawn where the shore is: the offset stays within its own 2 sigma of 0 and the
    position error is not worse than with the offset off."""
    from companion.config import ShoreOffsetConfig

    err_off, _ = _drive_errors(drive, CURVED, shore_offset=ShoreOffsetConfig(prior_sigma_m=0.0))
    err, est = _drive_errors(drive, CURVED, shore_offset=ShoreOffsetConfig(prior_sigma_m=3.0))
    offset = est.stats["shore_offset"]
    assert abs(offset["offset_m"]) < max(2.0 * offset["sigma_m"], 0.3) and offset["updates"] == 6
    assert err.max() <= err_off.max() + 0.02 and err[-1] <= err_off[-1] + 0.02


def test_water_plane_is_reacquired_after_the_prediction_drifted():
    """A prediction 10 deg off in pitch flags returns as mirror images below it or gates the plane,
    scan after scan; from the water_reacquire_after-th miss on, fits without the mirror test and the
    gate bring the plane back."""
    from companion.config import CoastalKissConfig
    from companion.frames import T_from_xyz_rpy
    from companion.lidar.coastal_kiss import get_estimator

    est = get_estimator(CoastalKissConfig(mode="water-plane", water_reacquire_after=3), None, T_VEHICLE_LIDAR)
    scan = make_scan(np.radians(1.0), np.radians(-0.5), 0.05, CURVED, seed=9)
    returns = est.water_plane.returns_mask(scan)
    T_pred = T_from_xyz_rpy(0.0, 0.0, 0.05, np.radians(1.0), np.radians(9.5), 0.0)
    planes = [est._water_plane(scan, returns, T_pred) for _ in range(4)]
    assert planes[:2] == [None, None] and None not in planes[2:]
    assert est.stats["water_reacquired"] >= 1
    assert abs(planes[2].height_m - 0.05) < 0.05 and abs(np.degrees(planes[2].pitch_rad) + 0.5) < 0.3
    # without a prior only a plausible plane is taken: no boat lists 12 deg or floats 1.5 m up
    assert est._plausible(dataclasses.replace(planes[2], roll_rad=np.radians(12.0))) is None
    assert est._plausible(dataclasses.replace(planes[2], height_m=1.5)) is None
    assert est._plausible(planes[2]) is planes[2]


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory):
    """A 3 s kaneohe-short recording (30 scans, no cameras) from the simulator."""
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    out = tmp_path_factory.mktemp("kaneohe")
    write_recording(load_sim_config("kaneohe-short", duration_s=3.0, cameras=False, seed=11), out)
    return out


def test_odometry_replayed_twice_gives_the_same_poses_bit_for_bit(short_recording):
    """Estimators are deterministic: the same recording through KISS-ICP twice (its default single
    thread; two threads gave poses 5e-15 m apart after 80 scans) gives identical poses."""
    from companion.config import LidarOdometryConfig
    from companion.lidar.odometry import LidarOdometry
    from companion.replay import T_vehicle_lidar
    from drivers.recording import open_recording

    def poses() -> np.ndarray:
        rec = open_recording(short_recording)
        odometry = LidarOdometry(LidarOdometryConfig(), T_vehicle_lidar(rec))
        return np.array([odometry.register(scan) for scan in rec.lidar_scans()])

    first, second = poses(), poses()
    assert len(first) >= 25 and np.linalg.norm(first[-1][:2, 3] - first[0][:2, 3]) > 3.0  # it moved
    np.testing.assert_array_equal(first, second)


def test_replay_cli_writes_trajectory_and_timing_log(short_recording, tmp_path):
    import argparse

    from companion import replay
    from companion.eval.trajectory import read_tum

    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    out = tmp_path / "est.tum"
    args = parser.parse_args(
        [str(short_recording), "--estimator", "water-plane", "--out", str(out), "--duration", "1.0", "--no-progress"]
    )
    assert replay.run(args) == 0
    est = read_tum(out)
    timing = (tmp_path / "est.timing.csv").read_text().splitlines()
    assert len(est) >= 9 and len(timing) == len(est) + 1
    assert "water_plane_ms" in timing[0] and "odometry_ms" in timing[0]
    assert json.loads((tmp_path / "est.summary.json").read_text())["stats"]["imu"] == 0  # LiDAR only
    assert (
        replay.run(
            parser.parse_args([str(short_recording), "--out", str(out), "--duration", "1.0", "--no-progress", "--imu"])
        )
        == 0
    )
    stats = json.loads((tmp_path / "est.summary.json").read_text())["stats"]
    assert stats["imu"] >= 190 and stats["attitude"] >= 45  # the EKF's attitude arrives ...
    assert stats["levelled_by_imu"] == 0 and stats["registrations"] >= 1  # ... but levels only when enabled
    assert stats["shore_offset"] == {"offset_m": 0.0, "sigma_m": 0.0, "updates": 0}  # off by default, reported


def test_short_replay_beats_kiss_icp_against_truth(short_recording):
    """Started 2.5 m and 2 deg off (a poor GPS fix; the initial pose prior says 3 m), Coastal-KISS is
    pulled onto the map by its shoreline registrations, while plain KISS-ICP (its own odometry, same
    pass) keeps the offset; both against the simulator's truth."""
    from companion.config import CoastalKissConfig
    from companion.eval.metrics import evaluate
    from companion.eval.trajectory import Trajectory
    from companion.frames import T_from_xyz_rpy
    from companion.lidar.coastal_kiss import get_estimator
    from companion.replay import T_vehicle_lidar, interpolate_pose
    from drivers.recording import open_recording

    rec = open_recording(short_recording)
    truth = Trajectory(*rec.truth())
    config = CoastalKissConfig.model_validate({"smoother": {"prior_sigmas": [0.01, 0.01, 0.05, 3.0, 3.0, 0.1]}})
    est = get_estimator(config, rec.coastline_map(), T_vehicle_lidar(rec))
    offset = T_from_xyz_rpy(2.0, -1.5, 0.0, 0.0, 0.0, np.radians(2.0))
    estimates = []
    for scan in rec.lidar_scans():
        if not estimates:
            t0 = float(scan.column_t_s[-1])
            est.initialize(t0, offset @ interpolate_pose(truth, t0))
        estimates.extend(est.add_scan(scan))
    t_s = np.array([e.t_s for e in estimates])
    ck = evaluate(Trajectory(t_s, np.array([e.T_map_vehicle for e in estimates])), truth)
    kiss = evaluate(Trajectory(t_s, np.array([e.diagnostics["T_map_vehicle_odometry"] for e in estimates])), truth)
    assert ck["n"] >= 25 and est.stats["registrations_accepted"] >= 2
    # measured T_xy: Coastal-KISS 0.85 m, KISS-ICP 2.38 m
    assert kiss["T_xy_m"] > 2.0 and kiss["R_deg"] > 1.5
    assert ck["T_xy_m"] < 0.5 * kiss["T_xy_m"] and ck["T_xy_m"] < 1.2
    assert ck["R_deg"] < 0.5 * kiss["R_deg"]
    # the velocity the output layer propagates with, 1 s after the start (a line through the odometry
    # positions: measured 0.035 m/s RMS; differences of the fused pose gave 1.5 m/s, a zigzag in the
    # MAVLink stream)
    truth_v = np.gradient(truth.T[:, :2, 3], truth.t_s, axis=0)
    later = [e for e in estimates if e.t_s > estimates[0].t_s + 1.0]
    est_v = np.array([e.velocity_map_mps[:2] for e in later])
    ref_v = np.column_stack([np.interp([e.t_s for e in later], truth.t_s, truth_v[:, i]) for i in (0, 1)])
    v_rms = np.sqrt(np.mean(np.sum((est_v - ref_v) ** 2, axis=1)))
    assert len(later) >= 15 and v_rms < 0.1


def test_short_replay_with_the_imu_uses_it_for_rotation_velocity_and_levelling(short_recording):
    """The daemon feeds the IMU (the recording's sbgECom stream) before each scan, as the replay does:
    the gyro predicts KISS-ICP's rotation, the velocity is filtered with the accelerometer and the
    EKF's roll/pitch level every satellite view."""
    from companion.config import CoastalKissConfig
    from companion.eval.trajectory import Trajectory
    from companion.lidar.coastal_kiss import get_estimator
    from companion.replay import T_vehicle_imu, T_vehicle_lidar, interpolate_pose, scans_with_imu
    from companion.types import feed_inertial
    from drivers.recording import open_recording

    rec = open_recording(short_recording)
    truth = Trajectory(*rec.truth())
    config = CoastalKissConfig(vertical_reference={"enabled": True})
    est = get_estimator(config, rec.coastline_map(), T_vehicle_lidar(rec), T_vehicle_imu(rec))
    estimates = []
    for scan, imu in scans_with_imu(rec, True):
        t_end = float(scan.column_t_s[-1])
        assert all(m.t_s <= t_end for m in imu)
        if not estimates:
            est.initialize(t_end, interpolate_pose(truth, t_end))
        feed_inertial(est, imu)
        estimates.extend(est.add_scan(scan))
    later = [e for e in estimates if e.t_s > estimates[0].t_s + 1.0]
    truth_v = np.gradient(truth.T[:, :2, 3], truth.t_s, axis=0)
    ref_v = np.column_stack([np.interp([e.t_s for e in later], truth.t_s, truth_v[:, k]) for k in (0, 1)])
    v_rms = np.sqrt(np.mean(np.sum((np.array([e.velocity_map_mps[:2] for e in later]) - ref_v) ** 2, axis=1)))
    assert est.stats["gyro_predictions"] >= 25 and est.stats["gyro_fallbacks"] == 0
    assert est.stats["velocity_imu"] >= 25 and est.stats["imu_rejected"] == 0
    assert est.stats["attitude"] >= 140 and est.stats["attitude_rejected"] == 0  # 50 Hz EKF_EULER
    assert est.stats["levelled_by_imu"] == est.stats["registrations"] >= 2
    # measured 0.09 m/s RMS from 1 s after the start (the filter starts at rest, 3 m/s sigma)
    assert len(later) >= 15 and v_rms < 0.15


def test_dense_scans_reach_kiss_icp_thinned_to_the_point_budget():
    """A river corridor's ~130k returns go to KISS-ICP as every 2nd beam and column (within 40k);
    an open-sea scan of 30k returns, and the water and near-hull returns, are left as they are."""
    from companion.config import LidarOdometryConfig
    from companion.lidar.odometry import LidarOdometry
    from companion.types import LidarScan

    def scan(rows: int) -> LidarScan:
        rng = np.zeros((128, 1024), np.float32)
        rng[:rows] = 30.0
        rng[rows : rows + 10] = 3.0  # inside min_range_m: not counted
        xyz = np.zeros((128, 1024, 3), np.float32)
        xyz[..., 0] = np.arange(128)[:, None]  # beam index, to see which beams are kept
        xyz[..., 1] = np.arange(1024)[None, :]  # column index
        xyz[..., 2] = rng
        return LidarScan(t_s=0.0, t_source_ns=0, range_m=rng, xyz_lidar_m=xyz, column_t_s=np.linspace(0, 0.1, 1024))

    odometry = LidarOdometry(LidarOdometryConfig(max_points=40000), T_VEHICLE_LIDAR)
    dense = odometry.points(scan(128))
    assert len(dense) == 64 * 512 and set(dense[:, 0] % 2) == {0} and set(dense[:, 1] % 2) == {0}
    sparse = odometry.points(scan(30))
    assert odometry.thinning(scan(30).range_m) == 1 and len(sparse) == 40 * 1024


def test_start_velocity_from_truth_is_the_speed_at_the_first_scan():
    """The velocity that seeds a replay at its first scan (a GPS at start): a boat at 1.7 m/s from the
    truth's first sample on reads 1.7 m/s there, not an average with the clamped end's standstill."""
    from companion.eval.trajectory import Trajectory
    from companion.replay import interpolate_velocity

    t_s = np.arange(0.0, 10.0, 0.1)
    T = np.tile(np.eye(4), (len(t_s), 1, 1))
    T[:, 0, 3] = 1.7 * t_s
    truth = Trajectory(t_s, T)
    for t in (0.0, 0.1, 5.0, 9.9):
        assert interpolate_velocity(truth, t) == pytest.approx([1.7, 0.0, 0.0], abs=1e-9)


def test_a_restart_from_an_uncertain_pose_is_pulled_onto_the_map(short_recording):
    """The daemon restarts Coastal-KISS from the cameras' output when its LiDAR comes back: 6 m off,
    the output claiming 5 m. Started with that covariance its registrations pull it onto the map;
    with its own 0.5 m start prior it gates them (10 sigma in the daemon's demo) and stays off."""
    from companion.config import CoastalKissConfig
    from companion.eval.trajectory import Trajectory
    from companion.frames import T_from_xyz_rpy
    from companion.lidar.coastal_kiss import get_estimator
    from companion.replay import T_vehicle_lidar, interpolate_pose
    from drivers.recording import open_recording

    rec = open_recording(short_recording)
    truth = Trajectory(*rec.truth())
    offset = T_from_xyz_rpy(4.8, -3.6, 0.0, 0.0, 0.0, 0.0)

    def final_error_m(cov_6x6) -> tuple[float, dict]:
        est = get_estimator(CoastalKissConfig(), rec.coastline_map(), T_vehicle_lidar(rec))
        estimates = []
        for i, scan in enumerate(rec.lidar_scans()):
            t_s = float(scan.column_t_s[-1])
            if i == 0:
                est.initialize(t_s, interpolate_pose(truth, t_s))
            elif i == 8:  # running on truth so far; now restarted from the other estimator's pose
                est.initialize(t_s, offset @ interpolate_pose(truth, t_s), None, cov_6x6)
            estimates.extend(est.add_scan(scan))
        last = estimates[-1]
        return float(np.linalg.norm(last.T_map_vehicle[:2, 3] - interpolate_pose(truth, last.t_s)[:2, 3])), est.stats

    wide = np.diag([25.0, 25.0, 0.04, 1e-4, 1e-4, 4e-4])
    error_wide_m, stats_wide = final_error_m(wide)
    error_narrow_m, stats_narrow = final_error_m(None)
    # measured: 0.34 m with the wide start (2 registrations accepted after it), 5.9 m without (1 gated)
    assert stats_narrow["registrations_gated"] >= 1 and error_narrow_m > 4.0
    assert stats_wide["registrations_accepted"] >= 3 and stats_wide["registrations_gated"] == 0
    assert error_wide_m < 1.0
