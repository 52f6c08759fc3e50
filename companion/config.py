"""config.yaml as pydantic models: validated at start-up, unknown keys are errors.

Each section is a model of its own so estimators and drivers take only their part
(`get_*(config.section)` factories). `load_config` turns a validation failure into a `ConfigError`
that names the key path, the value and what is allowed.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


log = logging.getLogger(__name__)


class InputError(ValueError):
    """A bad file or value from the user: `companion` prints it as one line and exits 2."""


class ConfigError(InputError):
    """A config file that does not validate; str() lists one line per problem."""


def failure_reason(exc: Exception, path) -> str:
    """Why reading `path` failed, in one line that does not repeat the path."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return " ".join(str(exc).split()).removeprefix(f"{path}: ")


@contextlib.contextmanager
def user_file(path, purpose: str = "") -> Iterator[None]:
    """Turn a failure to read or parse the user's file `path` (OSError, ValueError) into an
    InputError naming it, and what it is needed for when `purpose` is given."""
    try:
        yield
    except InputError:
        raise
    except (OSError, ValueError) as exc:
        suffix = f" ({purpose})" if purpose else ""
        raise InputError(f"{path}: {failure_reason(exc, path)}{suffix}") from None


# ----- shared pieces ------------------------------------------------------------------------------


class Extrinsics(Section):
    """T_vehicle_sensor: the sensor's pose in the vehicle frame (FLU), translation then RPY."""

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self):
        import numpy as np

        from companion.frames import T_from_xyz_rpy

        return T_from_xyz_rpy(*self.xyz_m, *np.radians(self.rpy_deg))


class Origin(Section):
    """WGS84 origin of the local ENU map frame."""

    lat_deg: float = Field(21.5975, ge=-90, le=90)
    lon_deg: float = Field(-158.104, ge=-180, le=180)
    alt_m: float = 0.0


# ----- sensors ------------------------------------------------------------------------------------


class LidarSensor(Section):
    enabled: bool = True
    hostname: str = "os-122201000000.local"
    udp_port_lidar: int = Field(7502, ge=1, le=65535)
    udp_port_imu: int = Field(7503, ge=1, le=65535)
    metadata: Path | None = None  # read from the sensor when absent
    lidar_mode: Literal["512x10", "1024x10", "2048x10", "512x20", "1024x20"] = "1024x10"
    timestamp_mode: Literal["TIME_FROM_INTERNAL_OSC", "TIME_FROM_SYNC_PULSE_IN", "TIME_FROM_PTP_1588"] = (
        "TIME_FROM_PTP_1588"
    )
    T_vehicle_sensor: Extrinsics = Extrinsics(xyz_m=(0.0, 0.0, 1.6))


class ImuSensor(Section):
    enabled: bool = True
    port: str = "/dev/ttyUSB0"
    baud: int = Field(921600, gt=0)
    configure_outputs: bool = False  # send sbgECom commands that set the output rates at start
    imu_rate_hz: float = Field(200.0, gt=0, le=1000)
    T_vehicle_sensor: Extrinsics = Extrinsics(xyz_m=(0.0, 0.0, 0.5), rpy_deg=(180.0, 0.0, 0.0))


class CameraSensor(Section):
    name: str
    device: str  # /dev/videoN, a GStreamer pipeline string, or a video file
    width: int = Field(960, gt=0)
    height: int = Field(600, gt=0)
    fps: float = Field(15.0, gt=0)
    camchain: Path | None = None  # Kalibr camchain YAML with intrinsics and distortion
    camchain_key: str = "cam0"
    T_vehicle_sensor: Extrinsics = Extrinsics(xyz_m=(0.3, 0.0, 1.2))


class Sensors(Section):
    lidar: LidarSensor = LidarSensor()
    imu: ImuSensor = ImuSensor()
    cameras: list[CameraSensor] = []


# ----- map ----------------------------------------------------------------------------------------


class MapConfig(Section):
    path: Path | None = None  # GeoTIFF raster or GeoJSON / shapefile land polygons; None = sim's map
    # what the map's land/water edge is: auto = what the file says (GeoJSON / shapefile: waterline;
    # a GeoTIFF: its COASTAL_MAP_EDGE tag, written by `map build`, else overhead); waterline;
    # overhead (a satellite-labelled mask, trees over the water as land)
    edge: Literal["auto", "waterline", "overhead"] = "auto"
    resolution_m: float = Field(1.0, gt=0, le=1.0)
    registration_window_m: float = Field(200.0, gt=10)


# ----- MAVLink output -----------------------------------------------------------------------------


class Signing(Section):
    key_file: Path | None = None  # 32-byte secret; hex or raw
    link_id: int = Field(0, ge=0, le=255)
    require_signed: bool = False


class InitialPose(Section):
    source: Literal["autopilot", "config"] = "autopilot"
    lat_deg: float | None = Field(None, ge=-90, le=90)
    lon_deg: float | None = Field(None, ge=-180, le=180)
    heading_deg: float | None = Field(None, ge=-360, le=360)
    # source autopilot: the GPS must have been good this long first (ArduPilot applies the magnetic
    # declination to its heading only some seconds after the first fix: 9.6 deg off before, in SITL)
    gps_settle_s: float = Field(8.0, ge=0)


ENDPOINT_FORMS = "serial:DEVICE:BAUD, udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT (also udp:, tcpin:)"
_ENDPOINT_MAX = {"serial": 2**31 - 1, "udpout": 65535, "udpin": 65535, "udp": 65535, "tcp": 65535, "tcpin": 65535}


def split_endpoint(endpoint: str) -> tuple[str, str, int]:
    """(scheme, device or host, baud or port) of a MAVLink endpoint, the forms that
    companion.output.mavlink.connection_url opens; ValueError listing them otherwise."""
    scheme, _, rest = endpoint.partition(":")
    where, _, number = rest.rpartition(":")
    if not where or not number.isdigit() or not 1 <= int(number) <= _ENDPOINT_MAX.get(scheme, 0):
        raise ValueError(f"not a MAVLink endpoint; allowed: {ENDPOINT_FORMS}")
    return scheme, where, int(number)


class MavlinkConfig(Section):
    endpoint: str = "udpout:127.0.0.1:14550"  # serial:/dev/ttyAMA0:921600, udpout:H:P, tcp:H:P
    source_system: int = Field(1, ge=1, le=255)
    source_component: int = Field(197, ge=1, le=255)  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    # the autopilot's system id; null: the first autopilot HEARTBEAT's (component 1), then pinned.
    # Messages from any other system or component are counted (rx_foreign) and ignored.
    autopilot_system: int | None = Field(None, ge=1, le=255)
    message: Literal["odometry", "vision_position"] = "odometry"
    rate_hz: float = Field(20.0, ge=10.0, le=30.0)
    reset_jump_m: float = Field(2.0, gt=0)
    ekf_source: Literal["switch", "always"] = "switch"
    ekf_source_set_external: int = Field(2, ge=1, le=3)
    ekf_source_set_gps: int = Field(1, ge=1, le=3)
    signing: Signing = Signing()
    initial_pose: InitialPose = InitialPose()
    # output behaviour:
    # estimator lost: stop sending, or keep sending with quality -1 (failed) while the last pose can
    # still be propagated (max_propagation_s), then stop
    lost_action: Literal["stop", "quality"] = "stop"
    max_propagation_s: float = Field(1.0, gt=0, le=5.0)  # output stops this long after the last estimate
    origin_wait_gps_s: float = Field(5.0, ge=0)  # with GPS, give the autopilot this long to set its own origin
    gps_recover_s: float = Field(3.0, ge=0)  # GPS must stay good this long before switching back to it

    @field_validator("endpoint")
    @classmethod
    def _endpoint_parses(cls, endpoint: str) -> str:
        split_endpoint(endpoint)
        return endpoint


class DaemonConfig(Section):
    """The asyncio shell around drivers, estimators and the MAVLink output."""

    status_interval_s: float = Field(5.0, gt=0)
    estimator_timeout_s: float = Field(2.0, gt=0)  # no estimate this long: the estimator is unhealthy
    max_restarts: int = Field(5, ge=0)  # a task that crashes more often than this is given up
    # systemd's watchdog is fed only while a trusted position has gone out within this long (since
    # READY=1 at first); then systemd restarts a daemon that cannot navigate. null: never starve it
    watchdog_no_position_s: float | None = Field(120.0, gt=0)
    reinit_max_age_s: float = Field(10.0, ge=0)  # a restarted estimator may start from a pose this old
    estimator_process: bool = True  # run the estimator in its own process (else a thread)
    recordings_dir: Path = Path("/var/lib/coastal-companion/recordings")


# ----- Coastal-KISS LiDAR estimator ---------------------------------------------------------------


class WaterPlaneConfig(Section):
    min_range_m: float = Field(2.0, ge=0)  # hull / deck self-returns closer than this are ignored
    max_range_m: float = Field(150.0, gt=0)
    min_neighbours: int = Field(2, ge=0, le=8)  # a return with fewer returns around it is isolated noise
    median_window_cols: int = Field(9, ge=1)  # 1-D median along the columns (odd)
    max_boundary_jump_rows: int = Field(3, ge=0)  # a column whose raw boundary is further from the median is dropped
    ransac_iterations: int = Field(120, ge=1)
    ransac_threshold_m: float = Field(0.25, gt=0)
    ransac_seed: int = 7
    max_tilt_deg: float = Field(25.0, gt=0, le=90)  # candidate planes steeper than this (vehicle frame) are not water
    min_inliers: int = Field(40, ge=3)
    min_inlier_ratio: float = Field(0.3, ge=0, le=1)
    mirror_margin_m: float = Field(0.3, ge=0)  # returns this far below the previous plane are mirror images
    # mirror images nearer than this are skipped, not their column: keeps the river's banks, but then
    # images within the margin bias the plane down and, with the smoother's prediction as the prior,
    # that runs away (measured on anahulu: +0.9 m in 6 s), so by default every such column is dropped
    mirror_near_m: float = Field(0.0, ge=0.0)
    gauss_newton_iterations: int = Field(3, ge=0)
    surface_sigma_m: float = Field(0.05, gt=0)  # water-surface / range noise of one boundary point
    beam_step_deg: float = Field(0.354, gt=0)  # elevation step between beams (OS1-128: 45 deg / 127)
    half_step_correction: bool = True  # lower each first return by half its step to the beam above


class SatelliteViewConfig(Section):
    cell_m: float = Field(1.0, gt=0)
    wake_radius_m: float = Field(5.0, ge=0)  # returns closer than this (spray, own hull) are dropped all round
    wake_rear_radius_m: float = Field(25.0, ge=0)  # ... and closer than this astern, where the wake trails
    wake_rear_half_angle_deg: float = Field(35.0, ge=0, le=180)
    max_range_m: float = Field(150.0, gt=0)
    min_height_m: float = 0.3  # above the water plane; lower returns are water (surf, wake) or mirrors
    max_height_m: float = Field(40.0, gt=0)
    close_px: int = Field(3, ge=0)  # dilate-then-erode kernel that fills gaps in sparse canopy
    min_blob_cells: int = Field(4, ge=0)  # occupied components smaller than this are noise
    ray_bins: int = Field(720, ge=8)  # radial rays (0.5 deg)
    min_points: int = Field(30, ge=3)
    # a waterline map (map.edge): the shore is where its LOW returns start (the bank's toe, trunks
    # and roots under trees overhanging the water, a wall's foot), not the canopy's face
    toe_min_height_m: float = Field(0.1, ge=0)  # the toe's returns: this high above the water ...
    toe_max_height_m: float = Field(0.9, gt=0)  # ... to this (the canopy's underside starts about 1 m up)
    toe_reach_m: float = Field(6.0, ge=0)  # a toe this far behind a ray's first (canopy) hit is its own
    # beach ramps: a first hit on a gently rising shore moves down the ground's ramp to z = 0
    ramp_max_shift_m: float = Field(12.0, ge=0)  # 0 turns it off
    ramp_band_m: tuple[float, float] = (-0.05, 1.2)  # heights [m] above the water that form the ramp
    ramp_window_m: tuple[float, float] = (14.0, 2.0)  # ramp returns from this far before to after the hit
    ramp_min_points: int = Field(4, ge=2)
    ramp_slope: tuple[float, float] = (0.02, 0.6)  # rise per metre of a beach, not a bank or cliff
    ramp_max_rms_m: float = Field(0.12, gt=0)  # line-fit residual: a ramp, not scattered waves


class ShoreRegistrationConfig(Section):
    max_correspondence_m: tuple[float, ...] = (8.0, 4.0, 2.0, 2.0, 1.5, 1.5)  # one per iteration
    cauchy_scale_m: float = Field(0.7, gt=0)
    normal_neighbours: int = Field(7, ge=2)
    min_points: int = Field(40, ge=3)
    fitness_gate_m: float = Field(3.0, gt=0)  # a scan point within this of the map coast counts as explained
    min_fitness: float = Field(0.5, ge=0, le=1)  # fraction of scan points explained by the map after alignment
    sigma_floor_m: float = Field(0.35, ge=0)  # 1 m map cells: residuals below this are quantisation, not precision
    degenerate_ratio: float = Field(
        1e-3, gt=0, lt=1
    )  # min/max information eigenvalue (scaled to metres) below: degenerate
    max_step_m: float = Field(10.0, gt=0)  # a total correction beyond this from the prior is rejected
    # the shoreline's errors (levelling, surf, beach height) are correlated along the shore and do not
    # average down with the number of rays (50-120): the covariance counts at most this many points.
    # 5 makes kaneohe's registrations consistent (150-450 s: median NEES 2.5, chi2(3) 2.4; 5.6 with
    # every ray); makalii's surf beach is still over-confident (20)
    independent_points: int = Field(5, ge=1)
    # with a prior wider than the first gate / 3, ICP also starts this many gates either side along the
    # prior's major axis (out to 2 sigma; 0: off), and solutions within this fitness of the best count
    # as equally good (companion/lidar/registration.py)
    ambiguity_max_starts: int = Field(4, ge=0)
    ambiguity_fitness_margin: float = Field(0.05, gt=0, le=1)


class LidarOdometryConfig(Section):
    # OS1-128 at sea: 5-90k returns per scan, shore 5-70 m away. A 2.0 m voxel halves KISS-ICP's cost
    # against 1.5 m (makalii 150 s: 43 vs 87 ms CPU median, ATE 0.31 vs 0.38 m; anahulu 30 s: 98 vs 222 ms,
    # same ATE); 30 ICP iterations cap the scans where moving water returns keep ICP from converging;
    # max range = the sensor's useful range on shore. Each map voxel keeps at most max_points_per_voxel
    # points, and ICP looks at all of them in 27 voxels per point: a river's banks fill every voxel and
    # KISS-ICP's 20 cost 89 / 159 ms CPU median / p95 there by the end of a 16 min mission. 5 points
    # (the first ones seen) halve it and lose nothing (300 s, CPU odometry p95 / Coastal-KISS T_xy:
    # anahulu 53 ms / 0.28 m vs 105 ms at 90 s already; makalii 29 / 0.46 vs 60 / 0.50; kaneohe 27 / 1.53
    # vs 62 / 1.50).
    min_range_m: float = Field(5.0, ge=0)  # drops the wake and hull returns, which move with the boat
    max_range_m: float = Field(120.0, gt=0)
    voxel_size_m: float = Field(2.0, gt=0)
    max_points_per_voxel: int = Field(5, ge=1)
    # deskew (companion/lidar/odometry.py) takes the sweep's motion from the last registration; with a distant,
    # one-sided shore that estimate is noisy and the loop oscillates (kaneohe 300 s: 0.84 m scan-to-scan
    # jitter and 6.0 m ATE with it, 0.29 m and 3.2 m without). The satellite view is deskewed open-loop.
    deskew: bool = False
    # one thread: KISS-ICP's parallel sums make two threads non-deterministic (poses 5e-15 apart after
    # 80 scans, metres apart after 5 river minutes) for the same CPU time; the other core is the vision's
    max_threads: int = Field(1, ge=1)
    max_iterations: int = Field(30, ge=1)
    column_stride: int = Field(1, ge=1)  # >1 keeps every n-th column before KISS-ICP (a cheaper scan)
    # a scan with more returns in range than this reaches KISS-ICP as every n-th beam and column, the
    # smallest n that brings it within: the river's ~90k returns cost twice the open sea's ~30k
    max_points: int = Field(40000, ge=1000)
    # predict the rotation between sweeps with the IMU's gyro when its samples arrive (KISS-ICP's
    # constant velocity otherwise): turns that start or stop within a sweep break constant velocity
    gyro_prediction: bool = True
    max_speed_mps: float = Field(10.0, gt=0)  # the boat's top speed: KISS-ICP's predicted step is capped to it
    # KISS-ICP predicts each sweep's translation with its last step; this many last steps are
    # averaged instead (1 = stock KISS-ICP): damps an along-shore oscillation of the prediction loop
    prediction_window: int = Field(10, ge=1)
    # along a smooth shore (a seawall, a canopy face) ICP has no information along it and KISS-ICP's
    # motion there is its prediction, pulled by the scan pattern (smooth-shore-short: 11-12 m after 120 s).
    # The scan's horizontal point-to-plane information ratio lambda_min / lambda_max (companion/lidar/
    # degeneracy.py; smooth shore 0.02-0.05, kaneohe's bay 0.06-0.15): at or below the first value the
    # motion along the weak direction is the prediction's, at or above the second ICP's, blended between
    degeneracy_prediction: bool = True
    degenerate_ratio: tuple[float, float] = (0.03, 0.08)

    @field_validator("degenerate_ratio")
    @classmethod
    def _ratio_band(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= v[0] < v[1] <= 1.0:
            raise ValueError(f"{list(v)}: must be [low, high] with 0 <= low < high <= 1")
        return v


class SmootherConfig(Section):
    lag_s: float = Field(3.0, gt=0)
    prior_sigmas: tuple[float, ...] = (0.01, 0.01, 0.01, 0.1, 0.1, 0.1)  # rot [rad], trans [m]
    # per scan, rot [rad], trans [m]. The rotation's sigma is the same about every axis: a looser yaw made
    # each water-plane roll/pitch correction of a rolled boat turn its heading too (kaneohe-beam-short,
    # water-plane mode: +1.34 deg in 180 s with (0.002, 0.002, 0.004), -0.71 deg with 0.004 on all,
    # KISS-ICP's own -0.74). A yaw as loose as 0.004 lets the registrations turn the heading along a
    # smooth shore (smooth-shore 600 s: 8.6 m RMS; 14.3 m with 0.003, 23.5 m with 0.002 on all)
    odom_sigmas: tuple[float, ...] = (0.004, 0.004, 0.004, 0.03, 0.03, 0.03)
    # a degenerate sweep's motion along its weak direction is a constant-velocity prediction: its error
    # is a velocity error that persists, so that direction's sigma grows as this speed sigma times the
    # time spent degenerate (the boat's unseen changes of speed: surge, throttle, current)
    degenerate_speed_sigma_mps: float = Field(0.3, gt=0)
    huber_k: float = Field(1.345, gt=0)
    relinearize_threshold: float = Field(0.01, gt=0)


class ShoreOffsetConfig(Section):
    """The cross-shore offset between the map's edge and the shoreline seen (companion/lidar/
    shore_offset.py): 0 within prior_sigma_m [m] (0: not estimated, the map's edge taken as it is),
    relaxing back to 0 with time_constant_s [s] (the rate a tide or a map's error along the shore
    changes), never beyond max_m [m] of the map; estimated against the odometry, whose horizontal
    drift after 100 m travelled is odometry_drift_sigma_m [m] (1 sigma, growing as the root of the
    distance). Off by default: for a map known to be drawn off the water's edge (a synthetic bay,
    map 5 m seaward: 4.0 m recovered, every registration used instead of none). Along makalii's
    shore the offset cannot tell the tide from KISS-ICP's drift (180 s, prior 3 m: makalii-tide-short
    1.05 -> 0.96 m and 223 -> 0 trusted positions beyond 3 sigma, but makalii at mean level
    0.29 -> 0.44 m, the odometry's drift taken for an offset; prior 1 m: 1.05 m, 2 beyond 3 sigma,
    and 0.35 m; prior 3 m elsewhere: kaneohe-beam-short 0.36 -> 0.67 m, seawall-short 2.14 -> 2.16 m)."""

    prior_sigma_m: float = Field(0.0, ge=0, le=20)
    time_constant_s: float = Field(600.0, gt=0)
    max_m: float = Field(10.0, gt=0, le=30)
    odometry_drift_sigma_m: float = Field(0.5, gt=0)


class VerticalReferenceConfig(Section):
    """The IMU's own roll/pitch (SBG EKF attitude) levels the satellite view when it is fresh and valid.
    A beach rises 1:10-1:15, so a tilt error d moves a first hit at range r by r d / slope (0.1 deg at
    50 m: 1 m); the water plane measures the tilt of the wave-tilted water patch around the boat.
    Off by default: since the plane's first returns are lowered by half their beam step, the plane
    levels better in chop (kaneohe, IMU fed, full mission: 0.92 m T_xy with the EKF's attitude vs
    0.45 m LiDAR only); on in a long swell, where waves tilt the plane (makalii: 1.06 vs 1.20 m)."""

    enabled: bool = False
    max_std_deg: float = Field(0.5, gt=0)  # a roll or pitch the unit reports less certain than this is not used
    max_age_s: float = Field(0.1, gt=0)  # the samples around the scan's end must be this close to it


class CoastalKissConfig(Section):
    """Coastal-KISS (companion/lidar): KISS-ICP odometry fused with water-plane and shoreline factors."""

    mode: Literal["kiss-icp", "water-plane", "coastal-kiss"] = "coastal-kiss"
    pose_factor_every: int = Field(10, ge=1)  # scans between full SE(3) coastal pose factors
    registration_min_sigmas: tuple[float, float, float] = (0.5, 0.5, 0.005)  # floor on x, y [m], yaw [rad]
    # errors of the map and of the shoreline seen that do not average out over registrations (1 m map
    # cells, the bank's toe under a canopy): added to the reported horizontal variance of a map-fused
    # position [m] (kaneohe 300 s: errors up to 1.55 m under a fused sigma of 0.29 m without it)
    systematic_sigma_m: float = Field(0.5, ge=0)
    # a registration further than this many sigmas (Mahalanobis, x / y / yaw, the prediction's and its own
    # covariance together) from the prediction is a false match and is dropped (registrations_gated)
    registration_gate_sigma: float = Field(4.0, gt=0)
    # along the odometry's weak direction a degenerate scan's registration gets this sigma [m] (times how
    # degenerate it is): the shoreline it sees is as straight as the surfaces the odometry sees
    registration_weak_sigma_m: float = Field(50.0, ge=0)
    water_min_sigmas: tuple[float, float, float] = (0.005, 0.005, 0.05)  # floor on roll, pitch [rad], z [m]
    # a registration without a water plane: the boat floats level (roll, pitch = 0) at its usual height
    # (the initial pose's, then the accepted planes' running mean) within these [rad, rad, m]
    level_sigmas: tuple[float, float, float] = (0.05, 0.05, 0.5)
    water_gate_sigma: float = Field(6.0, gt=0)  # a plane this many sigma off the prediction is dropped
    # after this many scans in a row without an accepted plane, planes are fitted without the mirror
    # test and the gate (independent of the prediction) until one passes them again: a drifted prediction
    # would otherwise flag every wave trough as a mirror image and lock the plane out for good
    water_reacquire_after: int = Field(10, ge=1)
    # a plane re-acquired without a prior must be physically plausible: a boat neither lists nor heaves
    # this far (on calm rivers, mirror images of the banks otherwise give planes tilted 10-20 deg)
    water_reacquire_max_tilt_deg: float = Field(8.0, gt=0, le=90)
    water_reacquire_max_height_m: float = Field(1.0, gt=0)
    water_innovation_alpha: float = Field(0.02, gt=0, le=1)  # running mean of squared innovations (~50 scans)
    water_noise_inflation: float = Field(3.0, ge=1)  # sigma factor for the innovations' time correlation
    # the reported velocity is a line fitted through this much of KISS-ICP's trajectory: longer is
    # smoother (1 s: 0.1-0.4 m/s RMS error, 3 s: 0.06-0.10 m/s on open water) and later, by half the
    # window, in a change of speed
    velocity_window_s: float = Field(3.0, gt=0, le=30)
    # with IMU samples, the velocity is filtered instead (accelerometer in, KISS-ICP position as the
    # measurement): it follows a change of speed at once, where the line is late by half its window
    velocity_imu: bool = True
    # that filter's KISS-ICP position sigma [m], accelerometer noise [m/s^2/sqrt(Hz)] (sensor noise plus
    # the error of rotating it with KISS-ICP's attitude) and bias random walk [m/s^2/sqrt(s)]
    velocity_filter_sigmas: tuple[float, float, float] = (0.5, 0.03, 0.005)
    water_plane: WaterPlaneConfig = WaterPlaneConfig()
    vertical_reference: VerticalReferenceConfig = VerticalReferenceConfig()
    satellite_view: SatelliteViewConfig = SatelliteViewConfig()
    registration: ShoreRegistrationConfig = ShoreRegistrationConfig()
    shore_offset: ShoreOffsetConfig = ShoreOffsetConfig()
    odometry: LidarOdometryConfig = LidarOdometryConfig()
    smoother: SmootherConfig = SmootherConfig()


# ----- end Coastal-KISS ---------------------------------------------------------------------------


# ----- visual hierarchy estimator -----------------------------------------------------------------


class VisualLocalConfig(Section):
    """The local fixed-lag smoother (companion/visual/local_smoother.py) in the odometry frame."""

    keyframe_rate_hz: float = Field(10.0, ge=10.0, le=100.0)
    lag_s: float = Field(3.0, gt=0)  # keyframes older than this are marginalised (must span a global step)
    accel_noise_mps2: float = Field(0.02, gt=0)  # accelerometer white noise per sample [m/s^2 / sqrt(Hz)]
    gyro_noise_radps: float = Field(0.002, gt=0)  # gyro white noise [rad/s / sqrt(Hz)]
    accel_bias_walk_mps2: float = Field(0.002, gt=0)  # bias random walk per keyframe step [m/s^2]
    gyro_bias_walk_radps: float = Field(0.0002, gt=0)
    prior_sigmas: tuple[float, float, float, float, float, float] = (0.01, 0.01, 0.02, 0.5, 0.5, 0.2)  # rot, trans
    velocity_prior_sigma_mps: float = Field(1.0, gt=0)  # on the first keyframe's velocity (from the start pose)
    bias_prior_sigmas: tuple[float, float] = (0.05, 0.005)  # accelerometer [m/s^2], gyro [rad/s]
    heading_sigma_rad: float = Field(0.02, gt=0)  # floor on the attitude source's own yaw std
    height_sigma_m: float = Field(0.5, gt=0)  # weak prior: the vehicle origin at its start height
    # roll/pitch of a frame without a horizon at its instant (the smoother's, through the gyro) [rad]
    attitude_sigma_rad: float = Field(0.005, gt=0)
    heave_sigma_m: float = Field(0.25, ge=0)  # the boat's heave in waves: the cameras' height varies [m]
    # weak forward-velocity prior in the vehicle frame: the cruise speed, and a boat does not slip;
    # its centre is the forward speed given at the start (the GPS fix's or the estimator handing over)
    # when the boat is moving then (forward_speed_source: start), else forward_speed_mps (config)
    forward_speed_mps: float = Field(2.0, ge=0)
    forward_speed_source: Literal["start", "config"] = "start"
    forward_speed_sigma_mps: float = Field(2.0, gt=0)
    lateral_speed_sigma_mps: float = Field(0.5, gt=0)
    vertical_speed_sigma_mps: float = Field(0.3, gt=0)
    huber_k: float = Field(1.345, gt=0)
    relinearize_threshold: float = Field(0.01, gt=0)


class VisualSubmapConfig(Section):
    """Shoreline submaps (companion/visual/submap.py)."""

    window_s: float = Field(10.0, gt=0)  # shoreline points of this long are accumulated
    cell_m: float = Field(1.0, gt=0)  # histogram cell
    density_percentile: float = Field(90.0, ge=0, lt=100)  # occupied cells below this density are dropped
    max_point_sigma_m: float = Field(10.0, gt=0)  # points whose range is less certain than this are dropped
    min_cells: int = Field(5, ge=2)  # fewer kept cells: no submap
    points: Literal["line", "cells"] = "cells"  # registered: the kept cells (each with its sigma), or the PCA line


class VisualCorrelativeConfig(Section):
    """Correlative XY matching of a submap against the coastline map (companion/visual/correlative.py)."""

    window_m: float = Field(200.0, gt=10)  # map window around the current estimate
    search_m: float = Field(40.0, gt=0)  # offsets searched, each axis, +-
    coarse_factor: int = Field(4, ge=1, le=16)  # coarse level: this many fine cells per side, max-pooled
    # a point's distance off the coast: Gaussian of the point's own sigma, floored at this [m] ...
    min_point_sigma_m: float = Field(1.0, gt=0)
    outlier_loglik: float = Field(-4.5, lt=0)  # ... its log-likelihood floored at this (an outlier)
    # an overhead map's edge (map.edge) is the canopy's: the waterline the cameras see may lie up
    # to this far inland of it (trees over the water), and scores as on the coast there [m]
    overhang_m: float = Field(3.0, ge=0)
    independent_points: int = Field(10, ge=1)  # the score counts at most this many independent points
    region_loglik: float = Field(3.0, gt=0)  # the high-scoring region: offsets this close to the best
    min_sigma_m: float = Field(1.5, gt=0)  # floor on each axis: the error a submap shares (waves, heave)
    unbounded_sigma_m: float = Field(1000.0, gt=0)  # along a region that reaches the search edge
    min_fitness: float = Field(0.5, ge=0, le=1)  # share of points within 2 sigma of the coast at the best offset


class VisualGlobalConfig(Section):
    """The sparse global pose graph (companion/visual/global_graph.py), hierarchy mode."""

    keyframe_rate_hz: float = Field(1.0, gt=0, le=5.0)
    register_every: int = Field(2, ge=1)  # global keyframes between submap registrations (all modes)
    relative_sigma_floor: tuple[float, float] = (0.001, 0.02)  # per relative factor: rot [rad], trans [m]
    roll_pitch_sigma_rad: float = Field(0.02, gt=0)  # floor on the unary roll / pitch
    huber_k: float = Field(1.345, gt=0)
    relinearize_threshold: float = Field(0.01, gt=0)


VisualMode = Literal["odom-only", "fixed-lag", "hierarchy", "full-history"]
VISUAL_MODES: tuple[str, ...] = get_args(VisualMode)


class VisualConfig(Section):
    """The visual hierarchy estimator (companion/visual): camera shoreline + IMU, no LiDAR.

    Modes: odom-only (local smoother alone), fixed-lag (registrations into the local smoother),
    hierarchy (the local smoother under a sparse global graph that takes the registrations),
    full-history (the local smoother with nothing marginalised, registrations in it).
    """

    mode: VisualMode = "hierarchy"
    frame_rate_hz: float = Field(3.75, gt=0)  # frames used per camera (segmentation is the hot path)
    local: VisualLocalConfig = VisualLocalConfig()
    submap: VisualSubmapConfig = VisualSubmapConfig()
    correlative: VisualCorrelativeConfig = VisualCorrelativeConfig()
    global_graph: VisualGlobalConfig = VisualGlobalConfig()

    @model_validator(mode="after")
    def _lag_spans_a_global_step(self) -> VisualConfig:
        step_s = 1.0 / self.global_graph.keyframe_rate_hz + 2.0 / self.local.keyframe_rate_hz
        if self.local.lag_s < step_s:
            raise ValueError(
                f"local.lag_s = {self.local.lag_s}: must be >= {step_s:.2f} s (one global keyframe step "
                "and two local keyframes), the relative factors join two keyframes inside the lag"
            )
        return self


class EstimatorConfig(Section):
    # auto: coastal-kiss with a LiDAR, else visual (cameras only); fallback auto: visual when the
    # primary is coastal-kiss and there are cameras, else none. Both run all the time.
    primary: Literal["auto", "coastal-kiss", "visual"] = "auto"
    fallback: Literal["auto", "coastal-kiss", "visual", "none"] = "auto"
    # the active estimator without a trusted estimate this long hands over to the other one if that
    # has one as fresh (with a reset); below mavlink.max_propagation_s the output never pauses
    handover_s: float = Field(0.5, gt=0)
    recover_s: float = Field(5.0, ge=0)  # the primary, healthy again this long, is taken back from the fallback
    coastal_kiss: CoastalKissConfig = CoastalKissConfig()
    visual: VisualConfig = VisualConfig()


# ----- vision front-end ---------------------------------------------------------------------------


class CpuSegmenterConfig(Section):
    """Colour/texture statistics + column-wise sky/land/water layering (no weights)."""

    work_width_px: int = Field(160, ge=32, le=640)  # internal resolution; boundaries refined at full res
    em_iterations: int = Field(3, ge=1, le=10)  # class-model re-estimations per frame (cold start)
    warm_em_iterations: int = Field(1, ge=1, le=10)  # per frame when warm-started from the last frame
    warm_start: bool = True  # start each frame from the previous frame's class models
    refine_boundaries: bool = True  # change-point search of each boundary on the full-res column
    max_water_b: float = 14.0  # Lab b* above which a 'water' region is rejected as sand/vegetation
    min_water_separation: float = Field(1.0, ge=0)  # Mahalanobis distance water vs land model, below: no water
    max_sky_texture: float = 3.5  # log local contrast above which the top layer is land, not sky
    max_sky_b: float = 8.0  # Lab b* above which the top layer is land (vegetation, sand), not sky
    min_sky_lightness: float = (
        35.0  # Lab L* below which the top layer is land (a shadowed cliff), not sky; daylight skies 53-88 here
    )
    min_land_warmth: float = 4.0  # land must exceed sky and water in Lab b* by this, else no land layer
    geometry_margin: float = Field(0.1, ge=0, le=0.4)  # no water in the top, no sky in the bottom fraction
    horizon_search: float = Field(0.35, ge=0, le=0.5)  # height fraction above the layer split searched for a horizon
    horizon_search_below: float = Field(0.1, ge=0, le=0.5)  # ... and below it (the bright haze over
    # the horizon can pull the split up to 100 px above it)
    boundary_jump_cost: float = Field(
        1.0, ge=0
    )  # log-likelihood per work row of waterline step between columns (0: independent columns)
    boundary_break_cost: float = Field(15.0, gt=0)  # most a step costs (occlusion edges)
    land_colour_min_b: float = 3.0  # Lab b* from which a pixel is land-coloured (sky and water are blue to grey)
    land_colour_loglik: float = -20.0  # least land log-likelihood (Gaussian units) of a land-coloured pixel
    reflection_reach: float = Field(
        0.2, ge=0, le=0.5
    )  # height fraction below the waterline searched for mirror images (0: off)
    reflection_max_gain: float = Field(0.6, ge=0, lt=1)  # most Fresnel mix of the mirrored scene into the water body
    reflection_cost: float = Field(0.5, ge=0)  # log prior cost of a pixel being a mirror image rather than water
    reflection_max_misfit: float = Field(4.5, gt=0)  # most half squared (water-whitened) residual of a mirror image
    reflection_refine_px: int = Field(
        10, ge=0
    )  # full-res rows under the refined waterline scored as its mirror image (0: off)
    reflection_keeps_waterline: float = Field(
        40.0, ge=0
    )  # mirror gain (log-lik) at the waterline above which the wet-beach step leaves it ...
    reflection_min_roughness: float = Field(
        2.5, ge=0
    )  # ... if the rows under it are also this rough (mean |dL*| row to row; a wet beach is a smooth ramp)
    reflection_share: float = Field(
        0.5, ge=0, lt=1
    )  # prior share of bank-coloured mirror images in the water at the waterline
    water_fit_max_b: float = (
        17.0  # Lab b* above which a pixel of the water layer is left out of the water model's refit (sand)
    )
    waterline_opening_px: int = Field(
        121, ge=0
    )  # coarse waterline: downward excursions narrower than this are cut (mirror images; <2: off)
    waterline_fine_opening_px: int = Field(15, ge=0)  # the same on the refined waterline
    waterline_step_ratio: float = Field(
        3.0, ge=0
    )  # a colour step below the waterline this much stronger than at it moves it down (wet beach; 0: off)
    waterline_step_min_lab: float = Field(8.0, ge=0)  # least such step, Lab distance of the 3-row means either side
    waterline_closing_px: int = Field(
        31, ge=0
    )  # after the step: upward notches narrower than this are filled (<2: off)


class GroundedSam2Config(Section):
    """Grounding DINO prompts -> SAM 2 video tracking (Hugging Face transformers, local weights only)."""

    grounding_dino_dir: Path | None = None  # save_pretrained() directory of a GroundingDino model
    sam2_dir: Path | None = None  # save_pretrained() directory of a Sam2Video model
    device: Literal["auto", "cpu", "cuda"] = "auto"
    prompts: dict[Literal["water", "sky"], str] = {"water": "water", "sky": "sky"}
    box_threshold: float = Field(0.3, ge=0, le=1)
    text_threshold: float = Field(0.25, ge=0, le=1)
    frame_stride: int = Field(4, ge=1)  # process one frame in N of the camera stream
    reinit_every: int = Field(100, ge=1)  # processed frames between Grounding DINO re-initialisations
    min_mask_fraction: float = Field(0.002, ge=0, le=1)  # a tracked mask below this image fraction is lost
    mask_threshold: float = 0.0  # SAM 2 logit threshold


class CnnSegmenterConfig(Section):
    """Compact encoder-decoder CNN trained on real photographs (`companion train-seg`), ONNX Runtime."""

    model_path: Path | None = None  # ONNX model file; None: the model shipped with the package
    threads: int = Field(1, ge=1, le=64)  # ONNX Runtime intra-op threads
    flip_average: bool = True  # average the logits of the image and its mirror (two inferences a frame)

    @field_validator("model_path")
    @classmethod
    def _model_file_exists(cls, path: Path | None) -> Path | None:
        if path is not None and not Path(path).expanduser().is_file():
            raise ValueError(f"{path}: no such model file (an ONNX file written by `companion train-seg`)")
        return path


class SegmenterConfig(Section):
    backend: Literal["cnn", "cpu", "grounded-sam2"] = "cnn"
    strip_max_px: int = Field(3, ge=0)  # unlabelled water/sky gaps up to this height stay background
    cpu: CpuSegmenterConfig = CpuSegmenterConfig()
    cnn: CnnSegmenterConfig = CnnSegmenterConfig()
    grounded_sam2: GroundedSam2Config = GroundedSam2Config()


class HorizonConfig(Section):
    """RANSAC line fit of undistorted water-sky boundary points -> camera roll and pitch."""

    ransac_threshold_px: float = Field(2.0, gt=0)
    ransac_iterations: int = Field(200, ge=10)
    min_inliers: int = Field(30, ge=2)
    min_inlier_fraction: float = Field(0.6, ge=0, le=1)
    min_span_fraction: float = Field(0.4, ge=0, le=1)  # inliers must span this fraction of the width
    max_rms_px: float = Field(1.5, gt=0)  # inlier RMS residual above this: poor fit
    max_sagitta_px: float = Field(3.0, gt=0)  # quadratic bow over the inlier span above this: curved
    pixel_sigma_px: float = Field(1.0, gt=0)  # floor of the boundary point noise
    correlation_px: float = Field(20.0, gt=0)  # boundary errors are correlated over this many columns
    use_coastline_points: bool = False  # also fit water-land points (distant shores as horizon)


class ShorelineConfig(Section):
    """Coastline pixels -> water-plane points in the vehicle frame."""

    camera_height_m: float | None = None  # above the water; None: the camera's T_vehicle_sensor z
    camera_height_sigma_m: float = Field(0.05, ge=0)
    pixel_sigma_px: float = Field(1.0, gt=0)
    min_depression_deg: float = Field(0.1, gt=0)  # rays flatter than this are dropped (too far)
    max_range_m: float = Field(1000.0, gt=0)


class VisionConfig(Section):
    segmenter: SegmenterConfig = SegmenterConfig()
    horizon: HorizonConfig = HorizonConfig()
    shoreline: ShorelineConfig = ShorelineConfig()


class LoggingConfig(Section):
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"


class Config(Section):
    origin: Origin = Origin()
    map: MapConfig = MapConfig()
    sensors: Sensors = Sensors()
    estimator: EstimatorConfig = EstimatorConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    daemon: DaemonConfig = DaemonConfig()
    logging: LoggingConfig = LoggingConfig()
    vision: VisionConfig = VisionConfig()

    @field_validator("sensors")
    @classmethod
    def _unique_camera_names(cls, sensors: Sensors) -> Sensors:
        names = [c.name for c in sensors.cameras]
        if len(names) != len(set(names)):
            raise ValueError(f"camera names must be unique, got {names}")
        return sensors


def _format_error(err: dict[str, Any]) -> str:
    key = ".".join(str(part) for part in err["loc"]) or "<root>"
    if err["type"] == "extra_forbidden":
        return f"{key}: unknown key (value {err['input']!r}); remove it or check its spelling"
    if err["type"] == "missing":
        return f"{key}: required key is missing"
    msg = str(err["ctx"]["error"]) if err["type"] == "value_error" else err["msg"]
    return f"{key} = {err['input']!r}: {msg}"


def config_error(source: str, problems: list[str]) -> ConfigError:
    """One line for one problem, else a line per problem under a heading."""
    if len(problems) == 1:
        return ConfigError(f"{source}: {problems[0]}")
    lines = "\n".join(f"  {problem}" for problem in problems)
    return ConfigError(f"{source}: invalid configuration:\n{lines}")


def validate_model(model: type[BaseModel], data: dict[str, Any] | None, source: str):
    """model.model_validate(data), with a ConfigError naming every bad key, value and limit."""
    try:
        return model.model_validate(data or {})
    except ValidationError as exc:
        raise config_error(source, [_format_error(e) for e in exc.errors()]) from None


def config_from_dict(data: dict[str, Any] | None, source: str = "config") -> Config:
    return validate_model(Config, data, source)


def load_config(path: str | Path | None) -> Config:
    """Read and validate config.yaml; None gives the built-in defaults."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read configuration: {failure_reason(exc, path)}") from None
    if data is None:
        log.warning("%s is empty: all defaults are used", path)
    elif not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections, got {type(data).__name__}")
    return config_from_dict(data, str(path))


def dump_config(config: Config) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
