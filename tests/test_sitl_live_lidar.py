"""LiDAR rendered live for an externally driven boat (companion/sitl/live_lidar.py), without ArduPilot."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.frames import LocalFrame, R_ned_frd_from_R_enu_flu, enu_to_ned, flu_to_frd, rot_from_rpy, rpy_from_rot
from companion.sim.config import load_sim_config
from companion.sim.lidar import CANOPY, GROUND
from companion.sitl.live_lidar import LiveLidar, TruthSample, scan_from_frame, truth_from_sim_state
from drivers.ouster import ScanWriter, read_scans, write_metadata


@pytest.fixture(scope="module")
def lidar() -> LiveLidar:
    config = load_sim_config("kaneohe-short", duration_s=60.0)
    config = config.model_copy(update={"lidar": config.lidar.model_copy(update={"columns": 512})})
    return LiveLidar(config, t0_s=100.0)


@pytest.fixture(scope="module")
def route_pose(lidar):
    """A pose on the preset's planned route (about 25-40 m off the shore), heading along it, 2 m/s."""
    from companion.sim.mission import build_mission

    route = build_mission(load_sim_config("kaneohe-short", duration_s=60.0)).route
    p = route.xy(30.0)
    d = route.xy(30.0, 1)
    yaw = math.atan2(d[1], d[0])
    return np.array([p[0], p[1], 0.0]), yaw


def _on_land(cmap, xy_m: np.ndarray, tolerance_m: float = 1.5) -> np.ndarray:
    """Land (ground or canopy seen from above) or within tolerance_m of its edge."""
    return cmap.is_land(xy_m) | (cmap.distance_to_coast_m(xy_m) <= tolerance_m)


def _sim_state(frame: LocalFrame, p_enu, roll, pitch, yaw_enu, v_enu, omega_flu):
    """A SIM_STATE as ArduPilot sends it: NED/FRD attitude and rates, NED velocity, lat_int/lon_int."""
    lat, lon, _ = frame.enu_to_geodetic(np.asarray(p_enu, dtype=float))
    r, p, y = rpy_from_rot(R_ned_frd_from_R_enu_flu(rot_from_rpy(roll, pitch, yaw_enu)))
    vn, ve, vd = enu_to_ned(np.asarray(v_enu, dtype=float))
    gx, gy, gz = flu_to_frd(np.asarray(omega_flu, dtype=float))
    return SimpleNamespace(
        lat_int=int(round(lat * 1e7)),
        lon_int=int(round(lon * 1e7)),
        roll=r,
        pitch=p,
        yaw=y,
        vn=vn,
        ve=ve,
        vd=vd,
        xgyro=gx,
        ygyro=gy,
        zgyro=gz,
    )


def test_sim_state_becomes_the_map_frame_pose(lidar):
    frame = LocalFrame(lidar.world.map.origin)
    msg = _sim_state(frame, [120.0, -30.0, 0.0], 0.05, -0.03, 0.4, [1.5, -0.5, 0.1], [0.01, 0.02, 0.1])
    s = truth_from_sim_state(msg, frame, t_s=7.0)
    np.testing.assert_allclose(s.p_map_m[:2], [120.0, -30.0], atol=0.02)  # 1e-7 deg quantisation
    np.testing.assert_allclose(rpy_from_rot(s.R_map_vehicle), [0.05, -0.03, 0.4], atol=1e-6)
    np.testing.assert_allclose(s.velocity_map_mps, [1.5, -0.5, 0.1], atol=1e-9)
    np.testing.assert_allclose(s.omega_vehicle_radps, [0.01, 0.02, 0.1], atol=1e-9)


def test_vessel_extrapolates_velocity_and_body_rates_over_the_sweep(lidar, route_pose):
    p, yaw = route_pose
    v = np.array([2.0 * math.cos(yaw), 2.0 * math.sin(yaw), 0.0])
    lidar.vessel.truth = TruthSample(100.05, p, v, rot_from_rpy(0.02, 0.0, yaw), np.array([0.0, 0.0, 0.2]))
    state = lidar.vessel.state(np.array([100.0, 100.05, 100.1]))
    np.testing.assert_allclose(state.T_map_vehicle[:, :2, 3], p[:2] + np.outer([-0.05, 0.0, 0.05], v[:2]), atol=1e-9)
    np.testing.assert_allclose(state.rpy_rad[:, 2], yaw + 0.2 * np.array([-0.05, 0.0, 0.05]), atol=1e-4)
    np.testing.assert_allclose(state.rpy_rad[:, 0], 0.02, atol=1e-3)
    heave = lidar.world.waves.eta_m(state.T_map_vehicle[:, :2, 3], state.t_s)
    np.testing.assert_allclose(state.T_map_vehicle[:, 2, 3], heave, atol=1e-9)  # it floats on the waves
    assert np.ptp(heave) < 0.5 and lidar.world.waves.hs_m > 0.1


def test_scan_puts_the_shore_where_the_world_has_it(lidar, route_pose):
    """Land returns of a sweep rendered for a route pose, put back into the map with that pose, lie on
    the world's land (satellite map) and as far from the boat as its shore is."""
    p, yaw = route_pose
    lidar.vessel.truth = TruthSample(100.05, p, np.zeros(3), rot_from_rpy(0.0, 0.0, yaw), np.zeros(3))
    frame = lidar.simulator.scan(0)
    scan = scan_from_frame(frame, lidar.simulator)
    land = (frame.kind == GROUND) | (frame.kind == CANOPY)
    assert land.sum() > 500, "the shore should be in view from the route"
    T_map_sensor = lidar.vessel.state(100.05).T_map_vehicle[0] @ lidar.simulator.T_vehicle_sensor
    xyz_map = scan.xyz_lidar_m[land] @ T_map_sensor[:3, :3].T + T_map_sensor[:3, 3]
    on_land = _on_land(lidar.world.map, xyz_map[:, :2])
    assert on_land.mean() > 0.9, on_land.mean()
    nearest_m = np.min(np.hypot(*(xyz_map[:, :2] - p[:2]).T))
    shore_m = float(lidar.world.waterline_map.distance_to_coast_m(p[None, :2])[0])
    assert abs(nearest_m - shore_m) < 0.3 * shore_m + 3.0, (nearest_m, shore_m)
    # the same scan, rendered 20 m off to the side, does not fit the map: the test can fail
    shifted = xyz_map[:, :2] + [0.0, -20.0]  # seaward
    assert _on_land(lidar.world.map, shifted).mean() < on_land.mean() - 0.2


def test_scan_matches_what_a_recording_of_it_reads_back(lidar, route_pose, tmp_path):
    """scan_from_frame == ScanWriter -> pcap -> read_scans, the recording/daemon path."""
    p, yaw = route_pose
    lidar.vessel.truth = TruthSample(100.25, p, np.zeros(3), rot_from_rpy(0.0, 0.0, yaw), np.zeros(3))
    frame = lidar.simulator.scan(2)
    live = scan_from_frame(frame, lidar.simulator)
    write_metadata(lidar.simulator.info, tmp_path / "lidar.json")
    with ScanWriter(tmp_path / "lidar.pcap", lidar.simulator.info) as writer:
        writer.write(
            frame.range_m, np.rint(frame.column_t_s * 1e9).astype(np.int64), frame.reflectivity, frame_id=frame.frame_id
        )
    (recorded,) = list(read_scans(tmp_path / "lidar.pcap", tmp_path / "lidar.json"))
    np.testing.assert_allclose(live.range_m, recorded.range_m, atol=1e-6)
    np.testing.assert_allclose(live.xyz_lidar_m, recorded.xyz_lidar_m, atol=1e-4)
    np.testing.assert_allclose(live.column_t_s, recorded.column_t_s, atol=1e-6)
    np.testing.assert_array_equal(live.reflectivity, recorded.reflectivity)
    assert live.t_s == pytest.approx(recorded.t_s, abs=1e-6) and live.complete
