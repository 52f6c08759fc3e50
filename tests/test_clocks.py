"""Clocks (#18 finding 2): a pcap recorded by Ouster's own tools (column timestamps since the sensor's
power-up, capture times on the recording computer's clock) is caught by inspect and replay, and
`companion import` puts it and an sbgECom log on one timeline.

The data: 6 s of the simulator's kaneohe-short (its boat rolls and pitches in a 0.3 m chop and hunts
in heading; its pcap has column timestamps = capture times = host time), and a "raw Ouster-tools"
copy of its pcap whose column timestamps are moved to sensor time: host - (t0 - 123.456 s), the
capture times left as they were, the CRCs recomputed, the metadata saying TIME_FROM_INTERNAL_OSC.
"""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest
import yaml
from ouster.sdk import core, pcap
from ouster.sdk._bindings import pcap as _pcap_io

from companion.cli import main
from companion.clock_sync import masked_ncc, sync_windows
from companion.clocks import Span, classify_lidar_clock
from companion.tools.inspect import inspect_path
from companion.types import ImuSample
from drivers import sbgecom
from drivers.ouster import packet_times
from drivers.recording import load_meta, open_recording

SENSOR_T0_S = 123.456  # the raw pcap's first column time: the LiDAR's uptime
# The import's LiDAR-to-IMU offset from the rotation correlation, against the simulator's truth: 4-9 ms
# off over 6 s of kaneohe, anahulu and makalii (3 presets, 4 runs); 20 ms is twice the worst seen and a
# fifth of a 100 ms sweep, the interval over which the LiDAR measures rotation at all.
OFFSET_TOLERANCE_S = 0.020


def rewrite_column_times(src, metadata, dst, shift_ns: int, capture_shift_s: float = 0.0) -> None:
    """Copy a pcap with every fired column's timestamp moved back by shift_ns (and the capture times
    by capture_shift_s), the packet CRCs recomputed."""
    source = pcap.PcapPacketSource(str(src), meta=[str(metadata)])
    fmt = core.PacketFormat.from_info(source.sensor_info[0])
    handle = _pcap_io.record_initialize(str(dst), pcap.pcap.MTU_SIZE, False)
    for _, packet in source:
        for column, stamp_ns in enumerate(fmt.packet_header(core.ColHeader.TIMESTAMP, packet.buf).astype(np.int64)):
            if stamp_ns:
                fmt.set_col_timestamp(packet, column, int(stamp_ns - shift_ns))
        packet.buf[-8:] = np.frombuffer(packet.calculate_crc().to_bytes(8, "little"), np.uint8)
        capture_s = packet.host_timestamp * 1e-9 - capture_shift_s
        _pcap_io.record_packet(handle, "127.0.0.1", "127.0.0.1", 7502, 7502, packet.buf, capture_s)
    _pcap_io.record_uninitialize(handle)
    source.close()


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """The simulator's recording (6 s, no cameras) and, beside it, raw.pcap / raw.json (sensor clock) and
    raw1970.pcap (sensor clock, capture times from a logger that starts at 1970)."""
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    out = tmp_path_factory.mktemp("clocks") / "sim"
    meta = write_recording(load_sim_config("kaneohe-short", duration_s=6.0, cameras=False), out)
    shift_ns = round((meta.t0_s - SENSOR_T0_S) * 1e9)
    rewrite_column_times(out / "lidar.pcap", out / "lidar.json", out.parent / "raw.pcap", shift_ns)
    rewrite_column_times(out / "lidar.pcap", out / "lidar.json", out.parent / "raw1970.pcap", shift_ns, meta.t0_s - 500)
    info = json.loads((out / "lidar.json").read_text())
    info["config_params"]["timestamp_mode"] = "TIME_FROM_INTERNAL_OSC"
    for name in ("raw", "raw1970"):
        (out.parent / f"{name}.json").write_text(json.dumps(info))
    return out


@pytest.fixture(scope="module")
def raw_recording(sim):
    """The simulator's recording with the raw pcap in it and recording.yaml untouched (clock: host by
    default): what a user who drops an Ouster-tools pcap into a recording directory has."""
    out = sim.parent / "raw_rec"
    shutil.copytree(sim, out)
    shutil.copyfile(sim.parent / "raw.pcap", out / "lidar.pcap")
    return out


@pytest.fixture(scope="module")
def imported(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("imported") / "rec"
    args = ["import", str(sim.parent / "raw.pcap"), "--metadata", str(sim.parent / "raw.json")]
    assert main(args + ["--imu", str(sim / "imu.sbg"), "--ref", str(sim / "truth.tum"), "--out", str(out)]) == 0
    return out


def _lidar_and_imu_error_s(imported_dir, sim_dir) -> tuple[float, float]:
    """(first scan's, middle IMU sample's) host time in the imported recording minus the simulator's [s]."""
    times = []
    for directory in (imported_dir, sim_dir):
        rec = open_recording(directory)
        imu_s = [m.t_s for m in rec.imu_samples() if isinstance(m, ImuSample)]
        times.append((next(rec.lidar_scans()).t_s, imu_s[len(imu_s) // 2]))
    (lidar, imu), (lidar0, imu0) = times
    return lidar - lidar0, imu - imu0


# ----- the recording format -----------------------------------------------------------------------


def test_a_recording_without_a_lidar_clock_is_on_the_host_clock(sim):
    clock = load_meta(sim).streams.lidar.clock
    assert (clock.kind, clock.offset_s) == ("host", 0.0)


def test_the_lidar_clock_offset_moves_the_scans_onto_host_time(sim, raw_recording, tmp_path):
    shutil.copytree(raw_recording, tmp_path / "rec")
    meta = yaml.safe_load((tmp_path / "rec" / "recording.yaml").read_text())
    offset_s = load_meta(sim).t0_s - SENSOR_T0_S
    meta["streams"]["lidar"]["clock"] = {"kind": "sensor", "offset_s": offset_s}
    (tmp_path / "rec" / "recording.yaml").write_text(yaml.safe_dump(meta))
    shifted, original = (list(open_recording(d).lidar_scans())[:3] for d in (tmp_path / "rec", sim))
    assert [s.t_source_ns * 1e-9 for s in shifted][0] == pytest.approx(SENSOR_T0_S, abs=1e-9)
    assert np.abs(np.array([s.t_s for s in shifted]) - [s.t_s for s in original]).max() < 1e-6
    assert np.abs(shifted[1].column_t_s - original[1].column_t_s).max() < 1e-6


@pytest.mark.parametrize(
    "clock, key, message",
    [
        ({"kind": "gps", "offset_s": 1.0}, "streams.lidar.clock.kind", "'host', 'sensor' or 'ptp'"),
        ({"kind": "host", "offset_s": 2.5}, "streams.lidar.clock", "kind host means the timestamps are already host"),
        ({"kind": "sensor", "offset_s": "soon"}, "streams.lidar.clock.offset_s", "valid number"),
    ],
)
def test_a_bad_lidar_clock_is_refused_naming_the_key(sim, tmp_path, clock, key, message):
    meta = yaml.safe_load((sim / "recording.yaml").read_text())
    meta["streams"]["lidar"]["clock"] = clock
    (tmp_path / "recording.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(ValueError, match="invalid recording metadata") as err:
        load_meta(tmp_path)
    assert f"{key}: " in str(err.value) and message in str(err.value)


# ----- clock sanity: inspect and replay -----------------------------------------------------------


def test_classify_lidar_clock():
    assert classify_lidar_clock(123.456, 1.755e9) == "sensor"  # Ouster's tools: uptime, capture on the host
    assert classify_lidar_clock(1.755e9, 2e-4) == "host"  # the simulator and `companion record`
    assert classify_lidar_clock(1.755e9 + 37, -37.0) == "ptp"  # PTP (TAI), capture in UTC
    assert classify_lidar_clock(5000.0, None) == "sensor" and classify_lidar_clock(1.7e9, None) == "ptp"


def test_packet_times_give_the_capture_clock_offset(sim):
    times = packet_times(sim.parent / "raw.pcap", sim.parent / "raw.json")
    assert times.packets == 60 * 64 and times.first_column_s == pytest.approx(SENSOR_T0_S, abs=1e-9)
    assert times.capture_lag_min_s == pytest.approx(load_meta(sim).t0_s - SENSOR_T0_S, abs=2e-6)  # us captures


def test_inspect_reports_the_sensor_clock_and_warns(raw_recording, sim, capsys):
    summary = inspect_path(raw_recording)
    clock = summary["streams"]["lidar"]["clock"]
    assert (clock["kind"], clock["looks_like"]) == ("host", "sensor")
    assert clock["first_s"] == pytest.approx(SENSOR_T0_S, abs=1e-6) and clock["last_s"] == pytest.approx(129.356)
    imu = summary["streams"]["imu"]["clock"]
    assert imu["first_s"] == pytest.approx(load_meta(sim).t0_s, abs=0.01)
    warnings = summary["warnings"]
    assert len(warnings) == 3, warnings
    assert "says the LiDAR clock is host, but its column timestamps start at 123.456 s" in warnings[0]
    assert "the IMU (after its clock map) 1755000000.003" in warnings[1] and "do not overlap" in warnings[1]
    assert "truth" in warnings[2] and "companion import" in warnings[2]
    assert main(["inspect", str(raw_recording)]) == 0
    table = capsys.readouterr().out
    assert "clock host (timestamps look sensor), host t 123.456..129.356 s (since power-up)" in table
    assert sum(line.startswith("WARNING: ") for line in table.splitlines()) == 3


def test_inspect_of_a_raw_pcap_and_of_the_simulator_recording(sim):
    raw = inspect_path(sim.parent / "raw.pcap", sim.parent / "raw.json")
    assert raw["streams"]["raw"]["clock"]["looks_like"] == "sensor"
    assert len(raw["warnings"]) == 1 and "not the recording computer's" in raw["warnings"][0]
    clean = inspect_path(sim)
    assert clean["warnings"] == [] and clean["streams"]["lidar"]["clock"]["looks_like"] == "host"


def test_replay_imu_refuses_streams_whose_clocks_do_not_overlap(raw_recording, tmp_path, capsys):
    out = tmp_path / "est.tum"
    args = ["replay", str(raw_recording), "--estimator", "kiss-icp", "--imu", "--out", str(out), "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "the LiDAR spans 123.456..129.456 s (since power-up) and the IMU (after its clock map) 1755000000.003" in err
    assert "--imu would feed 0 IMU samples" in err and "companion import" in err and "offset_s" in err
    assert not out.exists()


def test_replay_without_imu_warns_that_the_truth_does_not_overlap(raw_recording, tmp_path, caplog):
    out = tmp_path / "est.tum"
    args = ["replay", str(raw_recording), "--estimator", "kiss-icp", "--out", str(out), "--no-progress"]
    with caplog.at_level(logging.WARNING, logger="companion.replay"):
        assert main(args + ["--duration", "0.3"]) == 0
    warned = [r.getMessage() for r in caplog.records if "do not overlap" in r.getMessage()]
    assert len(warned) == 1 and "the truth 1755000000.000..1755000006.000 s" in warned[0]


def test_replay_imu_still_refuses_an_empty_imu_log(sim, tmp_path, capsys):
    shutil.copytree(sim, tmp_path / "rec")
    (tmp_path / "rec" / "imu.sbg").write_bytes(b"")
    args = ["replay", str(tmp_path / "rec"), "--estimator", "kiss-icp", "--imu", "--out", str(tmp_path / "e.tum")]
    assert main(args) == 2
    assert "imu.sbg: 0 usable IMU samples" in capsys.readouterr().err


# ----- companion import ---------------------------------------------------------------------------


def test_import_recovers_the_clocks(imported, sim, capsys):
    meta = load_meta(imported)
    lidar, imu = meta.streams.lidar.clock, meta.streams.imu.clock
    assert lidar.kind == "sensor" and lidar.offset_s == pytest.approx(load_meta(sim).t0_s - SENSOR_T0_S, abs=2e-6)
    assert imu.scale == 1.0 and imu.offset_s == pytest.approx(meta.stats["imu_clock_offset_s"])
    lidar_error_s, imu_error_s = _lidar_and_imu_error_s(imported, sim)
    assert abs(lidar_error_s) < 2e-6  # from the pcap's capture clock
    assert abs(imu_error_s) < OFFSET_TOLERANCE_S, imu_error_s  # from the rotation correlation
    assert meta.stats["clock_sync_peak"] > 0.8 and meta.stats["clock_sync_second_peak"] < 0.7
    assert meta.truth == "truth.tum" and meta.t0_s == pytest.approx(load_meta(sim).t0_s, abs=1e-5)


def test_the_imported_recording_replays_with_imu_samples(imported):
    from companion.config import CoastalKissConfig
    from companion.replay import replay

    result = replay(imported, CoastalKissConfig(mode="kiss-icp"), duration_s=1.0, progress=False, imu=True)
    assert len(result.estimates) >= 10
    assert 190 <= result.stats["imu"] <= 240  # 200 Hz up to the last scan's end, ~1.1 s
    assert result.stats["gyro_predictions"] >= 8


def test_import_without_a_calendar_capture_clock_places_the_lidar_by_the_imu(sim, tmp_path, caplog):
    args = ["import", str(sim.parent / "raw1970.pcap"), "--imu", str(sim / "imu.sbg"), "--out", str(tmp_path / "r")]
    with caplog.at_level(logging.WARNING):
        assert main(args) == 0
    assert any("the recording is on the IMU's device clock" in r.getMessage() for r in caplog.records)
    meta = load_meta(tmp_path / "r")
    assert meta.streams.imu.clock.offset_s == 0.0 and meta.streams.lidar.clock.kind == "sensor"
    lidar_error_s, imu_error_s = _lidar_and_imu_error_s(tmp_path / "r", sim)
    assert abs(lidar_error_s - imu_error_s) < OFFSET_TOLERANCE_S  # the LiDAR-to-IMU offset, by correlation


def test_import_of_a_pcap_alone_uses_its_capture_clock_or_refuses(sim, tmp_path, capsys, caplog):
    with caplog.at_level(logging.WARNING):
        assert main(["import", str(sim.parent / "raw.pcap"), "--out", str(tmp_path / "a")]) == 0
    assert any("placed on the pcap's capture clock" in r.getMessage() for r in caplog.records)
    meta = load_meta(tmp_path / "a")
    assert meta.streams.imu is None and meta.truth is None
    assert meta.t0_s == pytest.approx(load_meta(sim).t0_s, abs=2e-6)
    assert main(["import", str(sim.parent / "raw1970.pcap"), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "cannot place the LiDAR's clock" in err and "capture times start at 500.001 s" in err
    assert not (tmp_path / "b").exists()


def test_import_refuses_an_imu_whose_rotation_does_not_match(sim, tmp_path, capsys):
    rng = np.random.default_rng(7)
    logs = b"".join(  # an IMU at rest: gyro noise only, 200 Hz for 10 s
        sbgecom.encode_log(sbgecom.ImuShort(1_000_000 + k * 5000, 0, np.zeros(3), 0.002 * rng.standard_normal(3), 25.0))
        for k in range(2000)
    )
    (tmp_path / "rest.sbg").write_bytes(logs)
    args = ["import", str(sim.parent / "raw.pcap"), "--imu", str(tmp_path / "rest.sbg"), "--out", str(tmp_path / "r")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "the LiDAR-to-IMU clock offset is not distinct: rotation-rate correlation peak" in err
    assert "--imu-clock-offset" in err
    peak = float(err.split("correlation peak ")[1].split(",")[0])
    assert peak < 0.5


@pytest.mark.parametrize("value", ["abc", "nan", "1e999"])
def test_import_refuses_a_garbled_clock_offset(sim, tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exit_:
        main(["import", str(sim.parent / "raw.pcap"), "--out", str(tmp_path / "r"), "--lidar-clock-offset", value])
    assert exit_.value.code == 2
    assert f"argument --lidar-clock-offset: not a finite number of seconds: '{value}'" in capsys.readouterr().err


def test_import_names_a_missing_file(sim, tmp_path, capsys):
    raw = str(sim.parent / "raw.pcap")
    cases = [
        ([str(tmp_path / "none.pcap")], "none.pcap: no such file (the Ouster capture to import)"),
        ([raw, "--metadata", str(tmp_path / "none.json")], "none.json: No such file or directory (the Ouster metadata"),
        ([raw, "--imu", str(tmp_path / "none.sbg")], "none.sbg: no such file (the IMU log to import)"),
        ([raw, "--ref", str(tmp_path / "none.tum")], "none.tum: no such file (the reference trajectory to import)"),
    ]
    for args, message in cases:
        assert main(["import", *args, "--out", str(tmp_path / "r")]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    assert main(["import", raw, "--out", str(tmp_path / "full")]) == 2
    assert "exists and is not an empty directory" in capsys.readouterr().err


# ----- the correlation's pieces -------------------------------------------------------------------


def test_masked_ncc_finds_a_known_lag():
    rng = np.random.default_rng(3)
    y = np.convolve(rng.standard_normal(3000), np.ones(10) / 10, mode="same")
    x = y[1200:1700] + 0.05 * rng.standard_normal(500)  # x[j] = y[j + 1200]: lag -1200
    mask = np.ones(500)
    mask[200:260] = 0  # a gap in x
    lags, rho = masked_ncc(x, mask, y, np.ones_like(y), min_overlap=200)
    assert lags[np.argmax(rho)] == -1200 and rho.max() > 0.95
    assert np.sort(rho)[-30] < 0.9  # nothing else close: only the peak's neighbours


def test_sync_windows_bound_the_odometry():
    assert sync_windows(0.0, 100.0) is None
    windows = sync_windows(0.0, 3600.0)
    assert len(windows) == 6 and windows[0] == (0.0, 20.0) and windows[-1] == (3580.0, 3600.0)


def test_span_overlap():
    assert Span(0.0, 10.0).overlap_s(Span(5.0, 20.0)) == 5.0
    assert Span(0.0, 10.0).overlap_s(Span(1e9, 1e9 + 1)) < 0
