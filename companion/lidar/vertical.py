"""The IMU's own vertical reference (SBG EKF roll/pitch against gravity) for levelling the satellite view.

The water plane gives the tilt of the water patch around the boat, which waves tilt as well (makalii,
Hs 1 m: 0.64 deg std against gravity), and a beach turns a tilt error d into a first hit r d / slope
off along its ray (50 m away on a 1:12 beach, 0.64 deg: 6.7 m). The unit's EKF attitude, rotated from
its own FRD axes into the vehicle frame, is interpolated at the scan's end; a sample without the
attitude-valid flag, with a roll/pitch sigma over max_std_deg or non-finite is not used.
"""

from __future__ import annotations

import collections

import numpy as np

from companion.config import VerticalReferenceConfig
from companion.frames import R_FLU_FRD, R_enu_vehicle_from_imu_euler, rpy_from_rot
from companion.types import AttitudeSample

ATTITUDE_VALID = 1 << 4  # SBG solution status flag
BUFFER_S = 2.0


class VerticalReference:
    """Buffers the vehicle's roll/pitch [rad] from the IMU's attitude samples."""

    def __init__(self, params: VerticalReferenceConfig, T_vehicle_imu: np.ndarray | None):
        self.params = params
        self.R_vehicle_imu = R_FLU_FRD if T_vehicle_imu is None else np.asarray(T_vehicle_imu)[:3, :3]
        self._t_s: collections.deque = collections.deque()
        self._roll_pitch_rad: collections.deque = collections.deque()

    def add(self, sample: AttitudeSample) -> bool:
        """Keep a valid sample; False (not kept) for an invalid, uncertain, non-finite or late one."""
        angles = np.array([sample.roll_rad, sample.pitch_rad, sample.yaw_ned_rad], dtype=float)
        std_rad = np.asarray(sample.std_rad, dtype=float)[:2]
        if (
            not sample.solution_status & ATTITUDE_VALID
            or not np.all(np.isfinite(angles))
            or not np.all(std_rad <= np.radians(self.params.max_std_deg))
            or (self._t_s and sample.t_s <= self._t_s[-1])
        ):
            return False
        roll, pitch, _ = rpy_from_rot(R_enu_vehicle_from_imu_euler(*angles, self.R_vehicle_imu))
        self._t_s.append(float(sample.t_s))
        self._roll_pitch_rad.append((roll, pitch))
        while self._t_s[-1] - self._t_s[0] > BUFFER_S:
            self._t_s.popleft()
            self._roll_pitch_rad.popleft()
        return True

    def roll_pitch_at(self, t_s: float) -> tuple[float, float] | None:
        """Vehicle roll, pitch [rad] at t_s: linear between the samples around it, or the nearest one
        (the last, for a scan that ends before the next sample arrives); None if it is further than
        max_age_s away."""
        if not self._t_s:
            return None
        t = np.asarray(self._t_s)
        i = int(np.searchsorted(t, t_s))
        near = [j for j in (i - 1, i) if 0 <= j < len(t) and abs(t[j] - t_s) <= self.params.max_age_s]
        if not near:
            return None
        rp = np.asarray(self._roll_pitch_rad)
        if len(near) == 1:
            return tuple(float(v) for v in rp[near[0]])
        a = (t_s - t[i - 1]) / (t[i] - t[i - 1])
        return tuple(float(v) for v in (1 - a) * rp[i - 1] + a * rp[i])
