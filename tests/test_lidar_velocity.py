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
