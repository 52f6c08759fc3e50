"""Velocity from odometry poses: a least-squares line through the last window of positions.

KISS-ICP's scan-to-scan jitter (0.1-0.3 m per sweep on open water) makes a displacement over 1 s
0.1-0.4 m/s noisy; a line fitted through 3 s of positions is 0.06-0.10 m/s (kaneohe, makalii, 90 s).
The fitted slope is the velocity at the window's mean time. It is brought to the newest pose by the
IMU's velocity change since then where there is an IMU (companion/lidar/inertial.py), otherwise by the
fitted yaw rate times that lag (a steady turn is a constant velocity in the turning frame; a change
of speed is then late by half the window).
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from companion.frames import rot_from_rpy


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
