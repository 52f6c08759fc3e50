"""The IMU over the last seconds, in the vehicle (FLU) frame, for the LiDAR pipeline.

- Rotation between two times (gyro): KISS-ICP predicts each sweep with the motion of the previous one
  (constant velocity). A boat that starts or ends a 20-40 deg/s turn at a waypoint breaks that by
  2-4 deg per 0.1 s sweep, 3-7 m at 100 m range, enough for a false lock on a distant shore; the gyro
  measures the rotation itself. Only the prediction (and the deskew built on it) uses it: KISS-ICP
  still registers the sweep.
- Velocity and position increments between two times (gyro + accelerometer) in a fixed frame, for
  the velocity filter (companion/lidar/velocity.py).
"""

from __future__ import annotations

import collections

import numpy as np
from scipy.spatial.transform import Rotation

from companion.types import ImuSample

BUFFER_S = 2.0  # IMU history kept [s]
STEP_S = 0.005  # integration step [s]
MAX_GAP_S = 0.25  # an IMU gap longer than this inside the interval: no answer (the caller falls back)


class ImuHistory:
    """Buffers IMU samples (FRD sample axes) and integrates them in the vehicle (FLU) frame."""

    def __init__(self, T_vehicle_imu: np.ndarray | None):
        # IMU FRD sample axes -> vehicle FLU (an IMU mounted along the vehicle's axes when not given)
        self.R_vehicle_imu = np.diag([1.0, -1.0, -1.0]) if T_vehicle_imu is None else np.asarray(T_vehicle_imu)[:3, :3]
        self._t_s: collections.deque = collections.deque()
        self._omega_flu: collections.deque = collections.deque()
        self._f_flu: collections.deque = collections.deque()
        self.rejected = 0

    def add(self, sample: ImuSample) -> None:
        omega = np.asarray(sample.gyro_frd_radps, dtype=float)
        f = np.asarray(sample.accel_frd_mps2, dtype=float)
        if not (np.all(np.isfinite(omega)) and np.all(np.isfinite(f))) or (self._t_s and sample.t_s <= self._t_s[-1]):
            self.rejected += 1
            return
        self._t_s.append(float(sample.t_s))
        self._omega_flu.append(self.R_vehicle_imu @ omega)
        self._f_flu.append(self.R_vehicle_imu @ f)
        while self._t_s[-1] - self._t_s[0] > BUFFER_S:
            for q in (self._t_s, self._omega_flu, self._f_flu):
                q.popleft()

    @property
    def has_samples(self) -> bool:
        return bool(self._t_s)

    def rotation(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """R_vehicle(t0)_vehicle(t1) (3x3); None when the samples do not cover [t0, t1] within MAX_GAP_S."""
        steps = self._steps(t0_s, t1_s)
        return None if steps is None else steps[0][-1]

    def increments(
        self, t0_s: float, t1_s: float, R_frame_vehicle_t0: np.ndarray, g_frame_mps2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(dv, dp): the velocity change v(t1) - v(t0) [m/s] and the position change beyond v(t0) (t1 - t0)
        [m] that the IMU measured, in a fixed frame in which the vehicle's attitude at t0 is
        R_frame_vehicle_t0 and gravity is g_frame_mps2; None where the samples do not cover [t0, t1]."""
        steps = self._steps(t0_s, t1_s)
        if steps is None:
            return None
        R_t0_t, R_half, f_flu, dt_s = steps
        R_before = np.concatenate([np.eye(3)[None], R_t0_t[:-1]])
        a = np.einsum("ij,njk,nkl,nl->ni", R_frame_vehicle_t0, R_before, R_half, f_flu) + g_frame_mps2
        age_s = (t1_s - t0_s) - (np.arange(len(a)) + 0.5) * dt_s  # from each step's middle to t1
        return a.sum(axis=0) * dt_s, (a * age_s[:, None]).sum(axis=0) * dt_s

    def _steps(self, t0_s: float, t1_s: float):
        """(R_vehicle(t0)_vehicle after each step (n, 3, 3), each step's half rotation (n, 3, 3), the
        specific force at each step's middle (n, 3), step [s]) over [t0, t1], body rate and force
        interpolated linearly between samples; None when not covered."""
        if t1_s <= t0_s or len(self._t_s) < 2 or not self._covered(t0_s, t1_s):
            return None
        n = max(1, int(np.ceil((t1_s - t0_s) / STEP_S)))
        dt_s = (t1_s - t0_s) / n
        mid_s = t0_s + (np.arange(n) + 0.5) * dt_s
        t = np.asarray(self._t_s)
        omega = np.stack([np.interp(mid_s, t, w) for w in np.asarray(self._omega_flu).T], axis=1)
        f_flu = np.stack([np.interp(mid_s, t, f) for f in np.asarray(self._f_flu).T], axis=1)
        R_t0_t = np.empty((n, 3, 3))
        R = np.eye(3)
        for k, step in enumerate(Rotation.from_rotvec(omega * dt_s).as_matrix()):
            R = R @ step
            R_t0_t[k] = R
        return R_t0_t, Rotation.from_rotvec(0.5 * omega * dt_s).as_matrix(), f_flu, dt_s

    def _covered(self, t0_s: float, t1_s: float) -> bool:
        """No gap over MAX_GAP_S between the samples around [t0, t1] (or its ends)."""
        t = np.asarray(self._t_s)
        i0 = int(np.searchsorted(t, t0_s, side="right")) - 1  # the last sample at or before t0
        i1 = int(np.searchsorted(t, t1_s, side="left"))  # the first at or after t1
        knots = np.concatenate([[t0_s] if i0 < 0 else [], t[max(i0, 0) : i1 + 1], [t1_s] if i1 == len(t) else []])
        return bool(np.max(np.diff(knots)) <= MAX_GAP_S)
