"""The IMU's gyro over the last seconds: the vehicle's rotation between two times, for KISS-ICP's
motion prediction.

KISS-ICP predicts each sweep with the motion of the previous one (constant velocity). A boat that
starts or ends a 20-40 deg/s turn at a waypoint breaks that by 2-4 deg per 0.1 s sweep, 3-7 m at
100 m range, enough for a false lock on a distant shore; the gyro measures the rotation itself.
Only the prediction (and the deskew built on it) uses it: KISS-ICP still registers the sweep.
"""
from __future__ import annotations

import collections

import numpy as np
from scipy.spatial.transform import Rotation

from companion.types import ImuSample

BUFFER_S = 2.0  # gyro history kept [s]
STEP_S = 0.005  # integration step [s]
MAX_GAP_S = 0.25  # an IMU gap longer than this inside the interval: no answer (the caller falls back)


class ImuHistory:
    """Buffers IMU samples (FRD sample axes) and integrates the gyro in the vehicle (FLU) frame."""

    def __init__(self, T_vehicle_imu: np.ndarray | None):
        # IMU FRD sample axes -> vehicle FLU (an IMU mounted along the vehicle's axes when not given)
        self.R_vehicle_imu = np.diag([1.0, -1.0, -1.0]) if T_vehicle_imu is None else np.asarray(T_vehicle_imu)[:3, :3]
        self._t_s: collections.deque = collections.deque()
        self._omega_flu: collections.deque = collections.deque()
        self.rejected = 0

    def add(self, sample: ImuSample) -> None:
        omega = np.asarray(sample.gyro_frd_radps, dtype=float)
        if not np.all(np.isfinite(omega)) or (self._t_s and sample.t_s <= self._t_s[-1]):
            self.rejected += 1
            return
        self._t_s.append(float(sample.t_s))
        self._omega_flu.append(self.R_vehicle_imu @ omega)
        while self._t_s[-1] - self._t_s[0] > BUFFER_S:
            self._t_s.popleft()
            self._omega_flu.popleft()

    @property
    def has_samples(self) -> bool:
        return bool(self._t_s)

    def rotation(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """R_vehicle(t0)_vehicle(t1) (3x3); None when the samples do not cover [t0, t1] within MAX_GAP_S."""
        if t1_s <= t0_s or len(self._t_s) < 2 or not self._covered(t0_s, t1_s):
            return None
        n = max(1, int(np.ceil((t1_s - t0_s) / STEP_S)))
        dt_s = (t1_s - t0_s) / n
        mid_s = t0_s + (np.arange(n) + 0.5) * dt_s
        t = np.asarray(self._t_s)
        omega = np.stack([np.interp(mid_s, t, w) for w in np.asarray(self._omega_flu).T], axis=1)
        R = np.eye(3)
        for step in Rotation.from_rotvec(omega * dt_s).as_matrix():
            R = R @ step
        return R

    def _covered(self, t0_s: float, t1_s: float) -> bool:
        """No gap over MAX_GAP_S between the samples around [t0, t1] (or its ends)."""
        t = np.asarray(self._t_s)
        i0 = int(np.searchsorted(t, t0_s, side="right")) - 1  # the last sample at or before t0
        i1 = int(np.searchsorted(t, t1_s, side="left"))  # the first at or after t1
        knots = np.concatenate([[t0_s] if i0 < 0 else [], t[max(i0, 0):i1 + 1], [t1_s] if i1 == len(t) else []])
        return bool(np.max(np.diff(knots)) <= MAX_GAP_S)
