"""A WAM-V-like catamaran: a smooth route roughly parallel to the shore and wave-driven motion.

Times `t_s` are host (recording) seconds; the mission starts at t0_s. The state is analytic (sums of
sinusoids on a smoothing spline), so velocity, angular rate and specific force are exact
derivatives of the pose:
- route: the nominal polyline pushed along the distance-field gradient until its distance to the
  true waterline follows a smooth random profile (the preset's mean / max), then smoothed;
- along-route position s(t) = v t + slow surge oscillations;
- heave = the wave elevation at the boat, averaged over the hull;
- roll / pitch = the wave slope across / along the hull through a second-order response
  (natural period, damping), scaled to the preset's standard deviation over the mission;
- yaw = route heading + wave yaw + a slow autopilot hunt (the boat crabs: velocity stays on the route).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.ndimage import gaussian_filter1d

from companion.coastline_map import CoastlineMap
from companion.sim.config import MotionConfig, RouteConfig
from companion.sim.world import GRAVITY_MPS2, WaveField

ROUTE_STEP_M = 2.0


@dataclass(frozen=True)
class Route:
    """Planar route as a quintic spline of (approximately) arc length s [m]."""

    spline: object  # scipy BSpline, s -> (x, y)
    length_m: float
    shore_distance_m: np.ndarray  # (M,) distance to the true waterline at ROUTE_STEP_M spacing

    def xy(self, s_m, derivative: int = 0) -> np.ndarray:
        return self.spline(np.clip(s_m, 0.0, self.length_m), nu=derivative)


def plan_route(
    waterline_map: CoastlineMap,
    overhead_map: CoastlineMap,
    nominal_xy_m: np.ndarray,
    config: RouteConfig,
    needed_m: float,
    seed: int,
) -> Route:
    """Route of `needed_m` metres whose distance to the waterline follows the configured profile and
    which keeps out from under overhanging canopy (`overhead_map`: land or canopy seen from above)."""
    xy = _resample(nominal_xy_m, ROUTE_STEP_M)
    if len(xy) * ROUTE_STEP_M < needed_m:
        raise ValueError(
            f"the scene's route is {len(xy) * ROUTE_STEP_M:.0f} m long, the mission needs {needed_m:.0f} m"
        )
    profile = _standoff_profile(len(xy), config, np.random.default_rng([seed, 0x4077]))
    for _ in range(12):
        target = profile[np.minimum(np.arange(len(xy)), len(profile) - 1)]
        dist, grad = _distance_and_gradient(waterline_map, xy)
        xy = xy + np.clip(np.nan_to_num(target - dist), -4.0, 4.0)[:, None] * grad
        xy = _resample(gaussian_filter1d(xy, 6.0, axis=0, mode="nearest"), ROUTE_STEP_M)
    for _ in range(6):  # smoothing cuts bends: push those points back out to the minimum stand-offs
        xy = _push_out(xy, waterline_map, config.min_shore_distance_m)
        xy = _push_out(xy, overhead_map, config.min_canopy_distance_m)
        xy = _resample(gaussian_filter1d(xy, 2.0, axis=0, mode="nearest"), ROUTE_STEP_M)
    s = np.arange(len(xy)) * ROUTE_STEP_M
    spline = make_interp_spline(s, xy, k=5)
    return Route(spline, float(s[-1]), waterline_map.distance_to_coast_m(xy))


def _resample(xy: np.ndarray, step_m: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    xy, s = xy[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
    s_new = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(s_new, s, xy[:, 0]), np.interp(s_new, s, xy[:, 1])], 1)


def _standoff_profile(n: int, config: RouteConfig, rng) -> np.ndarray:
    """Smooth random distance profile with the configured mean and maximum (clipped at the minimum)."""
    s = np.arange(n) * ROUTE_STEP_M
    z = sum(
        rng.uniform(0.5, 1.0) * np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
        for lam in rng.uniform([500, 250, 120], [900, 400, 200])
    )
    mean, peak, low = config.mean_shore_distance_m, config.max_shore_distance_m, config.min_shore_distance_m
    d = mean + (peak - mean) * (z - z.mean()) / (z.max() - z.mean() + 1e-9)
    for _ in range(6):  # re-centre after clipping at the minimum
        d = np.clip(d + (mean - d.mean()), low, peak)
    return d


def _push_out(xy: np.ndarray, cmap: CoastlineMap, min_distance_m: float) -> np.ndarray:
    """Points closer than min_distance_m to cmap's coast (or on its land) moved up to 4 m seawards."""
    dist, grad = _distance_and_gradient(cmap, xy)
    return xy + np.clip(np.nan_to_num(min_distance_m - dist), 0.0, 4.0)[:, None] * grad


def _distance_and_gradient(cmap: CoastlineMap, xy: np.ndarray, h_m: float = 2.0):
    """Signed distance [m] (+ water) at xy and its unit gradient (seawards)."""
    dist = cmap.signed_distance_at(xy)
    gx = cmap.signed_distance_at(xy + [h_m, 0]) - cmap.signed_distance_at(xy - [h_m, 0])
    gy = cmap.signed_distance_at(xy + [0, h_m]) - cmap.signed_distance_at(xy - [0, h_m])
    grad = np.stack([gx, gy], 1)
    grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-9)
    return dist, grad


@dataclass(frozen=True)
class VesselState:
    """Arrays over N times: the vehicle frame (FLU) in the map frame (ENU) and its derivatives."""

    t_s: np.ndarray  # (N,) host time
    T_map_vehicle: np.ndarray  # (N, 4, 4)
    velocity_map_mps: np.ndarray  # (N, 3)
    accel_map_mps2: np.ndarray  # (N, 3)
    omega_vehicle_radps: np.ndarray  # (N, 3) angular rate in the vehicle frame
    rpy_rad: np.ndarray  # (N, 3) roll, pitch, yaw (map ENU, R = Rz Ry Rx)

    @property
    def specific_force_vehicle_mps2(self) -> np.ndarray:
        """(N, 3) what an accelerometer at the vehicle origin measures, vehicle axes."""
        f_map = self.accel_map_mps2 + [0.0, 0.0, GRAVITY_MPS2]
        return np.einsum("nji,nj->ni", self.T_map_vehicle[:, :3, :3], f_map)


class Vessel:
    """Ground-truth motion of the boat along a route through a wave field."""

    def __init__(
        self,
        route: Route,
        waves: WaveField,
        motion: MotionConfig,
        speed_mps: float,
        seed: int,
        duration_s: float,
        t0_s: float = 0.0,
    ):
        rng = np.random.default_rng([seed, 0xB0A7])
        self.t0_s = t0_s
        self.route, self.waves, self.motion, self.speed_mps = route, waves, motion, speed_mps
        self._surge = [
            (motion.surge_fraction * speed_mps / np.sqrt(2), 2 * np.pi / period, rng.uniform(0, 2 * np.pi))
            for period in rng.uniform([45.0, 17.0], [80.0, 30.0])
        ]
        hunt = 2 * np.pi / motion.yaw_hunt_period_s
        amp = np.radians(motion.yaw_hunt_amplitude_deg)
        self._hunt = [(amp, hunt, rng.uniform(0, 2 * np.pi)), (0.5 * amp, hunt / 2.7, rng.uniform(0, 2 * np.pi))]
        k = np.linalg.norm(waves.k_radpm, axis=1)
        hull = 0.5 * (motion.hull_length_m + motion.hull_beam_m)
        self._heave_gain = waves.amplitude_m * np.sinc(k * hull / (2 * np.pi))
        w = waves.omega_radps
        self._roll_rao = waves.amplitude_m * _rao(w, motion.roll_period_s, motion.damping_ratio)
        self._pitch_rao = waves.amplitude_m * _rao(w, motion.pitch_period_s, motion.damping_ratio)
        self._yaw_phase = rng.uniform(0, 2 * np.pi, len(w))
        self._gains = np.ones(3)
        t = np.arange(0.0, max(duration_s, 60.0), 0.25)
        raw = self._attitude(t)[0]  # mission time
        target = np.radians([motion.roll_std_deg, motion.pitch_std_deg, motion.yaw_wave_std_deg])
        self._gains = np.where(raw.std(axis=1) > 1e-12, target / np.maximum(raw.std(axis=1), 1e-12), 0.0)

    # --- along-route motion ---
    def _along(self, t):
        """Route position s(t) [m] (starting past the surge excursion) and its derivatives."""
        s0 = sum(b / w for b, w, _ in self._surge) + 1.0
        s, ds, dds = s0 + self.speed_mps * t, np.full_like(t, self.speed_mps), np.zeros_like(t)
        for b, w, ph in self._surge:
            s, ds, dds = s + b / w * np.sin(w * t + ph), ds + b * np.cos(w * t + ph), dds - b * w * np.sin(w * t + ph)
        return s, ds, dds

    def _planar(self, t):
        s, ds, dds = self._along(t)
        p, dp, ddp = (self.route.xy(s, n) for n in range(3))
        vel = dp * ds[:, None]
        acc = ddp * (ds**2)[:, None] + dp * dds[:, None]
        heading = np.arctan2(dp[:, 1], dp[:, 0])
        heading_rate = (dp[:, 0] * ddp[:, 1] - dp[:, 1] * ddp[:, 0]) / np.sum(dp**2, axis=1) * ds
        return p, vel, acc, heading, heading_rate

    def _wave_phase(self, t, p, vel, acc):
        """Phases at mission times t (the wave field's own time origin is the same t0)."""
        phase = p @ self.waves.k_radpm.T - t[:, None] * self.waves.omega_radps + self.waves.phase_rad
        return phase, vel @ self.waves.k_radpm.T - self.waves.omega_radps, acc @ self.waves.k_radpm.T

    def _attitude(self, t):
        """((3, N) wave roll, pitch, yaw before gains, their rates) and the planar quantities."""
        p, vel, acc, psi, dpsi = self._planar(t)
        ph, dph, _ = self._wave_phase(t, p, vel, acc)
        f = np.stack([np.cos(psi), np.sin(psi)], 1)
        left = np.stack([-np.sin(psi), np.cos(psi)], 1)
        k_f, k_l = f @ self.waves.k_radpm.T, left @ self.waves.k_radpm.T
        dk_f, dk_l = dpsi[:, None] * k_l, -dpsi[:, None] * k_f
        sin, cos = np.sin(ph), np.cos(ph)
        # slope across (left up: roll +), along (nose up: FLU pitch -)
        roll = -(k_l * sin) @ self._roll_rao
        droll = -(dk_l * sin + k_l * cos * dph) @ self._roll_rao
        pitch = (k_f * sin) @ self._pitch_rao
        dpitch = (dk_f * sin + k_f * cos * dph) @ self._pitch_rao
        yaw = (k_l * np.cos(ph + self._yaw_phase)) @ self._roll_rao
        dyaw = (dk_l * np.cos(ph + self._yaw_phase) - k_l * np.sin(ph + self._yaw_phase) * dph) @ self._roll_rao
        return np.stack([roll, pitch, yaw]), np.stack([droll, dpitch, dyaw]), (p, vel, acc, psi, dpsi, ph, dph)

    def state(self, t_s) -> VesselState:
        """The state at host times t_s (scalar or (N,))."""
        t_host = np.atleast_1d(np.asarray(t_s, dtype=float))
        t = t_host - self.t0_s
        ang, dang, (p, vel, acc, psi, dpsi, ph, dph) = self._attitude(t)
        ang, dang = ang * self._gains[:, None], dang * self._gains[:, None]
        _, _, ddph = self._wave_phase(t, p, vel, acc)
        hunt = sum(a * np.sin(w * t + q) for a, w, q in self._hunt)
        dhunt = sum(a * w * np.cos(w * t + q) for a, w, q in self._hunt)
        roll, pitch, yaw = ang[0], ang[1], psi + ang[2] + hunt
        droll, dpitch, dyaw = dang[0], dang[1], dpsi + dang[2] + dhunt
        z = np.cos(ph) @ self._heave_gain
        dz = -(np.sin(ph) * dph) @ self._heave_gain
        ddz = -(np.cos(ph) * dph**2 + np.sin(ph) * ddph) @ self._heave_gain
        R = _rot_zyx(roll, pitch, yaw)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = R
        T[:, :2, 3], T[:, 2, 3] = p, z
        sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
        omega = np.stack([droll - dyaw * sp, dpitch * cr + dyaw * sr * cp, -dpitch * sr + dyaw * cr * cp], 1)
        return VesselState(
            t_host, T, np.column_stack([vel, dz]), np.column_stack([acc, ddz]), omega, np.stack([roll, pitch, yaw], 1)
        )

    def pose_at(self, t_s) -> np.ndarray:
        """T_map_vehicle (4, 4) at a time, or (N, 4, 4) for an array of times."""
        T = self.state(t_s).T_map_vehicle
        return T[0] if np.ndim(t_s) == 0 else T


def _rao(omega, natural_period_s: float, damping: float) -> np.ndarray:
    r = omega * natural_period_s / (2 * np.pi)
    return 1.0 / np.sqrt((1 - r**2) ** 2 + (2 * damping * r) ** 2)


def _rot_zyx(roll, pitch, yaw) -> np.ndarray:
    """(N, 3, 3) Rz(yaw) Ry(pitch) Rx(roll), as companion.frames.rot_from_rpy, vectorised."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )
