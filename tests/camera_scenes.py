"""Small camera-simulator worlds for the tests: a World duck on a grid, a wave field, river chop."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from companion.sim.config import SeaState, WaveConfig
from companion.sim.world import WaveField


def sine_waves() -> WaveField:
    """A small deterministic wave field: three crests of 35, 14 and 5 m (0.25, 0.12, 0.05 m high)."""
    amp, length, heading = np.array([0.25, 0.12, 0.05]), np.array([35.0, 14.0, 5.0]), np.array([0.3, 1.1, -0.8])
    k = 2 * np.pi / length
    k_xy = np.stack([k * np.cos(heading), k * np.sin(heading)], axis=1)
    return WaveField(amp, k_xy, np.sqrt(9.81 * k), np.arange(3.0) - np.pi / 2)


def make_world(ground_fn, canopy_fn=None, x0=-300.0, y1=300.0, size=(600, 600), res=1.0):
    """A World duck: layers on a grid whose top-left corner is (x0, y1), row 0 north."""
    rows, cols = size
    X, Y = np.meshgrid(x0 + (np.arange(cols) + 0.5) * res, y1 - (np.arange(rows) + 0.5) * res)
    ground = ground_fn(X, Y)
    bottom = np.full_like(ground, np.nan)
    top = np.full_like(ground, np.nan)
    if canopy_fn is not None:
        mask, b, t = canopy_fn(X, Y)
        bottom[mask], top[mask] = b, t
    material = np.where(ground > 0, np.where(ground < 2, 1, 3), 0).astype(np.uint8)
    grid = SimpleNamespace(x0_m=x0, y1_m=y1, resolution_m=res, land=(ground > 0).astype(np.uint8))
    return SimpleNamespace(
        map=grid, ground_m=ground, canopy_bottom_m=bottom, canopy_top_m=top, material=material, waves=sine_waves()
    )


def river_chop(world):
    """The world with the river preset's short chop (Hs 4 cm, Tp 1.2 s: 0.3-2.3 m waves)."""
    sea = SeaState(hs_m=0.04, tp_s=1.2, direction_deg=0.0, spread_deg=60.0)
    world.waves = WaveField.from_config(WaveConfig(systems=[sea]), seed=3)
    return world
