"""Frames, units and geodesy: the one place that converts between them.

Conventions:
- map frame: local ENU (x east, y north, z up) tangent at a geodetic origin, metres.
- vehicle / sensor body frames: FLU (x forward, y left, z up), as ROS REP-103.
- autopilot side: NED local frame from the EKF origin and FRD body frame (MAVLink, SBG).
- yaw_enu_rad: angle of the body x axis from east, counter-clockwise; heading_ned_rad: from north,
  clockwise. heading = pi/2 - yaw.
- Poses are 4x4 homogeneous matrices named T_target_source (maps source coordinates to target).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import gtsam
import numpy as np
from pyproj import Transformer

# p_ned = R_NED_ENU @ p_enu (swap x/y, flip z); the matrix is its own inverse.
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# p_flu = R_FLU_FRD @ p_frd (flip y and z); its own inverse.
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def wrap_angle_rad(angle_rad):
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """Vectors (..., 3) from ENU to NED."""
    v = np.asarray(v_enu, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the same permutation both ways


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """Vectors (..., 3) from FLU to FRD body axes."""
    v = np.asarray(v_flu, dtype=float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


frd_to_flu = flu_to_frd


def yaw_enu_to_heading_ned(yaw_enu_rad):
    return wrap_angle_rad(np.pi / 2.0 - np.asarray(yaw_enu_rad))


heading_ned_to_yaw_enu = yaw_enu_to_heading_ned  # an involution as well


def R_ned_frd_from_R_enu_flu(R_enu_flu: np.ndarray) -> np.ndarray:
    """Rotation body->local in the autopilot's frames from ours."""
    return R_NED_ENU @ R_enu_flu @ R_FLU_FRD


def R_enu_flu_from_R_ned_frd(R_ned_frd: np.ndarray) -> np.ndarray:
    return R_NED_ENU @ R_ned_frd @ R_FLU_FRD


def R_enu_vehicle_from_imu_euler(
    roll_rad: float, pitch_rad: float, yaw_ned_rad: float, R_vehicle_imu: np.ndarray
) -> np.ndarray:
    """Vehicle attitude (ENU <- vehicle FLU) from an IMU's own attitude: NED Euler angles of its
    measurement axes (FRD, as the SBG EKF reports them), mounted with R_vehicle_imu (vehicle <- IMU)."""
    return R_NED_ENU @ rot_from_rpy(roll_rad, pitch_rad, yaw_ned_rad) @ np.asarray(R_vehicle_imu, dtype=float).T


# ----- SE(3) / SE(2) -----------------------------------------------------------------------------


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def rot_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll): intrinsic z-y'-x'' (aerospace) Euler angles."""
    return gtsam.Rot3.Ypr(yaw_rad, pitch_rad, roll_rad).matrix()


def rpy_from_rot(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in rad of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    ypr = gtsam.Rot3(np.asarray(R, dtype=float)).ypr()
    return np.array([ypr[2], ypr[1], ypr[0]])


def T_from_xyz_rpy(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    return make_T(rot_from_rpy(roll, pitch, yaw), np.array([x, y, z], dtype=float))


def pose3_from_T(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=float))


def T_from_pose3(pose: gtsam.Pose3) -> np.ndarray:
    return pose.matrix()


def se2_from_T(T: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a 3-D pose: its translation in the plane and the heading of its x axis."""
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def T2_from_se2(x: float, y: float, yaw: float) -> np.ndarray:
    """3x3 homogeneous planar transform."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 (or 3x3 planar) transform to points (..., 3) (or (..., 2))."""
    n = T.shape[0] - 1
    # a contiguous rotation: numpy's fast matrix product does not take the strided slice of T
    # (20 x slower on a 90k-point river scan: 12 vs 0.5 ms)
    return np.asarray(p) @ np.ascontiguousarray(T[:n, :n].T) + T[:n, n]


# ----- geodesy -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeodeticOrigin:
    """A WGS84 origin (degrees, metres above the ellipsoid) of a local tangent frame."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


@dataclass(frozen=True)
class LocalFrame:
    """Exact WGS84 <-> local ENU/NED at an origin (pyproj: geocentric then topocentric)."""

    origin: GeodeticOrigin

    @cached_property
    def _to_enu(self) -> Transformer:
        # float(): numpy 2 scalars repr as "np.float64(...)", which PROJ silently reads as 0.
        lat, lon, alt = (float(v) for v in (self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m))
        pipeline = (
            "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
            "+step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat!r} +lon_0={lon!r} +h_0={alt!r}"
        )
        return Transformer.from_pipeline(pipeline)

    def geodetic_to_enu(self, lat_deg, lon_deg, alt_m=0.0) -> np.ndarray:
        """(..., 3) ENU metres of WGS84 positions."""
        lat, lon, alt = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (lat_deg, lon_deg, alt_m)))
        e, n, u = self._to_enu.transform(lon, lat, alt)
        return np.stack([e, n, u], axis=-1)

    def enu_to_geodetic(self, p_enu_m: np.ndarray) -> np.ndarray:
        """(..., 3) latitude [deg], longitude [deg], altitude [m] of ENU positions."""
        p = np.asarray(p_enu_m, dtype=float)
        lon, lat, alt = self._to_enu.transform(p[..., 0], p[..., 1], p[..., 2], direction="INVERSE")
        return np.stack([lat, lon, alt], axis=-1)

    def geodetic_to_ned(self, lat_deg, lon_deg, alt_m=0.0) -> np.ndarray:
        return enu_to_ned(self.geodetic_to_enu(lat_deg, lon_deg, alt_m))

    def ned_to_geodetic(self, p_ned_m: np.ndarray) -> np.ndarray:
        return self.enu_to_geodetic(ned_to_enu(p_ned_m))


# ArduPilot's own local frame (AP_Common/Location.cpp): flat earth, 0.011131884502145034 m per 1e-7
# degree of latitude (a sphere of 6378137 m), longitude scaled by the cosine of the mean latitude. The
# EKF's NED is this; it differs from the exact tangent frame by 0.5 % of the northing at 21 deg N.
ARDUPILOT_M_PER_DEG = 0.011131884502145034 * 1e7


def ardupilot_ne_m(lat_deg, lon_deg, origin: GeodeticOrigin) -> np.ndarray:
    """(..., 2) NE metres from `origin` of WGS84 positions as ArduPilot computes them
    (Location::get_distance_NE: origin.get_distance_NE(position))."""
    lat, lon = np.asarray(lat_deg, dtype=float), np.asarray(lon_deg, dtype=float)
    dlon = (lon - origin.lon_deg + 180.0) % 360.0 - 180.0
    scale = np.maximum(np.cos(np.radians(0.5 * (lat + origin.lat_deg))), 0.01)
    return np.stack([(lat - origin.lat_deg) * ARDUPILOT_M_PER_DEG, dlon * ARDUPILOT_M_PER_DEG * scale], axis=-1)


def ardupilot_ned_m(lat_deg, lon_deg, alt_m, origin: GeodeticOrigin) -> np.ndarray:
    """(..., 3) NED metres from `origin` as ArduPilot's EKF holds them (flat: down = origin - altitude)."""
    ne = ardupilot_ne_m(lat_deg, lon_deg, origin)
    return np.concatenate([ne, (origin.alt_m - np.asarray(alt_m, dtype=float))[..., None]], axis=-1)
