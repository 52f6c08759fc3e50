"""Stand-ins for the live sensors' transports, to inject driver-level faults: a pseudo-terminal as
the SBG's serial port (unplugged and replugged), Ouster packets replayed over loopback UDP (dropped,
renumbered as after a sensor reboot), and a file that fills the disk.

Shared by tests/test_faults.py, tests/test_record.py, tests/test_sbg_serial.py, tests/test_ouster_io.py
and bench/bench_faults.py. The SBG bytes written here are SYNTHETIC (drivers.sbgecom's encoder).
"""

from __future__ import annotations

import asyncio
import errno
import os
import socket
import struct
import threading
import time
import tty
from pathlib import Path
from typing import BinaryIO

import numpy as np
from ouster.sdk import core, pcap

from drivers import sbgecom as s
from drivers.ouster import load_sensor_info

DEVICE_T0_US = 4_000_000_000  # sbg_logs' first device time: 4.9 min before the u32 wrap


# ----- the SBG serial port ------------------------------------------------------------------------


class SerialPty:
    """A pseudo-terminal standing in for the Ellipse's serial port. With `link`, it is reached
    through that symlink, and unplug() removes the link (the device node disappears) and closes the
    pty; plug() makes a new pty at the same path. `port` is the path a driver opens."""

    def __init__(self, link: Path | None = None):
        self.link = link
        self.plug()

    @property
    def port(self) -> str:
        return str(self.link) if self.link is not None else os.ttyname(self.slave)

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        if self.link is not None:
            tmp = self.link.with_suffix(".new")
            os.symlink(os.ttyname(self.slave), tmp)
            os.replace(tmp, self.link)

    def unplug(self) -> None:
        if self.link is not None:
            os.remove(self.link)
        os.close(self.master)
        os.close(self.slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view) :]


def sbg_logs(i: int) -> list:
    """Sample i of a SYNTHETIC 200 Hz IMU_SHORT stream (values exact in fixed point), EKF_EULER at 50 Hz."""
    t_us = DEVICE_T0_US + 5000 * i
    logs: list = [s.ImuShort(t_us, 0x3FF, (i / 64, -9.8125, 0.5), (0.001953125 * (i % 100), -0.25, 0.125), 21.5)]
    if i % 4 == 0:
        logs.append(s.EkfEuler(t_us, (0.01, -0.02, 0.5 + i * 1e-4), (0.001, 0.001, 0.01), 0x4))
    return logs


def feed_sbg(pty: SerialPty, n: int, stop: threading.Event | None = None, write=None, logs=sbg_logs) -> list[float]:
    """Write logs(0..n-1) (sbg_logs by default) in real time, two samples per 10 ms, through
    `write` (pty.write by default; e.g. one that corrupts bytes); returns each sample's send time."""
    write = write or pty.write
    sent_s, start_s = [], time.monotonic()
    for i in range(0, n, 2):
        if stop is not None and stop.is_set():
            break
        delay_s = start_s + i * 0.005 - time.monotonic()
        if delay_s > 0:
            time.sleep(delay_s)
        write(b"".join(s.encode_log(entry) for k in (i, i + 1) for entry in logs(k)))
        sent_s += [time.monotonic()] * 2
    return sent_s


# ----- the Ouster over UDP ------------------------------------------------------------------------


def free_udp_ports(n: int = 2) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for sock in socks:
        sock.bind(("127.0.0.1", 0))
    ports = [sock.getsockname()[1] for sock in socks]
    for sock in socks:
        sock.close()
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
    dropped: frozenset[int] | set[int] = frozenset(),
    pace_s: float = 0.001,
) -> None:
    """Send them to 127.0.0.1, one every pace_s (the loopback socket buffer holds ~25 packets)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for i, (buf, is_lidar) in enumerate(packets):
            if i not in dropped:
                sock.sendto(buf, ("127.0.0.1", lidar_port if is_lidar else imu_port))
            await asyncio.sleep(pace_s)


def with_frame_ids_from(
    packets: list[tuple[bytes, bool]], first_id: int, metadata: Path, shift_ns: int = 0
) -> list[tuple[bytes, bool]]:
    """The (lidar) packets renumbered: sweep k gets frame id first_id + k (mod 2^16), column
    timestamps moved by shift_ns, and a CRC to match."""
    pf = core.PacketFormat.from_info(load_sensor_info(metadata))
    out = []
    for buf, is_lidar in packets:
        p = core.LidarPacket(pf)
        p.buf[:] = np.frombuffer(buf, np.uint8)
        pf.set_frame_id(p, (first_id + pf.frame_id(p.buf)) & 0xFFFF)
        if shift_ns:
            for col, t_ns in enumerate(pf.packet_header(core.ColHeader.TIMESTAMP, p.buf)):
                pf.set_col_timestamp(p, col, int(t_ns) + shift_ns)
        p.buf[-8:] = np.frombuffer(struct.pack("<Q", p.calculate_crc()), np.uint8)
        out.append((bytes(p.buf), is_lidar))
    return out


# ----- the disk -----------------------------------------------------------------------------------


class FailingFile:
    """A file system that fills up: writes raise ENOSPC once `capacity` bytes are written."""

    def __init__(self, path, capacity: int):
        self._file: BinaryIO = open(path, "wb")  # noqa: SIM115 (closed by close())
        self.capacity = capacity
        self.closed = False
        self.full_s: float | None = None  # host monotonic time of the first ENOSPC

    def write(self, data: bytes) -> int:
        room = self.capacity - self._file.tell()
        if len(data) > room:
            self._file.write(data[: max(room, 0)])
            self.full_s = self.full_s or time.monotonic()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._file.write(data)

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        self.closed = True
