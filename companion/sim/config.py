"""SimConfig: a simulated mission as pydantic models (presets in companion/sim/presets/*.yaml).

Units are in the field names; angles in degrees where the name says `_deg`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import Field

from companion.config import Extrinsics, Origin, Section, validate_model

PRESET_DIR = Path(__file__).with_name("presets")


class SeaState(Section):
    """One wave system of a JONSWAP spectrum."""

    hs_m: float = Field(0.5, ge=0.0, le=8.0)  # significant wave height
    tp_s: float = Field(6.0, gt=0.5, le=25.0)  # peak period
    direction_deg: float = 0.0  # direction the waves travel TO, ENU, from east counter-clockwise
    spread_deg: float = Field(25.0, ge=0.0, le=90.0)
    gamma: float = Field(3.3, ge=1.0, le=10.0)  # JONSWAP peak enhancement


class WaveConfig(Section):
    systems: list[SeaState] = [SeaState()]
    components_per_system: int = Field(8, ge=1, le=64)


class ShoreType(Section):
    """A kind of shore: terrain profile across the waterline and its vegetation."""

    name: Literal["sand", "rock", "cliff", "bank"]
    fraction: float = Field(0.25, ge=0.0)  # share of the coast
    slope: float = Field(0.1, gt=0.0)  # land slope at the waterline [m/m]
    height_m: float = Field(3.0, gt=0.0)  # height the first rise saturates at
    seafloor_slope: float = Field(0.05, gt=0.0)
    vegetation_start_m: float = 20.0  # distance inland where trees start; negative: canopy over water
    tree_height_m: float = Field(10.0, ge=0.0)
    canopy_clearance_m: float = Field(1.5, ge=0.2)  # height of the overhanging canopy's underside


class TerrainConfig(Section):
    shores: list[ShoreType] = [
        ShoreType(name="sand", fraction=0.4, slope=0.08, height_m=3.0, vegetation_start_m=25.0),
        ShoreType(name="rock", fraction=0.4, slope=0.5, height_m=5.0, seafloor_slope=0.15, vegetation_start_m=-3.0),
        ShoreType(
            name="cliff",
            fraction=0.2,
            slope=3.0,
            height_m=15.0,
            seafloor_slope=0.4,
            vegetation_start_m=8.0,
            tree_height_m=6.0,
        ),
    ]
    shore_scale_m: float = Field(250.0, gt=10.0)  # length scale of the changes between shore types
    max_depth_m: float = Field(15.0, gt=0.5)
    canopy_gap_fraction: float = Field(0.15, ge=0.0, le=0.9)
    inland_relief_m: float = Field(8.0, ge=0.0)  # low hills behind the shore
    # the water level above the maps' datum (they are drawn at mean level): on a 1:12 beach a 0.6 m
    # high tide moves the true waterline ~7 m inland of the map's
    tide_m: float = Field(0.0, ge=-3.0, le=3.0)
    # moored boats and piers along the waterline that neither map has (boats move; a user's vector
    # shoreline has no piers): per km of waterline, half of each kind
    unmapped_moorings_per_km: float = Field(0.0, ge=0.0, le=40.0)


class MapSource(Section):
    """Procedural scene of a preset, or a real coastline (GeoJSON land polygons / GeoTIFF mask)."""

    kind: Literal["coast", "bay", "river", "straight", "file"] = "coast"
    path: Path | None = None  # for kind=file, relative to the working directory
    resolution_m: float = Field(1.0, gt=0.0, le=2.0)
    start_xy_m: tuple[float, float] = (0.0, 0.0)  # kind=file: where the route starts (ENU)
    direction: Literal[1, -1] = 1  # kind=file: which way along the shore
    # the map the recording ships: the overhead view (canopy over the water is land, as a satellite
    # mask) or the waterline (as a user's vector shoreline: OpenStreetMap, NOAA)
    edge: Literal["overhead", "waterline"] = "overhead"


class RouteConfig(Section):
    length_m: float = Field(2300.0, gt=10.0)
    speed_mps: float = Field(2.0, gt=0.1, le=10.0)
    mean_shore_distance_m: float = Field(25.0, gt=1.0)
    max_shore_distance_m: float = Field(48.0, gt=1.0)
    min_shore_distance_m: float = Field(6.0, gt=0.5)
    # boat centre to the overhead coastline (land or canopy): the sensor mast (LiDAR 1.6 m, cameras
    # 1.9 m) would run through branches that hang 1-2 m above the water
    min_canopy_distance_m: float = Field(2.0, ge=0.0)


class MotionConfig(Section):
    """Wave-driven motion, normalised to the preset's standard deviations."""

    roll_std_deg: float = Field(3.0, ge=0.0)
    pitch_std_deg: float = Field(2.0, ge=0.0)
    yaw_wave_std_deg: float = Field(1.0, ge=0.0)
    yaw_hunt_amplitude_deg: float = Field(2.0, ge=0.0)  # autopilot heading oscillation
    yaw_hunt_period_s: float = Field(25.0, gt=1.0)
    surge_fraction: float = Field(0.05, ge=0.0, le=0.5)  # slow speed variation, fraction of speed
    hull_length_m: float = Field(2.5, gt=0.1)
    hull_beam_m: float = Field(1.3, gt=0.1)
    roll_period_s: float = Field(2.0, gt=0.2)  # natural periods of the roll/pitch response
    pitch_period_s: float = Field(1.6, gt=0.2)
    damping_ratio: float = Field(0.2, gt=0.0, le=2.0)


class LidarModel(Section):
    enabled: bool = True
    columns: int = 1024
    fps: int = 10
    profile: Literal["RNG15_RFL8_NIR8", "RNG19_RFL8_SIG16_NIR16"] = "RNG15_RFL8_NIR8"  # low bandwidth: 1/3 size
    max_range_m: float = Field(120.0, gt=1.0)  # at 80 % reflectivity; shorter for darker targets
    min_range_m: float = Field(0.5, ge=0.0)
    range_noise_m: float = Field(0.03, ge=0.0)
    dropout: float = Field(0.02, ge=0.0, le=1.0)
    canopy_penetration_m: float = Field(0.25, ge=0.0)  # mean depth of a return inside foliage
    wake_return_prob: float = Field(0.5, ge=0.0, le=1.0)
    wake_length_m: float = Field(20.0, ge=0.0)
    crest_return_prob: float = Field(0.05, ge=0.0, le=1.0)  # per ray on a breaking crest
    crest_radius_m: float = Field(30.0, ge=0.0)
    surf_width_m: float = Field(4.0, ge=0.0)  # white water at the waterline
    surf_return_prob: float = Field(0.3, ge=0.0, le=1.0)
    specular: bool = False  # calm water: mirror images of the shore below the water plane
    specular_return_prob: float = Field(0.5, ge=0.0, le=1.0)
    T_vehicle_sensor: Extrinsics = Extrinsics(xyz_m=(0.0, 0.0, 1.6))


class ImuModel(Section):
    """SBG Ellipse-class MEMS IMU (see companion/sim/README.md for the sources of the numbers)."""

    enabled: bool = True
    rate_hz: float = 200.0
    gyro_arw_deg_rt_h: float = 0.15  # angle random walk
    gyro_bias_instability_deg_h: float = 7.0
    gyro_bias_initial_deg_s: float = 0.05
    accel_vrw_mps_rt_h: float = 0.03  # velocity random walk, m/s/sqrt(h)
    accel_bias_instability_mg: float = 0.014
    accel_bias_initial_mg: float = 5.0
    bias_correlation_s: float = 300.0
    mag_rate_hz: float = 50.0
    mag_noise: float = 0.005  # per axis, field magnitude 1
    mag_hard_iron: tuple[float, float, float] = (0.03, -0.02, 0.01)
    ekf_rate_hz: float = 50.0
    ekf_roll_pitch_error_deg: float = 0.1
    ekf_heading_error_deg: float = 1.5
    declination_deg: float = 9.7  # O'ahu, WMM 2025
    inclination_deg: float = 36.0
    power_up_s: float | None = None  # device uptime at mission start; None: drawn from the seed
    clock_drift_ppm: float = 25.0
    T_vehicle_sensor: Extrinsics = Extrinsics(xyz_m=(0.0, 0.0, 0.5), rpy_deg=(180.0, 0.0, 0.0))


class SimConfig(Section):
    preset: str = "custom"
    seed: int = 0
    duration_s: float = Field(60.0, gt=0.0)
    t0_s: float = 1_755_000_000.0  # host (PTP) time of the mission start
    origin: Origin = Origin()
    map: MapSource = MapSource()
    terrain: TerrainConfig = TerrainConfig()
    waves: WaveConfig = WaveConfig()
    route: RouteConfig = RouteConfig()
    motion: MotionConfig = MotionConfig()
    lidar: LidarModel = LidarModel()
    imu: ImuModel = ImuModel()
    lidar_format: Literal["pcap", "osf"] = "pcap"
    cameras: bool = True


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def load_sim_config(preset_or_path: str | Path, **overrides) -> SimConfig:
    """A preset name (`makalii`, `makalii-short`) or a YAML file; `base:` in a file names a preset
    whose values it overrides (one level deep per section)."""
    path = Path(preset_or_path)
    if not path.suffix:
        path = PRESET_DIR / f"{preset_or_path}.yaml"
        if not path.is_file():
            raise ValueError(f"unknown preset {preset_or_path!r}; presets: {', '.join(preset_names())}")
    data = yaml.safe_load(path.read_text()) or {}
    base = data.pop("base", None)
    if base is not None:
        merged = load_sim_config(base).model_dump(exclude_unset=True)
        merged.pop("preset", None)
        for key, value in data.items():
            if isinstance(value, dict) and isinstance(merged.get(key), dict):
                merged[key] = {**merged[key], **value}
            else:
                merged[key] = value
        data = merged
    data.setdefault("preset", path.stem)
    data.update({k: v for k, v in overrides.items() if v is not None})
    return validate_model(SimConfig, data, str(path))
