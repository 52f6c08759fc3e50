"""One simulated mission: scene -> world -> route -> vessel, all from a SimConfig and its seed."""

from __future__ import annotations

from dataclasses import dataclass

from companion.sim.config import SimConfig
from companion.sim.scenes import Scene, get_scene
from companion.sim.vessel import Route, Vessel, plan_route
from companion.sim.world import World, build_world


@dataclass(frozen=True)
class Mission:
    config: SimConfig
    scene: Scene
    world: World
    route: Route
    vessel: Vessel


def build_mission(config: SimConfig) -> Mission:
    scene = get_scene(config)
    world = build_world(scene.waterline_map, config.terrain, config.waves, config.seed, config.t0_s)
    needed_m = config.route.speed_mps * config.duration_s * 1.1 + 40.0
    route = plan_route(scene.waterline_map, world.map, scene.nominal_route_xy_m, config.route, needed_m, config.seed)
    vessel = Vessel(
        route, world.waves, config.motion, config.route.speed_mps, config.seed, config.duration_s, config.t0_s
    )
    return Mission(config, scene, world, route, vessel)
