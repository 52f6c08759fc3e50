"""SBG Ellipse-class MEMS IMU: the sbgECom log stream of a mission (IMU_SHORT 200 Hz, MAG and
EKF_EULER 50 Hz, STATUS and UTC_TIME 1 Hz), written with drivers.sbgecom.encode_log.

Samples are taken on the DEVICE clock (microseconds since power-up, free-running, drifting):
host_s = offset_s + scale * device_us * 1e-6 (the map stored in recording.yaml); the u32 wire time
wraps after 71.6 min of uptime, which a long power-up offset makes happen inside a mission.
Inertial data are in the unit's FRD measurement axes (its T_vehicle_sensor); the specific force is
that of the IMU's own position (lever arm included). Noise model and numbers: README.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.frames import R_NED_ENU
from companion.sim.config import ImuModel
from companion.sim.vessel import Vessel
from companion.sim.world import GRAVITY_MPS2
from drivers.sbgecom import EkfEuler, ImuShort, Mag, Status, UtcTime, encode_log

WRAP_US = 1 << 32
CHUNK = 20_000
_LEVER_DT_S = 1e-3
# EKF_EULER solution status: AHRS mode, attitude + heading valid, vertical reference + magnetometer used
EKF_STATUS_AHRS = 2 | 1 << 4 | 1 << 5 | 1 << 8 | 1 << 9
UTC_FREE_RUNNING_INVALID = 1 << 1  # clock state 1 (free-running) in bits 1-4, UTC status 0 (invalid)
STATUS_GENERAL_OK = 0x000F  # main power, IMU power, GPS power, settings OK


@dataclass(frozen=True)
class DeviceClockMap:
    offset_s: float
    scale: float

    def host_s(self, device_us):
        return self.offset_s + self.scale * np.asarray(device_us, dtype=float) * 1e-6

    def device_us(self, host_s) -> np.ndarray:
        return np.floor((np.asarray(host_s, dtype=float) - self.offset_s) / self.scale * 1e6).astype(np.int64)


@dataclass(frozen=True)
class ImuTruth:
    """What was generated (before wire quantisation), for tests and the README."""

    device_us: np.ndarray  # (N,) unwrapped
    accel_frd_mps2: np.ndarray  # (N, 3) measured (noise and bias included)
    gyro_frd_radps: np.ndarray
    gyro_bias_radps: np.ndarray  # (N, 3)
    accel_bias_mps2: np.ndarray


def device_clock(config: ImuModel, t0_s: float, seed: int) -> DeviceClockMap:
    """Device -> host map: uptime `power_up_s` at the mission start (drawn from the seed if unset)."""
    rng = np.random.default_rng([seed, 0xC10C])
    power_up_s = config.power_up_s if config.power_up_s is not None else float(rng.uniform(30.0, 4200.0))
    scale = 1.0 / (1.0 + config.clock_drift_ppm * 1e-6)  # the device clock runs fast by drift_ppm
    return DeviceClockMap(t0_s - scale * power_up_s, scale)


def simulate_imu(vessel: Vessel, config: ImuModel, t0_s: float, duration_s: float, seed: int):
    """(list of sbgECom logs in wire order, DeviceClockMap, ImuTruth) for [t0, t0 + duration]."""
    rng = np.random.default_rng([seed, 0x1A11])
    clock = device_clock(config, t0_s, seed)
    step_us = int(round(1e6 / config.rate_hz))
    first = -(-int(clock.device_us(t0_s)) // step_us) * step_us
    device_us = np.arange(first, int(clock.device_us(t0_s + duration_s)) + 1, step_us, dtype=np.int64)
    t = clock.host_s(device_us)
    T_vs = config.T_vehicle_sensor.matrix()
    accel, gyro, R_ned_sensor = _kinematics(vessel, T_vs, t)
    dt = step_us * 1e-6
    gyro_bias = _bias(
        rng,
        len(t),
        dt,
        np.radians(config.gyro_bias_initial_deg_s),
        np.radians(config.gyro_bias_instability_deg_h) / 3600.0,
        config.bias_correlation_s,
    )
    accel_bias = _bias(
        rng,
        len(t),
        dt,
        config.accel_bias_initial_mg * 1e-3 * GRAVITY_MPS2,
        config.accel_bias_instability_mg * 1e-3 * GRAVITY_MPS2,
        config.bias_correlation_s,
    )
    gyro_sigma = np.radians(config.gyro_arw_deg_rt_h) / 60.0 * np.sqrt(config.rate_hz)
    accel_sigma = config.accel_vrw_mps_rt_h / 60.0 * np.sqrt(config.rate_hz)
    gyro_m = gyro + gyro_bias + gyro_sigma * rng.standard_normal(gyro.shape)
    accel_m = accel + accel_bias + accel_sigma * rng.standard_normal(accel.shape)
    temperature = 38.0 + 2.0 * (1.0 - np.exp(-(t - t0_s) / 600.0)) + 0.05 * rng.standard_normal(len(t))
    logs = [
        ImuShort(int(us % WRAP_US), 0, tuple(a), tuple(g), float(c))
        for us, a, g, c in zip(device_us, accel_m.tolist(), gyro_m.tolist(), temperature)
    ]
    slow = _slow_logs(rng, config, device_us, accel_m, R_ned_sensor)
    ordered = _merge(device_us, logs, slow)
    return ordered, clock, ImuTruth(device_us, accel_m, gyro_m, gyro_bias, accel_bias)


def _kinematics(vessel: Vessel, T_vehicle_sensor: np.ndarray, t: np.ndarray):
    """True specific force and angular rate in the sensor axes, and R_ned_sensor, at host times."""
    R_vs, r_v = T_vehicle_sensor[:3, :3], T_vehicle_sensor[:3, 3]
    out = [np.empty((len(t), 3)), np.empty((len(t), 3)), np.empty((len(t), 3, 3))]
    for i in range(0, len(t), CHUNK):
        tc = t[i : i + CHUNK]
        s = vessel.state(tc)
        R = s.T_map_vehicle[:, :3, :3]
        lever = [vessel.state(tc + k * _LEVER_DT_S).T_map_vehicle[:, :3, :3] @ r_v for k in (-1, 1)]
        lever_accel = (lever[0] - 2.0 * (R @ r_v) + lever[1]) / _LEVER_DT_S**2
        f_map = s.accel_map_mps2 + lever_accel + [0.0, 0.0, GRAVITY_MPS2]
        R_ms = R @ R_vs
        out[0][i : i + CHUNK] = np.einsum("nji,nj->ni", R_ms, f_map)
        out[1][i : i + CHUNK] = s.omega_vehicle_radps @ R_vs  # R_vs^T omega_vehicle
        out[2][i : i + CHUNK] = R_NED_ENU @ R_ms
    return out


def _bias(rng, n: int, dt: float, initial: float, instability: float, tau_s: float) -> np.ndarray:
    """(n, 3) turn-on bias plus a first-order Gauss-Markov drift of steady-state std `instability`."""
    phi = np.exp(-dt / tau_s)
    drive = instability * np.sqrt(1.0 - phi**2) * rng.standard_normal((n, 3))
    drift = np.empty((n, 3))
    state = instability * rng.standard_normal(3)
    # exact AR(1) recursion, vectorised through a scaled cumulative sum in blocks
    for i in range(0, n, 4096):
        block = drive[i : i + 4096]
        k = np.arange(1, len(block) + 1)[:, None]
        scaled = np.cumsum(block * phi ** (-k + 1), axis=0) * phi ** (k - 1)
        drift[i : i + 4096] = state * phi**k + scaled
        state = drift[i + len(block) - 1]
    return initial * np.clip(rng.standard_normal(3), -2.5, 2.5) + drift


def _slow_logs(rng, config: ImuModel, device_us, accel_m, R_ned_sensor) -> list[tuple[int, object]]:
    """MAG and EKF_EULER at mag/ekf rates, STATUS and UTC_TIME at 1 Hz: (device us, log) pairs."""
    base_hz = round(1e6 / (device_us[1] - device_us[0])) if len(device_us) > 1 else config.rate_hz
    out = []
    dec, inc = np.radians(config.declination_deg), np.radians(config.inclination_deg)
    b_ned = np.array([np.cos(inc) * np.cos(dec), np.cos(inc) * np.sin(dec), np.sin(inc)])
    idx = np.arange(0, len(device_us), max(1, round(base_hz / config.mag_rate_hz)))
    field = np.einsum("nji,j->ni", R_ned_sensor[idx], b_ned) + config.mag_hard_iron
    field += config.mag_noise * rng.standard_normal(field.shape)
    out += [
        (int(device_us[i]), Mag(int(device_us[i] % WRAP_US), 0, tuple(f), tuple(accel_m[i])))
        for i, f in zip(idx, field.tolist())
    ]
    idx = np.arange(0, len(device_us), max(1, round(base_hz / config.ekf_rate_hz)))
    euler = _euler_frd_ned(R_ned_sensor[idx])
    rp_err = np.radians(config.ekf_roll_pitch_error_deg)
    hd_err = np.radians(config.ekf_heading_error_deg)
    dt = (device_us[idx[1]] - device_us[idx[0]]) * 1e-6 if len(idx) > 1 else 0.02
    err = _bias(rng, len(idx), dt, 0.0, 1.0, 60.0) * [rp_err, rp_err, 0.3 * hd_err]
    err[:, 2] += hd_err * np.clip(rng.standard_normal(), -2.0, 2.0)  # magnetic heading offset
    euler = euler + err
    euler[:, 2] = (euler[:, 2] + np.pi) % (2 * np.pi) - np.pi
    std = (rp_err, rp_err, hd_err)
    out += [
        (
            int(device_us[i]),
            EkfEuler(
                int(device_us[i] % WRAP_US),
                tuple(e),
                std,
                EKF_STATUS_AHRS,
                float(np.radians(config.declination_deg)),
                float(inc),
            ),
        )
        for i, e in zip(idx, euler.tolist())
    ]
    for i in np.arange(0, len(device_us), max(1, round(base_hz))):
        us = int(device_us[i])
        up = us // 1_000_000
        out.append((us, Status(us % WRAP_US, STATUS_GENERAL_OK, 0, 0, 0, up, 20)))
        out.append(
            (
                us,
                UtcTime(
                    us % WRAP_US,
                    UTC_FREE_RUNNING_INVALID,
                    1970,
                    1,
                    1 + up // 86400,
                    up // 3600 % 24,
                    up // 60 % 60,
                    up % 60,
                    us % 1_000_000 * 1000,
                    0,
                ),
            )
        )
    return out


def _euler_frd_ned(R: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw of R = Rz Ry Rx (NED <- FRD)."""
    return np.stack(
        [
            np.arctan2(R[:, 2, 1], R[:, 2, 2]),
            -np.arcsin(np.clip(R[:, 2, 0], -1, 1)),
            np.arctan2(R[:, 1, 0], R[:, 0, 0]),
        ],
        1,
    )


def _merge(device_us, imu_logs, slow) -> list:
    """All logs in wire order: by device time, the IMU sample first within a tick (stable)."""
    keyed = [(int(us), 0, k, log) for k, (us, log) in enumerate(zip(device_us, imu_logs))]
    keyed += [(us, 1, k, log) for k, (us, log) in enumerate(slow)]
    keyed.sort(key=lambda x: (x[0], x[1], x[2]))
    return [x[3] for x in keyed]


def write_sbg(path, logs) -> int:
    """Write the byte stream; returns its size in bytes."""
    data = b"".join(encode_log(log) for log in logs)
    with open(path, "wb") as f:
        f.write(data)
    return len(data)
