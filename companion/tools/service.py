"""`companion service install`: the systemd unit for the daemon, written or printed.

The unit is Type=notify (READY=1 once sensors and link are up, WATCHDOG=1 while healthy), restarts on
failure, runs as a dedicated user in the dialout (serial ports) and video (cameras) groups, is
hardened (NoNewPrivileges, ProtectSystem=strict with the recordings directory writable) and logs to
the journal. systemd/coastal-companion.service in the repository is this module's output for the
defaults below (`companion service install --print --prefix /opt/coastal-companion/.venv`).

After `install`, finish with the steps in STEPS (printed by the command).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from companion.config import ConfigError, load_config

log = logging.getLogger(__name__)
UNIT_NAME = "coastal-companion.service"
DEFAULT_CONFIG = Path("/etc/coastal-companion/config.yaml")

STEPS = """\
    useradd --system --no-create-home --groups dialout,video {user}
    install -d -o {user} -g {user} {recordings_dir}
    install -D -m 0644 config.yaml {config}
    systemctl daemon-reload && systemctl enable --now coastal-companion
    journalctl -u coastal-companion -f
"""

UNIT_TEMPLATE = """\
# coastal-companion navigation daemon. Install with `companion service install` (writes this unit with
# the right ExecStart), or copy it to /etc/systemd/system/ and adjust ExecStart and the paths.
[Unit]
Description=coastal-companion GPS-free coastline navigation for ArduPilot
After=network-online.target
Wants=network-online.target

[Service]
Type=notify
NotifyAccess=main
ExecStart={exec_start}
# READY=1 once sensors and the autopilot link are up; WATCHDOG=1 from the main loop while healthy.
TimeoutStartSec=120
WatchdogSec={watchdog_s}
Restart=on-failure
RestartSec=2
# SIGTERM: the daemon closes its recordings and exits within 2 s. SIGHUP is ignored (logged).
KillSignal=SIGTERM
TimeoutStopSec=5
User={user}
Group={user}
SupplementaryGroups=dialout video
# Logs go to the journal (journalctl -u coastal-companion).
StandardOutput=journal
StandardError=journal
SyslogIdentifier=coastal-companion
# Hardening
NoNewPrivileges=yes
ProtectSystem=strict
ProtectHome=yes
PrivateTmp=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectControlGroups=yes
RestrictSUIDSGID=yes
LockPersonality=yes
RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK
StateDirectory=coastal-companion
ReadWritePaths={recordings_dir}
# Serial ports (SBG IMU, autopilot) and cameras
DevicePolicy=closed
DeviceAllow=char-ttyUSB rw
DeviceAllow=char-ttyACM rw
DeviceAllow=char-ttyAMA rw
DeviceAllow=char-video4linux rw

[Install]
WantedBy=multi-user.target
"""


def render_unit(
    prefix: Path,
    config_path: Path = DEFAULT_CONFIG,
    user: str = "companion",
    recordings_dir: Path = Path("/var/lib/coastal-companion/recordings"),
    watchdog_s: int = 5,
) -> str:
    """The unit text for a companion installed under `prefix` (a virtualenv or /usr/local)."""
    exec_start = f"{Path(prefix) / 'bin' / 'companion'} run --config {config_path}"
    return UNIT_TEMPLATE.format(exec_start=exec_start, user=user, recordings_dir=recordings_dir, watchdog_s=watchdog_s)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=["install"], help="write the systemd unit")
    parser.add_argument("--user", default="companion", help="the dedicated service user (default companion)")
    parser.add_argument(
        "--prefix",
        type=Path,
        default=Path(sys.prefix),
        help="installation prefix holding bin/companion (default: this Python's prefix)",
    )
    parser.add_argument(
        "--config", type=Path, default=DEFAULT_CONFIG, help=f"config.yaml path (default {DEFAULT_CONFIG})"
    )
    parser.add_argument("--unit-dir", type=Path, default=Path("/etc/systemd/system"))
    parser.add_argument("--print", action="store_true", help="print the unit instead of writing it")


def run(args: argparse.Namespace) -> int:
    recordings_dir = Path("/var/lib/coastal-companion/recordings")
    if args.config.is_file():
        try:
            recordings_dir = load_config(args.config).daemon.recordings_dir
        except ConfigError as exc:
            log.error("%s", exc)
            return 2
    unit = render_unit(args.prefix, args.config, args.user, recordings_dir)
    if args.print:
        sys.stdout.write(unit)
        return 0
    path = args.unit_dir / UNIT_NAME
    try:
        path.write_text(unit)
    except OSError as exc:
        log.error("cannot write %s: %s (run as root, or use --print)", path, exc)
        return 1
    print(f"wrote {path}. Then, as root:")
    print(STEPS.format(user=args.user, recordings_dir=recordings_dir, config=args.config))
    return 0
