"""Velocity from odometry poses, in the odometry frame.

- WindowVelocity (no IMU): KISS-ICP's scan-to-scan jitter (0.1-0.3 m per sweep on open water) makes a
  displacement over 1 s 0.1-0.4 m/s noisy; a least-squares line through 3 s of positions is
  0.06-0.10 m/s (kaneohe, makalii, 90 s). Its slope is the velocity at the window's mean time, turned
  to the newest pose by the fitted yaw rate (a steady turn is a constant velocity in the turning
  frame); a change of speed stays late by half the window.
- InertialVelocity (with IMU samples): a Kalman filter over position, velocity and accelerometer bias
  with the IMU's increments between poses as input, which follows a change of speed at once.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from companion.frames import rot_from_rpy
from companion.lidar.inertial import ImuHistory


@dataclass(frozen=True)
class VelocityFit:
    """The fitted line: velocity v_mid [m/s, odometry frame] at t_mid_s, and the yaw rate [rad/s]."""

    t_mid_s: float
    v_mid: np.ndarray
    yaw_rate_radps: float

    def turned_to(self, t_s: float) -> np.ndarray:
        """v_mid rotated by the yaw rate over t_s - t_mid_s: the velocity at t_s in a steady turn."""
        return rot_from_rpy(0.0, 0.0, self.yaw_rate_radps * (t_s - self.t_mid_s)) @ self.v_mid


class WindowVelocity:
    """A line through the odometry positions of the last window_s."""

    def __init__(self, window_s: float):
        self.window_s = float(window_s)
        self._samples: collections.deque = collections.deque()  # (t_s, p_odom_m, yaw_odom_rad)

    def update(self, t_s: float, T_odom_vehicle: np.ndarray) -> VelocityFit | None:
        """Add a pose; the fit over the window (None until two distinct times are in it)."""
        yaw_rad = float(np.arctan2(T_odom_vehicle[1, 0], T_odom_vehicle[0, 0]))
        self._samples.append((float(t_s), T_odom_vehicle[:3, 3].copy(), yaw_rad))
        while self._samples[-1][0] - self._samples[0][0] > self.window_s:
            self._samples.popleft()
        t = np.array([s[0] for s in self._samples])
        dt_s = t - t.mean()
        if len(t) < 2 or not np.any(dt_s):
            return None
        p = np.array([s[1] for s in self._samples])
        yaw = np.unwrap([s[2] for s in self._samples])
        return VelocityFit(float(t.mean()), _slope(dt_s, p), float(_slope(dt_s, yaw)))


def _slope(dt_s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares slope of y (n, ...) over centred times dt_s (n,)."""
    return np.tensordot(dt_s, y - y.mean(axis=0), axes=(0, 0)) / float(dt_s @ dt_s)


class InertialVelocity:
    """Kalman filter per axis of the odometry frame over [position, velocity, accelerometer bias]:
    the IMU's velocity and position increments between sweeps (rotated with KISS-ICP's attitude) are
    the input, KISS-ICP's position the measurement. The velocity then follows a change of speed at
    once, where the line fit is late by half its window; the bias state takes up gravity leaking
    through the tilt of the odometry frame and the accelerometer's own bias."""

    def __init__(
        self,
        imu: ImuHistory,
        position_sigma_m: float,
        accel_noise_mps2_per_sqrt_hz: float,
        bias_walk_mps2_per_sqrt_s: float,
    ):
        self.imu = imu
        self.r_m2 = position_sigma_m**2
        self.q_accel = accel_noise_mps2_per_sqrt_hz**2
        self.q_bias = bias_walk_mps2_per_sqrt_s**2
        self._x: np.ndarray | None = None  # (3 axes, [p, v, b])
        self._P: np.ndarray | None = None  # (3 axes, 3, 3)
        self._last: tuple[float, np.ndarray] | None = None  # (t_s, R_odom_vehicle)

    def update(self, t_s: float, T_odom_vehicle: np.ndarray, g_odom_mps2: np.ndarray) -> np.ndarray | None:
        """The velocity [m/s, odometry frame] at t_s after this pose; None while the IMU does not cover
        the time since the previous pose (the filter then starts again)."""
        last, self._last = self._last, (float(t_s), T_odom_vehicle[:3, :3].copy())
        p_m = T_odom_vehicle[:3, 3]
        increments = None if last is None else self.imu.increments(last[0], t_s, last[1], g_odom_mps2)
        if increments is None:
            self._start(p_m)
            return None
        self._predict(t_s - last[0], *increments)
        self._correct(p_m)
        return self._x[:, 1].copy()

    def _start(self, p_m: np.ndarray) -> None:
        self._x = np.column_stack([p_m, np.zeros(3), np.zeros(3)])
        self._P = np.broadcast_to(np.diag([self.r_m2, 3.0**2, 0.3**2]), (3, 3, 3)).copy()

    def _predict(self, T: float, dv: np.ndarray, dp: np.ndarray) -> None:
        F = np.array([[1.0, T, -0.5 * T * T], [0.0, 1.0, -T], [0.0, 0.0, 1.0]])
        self._x = self._x @ F.T + np.column_stack([dp, dv, np.zeros(3)])
        Q = self.q_accel * np.array([[T**3 / 3, T**2 / 2, 0.0], [T**2 / 2, T, 0.0], [0.0, 0.0, 0.0]])
        Q[2, 2] = self.q_bias * T
        self._P = F @ self._P @ F.T + Q

    def _correct(self, p_m: np.ndarray) -> None:
        S = self._P[:, 0, 0] + self.r_m2  # (3,)
        K = self._P[:, :, 0] / S[:, None]  # (3 axes, 3)
        self._x = self._x + K * (p_m - self._x[:, 0])[:, None]
        self._P = self._P - K[:, :, None] * self._P[:, 0, :][:, None, :]
