"""ImuHistory and the gyro-predicted KISS-ICP rotation."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.lidar.inertial import ImuHistory
from companion.types import ImuSample


def _imu(t_s: float, gyro_frd_radps, accel_frd_mps2=(0.0, 0.0, -9.80665)) -> ImuSample:
    return ImuSample(t_s, int(t_s * 1e6), np.asarray(accel_frd_mps2, dtype=float), np.asarray(gyro_frd_radps, dtype=float))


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
