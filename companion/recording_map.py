"""The coastline map of a recording directory, resolved above the driver.

`drivers/recording.py` reads what a recording holds (its GeoTIFF `map.tif` included) and imports
nothing of the simulator. A recording whose `recording.yaml` names `map.path: builtin:<preset>`
refers to a simulator preset's world instead of a file; that map is regenerated here, with
companion.sim, from the preset, the recording's seed and its duration.
"""

from __future__ import annotations


def builtin_map(preset: str, seed: int | None, duration_s: float):
    """The overhead coastline map of a simulator preset's world (what `companion sim` writes as map.tif)."""
    from companion.sim.config import load_sim_config
    from companion.sim.mission import build_mission

    from companion.sim.recording import shipped_map

    config = load_sim_config(preset, seed=seed, duration_s=duration_s)
    return shipped_map(build_mission(config))


def recording_coastline_map(rec):
    """The CoastlineMap of an open drivers.recording.Recording: its GeoTIFF, or a preset's built-in map."""
    return rec.coastline_map(resolve_builtin=builtin_map)
