"""WindowVelocity: the velocity Coastal-KISS reports, from a line through 3 s of odometry poses."""

import numpy as np

from companion.frames import T_from_xyz_rpy
from companion.lidar.velocity import WindowVelocity


def _turning_track(t_s: np.ndarray, speed_mps: float, yaw_rate_radps: float) -> np.ndarray:
    """Poses on a circle at constant speed, heading along the track."""
    yaw = yaw_rate_radps * t_s
    r = speed_mps / yaw_rate_radps
    return np.array([T_from_xyz_rpy(r * np.sin(a), r * (1 - np.cos(a)), 0.0, 0.0, 0.0, a) for a in yaw])


def test_velocity_in_a_steady_turn_is_rotated_on_to_the_newest_pose():
    # the SITL boat turns at up to 23 deg/s at waypoints: a line fit alone lags 1.5 s, i.e. 35 deg or
    # 1.1 m/s at 1.8 m/s; rotated by the fitted yaw rate only the chord's 4 % shortfall is left
    t_s = np.arange(0.0, 3.01, 0.1)
    speed, rate = 1.8, np.radians(23.0)
    v = WindowVelocity(3.0)
    for t, T in zip(t_s, _turning_track(t_s, speed, rate)):
        fit = v.update(t, T)
    out = fit.turned_to(t_s[-1])
    a = rate * t_s[-1]
    expected = speed * np.array([np.cos(a), np.sin(a), 0.0])
    assert np.linalg.norm(out - expected) < 0.05 * speed


def test_velocity_averages_out_scan_to_scan_jitter():
    # 0.2 m of white position noise per scan (KISS-ICP on a distant shore): a 1 s endpoint difference
    # would be 0.28 m/s RMS off; the 3 s line must be 3 x better
    rng = np.random.default_rng(0)
    t_s = np.arange(0.0, 60.0, 0.1)
    v = WindowVelocity(3.0)
    errors = []
    for t in t_s:
        T = T_from_xyz_rpy(1.5 * t + rng.normal(0, 0.2), -0.5 * t + rng.normal(0, 0.2), 0.0, 0.0, 0.0, 0.3)
        fit = v.update(t, T)
        if t > 3.0:
            out = fit.turned_to(t)
            errors.append(np.linalg.norm(out[:2] - [1.5, -0.5]))
    assert np.sqrt(np.mean(np.square(errors))) < 0.09


def test_no_fit_until_two_distinct_times_are_seen():
    v = WindowVelocity(3.0)
    T = T_from_xyz_rpy(5.0, 1.0, 0.0, 0.0, 0.0, 0.0)
    assert v.update(1.0, T) is None and v.update(1.0, T) is None
    fit = v.update(1.5, T_from_xyz_rpy(6.0, 1.0, 0.0, 0.0, 0.0, 0.0))
    assert np.allclose(fit.v_mid, [2.0, 0.0, 0.0]) and abs(fit.t_mid_s - 3.5 / 3.0) < 1e-12


def test_inertial_velocity_follows_a_change_of_speed_that_the_line_fit_lags():
    # the SITL boat brakes from 1.8 m/s to 0.2 m/s and speeds up again at a waypoint (1 m/s^2); a level
    # IMU (FRD, gravity in its specific force) at 10 Hz and KISS-ICP positions with 0.2 m of jitter at 5 Hz
    from companion.lidar.inertial import ImuHistory
    from companion.lidar.velocity import InertialVelocity
    from companion.types import ImuSample

    def accel(t):
        return -1.0 if 5.0 <= t < 6.6 else (1.0 if 8.0 <= t < 9.6 else 0.0)

    dt = 0.01
    t_fine = np.arange(0.0, 14.0, dt)
    a = np.array([accel(t) for t in t_fine])
    v = 1.8 + np.cumsum(a) * dt
    x = np.cumsum(v) * dt
    imu = ImuHistory(None)
    filt, line = InertialVelocity(imu, 0.5, 0.03, 0.005), WindowVelocity(3.0)
    rng = np.random.default_rng(1)
    g_odom = np.array([0.0, 0.0, -9.80665])
    err_filter, err_line = [], []
    next_imu = 0.0
    for k, t in enumerate(t_fine):
        if t >= next_imu - 1e-9:
            imu.add(ImuSample(t, int(t * 1e6), np.array([accel(t), 0.0, -9.80665]), np.zeros(3)))
            next_imu += 0.1
        if k % 20 == 0 and t > 0.0:
            T = T_from_xyz_rpy(x[k] + rng.normal(0, 0.2), rng.normal(0, 0.2), 0.0, 0.0, 0.0, 0.0)
            out = filt.update(t, T, g_odom)
            fit = line.update(t, T)
            if t > 4.0 and out is not None:
                err_filter.append(abs(out[0] - v[k]))
                err_line.append(abs(fit.turned_to(t)[0] - v[k]))
    assert len(err_filter) > 40
    assert max(err_line) > 0.6  # the line is 1.5 s late in the speed change
    # measured: line 1.22 m/s off at worst, the filter 0.10 m/s (0.04 RMS)
    assert max(err_filter) < 0.3 and np.sqrt(np.mean(np.square(err_filter))) < 0.12
