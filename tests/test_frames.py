"""Property and known-value tests for companion.frames (conventions, SE(3), geodesy)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import Geod

from companion import frames as F

finite = st.floats(-1e4, 1e4, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
# Euler angles away from gimbal lock (|pitch| < 80 deg).
rpy = st.tuples(angle, st.floats(-1.4, 1.4), angle)
lat = st.floats(-80.0, 80.0)
lon = st.floats(-180.0, 180.0)
origins = st.builds(F.GeodeticOrigin, lat, lon, st.floats(-100.0, 3000.0))
# ENU offsets within 50 km horizontally of the origin, +-1 km vertically.
enu_offsets = st.tuples(st.floats(0.0, 50e3), angle, st.floats(-1e3, 1e3)).map(
    lambda r: np.array([r[0] * np.cos(r[1]), r[0] * np.sin(r[1]), r[2]])
)
MM = 1e-3


def rotation(r: tuple[float, float, float]) -> np.ndarray:
    return F.rot_from_rpy(*r)


@given(vec3)
def test_enu_ned_and_flu_frd_are_involutions(v):
    np.testing.assert_allclose(F.ned_to_enu(F.enu_to_ned(v)), v)
    np.testing.assert_allclose(F.frd_to_flu(F.flu_to_frd(v)), v)
    np.testing.assert_allclose(F.enu_to_ned(v), F.R_NED_ENU @ v)
    np.testing.assert_allclose(F.flu_to_frd(v), F.R_FLU_FRD @ v)


def test_enu_ned_axes():
    np.testing.assert_array_equal(F.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(F.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    # batched (..., 3)
    assert F.enu_to_ned(np.zeros((4, 5, 3))).shape == (4, 5, 3)


@given(angle)
def test_yaw_heading_involution_and_known_values(yaw):
    heading = F.yaw_enu_to_heading_ned(yaw)
    assert -np.pi <= heading < np.pi
    assert abs(F.wrap_angle_rad(F.heading_ned_to_yaw_enu(heading) - yaw)) < 1e-12
    # a body x axis at yaw (from east, CCW) points at heading (from north, CW)
    x_enu = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    x_ned = F.enu_to_ned(x_enu)
    np.testing.assert_allclose(x_ned[:2], [np.cos(heading), np.sin(heading)], atol=1e-12)


@pytest.mark.parametrize("yaw_deg, heading_deg", [(0, 90), (90, 0), (180, -90), (-90, 180), (45, 45)])
def test_yaw_heading_table(yaw_deg, heading_deg):
    h = np.degrees(F.yaw_enu_to_heading_ned(np.radians(yaw_deg)))
    assert abs(((h - heading_deg) + 180) % 360 - 180) < 1e-9


@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_range(a):
    w = F.wrap_angle_rad(a)
    assert -np.pi <= w < np.pi
    assert abs(np.sin(w) - np.sin(a)) < 1e-9 and abs(np.cos(w) - np.cos(a)) < 1e-9


@given(rpy)
def test_rpy_rotation_round_trip(r):
    R = rotation(r)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(F.rpy_from_rot(R), r, atol=1e-9)


@given(rpy)
def test_rpy_is_z_y_x_composition(r):
    roll, pitch, yaw = r
    c, s = np.cos, np.sin
    Rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    Ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    Rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(F.rot_from_rpy(roll, pitch, yaw), Rz @ Ry @ Rx, atol=1e-12)


@given(rpy, vec3, vec3)
def test_invert_T(r, t, p):
    T = F.make_T(rotation(r), t)
    T_inv = F.invert_T(T)
    np.testing.assert_allclose(T_inv @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(T_inv, np.linalg.inv(T), atol=1e-9)
    np.testing.assert_allclose(F.transform_points(T_inv, F.transform_points(T, p)), p, atol=1e-8)


@given(rpy, vec3)
def test_pose3_and_xyz_rpy_round_trip(r, t):
    T = F.T_from_xyz_rpy(*t, *r)
    np.testing.assert_allclose(F.T_from_pose3(F.pose3_from_T(T)), T, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], t)


@given(rpy, vec3)
def test_se2_of_level_pose(r, t):
    yaw = r[2]
    T = F.T_from_xyz_rpy(t[0], t[1], t[2], 0.0, 0.0, yaw)
    x, y, yaw2 = F.se2_from_T(T)
    assert (x, y) == (t[0], t[1])
    assert abs(F.wrap_angle_rad(yaw2 - yaw)) < 1e-9
    np.testing.assert_allclose(
        F.transform_points(F.T2_from_se2(x, y, yaw), [[1.0, 0.0]]),
        F.transform_points(T, [[1.0, 0.0, 0.0]])[:, :2],
        atol=1e-9,
    )


@given(rpy)
def test_R_ned_frd_round_trip_and_vector_consistency(r):
    R_enu_flu = rotation(r)
    R_ned_frd = F.R_ned_frd_from_R_enu_flu(R_enu_flu)
    np.testing.assert_allclose(F.R_enu_flu_from_R_ned_frd(R_ned_frd), R_enu_flu, atol=1e-12)
    assert np.linalg.det(R_ned_frd) == pytest.approx(1.0)
    # a body vector, rotated in either convention, is the same physical vector
    v_flu = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(R_ned_frd @ F.flu_to_frd(v_flu), F.enu_to_ned(R_enu_flu @ v_flu), atol=1e-12)


@given(rpy, rpy)
def test_vehicle_attitude_from_a_mounted_imus_own_euler_angles(r_vehicle, r_mount):
    """An IMU mounted at any R_vehicle_imu reports the NED Euler angles of its own FRD axes; turned
    back, they give the vehicle's attitude (with the usual upright mount, R_FLU_FRD, the plain
    FRD/FLU conversion)."""
    R_enu_vehicle, R_vehicle_imu = rotation(r_vehicle), rotation(r_mount)
    R_ned_imu = F.R_NED_ENU @ R_enu_vehicle @ R_vehicle_imu
    euler = F.rpy_from_rot(R_ned_imu)
    np.testing.assert_allclose(F.R_enu_vehicle_from_imu_euler(*euler, R_vehicle_imu), R_enu_vehicle, atol=1e-9)
    np.testing.assert_allclose(
        F.R_enu_vehicle_from_imu_euler(*euler, F.R_FLU_FRD), F.R_enu_flu_from_R_ned_frd(R_ned_imu), atol=1e-9
    )


@given(rpy)
def test_heading_of_R_ned_frd_matches_yaw_conversion(r):
    roll, pitch, yaw = r
    rpy_ned = F.rpy_from_rot(F.R_ned_frd_from_R_enu_flu(F.rot_from_rpy(roll, pitch, yaw)))
    # nose-up is a negative rotation about FLU's y (left), a positive one about FRD's y (right);
    # right-side-down is positive roll in both.
    assert abs(F.wrap_angle_rad(rpy_ned[2] - F.yaw_enu_to_heading_ned(yaw))) < 1e-9
    assert rpy_ned[1] == pytest.approx(-pitch, abs=1e-9)
    assert abs(F.wrap_angle_rad(rpy_ned[0] - roll)) < 1e-9


def test_boat_heading_north_east():
    R_ned_frd = F.R_ned_frd_from_R_enu_flu(F.rot_from_rpy(0.0, 0.0, np.radians(45.0)))
    roll, pitch, heading = np.degrees(F.rpy_from_rot(R_ned_frd))
    assert heading == pytest.approx(45.0) and roll == pytest.approx(0.0) and pitch == pytest.approx(0.0)
    # an east-heading boat: yaw 0 in ENU is heading 90 deg in NED
    heading_east = np.degrees(F.rpy_from_rot(F.R_ned_frd_from_R_enu_flu(np.eye(3)))[2])
    assert heading_east == pytest.approx(90.0)
    # FRD "down" is NED down
    np.testing.assert_allclose(R_ned_frd @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-12)


# ----- geodesy ---------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(origins, enu_offsets)
def test_enu_geodetic_round_trip_mm(origin, p_enu):
    frame = F.LocalFrame(origin)
    lla = frame.enu_to_geodetic(p_enu)
    np.testing.assert_allclose(frame.geodetic_to_enu(*lla), p_enu, atol=MM)
    p_ned = F.enu_to_ned(p_enu)
    np.testing.assert_allclose(frame.ned_to_geodetic(p_ned), lla, atol=1e-9)
    np.testing.assert_allclose(frame.geodetic_to_ned(*frame.ned_to_geodetic(p_ned)), p_ned, atol=MM)


@settings(max_examples=30, deadline=None)
@given(origins)
def test_origin_maps_to_zero(origin):
    frame = F.LocalFrame(origin)
    np.testing.assert_allclose(
        frame.geodetic_to_enu(origin.lat_deg, origin.lon_deg, origin.alt_m), [0.0, 0.0, 0.0], atol=MM
    )


def test_origin_with_numpy_scalars():
    """Origins built from numpy arrays (e.g. a parsed recording) work like plain floats."""
    ref = F.LocalFrame(F.GeodeticOrigin(21.6, -158.1, 2.0)).geodetic_to_enu(21.61, -158.09, 0.0)
    lat, lon, alt = np.array([21.6, -158.1, 2.0])
    got = F.LocalFrame(F.GeodeticOrigin(lat, lon, alt)).geodetic_to_enu(21.61, -158.09, 0.0)
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_known_distances_at_north_shore():
    frame = F.LocalFrame(F.GeodeticOrigin(21.6, -158.1, 0.0))
    north = frame.geodetic_to_enu(21.61, -158.1, 0.0)
    east = frame.geodetic_to_enu(21.6, -158.09, 0.0)
    geod = Geod(ellps="WGS84")
    # 0.01 deg of latitude at 21.6 N: WGS84 meridian radius a(1-e^2)/(1-e^2 sin^2)^1.5 -> 1107.25 m
    assert north[1] == pytest.approx(1107.25, abs=0.01) and abs(north[0]) < 1e-6
    assert north[1] == pytest.approx(geod.inv(-158.1, 21.6, -158.1, 21.61)[2], abs=MM)
    # 0.01 deg of longitude: prime-vertical radius N cos(lat) -> 1035.49 m
    assert east[0] == pytest.approx(1035.49, abs=0.01)
    assert east[0] == pytest.approx(geod.inv(-158.1, 21.6, -158.09, 21.6)[2], abs=MM)
    # the parallel curves north of the tangent plane's east axis: d^2 tan(lat) / (2N) = 3.3 cm
    assert east[1] == pytest.approx(east[0] ** 2 * np.tan(np.radians(21.6)) / (2 * 6381034.0), abs=MM)
    # and the surface drops below the tangent plane: u ~ -d^2 / (2R)
    assert east[2] == pytest.approx(-(east[0] ** 2) / (2 * 6.38e6), rel=0.01)
    np.testing.assert_allclose(frame.geodetic_to_ned(21.61, -158.1, 0.0), F.enu_to_ned(north))


def test_altitude_is_up():
    frame = F.LocalFrame(F.GeodeticOrigin(21.6, -158.1, 10.0))
    np.testing.assert_allclose(frame.geodetic_to_enu(21.6, -158.1, 25.0), [0.0, 0.0, 15.0], atol=MM)
    np.testing.assert_allclose(frame.geodetic_to_ned(21.6, -158.1, 25.0), [0.0, 0.0, -15.0], atol=MM)


def test_ardupilot_flat_earth_frame():
    """ArduPilot's Location::get_distance_NE: 1e-7 deg of latitude is 0.011131884502145034 m, east
    scaled by the cosine of the mean latitude; within 0.6 % of the exact frame a few km out."""
    o = F.GeodeticOrigin(21.6, -158.1, 0.0)
    np.testing.assert_allclose(F.ardupilot_ne_m(21.6 + 1e-7, -158.1, o), [0.011131884502145034, 0.0], rtol=1e-6)
    ne = F.ardupilot_ne_m(21.6, -158.1 + 0.01, o)
    assert ne[1] == pytest.approx(0.01 * 1e7 * 0.011131884502145034 * np.cos(np.radians(21.6)), rel=1e-12)
    exact = F.LocalFrame(o).geodetic_to_ned(21.64, -158.06, 0.0)[:2]
    ap = F.ardupilot_ne_m(21.64, -158.06, o)
    assert 0.003 < abs(ap[0] / exact[0] - 1) < 0.006 and abs(ap[1] / exact[1] - 1) < 0.001
    np.testing.assert_allclose(
        F.ardupilot_ne_m(0.0, 179.99, F.GeodeticOrigin(0.0, -179.99)), [0.0, -0.02 * 1.1131884502145034e5]
    )
    np.testing.assert_allclose(F.ardupilot_ned_m(21.6, -158.1, 3.0, o), [0.0, 0.0, -3.0], atol=1e-12)
