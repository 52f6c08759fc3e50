"""`companion config check FILE`: validate a config and print it with every default filled in.

The same checks run before `companion run` starts anything (`check_run`): a config the daemon
cannot run (an estimator without its sensors, no map for Coastal-KISS or the visual estimator on
live sensors, a camera without its calibration, a missing or bad signing key or map file) is
refused here with the key, its value and what is allowed. With --offline the recording brings its
sensors and map (the daemon checks those when it opens it).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from companion.config import (
    Config,
    config_error,
    dump_config,
    failure_reason,
    load_config,
    split_endpoint,
)

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    check = sub.add_parser("check", help="validate FILE and print the defaulted config")
    check.add_argument("file")
    check.add_argument(
        "--offline",
        action="store_true",
        help="check for `run --replay/--sim` (the recording brings its map) rather than live sensors",
    )


def run(args: argparse.Namespace) -> int:
    config = load_config(args.file)
    check_runnable(config, args.file, live=not args.offline)
    sys.stdout.write(dump_config(config))
    return 0


def check_run(args: argparse.Namespace) -> None:
    """`companion run`'s check before it starts: raises ConfigError as `config check` would."""
    check_runnable(
        load_config(args.config), args.config or "default config", live=args.replay is None and args.sim is None
    )


def check_runnable(config: Config, source, live: bool = True) -> None:
    """Raise one ConfigError listing what `companion run` would reject; log what may be transient
    (a serial device that is not plugged in now)."""
    problems = _key_file_problems(config)
    if live:
        problems += _estimator_problems(config) + _map_problems(config) + _lidar_problems(config)
    if problems:
        raise config_error(str(source), problems)
    for warning in _serial_warnings(config, live):
        log.warning("%s: %s", source, warning)


def chosen_estimators(config: Config) -> dict[str, str]:
    """estimator.primary / fallback as the live sensors of the config resolve them (auto)."""
    from companion.workers import estimator_roles

    return estimator_roles(config.estimator, config.sensors.lidar.enabled, bool(config.sensors.cameras))


def _estimator_problems(config: Config) -> list[str]:
    """Each chosen estimator's sensors on live sensors: the LiDAR for coastal-kiss; the IMU and
    calibrated cameras for visual."""
    problems = []
    for key, name in chosen_estimators(config).items():
        value = getattr(config.estimator, key)
        said = f"estimator.{key} = {value!r}" + (f" (here {name!r})" if value != name else "")
        if name == "coastal-kiss" and not config.sensors.lidar.enabled:
            problems.append(
                f"{said}: needs the LiDAR, and sensors.lidar.enabled is false; allowed: visual "
                "(with sensors.cameras) or enable the LiDAR"
            )
        if name == "visual":
            problems += _visual_problems(config, said)
    return problems


def _visual_problems(config: Config, said: str) -> list[str]:
    from drivers.camera import load_camchain

    sensors = config.sensors
    if not sensors.cameras:
        return [f"{said}: needs cameras, and sensors.cameras is empty; allowed: coastal-kiss, none"]
    problems = [] if sensors.imu.enabled else [f"sensors.imu.enabled = False: {said} needs the IMU"]
    for i, cam in enumerate(sensors.cameras):
        key = f"sensors.cameras[{i}].camchain"
        if cam.camchain is None:
            problems.append(f"{key} = None: {said} needs each camera's calibration (a Kalibr camchain YAML)")
            continue
        problems += _load_problems(key, cam.camchain, lambda path, cam=cam: _camchain_entry(load_camchain(path), cam))
    return problems


def _camchain_entry(chain: dict, cam) -> None:
    if cam.camchain_key not in chain:
        raise ValueError(f"no {cam.camchain_key!r} (camchain_key of camera {cam.name!r}); it holds {sorted(chain)}")


def _map_problems(config: Config) -> list[str]:
    """Coastal-KISS and the visual estimator register against the map: on live sensors map.path must
    name one that loads."""
    from companion.coastline_map import get_coastline_map

    kiss_registers = config.estimator.coastal_kiss.mode == "coastal-kiss"
    chosen = set(chosen_estimators(config).values())
    needs = [name for name in sorted(chosen) if name == "visual" or (name == "coastal-kiss" and kiss_registers)]
    if config.map.path is None:
        if needs:
            kiss = " (estimator.coastal_kiss.mode 'coastal-kiss')" if "coastal-kiss" in needs else ""
            return [
                (
                    f"map.path = None: estimator {' and '.join(map(repr, needs))}{kiss} needs a "
                    "coastline map on live sensors; allowed: a GeoTIFF, GeoJSON or shapefile path (or mode "
                    "kiss-icp / water-plane, or `run --replay / --sim`, whose recording brings its map)"
                )
            ]
        return []
    return _load_problems("map.path", config.map.path, lambda _: get_coastline_map(config))


def _key_file_problems(config: Config) -> list[str]:
    key_file = config.mavlink.signing.key_file
    if key_file is None:
        return []
    from companion.output.mavlink import load_signing_key

    return _load_problems("mavlink.signing.key_file", key_file, load_signing_key)


def _lidar_problems(config: Config) -> list[str]:
    lidar = config.sensors.lidar
    if not lidar.enabled or lidar.metadata is None or lidar.metadata.is_file():
        return []
    return [f"sensors.lidar.metadata = {str(lidar.metadata)!r}: no such file"]


def _load_problems(key: str, path: Path, load) -> list[str]:
    try:
        load(path)
    except (OSError, ValueError) as exc:
        return [f"{key} = {str(path)!r}: {failure_reason(exc, path)}"]
    return []


def _serial_warnings(config: Config, live: bool) -> list[str]:
    """Serial devices that do not exist now: not errors, a USB link comes and goes."""
    scheme, device, _ = split_endpoint(config.mavlink.endpoint)
    ports = {"mavlink.endpoint": device} if scheme == "serial" else {}
    if live and config.sensors.imu.enabled:
        ports["sensors.imu.port"] = config.sensors.imu.port
    return [
        f"{key}: serial device {port} does not exist now (it may be plugged in later)"
        for key, port in ports.items()
        if not Path(port).exists()
    ]
