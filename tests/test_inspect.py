"""`companion inspect` on the simulator's capture and a real one (../shared, skipped where absent), a
damaged pcap, a generated recording and an sbgECom file."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from companion.cli import main
from companion.tools.inspect import inspect_path, timing
from drivers import sbgecom
from drivers.ouster import ScanWriter, simulated_sensor_info, write_metadata
from pcap_files import PACKETS_PER_SWEEP, SIM_SWEEPS, cut_inside_record


def test_timing_counts_gaps():
    t = np.r_[np.arange(10) * 0.1, 1.5, 1.6]  # one 0.6 s hole
    out = timing(t)
    assert out["count"] == 12 and out["gaps"] == 1 and out["max_gap_s"] == pytest.approx(0.6)
    assert out["median_period_s"] == pytest.approx(0.1) and out["span_s"] == pytest.approx(1.6)


# lidar packets and IMU packets of each capture: the simulator writes none of the sensor's own IMU packets
@pytest.mark.parametrize(
    "capture, n_scans, imu_packets", [("sim", SIM_SWEEPS, 0), ("os128", 3, 30)], ids=["sim", "os128"]
)
def test_inspect_pcap_json(ouster_capture, capture, n_scans, imu_packets, capsys):
    pcap_path, meta_path = ouster_capture(capture)
    assert main(["inspect", str(pcap_path), "--metadata", str(meta_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    (stream,) = summary["streams"].values()
    assert stream["messages"]["scan"]["count"] == n_scans and stream["messages"]["complete_scans"] == n_scans
    assert stream["messages"]["lidar_packets"] == n_scans * PACKETS_PER_SWEEP
    assert stream["messages"]["imu_packets"] == imu_packets
    assert stream["messages"]["scan"]["rate_hz"] == pytest.approx(10.0, abs=0.05)
    assert stream["messages"]["scan"]["gaps"] == 0
    assert stream["errors"] == {} and "RNG15_RFL8_NIR8 128x1024" in stream["sensor"]


# sim: cut inside its record 94, 30 of the second sweep's 64 packets whole; os128: at 1 MB
@pytest.mark.parametrize("capture, dropped", [("sim", PACKETS_PER_SWEEP - 30), ("os128", 11)])
def test_inspect_truncated_pcap_reports_partial_scan(ouster_capture, capture, dropped, tmp_path, capsys):
    pcap_path, meta_path = ouster_capture(capture)
    if capture == "sim":
        cut_inside_record(pcap_path, tmp_path / "cut.pcap", 2 * PACKETS_PER_SWEEP - dropped)
    else:
        (tmp_path / "cut.pcap").write_bytes(pcap_path.read_bytes()[:1_000_000])
    (tmp_path / "cut.json").write_bytes(meta_path.read_bytes())
    assert main(["inspect", str(tmp_path / "cut.pcap")]) == 1
    table = capsys.readouterr().out
    assert "partial_scans=1" in table and f"dropped_packets={dropped}" in table
    row = next(line for line in table.splitlines() if line.startswith("cut "))
    assert row.split()[1:3] == ["scan", "2"]
    assert main(["inspect", str(pcap_path), "--metadata", str(meta_path)]) == 0  # the whole capture is clean
    assert "partial_scans=" not in capsys.readouterr().out


def _write_recording(directory, with_imu, truth="truth.tum"):
    info = simulated_sensor_info()
    with ScanWriter(directory / "lidar.pcap", info) as writer:
        for k in (0, 1, 2, 4):  # scan 3 missing: one gap
            range_m = np.full((info.h, info.w), 20.0, np.float32)
            writer.write(range_m, 10**9 * 5 + k * 10**8 + np.arange(info.w) * 97_656, frame_id=k)
    write_metadata(info, directory / "lidar.json")
    video = cv2.VideoWriter(str(directory / "cam0.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 15, (96, 64))
    for i in range(30):
        video.write(np.full((64, 96, 3), i, np.uint8))
    video.release()
    t = 5.0 + np.arange(50) * 0.02
    np.savetxt(directory / "truth.tum", np.column_stack([t, np.zeros((50, 6)), np.ones(50)]))
    streams = {
        "lidar": {"file": "lidar.pcap", "metadata": "lidar.json", "format": "pcap"},
        "cameras": [{"name": "cam0", "file": "cam0.mp4", "camchain": "camchain.yaml"}],
    }
    if with_imu:
        streams["imu"] = {"file": "imu.sbg", "format": "sbgecom"}
    (directory / "recording.yaml").write_text(yaml.safe_dump({"version": 1, "streams": streams, "truth": truth}))


def test_inspect_recording_directory(tmp_path):
    _write_recording(tmp_path, with_imu=False)
    streams = inspect_path(tmp_path)["streams"]
    assert set(streams) == {"lidar", "cam0", "truth"}
    scans = streams["lidar"]["messages"]["scan"]
    assert scans["count"] == 4 and scans["gaps"] == 1 and scans["max_gap_s"] == pytest.approx(0.2)
    assert streams["lidar"]["errors"] == {"dropped_packets": 64, "dropped_frames": 1, "frame_gaps": 1}
    assert streams["cam0"]["messages"]["frame"]["count"] == 30
    assert streams["cam0"]["messages"]["frame"]["rate_hz"] == pytest.approx(15.0, abs=0.01)
    assert streams["truth"]["messages"]["pose"]["rate_hz"] == pytest.approx(50.0)


def test_inspect_field_recording_without_truth(tmp_path):
    """`companion record` writes truth: null (no reference on the boat)."""
    _write_recording(tmp_path, with_imu=False, truth=None)
    (tmp_path / "truth.tum").unlink()
    assert set(inspect_path(tmp_path)["streams"]) == {"lidar", "cam0"}


def test_inspect_sbg_file(tmp_path):
    data = bytearray()
    for k in range(400):  # 200 Hz IMU, 50 Hz EKF for 2 s; samples 100-109 lost
        if 100 <= k < 110:
            continue
        t_us = 1_000_000 + k * 5000
        data += sbgecom.encode_log(sbgecom.ImuShort(t_us, 0, np.zeros(3), np.zeros(3), 25.0))
        if k % 4 == 0:
            data += sbgecom.encode_log(sbgecom.EkfEuler(t_us, np.zeros(3), np.full(3, 0.01), 0, 0.0, 0.0))
    bad = bytearray(sbgecom.encode_log(sbgecom.ImuShort(3_000_000, 0, np.zeros(3), np.zeros(3), 25.0)))
    bad[10] ^= 0xFF  # one frame with a CRC error
    (tmp_path / "imu.sbg").write_bytes(bytes(data + bad + b"garbage" + data[:7]))
    stream = inspect_path(tmp_path / "imu.sbg")["streams"]["imu"]
    imu = stream["messages"]["ImuShort"]
    assert imu["count"] == 390 and imu["gaps"] == 1 and imu["max_gap_s"] == pytest.approx(0.055)
    assert imu["rate_hz"] == pytest.approx(389 / 1.995, rel=1e-6)  # (n - 1) / span
    assert stream["messages"]["EkfEuler"]["count"] == 97
    assert stream["errors"]["bad_crc"] == 1 and stream["errors"]["truncated_bytes"] == 7
