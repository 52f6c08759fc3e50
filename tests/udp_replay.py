"""Test helper: replay an Ouster capture's packets over UDP to 127.0.0.1 (a live sensor stand-in).

Shared by the tests of the live Ouster source and of the recorder.
"""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

from ouster.sdk import core, pcap


def free_udp_ports(n: int = 2) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def capture_packets(pcap_path: Path, meta_path: Path) -> list[tuple[bytes, bool]]:
    """(payload, is_lidar) of every packet of a capture, in order."""
    return [
        (bytes(p.buf), isinstance(p, core.LidarPacket))
        for _, p in pcap.PcapPacketSource(str(pcap_path), meta=[str(meta_path)])
    ]


async def send_packets(
    packets: list[tuple[bytes, bool]],
    lidar_port: int,
    imu_port: int,
    dropped: set[int] = frozenset(),
    pace_s: float = 0.001,
) -> None:
    """Send them to 127.0.0.1, one every pace_s (the loopback socket buffer holds ~25 packets)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for i, (buf, is_lidar) in enumerate(packets):
            if i not in dropped:
                sock.sendto(buf, ("127.0.0.1", lidar_port if is_lidar else imu_port))
            await asyncio.sleep(pace_s)
