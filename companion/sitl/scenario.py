"""Where a SITL mission happens: the map frame, the SITL home and the waypoints, for the stand-in
estimator off the O'ahu north shore or along a simulator preset's planned route."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.frames import GeodeticOrigin, LocalFrame, yaw_enu_to_heading_ned

HOME = GeodeticOrigin(21.5975, -158.104, 0.0)  # off the O'ahu north shore, the map origin


# a leg parallel to the coast and back out: ENU metres from home
WAYPOINTS_ENU = [(0.0, -40.0), (60.0, -40.0), (120.0, -30.0), (180.0, -40.0), (240.0, -40.0)]


@dataclass(frozen=True)
class Scenario:
    """Where the mission happens: the map frame, the SITL home and the waypoints (map ENU metres)."""

    map_origin: GeodeticOrigin
    home_enu: tuple[float, float]
    home_heading_deg: float  # compass
    waypoints_enu: list[tuple[float, float]]
    sim_config: object | None = None  # companion.sim SimConfig of the world the LiDAR sees
    coastline_map: object | None = None  # its satellite map (what Coastal-KISS registers against)

    @property
    def home(self) -> GeodeticOrigin:
        lat, lon, _ = LocalFrame(self.map_origin).enu_to_geodetic(np.array([*self.home_enu, 0.0]))
        return GeodeticOrigin(float(lat), float(lon), 0.0)


STAND_IN = Scenario(HOME, (0.0, 0.0), 90.0, WAYPOINTS_ENU)


def route_stations_m(legs: int, leg_m: float, out_and_back: bool) -> np.ndarray:
    """Distances along the route [m] of home and each waypoint: `legs` legs of leg_m onward, or (out
    and back) half of them onward and the rest back the way it came, the shore on the other side."""
    if not out_and_back:
        return np.arange(legs + 1) * leg_m
    out = (legs + 1) // 2
    return np.concatenate([np.arange(out + 1), out - np.arange(1, legs - out + 1)]) * leg_m


def preset_scenario(
    preset: str, leg_m: float = 40.0, legs: int = 5, lidar_columns: int = 512, out_and_back: bool = False
) -> Scenario:
    """The SITL home at the start of the preset's planned route, waypoints every leg_m along it (see
    route_stations_m); the preset's LiDAR in its `lidar_columns` x 10 Hz mode (512: half the render and
    odometry cost of 1024)."""
    from companion.sim.config import load_sim_config
    from companion.sim.mission import build_mission

    stations_m = route_stations_m(legs, leg_m, out_and_back)
    probe = load_sim_config(preset)
    if stations_m.max() + 100.0 > probe.route.length_m:
        raise ValueError(
            f"{legs} legs of {leg_m:g} m reach {stations_m.max():.0f} m along {preset}'s "
            f"{probe.route.length_m:.0f} m route (less 100 m); use fewer legs or --out-and-back"
        )
    sim_config = load_sim_config(preset, duration_s=(stations_m.max() + 100.0) / probe.route.speed_mps)
    sim_config = sim_config.model_copy(update={"lidar": sim_config.lidar.model_copy(update={"columns": lidar_columns})})
    mission = build_mission(sim_config)
    xy = mission.route.xy(stations_m)
    dx, dy = mission.route.xy(0.0, 1)
    heading = float(np.degrees(yaw_enu_to_heading_ned(math.atan2(dy, dx)))) % 360.0
    o = sim_config.origin
    return Scenario(
        GeodeticOrigin(o.lat_deg, o.lon_deg, o.alt_m),
        tuple(map(float, xy[0])),
        heading,
        [tuple(map(float, p)) for p in xy[1:]],
        sim_config,
        mission.world.map,
    )
