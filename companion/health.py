"""The daemon's word to systemd: sd_notify(3) READY / WATCHDOG / STOPPING."""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger("companion.daemon")


class SdNotify:
    """sd_notify(3) without libsystemd: one datagram to $NOTIFY_SOCKET (no-op when unset)."""

    def __init__(self, address: str | None = None):
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address = ("\0" + address[1:]) if address and address.startswith("@") else address
        watchdog_usec = os.environ.get("WATCHDOG_USEC")
        self.watchdog_interval_s = int(watchdog_usec) * 1e-6 / 2 if watchdog_usec else 1.0

    def notify(self, **fields) -> bool:
        if not self.address:
            return False
        text = "\n".join(f"{k.upper()}={v}" for k, v in fields.items())
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
                sock.sendto(text.encode(), socket.MSG_DONTWAIT, self.address)  # never block the loop
            return True
        except OSError as exc:
            log.debug("sd_notify failed: %s", exc)
            return False
