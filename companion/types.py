"""The typed measurements that drivers produce and estimators consume, and the estimators' output.

Every measurement carries `t_s`, the host-monotonic capture time in seconds (the companion's one
clock; in replay and simulation, the recording's clock), and its source timestamp as the sensor
reported it. Frames are part of the field names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ImuSample:
    """One inertial sample in the IMU's body FRD axes."""

    t_s: float
    t_source_us: int
    accel_frd_mps2: np.ndarray  # (3,) specific force
    gyro_frd_radps: np.ndarray  # (3,)
    temperature_c: float = float("nan")
    status: int = 0


@dataclass(frozen=True)
class MagSample:
    """Calibrated magnetic field in the IMU's body FRD axes (arbitrary units, |B| about 1)."""

    t_s: float
    t_source_us: int
    field_frd: np.ndarray  # (3,)
    status: int = 0


@dataclass(frozen=True)
class AttitudeSample:
    """The IMU's own attitude solution (SBG EKF_EULER): NED/FRD Euler angles, yaw true north."""

    t_s: float
    t_source_us: int
    roll_rad: float
    pitch_rad: float
    yaw_ned_rad: float
    std_rad: np.ndarray  # (3,) roll, pitch, yaw 1-sigma
    solution_status: int = 0


@dataclass(frozen=True)
class LidarScan:
    """One complete, destaggered LiDAR sweep in the sensor frame (x forward, y left, z up).

    Rows are beams from the top (highest elevation) to the bottom, columns azimuth samples.
    A range of 0 means no return.
    """

    t_s: float  # capture time of the first column
    t_source_ns: int
    range_m: np.ndarray  # (H, W) float32, 0 = no return
    xyz_lidar_m: np.ndarray  # (H, W, 3) float32, zeros where no return
    column_t_s: np.ndarray  # (W,) capture time of each column, host clock
    reflectivity: np.ndarray | None = None  # (H, W) uint16/uint8 where the profile has it
    beam_altitude_rad: np.ndarray | None = None  # (H,) elevation of each beam
    frame_id: int = 0
    complete: bool = True


@dataclass(frozen=True)
class CameraFrame:
    t_s: float
    t_source_s: float
    camera: str
    image_bgr: np.ndarray  # (H, W, 3) uint8
    frame_index: int = 0
    labels: np.ndarray | None = None  # (H, W) uint8 ground-truth label image (simulation), else None


@dataclass(frozen=True)
class PoseEstimate:
    """An estimator's pose of the vehicle frame (FLU) in the map frame (local ENU at the map origin).

    cov_6x6 is ordered (x_e, y_n, z_u, rot_x, rot_y, rot_z): position in the map frame [m^2],
    rotation as a right perturbation of R_map_vehicle [rad^2].
    quality: 0 (do not use) .. 100. reset_counter changes at every discontinuity of the estimate.
    """

    t_s: float
    T_map_vehicle: np.ndarray  # (4, 4)
    velocity_map_mps: np.ndarray  # (3,)
    cov_6x6: np.ndarray  # (6, 6)
    quality: int
    reset_counter: int = 0
    source: str = ""
    diagnostics: dict = field(default_factory=dict)

    @property
    def position_map_m(self) -> np.ndarray:
        return self.T_map_vehicle[:3, 3]


_INERTIAL_METHODS = {ImuSample: "add_imu", AttitudeSample: "add_attitude"}


def feed_inertial(estimator, samples) -> list[PoseEstimate]:
    """Hand an estimator the IMU's samples it takes: ImuSample to add_imu, AttitudeSample to
    add_attitude (an estimator without the method ignores them; MagSample is not used). Returns the
    estimates they gave (an IMU-rate estimator's, e.g. the visual one's keyframes)."""
    estimates: list[PoseEstimate] = []
    for sample in samples:
        method = _INERTIAL_METHODS.get(type(sample))
        if method and hasattr(estimator, method):
            estimates += getattr(estimator, method)(sample) or []
    return estimates
