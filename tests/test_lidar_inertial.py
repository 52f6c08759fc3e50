"""ImuHistory and the gyro-predicted KISS-ICP rotation; the IMU attitude as the satellite view's vertical reference."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.config import CoastalKissConfig, VerticalReferenceConfig
from companion.frames import R_NED_ENU, T_from_xyz_rpy, rot_from_rpy, rpy_from_rot
from companion.lidar.coastal_kiss import get_estimator
from companion.lidar.inertial import ImuHistory
from companion.lidar.vertical import ATTITUDE_VALID, VerticalReference
from companion.lidar.water_plane import WaterPlane
from companion.types import AttitudeSample, ImuSample


def _imu(t_s: float, gyro_frd_radps, accel_frd_mps2=(0.0, 0.0, -9.80665)) -> ImuSample:
    return ImuSample(
        t_s, int(t_s * 1e6), np.asarray(accel_frd_mps2, dtype=float), np.asarray(gyro_frd_radps, dtype=float)
    )


def test_rotation_integrates_a_ramping_yaw_rate_in_the_vehicle_frame():
    # a turn that starts: yaw rate ramps 0 -> 40 deg/s over 1 s, sampled at 10 Hz (SIM_STATE's rate);
    # FRD z down, so a left (positive FLU) turn is a negative FRD z rate
    gyro = ImuHistory(None)
    ramp_radps2 = np.radians(40.0)
    for t in np.arange(0.0, 1.01, 0.1):
        gyro.add(_imu(t, [0.0, 0.0, -ramp_radps2 * t]))
    R = gyro.rotation(0.45, 0.55)
    yaw_true = 0.5 * ramp_radps2 * (0.55**2 - 0.45**2)
    np.testing.assert_allclose(Rotation.from_matrix(R).as_rotvec(), [0.0, 0.0, yaw_true], atol=1e-6)


def test_rotation_composes_roll_and_yaw_rates_about_the_body_axes():
    gyro = ImuHistory(None)
    w_frd = np.array([0.3, 0.0, -0.5])
    for t in np.arange(0.0, 1.01, 0.05):
        gyro.add(_imu(t, w_frd))
    w_flu = np.array([0.3, 0.0, 0.5])
    np.testing.assert_allclose(gyro.rotation(0.2, 0.7), Rotation.from_rotvec(0.5 * w_flu).as_matrix(), atol=1e-9)


def test_rotation_is_none_where_the_gyro_does_not_cover_the_interval():
    gyro = ImuHistory(None)
    assert gyro.rotation(0.0, 0.1) is None and not gyro.has_samples
    for t in (0.0, 0.1, 0.2, 0.8, 0.9):  # a 0.6 s gap (a dropped IMU link)
        gyro.add(_imu(t, [0.0, 0.0, 0.1]))
    assert gyro.rotation(0.05, 0.15) is not None
    assert gyro.rotation(0.3, 0.4) is None  # inside the gap
    assert gyro.rotation(0.85, 1.5) is None  # beyond the newest sample
    gyro.add(_imu(0.95, [np.nan, 0.0, 0.0]))
    gyro.add(_imu(0.5, [0.0, 0.0, 0.0]))  # older than the newest
    assert gyro.rejected == 2


def test_odometry_prediction_takes_the_gyro_rotation():
    import gtsam
    from lidar_scenes import T_VEHICLE_LIDAR

    from companion.config import LidarOdometryConfig
    from companion.lidar.odometry import LidarOdometry

    odometry = LidarOdometry(LidarOdometryConfig(), T_VEHICLE_LIDAR)
    xi = np.array([0.0, 0.0, 0.0, 0.18, 0.0, 0.0])  # straight ahead at 1.8 m/s
    odometry.kiss.last_delta = gtsam.Pose3.Expmap(xi).matrix()
    odometry._t_end_s, odometry._dt_last_s = 10.1, 0.1
    R_v = Rotation.from_euler("z", 4.0, degrees=True).as_matrix()  # the turn started: 4 deg in 0.1 s
    odometry._predict_rotation(R_v)
    R_l = T_VEHICLE_LIDAR[:3, :3].T @ R_v @ T_VEHICLE_LIDAR[:3, :3]
    np.testing.assert_allclose(odometry.kiss.last_delta[:3, :3], R_l, atol=1e-12)
    np.testing.assert_allclose(odometry.kiss.last_delta[:3, 3], [0.18, 0.0, 0.0], atol=1e-12)
    odometry._predict_rotation(None)
    assert odometry.gyro_predictions == 1 and odometry.gyro_fallbacks == 1


def test_odometry_prediction_is_capped_to_the_boats_top_speed():
    import gtsam
    from lidar_scenes import T_VEHICLE_LIDAR

    from companion.config import LidarOdometryConfig
    from companion.lidar.odometry import LidarOdometry

    odometry = LidarOdometry(LidarOdometryConfig(max_speed_mps=10.0), T_VEHICLE_LIDAR)
    odometry.kiss.last_delta = gtsam.Pose3.Expmap(np.array([0.0, 0.0, 0.1, 3.0, 4.0, 0.0])).matrix()  # 50 m/s
    odometry._cap_speed(0.1)
    assert abs(np.linalg.norm(odometry.kiss.last_delta[:3, 3]) - 1.0) < 1e-9 and odometry.speed_capped == 1
    R = np.array(odometry.kiss.last_delta[:3, :3])
    odometry._cap_speed(0.1)  # within the cap now: untouched
    np.testing.assert_allclose(odometry.kiss.last_delta[:3, :3], R)
    assert odometry.speed_capped == 1


def test_odometry_predicts_with_the_mean_velocity_of_the_last_sweeps():
    """An along-shore oscillation of KISS-ICP's steps (0.1, 0.3 m per 0.1 s) is predicted at its mean,
    2 m/s, also over a 0.2 s gap; with prediction_window 1 the last step alone (stock KISS-ICP)."""
    import gtsam
    from lidar_scenes import T_VEHICLE_LIDAR

    from companion.config import LidarOdometryConfig
    from companion.lidar.odometry import LidarOdometry

    def after_steps(window: int, gap_s: float) -> np.ndarray:
        odometry = LidarOdometry(LidarOdometryConfig(prediction_window=window), T_VEHICLE_LIDAR)
        for k, step_m in enumerate([0.5, 0.1, 0.3, 0.1, 0.3]):  # the first, from far off, leaves the window
            odometry.kiss.last_delta = gtsam.Pose3.Expmap(np.array([0, 0, 0.01, step_m, 0, 0])).matrix()
            odometry._t_end_s, odometry._dt_last_s = 10.0 + 0.1 * k, 0.1
            odometry._remember_velocity()
        odometry._smooth_translation()
        odometry._rescale_motion(odometry._t_end_s + gap_s)
        return gtsam.Pose3.Logmap(gtsam.Pose3(odometry.kiss.last_delta))

    np.testing.assert_allclose(after_steps(4, 0.1)[3:], [0.2, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(after_steps(4, 0.2)[3:], [0.4, 0.0, 0.0], atol=2e-3)
    assert after_steps(4, 0.1)[2] == pytest.approx(0.01, abs=1e-9)  # the rotation stays KISS-ICP's
    np.testing.assert_allclose(after_steps(1, 0.1)[3:], [0.3, 0.0, 0.0], atol=1e-3)


# an SBG mounted upside down and turned 90 deg about z (yaw) on the vehicle: vehicle <- IMU axes
R_VEHICLE_IMU = rot_from_rpy(np.pi, 0.0, np.pi / 2)


def _attitude(
    t_s: float, roll_deg: float, pitch_deg: float, status: int = ATTITUDE_VALID | 2, std_deg: float = 0.1
) -> AttitudeSample:
    """The EKF_EULER sample such a unit reports for the vehicle at roll/pitch (FLU/ENU), heading 30 deg."""
    R_enu_vehicle = rot_from_rpy(np.radians(roll_deg), np.radians(pitch_deg), np.radians(60.0))
    roll, pitch, yaw = rpy_from_rot(R_NED_ENU @ R_enu_vehicle @ R_VEHICLE_IMU)
    return AttitudeSample(t_s, int(t_s * 1e6), roll, pitch, yaw, np.radians([std_deg, std_deg, 1.0]), status)


def test_vertical_reference_gives_the_vehicles_roll_and_pitch_between_samples():
    ref = VerticalReference(VerticalReferenceConfig(), T_from_xyz_rpy(0, 0, 0, *rpy_from_rot(R_VEHICLE_IMU)))
    assert ref.add(_attitude(10.00, 2.0, -1.0)) and ref.add(_attitude(10.02, 3.0, -2.0))
    roll, pitch = np.degrees(ref.roll_pitch_at(10.01))
    assert roll == pytest.approx(2.5, abs=1e-6) and pitch == pytest.approx(-1.5, abs=1e-6)
    assert np.degrees(ref.roll_pitch_at(10.09)) == pytest.approx([3.0, -2.0], abs=1e-6)  # the last, 70 ms on
    assert ref.roll_pitch_at(10.2) is None and ref.roll_pitch_at(9.8) is None  # further than max_age_s


def test_vertical_reference_drops_invalid_uncertain_nan_and_late_samples():
    ref = VerticalReference(VerticalReferenceConfig(max_std_deg=0.5), None)
    assert not ref.add(_attitude(1.0, 2.0, 0.0, status=2))  # attitude-valid flag clear (aligning)
    assert not ref.add(_attitude(1.0, 2.0, 0.0, std_deg=2.0))
    assert not ref.add(_attitude(1.0, float("nan"), 0.0))
    assert ref.roll_pitch_at(1.0) is None
    assert ref.add(_attitude(1.0, 2.0, 0.0)) and not ref.add(_attitude(0.99, 2.0, 0.0))


def test_satellite_view_is_levelled_by_the_imu_where_its_attitude_is_fresh():
    """With fresh IMU attitude the shoreline is levelled by its roll/pitch, not by the wave-tilted
    water plane; 0.2 s after the last sample, by the plane again; without either, by the prediction.
    The height is always the smoother's."""
    est = get_estimator(
        CoastalKissConfig(mode="water-plane", vertical_reference={"enabled": True}),
        None,
        np.eye(4),
        T_from_xyz_rpy(0, 0, 0, *rpy_from_rot(R_VEHICLE_IMU)),
    )
    for t in np.arange(0.0, 1.0, 0.02):
        est.add_attitude(_attitude(t, 1.5, -0.5))
    est.add_attitude(_attitude(1.0, 1.5, -0.5, status=2))
    plane = WaterPlane(np.radians(0.8), np.radians(0.3), 1.2, np.eye(3), 100, 100, 0.05)
    T_pred = T_from_xyz_rpy(3.0, 4.0, 1.5, np.radians(0.2), np.radians(0.1), 0.4)
    level = est._level(0.95, plane, T_pred)
    np.testing.assert_allclose([np.degrees(level[0]), np.degrees(level[1]), level[2]], [1.5, -0.5, 1.5], atol=1e-6)
    assert est._level(1.2, plane, T_pred) == (plane.roll_rad, plane.pitch_rad, 1.5)
    np.testing.assert_allclose(est._level(1.2, None, T_pred), (np.radians(0.2), np.radians(0.1), 1.5), atol=1e-9)
    assert est.stats["attitude"] == 51 and est.stats["attitude_rejected"] == 1 and est.stats["levelled_by_imu"] == 1
    off = get_estimator(CoastalKissConfig(mode="water-plane"), None, np.eye(4))  # off by default
    off.add_attitude(_attitude(0.95, 1.5, -0.5))
    assert off._level(0.95, plane, T_pred) == (plane.roll_rad, plane.pitch_rad, 1.5)
