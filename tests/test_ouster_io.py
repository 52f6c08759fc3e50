"""Ouster reader on real captures, bad input, and the simulator's writer round trip."""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ouster.sdk import core, open_source, pcap

from companion.config import LidarSensor
from udp_replay import capture_packets, free_udp_ports, send_packets
from drivers.ouster import (
    FrameAssembler,
    OusterUdpSource,
    ScanConverter,
    ScanReader,
    ScanWriter,
    load_sensor_info,
    ray_lut,
    read_scans,
    simulated_sensor_info,
    write_metadata,
)

OS128 = ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "OS-1-128_v2.3.0_1024x10.json")
OS64 = ("OS-1-64_1024x10_fw20.pcap", "OS-1-64_sensor_config_reduced.json")
OS32 = ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json")


def _paths(shared_data, capture):
    return [shared_data / "ouster" / name for name in capture]


# Valid-return counts measured on these captures (see the report): 107k, 16.7k, 27.3k.
@pytest.mark.parametrize(
    "capture, beams, n_scans, min_valid, median_range_m",
    [
        (OS128, 128, 3, 100_000, (5.0, 20.0)),  # low-bandwidth RNG15_RFL8_NIR8, fw 2.3
        (OS64, 64, 1, 15_000, (1.0, 5.0)),  # legacy profile, fw 2.0, indoor
        (OS32, 32, 1, 25_000, (5.0, 25.0)),  # legacy profile, fw 2.1
    ],
)
def test_real_captures(shared_data, capture, beams, n_scans, min_valid, median_range_m):
    reader = ScanReader(*_paths(shared_data, capture))
    scans = list(reader)
    assert len(scans) == n_scans and reader.healthy
    assert reader.counters["partial_scans"] == 0 and reader.counters["bad_packets"] == 0
    for scan in scans:
        assert scan.range_m.shape == (beams, 1024) and scan.range_m.dtype == np.float32
        assert scan.xyz_lidar_m.shape == (beams, 1024, 3) and scan.complete
        valid = scan.range_m > 0
        assert valid.sum() > min_valid
        assert median_range_m[0] < np.median(scan.range_m[valid]) < median_range_m[1]  # metres, not mm
        # xyz from the XYZLut: |xyz| is the range up to the beam-origin offsets (< 5 cm)
        norm_m = np.linalg.norm(scan.xyz_lidar_m, axis=2)
        assert np.abs(norm_m[valid] - scan.range_m[valid]).max() < 0.05
        assert not scan.xyz_lidar_m[~valid].any()
        # 1024 columns at 10 Hz: about 97.7 us apart, strictly increasing
        step_s = np.diff(scan.column_t_s)
        assert np.all(step_s > 0) and abs(np.median(step_s) - 0.1 / 1024) < 5e-6
        assert scan.t_s == scan.column_t_s[0]
        assert scan.reflectivity is not None and scan.reflectivity.shape == (beams, 1024)
        assert np.all(np.diff(scan.beam_altitude_rad) < 0)  # top row first
    assert np.all(np.diff([s.t_s for s in scans]) == pytest.approx(0.1, abs=2e-3))


def test_truncated_pcap_flags_partial_scan(shared_data, tmp_path):
    pcap_path, meta_path = _paths(shared_data, OS128)
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(pcap_path.read_bytes()[:1_000_000])  # ends inside the second sweep
    reader = ScanReader(cut, meta_path)
    scans = list(reader)
    assert [s.complete for s in scans] == [True, False]
    assert reader.counters["partial_scans"] == 1 and reader.counters["cut_off_scans"] == 1
    last = scans[-1]
    assert 0 < (last.range_m > 0).sum() < 0.9 * (scans[0].range_m > 0).sum()
    assert np.all(np.diff(last.column_t_s) > 0)  # missing columns' times interpolated


def test_dropped_packets_make_partial_scan(shared_data):
    pcap_path, meta_path = _paths(shared_data, OS128)
    source = pcap.PcapPacketSource(str(pcap_path), meta=[str(meta_path)])
    info = source.sensor_info[0]
    counters: collections.Counter = collections.Counter()
    assembler, converter = FrameAssembler(info, counters), ScanConverter(info, counters)
    lidar = [p for _, p in source if isinstance(p, core.LidarPacket)]
    frames = [assembler.add(p) for i, p in enumerate(lidar) if i not in (10, 11, 100)]
    scans = [converter.convert(f) for f in frames if f is not None]
    assert [s.complete for s in scans] == [False, False, True]
    assert counters["partial_scans"] == 2 and counters["dropped_packets"] == 3
    empty_columns = ~np.any(scans[0].range_m > 0, axis=0)
    assert empty_columns.sum() == 32 - 24  # 2 packets x 16 columns, minus the 24-column row shifts


def test_mismatched_metadata_is_reported(shared_data, caplog):
    pcap_path, _ = _paths(shared_data, OS64)
    _, wrong_meta = _paths(shared_data, OS128)
    reader = ScanReader(pcap_path, wrong_meta)
    with caplog.at_level(logging.ERROR):
        scans = list(reader)
    assert scans == [] and not reader.healthy
    assert reader.counters["metadata_mismatch"] == 1 and reader.counters["bad_packets"] == 64
    assert "does not match the packets" in caplog.text and "RNG15_RFL8_NIR8 128x1024" in caplog.text


def test_metadata_of_another_sensor_is_reported(tmp_path):
    info = simulated_sensor_info()
    with ScanWriter(tmp_path / "lidar.pcap", info) as writer:
        for range_m, column_t_ns, refl in _synthetic_scans(info, n=2):
            writer.write(range_m, column_t_ns, refl)
    other = json.loads(info.to_json_string())
    other["sensor_info"]["initialization_id"] = 77  # same model and profile, another unit
    (tmp_path / "other.json").write_text(json.dumps(other))
    reader = ScanReader(tmp_path / "lidar.pcap", tmp_path / "other.json")
    assert list(reader) == [] and reader.counters["metadata_mismatch"] == 1
    assert reader.counters["bad_packets"] == 128  # every lidar packet, by init_id


@pytest.mark.parametrize("meta_name", ["missing.json", "LICENSE.ouster-sdk"])
def test_missing_or_corrupt_metadata_ends_cleanly(shared_data, meta_name, caplog):
    pcap_path, _ = _paths(shared_data, OS32)
    reader = ScanReader(pcap_path, shared_data / "ouster" / meta_name)
    with caplog.at_level(logging.ERROR):
        assert list(reader) == []
    assert reader.counters["open_errors"] == 1 and "cannot open" in caplog.text


def test_missing_pcap_ends_cleanly(tmp_path):
    reader = ScanReader(tmp_path / "none.pcap")
    assert list(reader) == [] and reader.counters["open_errors"] == 1 and not reader.healthy


def test_capture_clock_maps_scans_onto_pcap_time(shared_data):
    pcap_path, meta_path = _paths(shared_data, OS128)
    sensor = list(ScanReader(pcap_path, meta_path))
    capture = list(ScanReader(pcap_path, meta_path, clock="capture"))
    first_capture_s = 1650410295.350216  # pcap record time of the first packet
    assert capture[0].t_s == pytest.approx(first_capture_s, abs=0.01)
    assert np.allclose(np.diff([s.t_s for s in capture]), np.diff([s.t_s for s in sensor]), atol=2e-3)
    assert [s.t_source_ns for s in capture] == [s.t_source_ns for s in sensor]


def test_default_metadata_path_beside_pcap(shared_data, tmp_path):
    pcap_path, meta_path = _paths(shared_data, OS32)
    shutil.copy(pcap_path, tmp_path / "lidar.pcap")
    shutil.copy(meta_path, tmp_path / "lidar.json")
    assert len(list(read_scans(tmp_path / "lidar.pcap"))) == 1


# ----- simulator writer --------------------------------------------------------------------------


def test_simulated_sensor_info_is_os1_128_like(tmp_path):
    info = simulated_sensor_info()
    assert (info.h, info.w, info.format.fps) == (128, 1024, 10)
    assert str(info.format.udp_profile_lidar) == "RNG19_RFL8_SIG16_NIR16"
    altitude_deg = np.asarray(info.beam_altitude_angles)
    assert altitude_deg[0] == pytest.approx(22.5) and altitude_deg[-1] == pytest.approx(-22.5)
    assert np.allclose(np.diff(altitude_deg), -45 / 127, atol=1e-3)
    assert list(info.format.pixel_shift_by_row[:4]) == [24, 16, 8, 0]
    write_metadata(info, tmp_path / "lidar.json")
    again = load_sensor_info(tmp_path / "lidar.json")
    assert (again.h, again.w, again.sn) == (128, 1024, info.sn)


def _synthetic_scans(info, n=3, seed=0):
    rng = np.random.default_rng(seed)
    for k in range(n):
        hit = rng.random((info.h, info.w)) < 0.15
        range_m = np.where(hit, rng.uniform(0.5, 120.0, hit.shape), 0.0).astype(np.float32)
        column_t_ns = 1_700_000_000_000_000_000 + k * 100_000_000 + np.arange(info.w) * 97_656
        yield range_m, column_t_ns, rng.integers(0, 256, hit.shape).astype(np.uint8)


@pytest.mark.parametrize("fmt", ["pcap", "osf"])
def test_writer_round_trip(tmp_path, fmt):
    info = simulated_sensor_info()
    path = tmp_path / f"lidar.{fmt}"
    written = list(_synthetic_scans(info))
    with ScanWriter(path, info, fmt) as writer:
        for range_m, column_t_ns, refl in written:
            writer.write(range_m, column_t_ns, refl)
    write_metadata(info, tmp_path / "lidar.json")
    reader = ScanReader(path)
    scans = list(reader)
    assert len(scans) == 3 and reader.healthy and all(s.complete for s in scans)
    origin_m, direction = ray_lut(info)
    for scan, (range_m, column_t_ns, refl) in zip(scans, written):
        assert scan.range_m.shape == (128, 1024)
        assert np.abs(scan.range_m - range_m).max() <= 0.0005 + 1e-5  # 1 mm quantisation, float32
        assert np.array_equal(scan.range_m > 0, range_m > 0)
        assert np.array_equal(scan.reflectivity, refl)
        assert np.abs(scan.column_t_s - column_t_ns * 1e-9).max() < 1e-6
        assert scan.t_source_ns == column_t_ns[0]
        expected_xyz = np.where(scan.range_m[..., None] > 0, origin_m + scan.range_m[..., None] * direction, 0)
        assert np.abs(scan.xyz_lidar_m - expected_xyz).max() < 1e-3
    # and ouster-sdk's own reader sees 128 x 1024 LidarFrames with our column timestamps
    frame_sets = list(
        open_source(str(path), meta=[str(tmp_path / "lidar.json")]) if fmt == "pcap" else open_source(str(path))
    )
    assert len(frame_sets) == 3 and (frame_sets[0][0].h, frame_sets[0][0].w) == (128, 1024)
    assert np.array_equal(frame_sets[2][0].timestamp, written[2][1])


def test_ray_lut_unit_directions_and_geometry():
    info = simulated_sensor_info()
    origin_m, direction = ray_lut(info)
    assert np.allclose(np.linalg.norm(direction, axis=2), 1.0)
    elevation_deg = np.degrees(np.arcsin(direction[:, 512, 2]))
    assert elevation_deg[0] == pytest.approx(22.5, abs=0.1) and elevation_deg[-1] == pytest.approx(-22.5, abs=0.1)
    # beam origins: 36.18 mm above the sensor origin, offset by the 15.8 mm beam-origin radius (metres)
    assert np.all((np.linalg.norm(origin_m, axis=2) > 0.02) & (np.linalg.norm(origin_m, axis=2) < 0.05))


def test_corrupted_packet_counts_crc_error(tmp_path):
    info = simulated_sensor_info()
    path = tmp_path / "lidar.pcap"
    with ScanWriter(path, info) as writer:
        for range_m, column_t_ns, refl in _synthetic_scans(info, n=2):
            writer.write(range_m, column_t_ns, refl)
    write_metadata(info, tmp_path / "lidar.json")
    data = bytearray(path.read_bytes())
    data[24 + 16 + 42 + 5000] ^= 0xFF  # inside the first packet's payload
    path.write_bytes(bytes(data))
    reader = ScanReader(path)
    scans = list(reader)
    assert reader.counters["crc_errors"] == 1 and reader.counters["bad_packets"] == 1
    assert [s.complete for s in scans] == [False, True]


def test_low_bandwidth_profile_quantises_to_8_mm(tmp_path):
    info = simulated_sensor_info(profile="RNG15_RFL8_NIR8")
    path = tmp_path / "lidar.pcap"
    range_m, column_t_ns, refl = next(_synthetic_scans(info))
    with ScanWriter(path, info) as writer:
        writer.write(range_m, column_t_ns, refl)
    write_metadata(info, tmp_path / "lidar.json")
    (scan,) = read_scans(path)
    assert np.abs(scan.range_m - range_m).max() <= 0.004 + 1e-5


# ----- live UDP source (loopback replay of a real capture) ---------------------------------------


def test_udp_source_replays_capture_over_loopback(shared_data):
    pcap_path, meta_path = _paths(shared_data, OS128)
    packets = capture_packets(pcap_path, meta_path)
    lidar_port, imu_port = free_udp_ports()
    config = LidarSensor(hostname="127.0.0.1", udp_port_lidar=lidar_port, udp_port_imu=imu_port, metadata=meta_path)
    lidar_index = [i for i, (_, is_lidar) in enumerate(packets) if is_lidar]
    dropped = {lidar_index[70], lidar_index[71]}  # two packets of the second sweep

    async def until(condition, timeout_s=5.0):
        for _ in range(int(timeout_s / 0.05)):
            if condition():
                return
            await asyncio.sleep(0.05)

    async def replay():
        source = OusterUdpSource(config, silence_timeout_s=0.3)
        try:
            stream = source.__aiter__()
            first = asyncio.ensure_future(stream.__anext__())
            await until(lambda: source.counters["silences"] == 1)
            assert not source.healthy  # nothing sent yet
            await send_packets(packets, lidar_port, imu_port, dropped=dropped)
            scans = [await asyncio.wait_for(first, 5)]
            scans += [await asyncio.wait_for(stream.__anext__(), 5) for _ in range(2)]
            healthy_while_streaming = source.healthy
            await until(lambda: source.counters["silences"] == 2)
        finally:
            source.close()
        return source, scans, healthy_while_streaming

    source, scans, healthy_while_streaming = asyncio.run(replay())
    assert healthy_while_streaming and not source.healthy and source.counters["silences"] == 2
    assert [s.complete for s in scans] == [True, False, True]
    assert [s.range_m.shape for s in scans] == [(128, 1024)] * 3
    assert (scans[0].range_m > 0).sum() == 107_647  # the same sweep as read from the pcap
    assert source.counters["partial_scans"] == 1 and source.counters["dropped_packets"] == 2
    assert np.all(np.diff([s.t_s for s in scans]) > 0)
    assert 0 < source.latency_s < 0.5


def test_udp_source_with_unreadable_metadata_ends(tmp_path, caplog):
    source = OusterUdpSource(LidarSensor(hostname="127.0.0.1", metadata=tmp_path / "missing.json"))

    async def drain():
        return [scan async for scan in source]

    with caplog.at_level(logging.ERROR):
        assert asyncio.run(drain()) == []
    assert source.counters["open_errors"] == 1 and not source.healthy
    assert "cannot open the sensor source" in caplog.text


def test_exit_without_close_does_not_abort(shared_data, tmp_path):
    """A reader thread left inside the SDK at interpreter exit used to abort Python (SIGABRT)."""
    _, meta_path = _paths(shared_data, OS128)
    lidar_port, imu_port = free_udp_ports()
    script = tmp_path / "forget_close.py"
    script.write_text(f"""
import asyncio
from companion.config import LidarSensor
from drivers.ouster import OusterUdpSource

async def main():
    source = OusterUdpSource(LidarSensor(hostname="127.0.0.1", udp_port_lidar={lidar_port},
                                         udp_port_imu={imu_port}, metadata={str(meta_path)!r}))
    pending = asyncio.ensure_future(source.__aiter__().__anext__())
    await asyncio.sleep(0.3)
    pending.cancel()

asyncio.run(main())
""")
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, str(script)],
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        capture_output=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr.decode()[-500:]
