"""drivers.clock (inter-stream skew) and `companion record` on loopback sources.

The SBG byte stream is SYNTHETIC (drivers.sbgecom's encoder into a pty); the LiDAR stream is the
simulator's capture (real Ouster packets) and, where ../shared/data/ouster is present, the real OS-1-128
capture, replayed over UDP to 127.0.0.1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.clock import SkewMonitor


# ----- drivers.clock ------------------------------------------------------------------------------


def test_skew_monitor_latency_offset_drift_and_pairwise_skew():
    rng = np.random.default_rng(1)
    monitor = SkewMonitor(window=5000)
    true_s = np.arange(0.0, 60.0, 0.005)  # 200 Hz for a minute
    # IMU: device clock 25 ppm fast, mapped 3 ms late-free; transport latency 1..4 ms
    for t in true_s:
        source_s = 100.0 + t * (1 + 25e-6)
        monitor.observe("imu", source_s, t, t + 0.001 + 0.003 * rng.random())
    # LiDAR: PTP epoch, mapped 2 ms too early (latency floor 2 ms larger), every 0.1 s
    for t in true_s[::20]:
        monitor.observe("lidar", 1.7e9 + t, t - 0.002, t + 0.0005 * rng.random(), epoch="utc")
    imu, lidar = monitor.stream("imu"), monitor.stream("lidar")
    assert imu.n == true_s.size and lidar.n == true_s[::20].size
    assert 1.0 <= imu.latency_min_s * 1e3 < 1.05 and 2.4 < imu.latency_median_s * 1e3 < 2.6
    assert imu.latency_max_s * 1e3 == pytest.approx(4.0, abs=0.05)
    assert imu.drift_ppm == pytest.approx(-25.0, abs=0.01)  # mapped - source loses 25 us per s
    assert lidar.drift_ppm == pytest.approx(0.0, abs=1e-3) and lidar.offset_s == pytest.approx(-1.7e9 - 0.002)
    assert monitor.skew_s("lidar", "imu") * 1e3 == pytest.approx(1.0, abs=0.06)  # 2 ms vs 1 ms floors
    assert math.isnan(monitor.clock_disagreement_s("lidar", "imu"))  # imu source clock has no epoch
    summary = monitor.summary()
    assert summary["skew_imu_lidar_ms"] == pytest.approx(-1.0, abs=0.06) and summary["imu_n"] == true_s.size
    assert "skew imu-lidar -1.0" in monitor.summary_line()


def test_skew_monitor_shared_epoch_disagreement_decimation_and_bad_input():
    monitor = SkewMonitor(window=100, every={"imu": 10})
    for i in range(1000):
        t = i * 0.005
        monitor.observe("imu", 1.7e9 + t + 0.0031, t, t + 0.001, epoch="utc")
        monitor.observe("lidar", 1.7e9 + t, t, t + 0.001, epoch="utc")
    monitor.observe("imu", math.nan, 1.0, 1.0)  # ignored
    assert monitor.stream("imu").n == 1000  # counted: every sample seen; kept: 1 in 10, last 100
    assert monitor.clock_disagreement_s("imu", "lidar") * 1e3 == pytest.approx(-3.1, abs=1e-3)
    assert monitor.summary()["clock_imu_lidar_ms"] == pytest.approx(-3.1, abs=1e-3)
    assert monitor.stream("cam0") is None and math.isnan(monitor.skew_s("imu", "cam0"))
    assert SkewMonitor().summary_line() == "no measurements yet"


# ----- companion record on loopback sources -------------------------------------------------------

import asyncio  # noqa: E402
import errno  # noqa: E402
import os  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

from companion.config import Config, ImuSensor, LidarSensor, Sensors  # noqa: E402
from companion.types import AttitudeSample, ImuSample  # noqa: E402
from companion.tools import record as rec  # noqa: E402
from drivers import sbgecom as s  # noqa: E402
from drivers.ouster import load_sensor_info  # noqa: E402
from drivers.recording import open_recording  # noqa: E402
from ouster.sdk import core  # noqa: E402
from pcap_files import PACKETS_PER_SWEEP  # noqa: E402
from companion.sitl.fake_sensors import (  # noqa: E402
    DEVICE_T0_US,
    FailingFile,
    SerialPty,
    capture_packets,
    feed_sbg,
    free_udp_ports,
    sbg_logs,
    send_packets,
)


async def until(condition, timeout_s: float = 5.0) -> None:
    for _ in range(int(timeout_s / 0.01)):
        if condition():
            return
        await asyncio.sleep(0.01)
    raise TimeoutError(f"condition not reached: {condition.__doc__ or ''}")


def three_sweeps(ouster_capture, capture: str):
    """(pcap, metadata, packets): the first three sweeps of a capture (all of the real OS-1-128 one, its
    IMU packets among them; the simulator's has no IMU packets)."""
    pcap_path, meta_path = ouster_capture(capture)
    packets = capture_packets(pcap_path, meta_path)
    if capture == "sim":
        packets = packets[: 3 * PACKETS_PER_SWEEP]
    assert sum(is_lidar for _, is_lidar in packets) == 3 * PACKETS_PER_SWEEP
    return pcap_path, meta_path, packets


# the simulator's column times are UTC (1.755e9 s): read back as float64 seconds they step by 2.4e-7 s;
# the real capture's sensor clock counts from its boot (992 s), where float64 keeps the nanoseconds
@pytest.mark.parametrize(
    "capture, first_sweep_returns, column_atol_s", [("sim", None, 5e-7), ("os128", 107_647, 1e-9)], ids=["sim", "os128"]
)
def test_record_sbg_pty_and_ouster_udp_replays_through_open_recording(
    ouster_capture, capture, first_sweep_returns, column_atol_s, tmp_path
):
    pcap_path, meta_path, packets = three_sweeps(ouster_capture, capture)
    lidar_port, imu_port = free_udp_ports()
    pty = SerialPty()
    config = Config(
        sensors=Sensors(
            lidar=LidarSensor(
                hostname="127.0.0.1", udp_port_lidar=lidar_port, udp_port_imu=imu_port, metadata=meta_path
            ),
            imu=ImuSensor(port=pty.port),
            cameras=[],
        )
    )
    recorder = rec.Recorder(
        config, tmp_path / "rec", sbg_options={"reconnect_s": 0.02}, lidar_options={"silence_timeout_s": 0.3}
    )
    n_imu = 300  # 1.5 s at 200 Hz

    async def scenario():
        task = asyncio.ensure_future(recorder.run())
        await until(lambda: recorder.lidar is not None and recorder.lidar.counters["silences"] >= 1)
        await until(lambda: recorder.imu is not None and recorder.imu.counters["opens"] == 1)
        feeder = asyncio.ensure_future(asyncio.to_thread(feed_sbg, pty, n_imu))
        sent_lidar_s = time.monotonic()
        await send_packets(packets, lidar_port, imu_port, pace_s=0.3 / len(packets))  # 3 sweeps at 10 Hz
        sent_imu_s = await feeder
        await until(lambda: recorder.spans["imu"].n == n_imu * 5 // 4 and recorder.spans["lidar"].n == 3)
        recorder.stop("test done")
        return await task, sent_imu_s, sent_lidar_s

    try:
        result, sent_imu_s, sent_lidar_s = asyncio.run(asyncio.wait_for(scenario(), 30))
    finally:
        pty.unplug()
    assert result.error is None and result.stop_reason == "test done"
    recording = open_recording(tmp_path / "rec")
    # SBG: the byte stream exactly as written to the port
    assert (tmp_path / "rec" / "imu.sbg").read_bytes() == b"".join(
        s.encode_log(entry) for i in range(n_imu) for entry in sbg_logs(i)
    )
    imu = [m for m in recording.imu_samples() if isinstance(m, ImuSample)]
    attitude = [m for m in recording.imu_samples() if isinstance(m, AttitudeSample)]
    assert len(imu) == n_imu and len(attitude) == n_imu // 4
    assert [m.t_source_us for m in imu] == [DEVICE_T0_US + 5000 * i for i in range(n_imu)]
    assert imu[37].accel_frd_mps2.tolist() == [37 / 64, -9.8125, 0.5] and attitude[10].yaw_ned_rad == pytest.approx(
        0.504
    )
    # device -> host map of the recording (minimum-latency envelope): never after a sample was sent,
    # mostly within a few ms of it (the feeder thread is late now and then on a loaded machine)
    t_imu = np.array([m.t_s for m in imu])
    late_s = np.array(sent_imu_s) - t_imu
    assert late_s.min() > -0.005 and np.median(late_s) < 0.01 and late_s.max() < 0.2
    assert np.diff(t_imu) == pytest.approx(0.005, abs=1e-6)
    # LiDAR: the same three sweeps as the capture, now on the host clock
    scans = list(recording.lidar_scans())
    assert [sc.complete for sc in scans] == [True, True, True]
    original = list(read_original(pcap_path, meta_path))[:3]
    if first_sweep_returns is not None:
        assert (scans[0].range_m > 0).sum() == first_sweep_returns  # as read from the original pcap
    assert all(-0.01 < sc.t_s - sent_lidar_s < 1.0 for sc in scans)  # first columns fire before a packet leaves
    # the replayed times are the live ones up to the packet latency jitter: the first sweep is mapped with
    # its first packet's offset, later sweeps with the live source's offset after the sweep before
    live = recorder.spans["lidar"]
    assert scans[0].t_s == pytest.approx(live.first_s, abs=0.01) and scans[-1].t_s == pytest.approx(
        live.last_s, abs=0.01
    )
    assert np.diff([sc.t_s for sc in scans]) == pytest.approx(0.1, abs=0.01)
    for mine, theirs in zip(scans, original, strict=True):
        assert np.array_equal(mine.range_m, theirs.range_m)
        assert np.allclose(np.diff(mine.column_t_s), np.diff(theirs.column_t_s), atol=column_atol_s)
    # recording.yaml: both streams, the skew between them measured
    meta = recording.meta
    assert meta.streams.imu.clock.scale == 1.0 and meta.truth is None
    assert meta.stats["imu_count"] == n_imu * 5 // 4 and meta.stats["lidar_count"] == 3
    assert 0 <= meta.stats["imu_latency_min_ms"] < 30 and "skew_imu_lidar_ms" in meta.stats
    assert meta.t0_s == pytest.approx(min(t_imu[0], scans[0].t_s), abs=3e-3)  # live lidar times
    assert meta.t0_s + meta.duration_s == pytest.approx(max(t_imu[-1], scans[-1].t_s), abs=0.05)


def read_original(pcap_path, meta_path):
    from drivers.ouster import read_scans

    return read_scans(pcap_path, meta_path)


def test_disk_full_stops_cleanly_with_a_readable_partial_recording(tmp_path, monkeypatch, capsys):
    capacity = 20_000  # about 1.9 s of the stream (10.6 kB/s)
    monkeypatch.setattr(rec, "open_output", lambda path: FailingFile(path, capacity))
    pty = SerialPty()
    (tmp_path / "config.yaml").write_text(f"sensors:\n  lidar: {{enabled: false}}\n  imu: {{port: {pty.port}}}\n")
    stop = threading.Event()
    feeder = threading.Thread(target=feed_sbg, args=(pty, 1000, stop))
    feeder.start()
    try:
        from companion.cli import main

        status = main(
            ["record", "--config", str(tmp_path / "config.yaml"), "--out", str(tmp_path / "rec"), "--duration", "6"]
        )
    finally:
        stop.set()
        feeder.join()
        pty.unplug()
    err = capsys.readouterr().err
    assert status == 1
    assert f"cannot write {tmp_path / 'rec' / 'imu.sbg'}: [Errno 28] No space left on device" in err
    assert (tmp_path / "rec" / "imu.sbg").stat().st_size == capacity
    recording = open_recording(tmp_path / "rec")  # recording.yaml written after the failure
    imu = [m for m in recording.imu_samples() if isinstance(m, ImuSample)]
    # the port is opened (and its input flushed) while the feeder already runs: the file is a
    # contiguous slice of the sent stream, cut at the capacity; every whole frame in it reads back
    logs = [e for i in range(1000) for e in sbg_logs(i)]
    sent = b"".join(s.encode_log(e) for e in logs)
    start = sent.find((tmp_path / "rec" / "imu.sbg").read_bytes())
    assert start >= 0
    ends = np.cumsum([len(s.encode_log(e)) for e in logs])
    whole = [e for e, end in zip(logs, ends) if end - len(s.encode_log(e)) >= start and end <= start + capacity]
    expected_us = [e.time_stamp_us for e in whole if isinstance(e, s.ImuShort)]
    assert [m.t_source_us for m in imu] == expected_us and len(imu) > 300
    i = (imu[5].t_source_us - DEVICE_T0_US) // 5000
    assert imu[5].accel_frd_mps2.tolist() == [i / 64, -9.8125, 0.5]
    assert recording.meta.streams.lidar is None and recording.meta.duration_s < 2.0


@pytest.mark.parametrize("capture, first_sweep_returns", [("sim", None), ("os128", 107_647)], ids=["sim", "os128"])
def test_lidar_write_error_stops_cleanly_and_the_partial_pcap_reads(
    ouster_capture, capture, first_sweep_returns, tmp_path, monkeypatch
):
    pcap_path, meta_path, packets = three_sweeps(ouster_capture, capture)
    record_packet = rec.LidarPcapWriter._record
    written = []

    def fill_up(self, buf, port, capture_s):
        if len(written) == 100:  # the 101st packet finds the disk full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written.append(port)
        record_packet(self, buf, port, capture_s)

    monkeypatch.setattr(rec.LidarPcapWriter, "_record", fill_up)
    lidar_port, imu_port = free_udp_ports()
    config = Config(
        sensors=Sensors(
            lidar=LidarSensor(
                hostname="127.0.0.1", udp_port_lidar=lidar_port, udp_port_imu=imu_port, metadata=meta_path
            ),
            imu=ImuSensor(enabled=False),
            cameras=[],
        )
    )
    recorder = rec.Recorder(config, tmp_path / "rec", lidar_options={"silence_timeout_s": 0.3})

    async def scenario():
        task = asyncio.ensure_future(recorder.run())
        await until(lambda: recorder.lidar is not None and recorder.lidar.counters["silences"] >= 1)
        sender = asyncio.ensure_future(send_packets(packets, lidar_port, imu_port))
        result = await asyncio.wait_for(task, 10)  # stops by itself
        sender.cancel()
        return result

    result = asyncio.run(scenario())
    assert result.stop_reason == "write error" and result.error.path == tmp_path / "rec" / "lidar.pcap"
    assert "No space left on device" in str(result.error)
    recording = open_recording(tmp_path / "rec")
    assert recording.meta.streams.lidar is not None and 64 < written.count(lidar_port) < 128
    scans = list(recording.lidar_scans())  # 64 packets a sweep: one whole sweep, then the cut-off one
    assert [sc.complete for sc in scans] == [True, False]
    original = list(read_original(pcap_path, meta_path))[:2]
    if first_sweep_returns is not None:
        assert (scans[0].range_m > 0).sum() == first_sweep_returns
    assert np.array_equal(scans[0].range_m, original[0].range_m)
    # the second sweep's packets up to the full disk, exactly; nothing of those never written
    cut = 16 * (written.count(lidar_port) - PACKETS_PER_SWEEP)
    staggered = np.zeros(original[1].range_m.shape, bool)
    staggered[:, :cut] = True
    received = core.destagger(load_sensor_info(meta_path), staggered)
    assert np.array_equal(scans[1].range_m, np.where(received, original[1].range_m, 0))


def test_sigterm_stops_cleanly(tmp_path):
    import signal

    pty = SerialPty()
    config = Config(sensors=Sensors(lidar=LidarSensor(enabled=False), imu=ImuSensor(port=pty.port), cameras=[]))
    recorder = rec.Recorder(config, tmp_path / "rec", sbg_options={"reconnect_s": 0.02})

    async def scenario():
        task = asyncio.ensure_future(recorder.run())
        await until(lambda: recorder.imu is not None and recorder.imu.counters["opens"] == 1)
        await asyncio.to_thread(feed_sbg, pty, 40)
        await until(lambda: recorder.spans["imu"].n == 50)
        os.kill(os.getpid(), signal.SIGTERM)
        return await asyncio.wait_for(task, 5)

    try:
        result = asyncio.run(scenario())
    finally:
        pty.unplug()
    assert result.stop_reason == "SIGTERM" and result.error is None
    imu = [m for m in open_recording(tmp_path / "rec").imu_samples() if isinstance(m, ImuSample)]
    assert [m.t_source_us for m in imu] == [DEVICE_T0_US + 5000 * i for i in range(40)]


def test_sigterm_mid_stream_returns_within_2_s_with_every_sample_before_it(tmp_path):
    """SIGTERM while the IMU stream flows (bytes arriving every 10 ms): the recorder returns within
    2 s, and the file holds every sample from the first up to the signal, in order, none torn."""
    import signal

    pty = SerialPty()
    config = Config(sensors=Sensors(lidar=LidarSensor(enabled=False), imu=ImuSensor(port=pty.port), cameras=[]))
    recorder = rec.Recorder(config, tmp_path / "rec", sbg_options={"reconnect_s": 0.02})
    stop = threading.Event()

    async def scenario():
        task = asyncio.ensure_future(recorder.run())
        await until(lambda: recorder.imu is not None and recorder.imu.counters["opens"] == 1)
        feeder = asyncio.ensure_future(asyncio.to_thread(feed_sbg, pty, 2000, stop))
        await until(lambda: recorder.spans["imu"].n >= 200)
        signalled_s, seen = time.monotonic(), recorder.spans["imu"].n
        os.kill(os.getpid(), signal.SIGTERM)
        result = await asyncio.wait_for(task, 5)
        took_s = time.monotonic() - signalled_s
        stop.set()
        await feeder
        return result, took_s, seen

    try:
        result, took_s, seen = asyncio.run(scenario())
    finally:
        stop.set()
        pty.unplug()
    assert result.stop_reason == "SIGTERM" and result.error is None and took_s < 2.0
    imu = [m for m in open_recording(tmp_path / "rec").imu_samples() if isinstance(m, ImuSample)]
    assert len(imu) >= seen * 4 // 5  # all seen before the signal: 4 of 5 are IMU (200 Hz; attitude 50 Hz)
    assert [m.t_source_us for m in imu] == [DEVICE_T0_US + 5000 * i for i in range(len(imu))]


def test_camera_recorded_as_video_times_and_camchain(tmp_path):
    import cv2
    import yaml

    from companion.config import CameraSensor
    from drivers.camera import load_camchain

    video = tmp_path / "in.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 15, (64, 48))
    for k in range(20):
        writer.write(np.full((48, 64, 3), 10 * k, np.uint8))
    writer.release()
    camchain = tmp_path / "kalibr.yaml"
    camchain.write_text(
        yaml.safe_dump(
            {
                "cam3": {
                    "camera_model": "pinhole",
                    "distortion_model": "radtan",
                    "distortion_coeffs": [0.1, -0.05, 0.0, 0.0],
                    "intrinsics": [50.0, 51.0, 32.0, 24.0],
                    "resolution": [64, 48],
                }
            }
        )
    )
    config = Config(
        sensors=Sensors(
            lidar=LidarSensor(enabled=False),
            imu=ImuSensor(enabled=False),
            cameras=[CameraSensor(name="bow", device=str(video), camchain=camchain, camchain_key="cam3")],
        )
    )
    result = rec.record(config, tmp_path / "rec")
    assert result.stop_reason == "every stream ended" and result.error is None
    recording = open_recording(tmp_path / "rec")
    frames = list(recording.camera_frames("bow"))
    assert len(frames) == 20 and np.all(np.diff([f.t_s for f in frames]) > 0)
    assert [round(float(f.image_bgr.mean()) / 10) for f in frames] == list(range(20))
    (cam,) = recording.meta.streams.cameras
    model = load_camchain(tmp_path / "rec" / cam.camchain)[cam.camchain_key]
    assert model.K[0, 0] == 50.0 and model.K[1, 2] == 24.0 and model.dist[0] == 0.1
