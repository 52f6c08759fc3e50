"""Steady-rate pose propagation between estimator updates.

The estimators deliver a PoseEstimate at 10 Hz or slower, some 10-300 ms after its capture time.
ArduPilot wants a steady 10-30 Hz. `PosePropagator` keeps the newest estimate as an anchor and
integrates the IMU from the anchor's capture time onwards (attitude from the gyro, velocity from the
specific force minus gravity), or holds a constant velocity when there is no IMU, so a pose can be
sampled at any time up to `max_age_s` after the anchor.

It also owns the output's reset_counter: it increments on every discontinuity of the stream the
autopilot sees (the estimator re-initialised, a correction jump over `reset_jump_m`, a change of
estimator, a resume after the output went stale).

Pure, synchronous and deterministic: the caller passes every time explicitly.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import gtsam
import numpy as np

from companion.types import ImuSample, PoseEstimate

GRAVITY_ENU_MPS2 = np.array([0.0, 0.0, -9.80665])
MAX_LEAD_S = 0.2  # how far an estimate may be stamped ahead of the output clock (a 10 Hz sweep is 0.1 s)


@dataclass(frozen=True)
class PropagatedPose:
    """The vehicle pose (FLU in map ENU) at t_s, propagated from the estimate captured at anchor_t_s."""

    t_s: float
    T_map_vehicle: np.ndarray  # (4, 4)
    velocity_map_mps: np.ndarray  # (3,)
    angular_rate_flu_radps: np.ndarray  # (3,) body rates, zero without IMU
    cov_6x6: np.ndarray  # the anchor's covariance grown by the propagation
    quality: int
    reset_counter: int
    source: str
    anchor_t_s: float
    newest_input_t_s: float  # capture time of the newest data that went into this pose

    @property
    def position_map_m(self) -> np.ndarray:
        return self.T_map_vehicle[:3, 3]


@dataclass
class _State:
    t_s: float
    R_map_vehicle: np.ndarray
    p_map_m: np.ndarray
    v_map_mps: np.ndarray
    omega_flu_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    f_flu_mps2: np.ndarray | None = None  # specific force of the last IMU sample; None = no IMU


class PosePropagator:
    """Anchor = newest estimate; output = anchor propagated with the IMU (or constant velocity)."""

    def __init__(
        self,
        T_vehicle_imu: np.ndarray | None = None,
        reset_jump_m: float = 2.0,
        max_age_s: float = 1.0,
        imu_buffer_s: float = 2.0,
        velocity_noise_mps: float = 0.2,
    ):
        """T_vehicle_imu maps the IMU's FRD sample axes into the vehicle FLU frame (config
        sensors.imu.T_vehicle_sensor); max_age_s is how far past its anchor a pose may be propagated;
        velocity_noise_mps grows the position covariance with the propagated time."""
        self.R_vehicle_imu = np.eye(3) if T_vehicle_imu is None else np.asarray(T_vehicle_imu)[:3, :3]
        self.reset_jump_m = reset_jump_m
        self.max_age_s = max_age_s
        self.imu_buffer_s = imu_buffer_s
        self.velocity_noise_mps = velocity_noise_mps
        self.reset_counter = 0
        self.resets: collections.Counter = collections.Counter()
        self.counters: collections.Counter = collections.Counter()
        self._imu: collections.deque[ImuSample] = collections.deque()
        self._anchor: PoseEstimate | None = None
        self._state: _State | None = None  # anchor integrated over the buffered IMU

    # ----- inputs ---------------------------------------------------------------------------------

    def add_imu(self, sample: ImuSample) -> None:
        """Buffer one IMU sample (time order expected; older or non-finite samples are dropped)."""
        if not (np.all(np.isfinite(sample.gyro_frd_radps)) and np.all(np.isfinite(sample.accel_frd_mps2))):
            self.counters["imu_nonfinite"] += 1
            return
        if self._imu and sample.t_s <= self._imu[-1].t_s:
            self.counters["imu_out_of_order"] += 1
            return
        self._imu.append(sample)
        while self._imu and self._imu[0].t_s < sample.t_s - self.imu_buffer_s:
            self._imu.popleft()
        if self._state is not None and sample.t_s > self._state.t_s:
            self._step(self._state, sample)

    def add_estimate(self, estimate: PoseEstimate) -> bool:
        """Make `estimate` the new anchor; returns True when it starts a new reset_counter."""
        if not np.all(np.isfinite(estimate.T_map_vehicle)) or not np.all(np.isfinite(estimate.velocity_map_mps)):
            self.counters["estimate_nonfinite"] += 1
            return False
        if self._anchor is not None and estimate.t_s <= self._anchor.t_s:
            self.counters["estimate_out_of_order"] += 1
            return False
        reason = self._discontinuity(estimate)
        t_now = max(estimate.t_s, self._imu[-1].t_s if self._imu else estimate.t_s)
        before = None if reason else self.sample(t_now)
        self._anchor = estimate
        self._state = self._integrate(estimate)
        if before is not None:  # a late estimate can move the output "now" more than at its capture time
            after = self.sample(t_now)
            if np.linalg.norm(after.position_map_m - before.position_map_m) > self.reset_jump_m:
                reason = "jump"
        if reason:
            self.reset_counter = (self.reset_counter + 1) % 256
            self.resets[reason] += 1
        self.counters["estimates"] += 1
        return bool(reason)

    def force_reset(self, reason: str) -> None:
        """Count a discontinuity the caller knows of (e.g. the estimator was re-initialised)."""
        self.reset_counter = (self.reset_counter + 1) % 256
        self.resets[reason] += 1

    # ----- output ---------------------------------------------------------------------------------

    @property
    def anchor(self) -> PoseEstimate | None:
        return self._anchor

    def is_stale(self, t_s: float) -> bool:
        return self._anchor is None or t_s - self._anchor.t_s > self.max_age_s

    def sample(self, t_s: float) -> PropagatedPose | None:
        """The pose at t_s, or None when there is no anchor, it is older than max_age_s, or t_s is more
        than MAX_LEAD_S before it. An estimate can be stamped a little ahead of the output clock (a
        LiDAR estimate is stamped at the end of its sweep): such a pose is extrapolated back."""
        if self.is_stale(t_s) or t_s < self._anchor.t_s - MAX_LEAD_S:
            return None
        a = self._anchor
        s = self._state if t_s >= self._state.t_s else self._integrate(a, until_s=t_s)
        dt = t_s - s.t_s  # < 0 only before the anchor itself
        R = s.R_map_vehicle @ gtsam.Rot3.Expmap(s.omega_flu_radps * dt).matrix()
        accel = np.zeros(3) if s.f_flu_mps2 is None else s.R_map_vehicle @ s.f_flu_mps2 + GRAVITY_ENU_MPS2
        v = s.v_map_mps + accel * dt
        p = s.p_map_m + s.v_map_mps * dt + 0.5 * accel * dt * dt
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        age_s = t_s - a.t_s
        cov = np.array(a.cov_6x6, dtype=float, copy=True)
        cov[[0, 1, 2], [0, 1, 2]] += (self.velocity_noise_mps * age_s) ** 2
        newest = max(a.t_s, self._imu[-1].t_s if self._imu else a.t_s)
        return PropagatedPose(
            t_s=t_s,
            T_map_vehicle=T,
            velocity_map_mps=v,
            angular_rate_flu_radps=s.omega_flu_radps.copy(),
            cov_6x6=cov,
            quality=a.quality,
            reset_counter=self.reset_counter,
            source=a.source,
            anchor_t_s=a.t_s,
            newest_input_t_s=min(newest, t_s),
        )

    # ----- internals ------------------------------------------------------------------------------

    def _discontinuity(self, estimate: PoseEstimate) -> str:
        prev = self._anchor
        if prev is None:
            return ""
        if estimate.source != prev.source:
            return "estimator_change"
        if estimate.reset_counter != prev.reset_counter:
            return "estimator_reset"
        if estimate.t_s - prev.t_s > self.max_age_s:
            return "resume_after_stale"
        predicted = self.sample(estimate.t_s)
        jump_m = np.linalg.norm(estimate.position_map_m - predicted.position_map_m)
        return "jump" if jump_m > self.reset_jump_m else ""

    def _integrate(self, estimate: PoseEstimate, until_s: float = np.inf) -> _State:
        """The estimate advanced over the buffered IMU samples after it, up to until_s."""
        state = _State(
            t_s=estimate.t_s,
            R_map_vehicle=np.array(estimate.T_map_vehicle[:3, :3], dtype=float),
            p_map_m=np.array(estimate.T_map_vehicle[:3, 3], dtype=float),
            v_map_mps=np.array(estimate.velocity_map_mps, dtype=float),
        )
        before = [s for s in self._imu if s.t_s <= estimate.t_s]
        if before:  # rates at the anchor: the last IMU sample at or before it
            state.omega_flu_radps = self.R_vehicle_imu @ before[-1].gyro_frd_radps
            state.f_flu_mps2 = self.R_vehicle_imu @ before[-1].accel_frd_mps2
        for sample in self._imu:
            if estimate.t_s < sample.t_s <= until_s:
                self._step(state, sample)
        return state

    def _step(self, s: _State, sample: ImuSample) -> None:
        """Advance the state to sample.t_s with the rates held since s.t_s, then take the sample's."""
        dt = sample.t_s - s.t_s
        if s.f_flu_mps2 is not None:
            accel = s.R_map_vehicle @ s.f_flu_mps2 + GRAVITY_ENU_MPS2
        else:
            accel = np.zeros(3)
        s.p_map_m = s.p_map_m + s.v_map_mps * dt + 0.5 * accel * dt * dt
        s.v_map_mps = s.v_map_mps + accel * dt
        s.R_map_vehicle = s.R_map_vehicle @ gtsam.Rot3.Expmap(s.omega_flu_radps * dt).matrix()
        s.omega_flu_radps = self.R_vehicle_imu @ sample.gyro_frd_radps
        s.f_flu_mps2 = self.R_vehicle_imu @ sample.accel_frd_mps2
        s.t_s = sample.t_s
