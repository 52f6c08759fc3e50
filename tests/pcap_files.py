"""Test helper: the Ouster captures tests read (the simulator's, the real ones in ../shared/data/ouster)
and byte-level edits of a pcap file (cut inside a record, capture times moved).

Shared by conftest's capture fixtures and the tests of the reader, `companion inspect` and the recorder.
"""

from __future__ import annotations

import struct
from pathlib import Path

SIM_DURATION_S = 1.0  # conftest's sim_recording
SIM_SWEEPS = 10  # in it: 10 Hz
PACKETS_PER_SWEEP = 64  # 1024 columns, 16 a lidar packet (the simulator's and the real captures')

# real Ouster captures in shared_data / "ouster": (pcap, metadata JSON)
SHARED_OUSTER = {
    "os128": ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "OS-1-128_v2.3.0_1024x10.json"),
    "os64": ("OS-1-64_1024x10_fw20.pcap", "OS-1-64_sensor_config_reduced.json"),
    "os32": ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json"),
}

_GLOBAL_HEADER = 24  # libpcap file header; each record: ts_sec, ts_usec, incl_len, orig_len (u32 LE)
_RECORD = struct.Struct("<IIII")
_MAGIC_US_LE = bytes.fromhex("d4c3b2a1")


def record_offsets(path: Path) -> list[int]:
    """Byte offset of each record (its 16-byte header) in a little-endian microsecond pcap."""
    data = Path(path).read_bytes()
    assert data[:4] == _MAGIC_US_LE, f"{path}: not a little-endian microsecond pcap"
    offsets, at = [], _GLOBAL_HEADER
    while at + _RECORD.size <= len(data):
        offsets.append(at)
        at += _RECORD.size + _RECORD.unpack_from(data, at)[2]
    return offsets


def capture_times_s(path: Path) -> list[float]:
    """Each record's capture time (seconds)."""
    data = Path(path).read_bytes()
    return [sec + usec * 1e-6 for sec, usec, _, _ in (_RECORD.unpack_from(data, at) for at in record_offsets(path))]


def shift_capture_times(src: Path, dst: Path, offset_s: float) -> None:
    """Copy src to dst with every record's capture time moved by offset_s (whole microseconds)."""
    data = bytearray(Path(src).read_bytes())
    shift_us = round(offset_s * 1e6)
    for at in record_offsets(src):
        sec, usec, incl, orig = _RECORD.unpack_from(data, at)
        sec, usec = divmod(sec * 1_000_000 + usec + shift_us, 1_000_000)
        _RECORD.pack_into(data, at, sec, usec, incl, orig)
    Path(dst).write_bytes(bytes(data))


def cut_inside_record(src: Path, dst: Path, index: int) -> None:
    """Copy src to dst ending 100 bytes into record `index` (a capture cut off mid-packet)."""
    Path(dst).write_bytes(Path(src).read_bytes()[: record_offsets(src)[index] + 100])
