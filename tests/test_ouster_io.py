"""Ouster reader on the simulator's capture and the real ones in ../shared (extra cases, skipped where
absent), bad input made here from them, and the simulator's writer round trip."""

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
from pcap_files import PACKETS_PER_SWEEP, SIM_SWEEPS, capture_times_s, cut_inside_record, shift_capture_times
from companion.sitl.fake_sensors import capture_packets, free_udp_ports, send_packets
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


# Valid-return counts measured on the real captures (see the report): 107k, 16.7k, 27.3k. The simulator's
# capture (1 s of kaneohe-short) sees a shore 15-67 m off over some 500 of the 1024 columns.
@pytest.mark.parametrize(
    "capture, beams, n_scans, min_valid, median_range_m",
    [
        ("sim", 128, SIM_SWEEPS, 10_000, (10.0, 70.0)),  # low-bandwidth RNG15_RFL8_NIR8, as written by the simulator
        ("os128", 128, 3, 100_000, (5.0, 20.0)),  # low-bandwidth RNG15_RFL8_NIR8, fw 2.3
        ("os64", 64, 1, 15_000, (1.0, 5.0)),  # legacy profile, fw 2.0, indoor
        ("os32", 32, 1, 25_000, (5.0, 25.0)),  # legacy profile, fw 2.1
    ],
    ids=["sim", "os128", "os64", "os32"],
)
def test_captures(ouster_capture, capture, beams, n_scans, min_valid, median_range_m):
    reader = ScanReader(*ouster_capture(capture))
    scans = list(reader)
    assert len(scans) == n_scans and reader.healthy
    assert reader.counters["partial_scans"] == 0 and reader.counters["bad_packets"] == 0
    assert reader.counters["lidar_packets"] == n_scans * PACKETS_PER_SWEEP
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


def _received_pixels(info, n_columns: int, first_column: int = 0) -> np.ndarray:
    """(H, W) mask, destaggered like a scan, of the pixels of measurement columns [first, first + n)."""
    staggered = np.zeros((info.h, info.w), bool)
    staggered[:, first_column : first_column + n_columns] = True
    return core.destagger(info, staggered)


# where each cut ends: sim inside its record 94 (sweep 2 has 30 whole packets); os128 at 1 MB, inside the
# second sweep after 53 of its lidar packets (the capture interleaves IMU packets). The real scene has
# returns all round, the simulator's mostly where the shore is (in the columns that arrived).
@pytest.mark.parametrize("capture, packets_of_cut_sweep, returns_left", [("sim", 30, 1.0), ("os128", 53, 0.9)])
def test_truncated_pcap_flags_partial_scan(ouster_capture, capture, packets_of_cut_sweep, returns_left, tmp_path):
    pcap_path, meta_path = ouster_capture(capture)
    cut = tmp_path / "cut.pcap"
    if capture == "sim":
        cut_inside_record(pcap_path, cut, PACKETS_PER_SWEEP + packets_of_cut_sweep)
    else:
        cut.write_bytes(pcap_path.read_bytes()[:1_000_000])  # ends inside the second sweep
    reader = ScanReader(cut, meta_path)
    scans = list(reader)
    assert [s.complete for s in scans] == [True, False]
    assert reader.counters["partial_scans"] == 1 and reader.counters["cut_off_scans"] == 1
    assert reader.counters["dropped_packets"] == PACKETS_PER_SWEEP - packets_of_cut_sweep
    whole = list(ScanReader(pcap_path, meta_path))[:2]
    assert np.array_equal(scans[0].range_m, whole[0].range_m)
    last = scans[-1]
    assert 0 < (last.range_m > 0).sum() < returns_left * (whole[1].range_m > 0).sum()
    # the packets that arrived, exactly; nothing where the cut-off ones would have been
    received = _received_pixels(reader.info, 16 * packets_of_cut_sweep)
    assert np.array_equal(last.range_m, np.where(received, whole[1].range_m, 0))
    assert np.all(np.diff(last.column_t_s) > 0)  # missing columns' times interpolated
    assert np.allclose(last.column_t_s, whole[1].column_t_s, atol=1e-6)


@pytest.mark.parametrize("capture, empty_columns", [("sim", None), ("os128", 32 - 24)])
def test_dropped_packets_make_partial_scan(ouster_capture, capture, empty_columns):
    """Packets 10, 11 (first sweep) and 100 (second) of the first three sweeps lost."""
    pcap_path, meta_path = ouster_capture(capture)
    source = pcap.PcapPacketSource(str(pcap_path), meta=[str(meta_path)])
    info = source.sensor_info[0]
    counters: collections.Counter = collections.Counter()
    assembler, converter = FrameAssembler(info, counters), ScanConverter(info, counters)
    lidar = [p for _, p in source if isinstance(p, core.LidarPacket)][: 3 * PACKETS_PER_SWEEP]
    frames = [assembler.add(p) for i, p in enumerate(lidar) if i not in (10, 11, 100)]
    scans = [converter.convert(f) for f in frames if f is not None]
    assert [s.complete for s in scans] == [False, False, True]
    assert counters["partial_scans"] == 2 and counters["dropped_packets"] == 3
    whole = list(ScanReader(pcap_path, meta_path))[:3]
    assert np.array_equal(scans[0].range_m, np.where(_received_pixels(info, 32, 160), 0, whole[0].range_m))
    assert np.array_equal(scans[1].range_m, np.where(_received_pixels(info, 16, 36 * 16), 0, whole[1].range_m))
    assert np.array_equal(scans[2].range_m, whole[2].range_m)
    if empty_columns is not None:  # every column of the real capture has returns
        empty = ~np.any(scans[0].range_m > 0, axis=0)
        assert empty.sum() == empty_columns  # 2 packets x 16 columns, minus the 24-column row shifts


@pytest.mark.parametrize(
    "capture, wrong, expects, n_bad",
    [
        ("sim", "sim-rng19", "RNG19_RFL8_SIG16_NIR16 128x1024", SIM_SWEEPS * PACKETS_PER_SWEEP),
        ("os64", "os128", "RNG15_RFL8_NIR8 128x1024", 64),
    ],
    ids=["sim", "os64"],
)
def test_mismatched_metadata_is_reported(ouster_capture, capture, wrong, expects, n_bad, tmp_path, caplog):
    """Metadata of another profile: the packets have the wrong size, every one is counted and the log
    names what the metadata expects."""
    pcap_path, _ = ouster_capture(capture)
    if wrong == "sim-rng19":  # the simulator's sensor in its full-bandwidth profile
        wrong_meta = tmp_path / "rng19.json"
        write_metadata(simulated_sensor_info(profile="RNG19_RFL8_SIG16_NIR16"), wrong_meta)
    else:
        _, wrong_meta = ouster_capture(wrong)
    reader = ScanReader(pcap_path, wrong_meta)
    with caplog.at_level(logging.ERROR):
        scans = list(reader)
    assert scans == [] and not reader.healthy
    assert reader.counters["metadata_mismatch"] == 1 and reader.counters["bad_packets"] == n_bad
    assert "does not match the packets" in caplog.text and expects in caplog.text
    assert f"{n_bad} of wrong size" in caplog.text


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


def _bad_metadata(kind: str, good: Path, directory: Path) -> Path:
    """A metadata file that is not one: absent, not JSON, cut short, empty, or without the beam angles."""
    path = directory / "lidar.json"
    if kind == "not-json":
        path.write_text("BSD 3-Clause License\n\nCopyright (c) 2018, Ouster, Inc.\n")
    elif kind == "truncated":
        path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "no-beam-intrinsics":
        meta = json.loads(good.read_text())
        del meta["beam_intrinsics"]
        path.write_text(json.dumps(meta))
    else:
        assert kind == "missing"
    return path


@pytest.mark.parametrize(
    "capture, metadata",
    [
        *(("sim", kind) for kind in ("missing", "not-json", "truncated", "empty", "no-beam-intrinsics")),
        ("os32", "missing.json"),
        ("os32", "LICENSE.ouster-sdk"),  # a real file that is not JSON
    ],
)
def test_missing_or_corrupt_metadata_ends_cleanly(ouster_capture, capture, metadata, tmp_path, caplog):
    pcap_path, meta_path = ouster_capture(capture)
    if capture == "sim":
        bad_meta = _bad_metadata(metadata, meta_path, tmp_path)
    else:
        bad_meta = meta_path.parent / metadata
    reader = ScanReader(pcap_path, bad_meta)
    with caplog.at_level(logging.ERROR):
        assert list(reader) == []
    assert reader.counters["open_errors"] == 1 and not reader.healthy and reader.counters["lidar_packets"] == 0
    assert "cannot open" in caplog.text and str(bad_meta) in caplog.text


def test_missing_pcap_ends_cleanly(tmp_path):
    reader = ScanReader(tmp_path / "none.pcap")
    assert list(reader) == [] and reader.counters["open_errors"] == 1 and not reader.healthy


# the simulator's pcap records each packet at its last column's time (capture = sensor clock): its case
# moves the capture times 1000.25 s on, so the two clocks disagree as a host's and a sensor's do
@pytest.mark.parametrize("capture", ["sim", "os128"])
def test_capture_clock_maps_scans_onto_pcap_time(ouster_capture, capture, tmp_path):
    pcap_path, meta_path = ouster_capture(capture)
    if capture == "sim":
        shift_capture_times(pcap_path, tmp_path / "host.pcap", 1000.25)
        pcap_path = tmp_path / "host.pcap"
        first_capture_s = capture_times_s(pcap_path)[0]
    else:
        first_capture_s = 1650410295.350216  # pcap record time of the first packet
    sensor = list(ScanReader(pcap_path, meta_path))
    capture_clock = list(ScanReader(pcap_path, meta_path, clock="capture"))
    assert len(capture_clock) == len(sensor) > 1
    assert capture_clock[0].t_s == pytest.approx(first_capture_s, abs=0.01)
    assert np.allclose(np.diff([s.t_s for s in capture_clock]), np.diff([s.t_s for s in sensor]), atol=2e-3)
    assert [s.t_source_ns for s in capture_clock] == [s.t_source_ns for s in sensor]
    if capture == "sim":
        offset_s = np.array([c.t_s - s.t_s for c, s in zip(capture_clock, sensor)])
        assert np.allclose(offset_s, 1000.25, atol=2e-3)


@pytest.mark.parametrize("capture, n_scans", [("sim", SIM_SWEEPS), ("os32", 1)])
def test_default_metadata_path_beside_pcap(ouster_capture, capture, n_scans, tmp_path):
    pcap_path, meta_path = ouster_capture(capture)
    shutil.copy(pcap_path, tmp_path / "capture.pcap")
    shutil.copy(meta_path, tmp_path / "capture.json")
    assert len(list(read_scans(tmp_path / "capture.pcap"))) == n_scans
    (tmp_path / "capture.json").unlink()  # and without one there, it says so
    reader = ScanReader(tmp_path / "capture.pcap")
    assert list(reader) == [] and reader.counters["open_errors"] == 1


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


@pytest.mark.parametrize("capture, first_sweep_returns", [("sim", None), ("os128", 107_647)])
def test_udp_source_replays_capture_over_loopback(ouster_capture, capture, first_sweep_returns):
    pcap_path, meta_path = ouster_capture(capture)
    packets = capture_packets(pcap_path, meta_path)
    if capture == "sim":  # its first three sweeps, as many as the real capture has (it has no IMU packets)
        packets = packets[: 3 * PACKETS_PER_SWEEP]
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
    from_pcap = list(ScanReader(pcap_path, meta_path))[:3]
    if first_sweep_returns is not None:
        assert (scans[0].range_m > 0).sum() == first_sweep_returns  # the same sweep as read from the pcap
    assert np.array_equal(scans[0].range_m, from_pcap[0].range_m)
    assert np.array_equal(scans[2].range_m, from_pcap[2].range_m)
    lost = _received_pixels(load_sensor_info(meta_path), 32, 16 * 6)  # packets 6 and 7 of the second sweep
    assert np.array_equal(scans[1].range_m, np.where(lost, 0, from_pcap[1].range_m))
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


def test_exit_without_close_does_not_abort(tmp_path):
    """A reader thread left inside the SDK at interpreter exit used to abort Python (SIGABRT)."""
    meta_path = tmp_path / "lidar.json"
    write_metadata(simulated_sensor_info(), meta_path)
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


def test_a_reader_that_outlives_the_event_loop_ends_without_a_traceback():
    """The daemon's loop closes while the Ouster reader thread is still closing the sensor: its last
    put (the end marker) goes nowhere instead of raising 'Event loop is closed' in the thread."""
    import asyncio

    from drivers.ouster import loop_emitter

    loop = asyncio.new_event_loop()
    queue: asyncio.Queue = asyncio.Queue()
    emit = loop_emitter(loop, queue)
    emit(1)
    loop.run_until_complete(asyncio.sleep(0))
    assert queue.get_nowait() == 1
    loop.close()
    emit(None)  # must not raise
