"""Coastal mission simulator: recordings read back through the real parsers, against ground truth."""

from __future__ import annotations

import hashlib
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from ouster.sdk import core, open_source

from companion.sim.config import load_sim_config
from companion.sim.imu import simulate_imu
from companion.sim.lidar import CANOPY, CREST, GROUND, MIRROR, NONE, SURF, WAKE, LidarSimulator
from companion.sim.mission import build_mission
from companion.sim.recording import mission_stats, write_recording
from companion.types import AttitudeSample, ImuSample, MagSample
from drivers.recording import open_recording
from drivers.sbgecom import ImuShort, read_sbg_file

DURATION_S = 2.0
ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def makalii(tmp_path_factory):
    """A 2 s makalii-short recording (20 scans), and its mission rebuilt from the same config."""
    config = load_sim_config("makalii-short", duration_s=DURATION_S, cameras=False, seed=3)
    out = tmp_path_factory.mktemp("makalii")
    write_recording(config, out)
    return out, config, build_mission(config)


def _digest(directory) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.iterdir()) if p.is_file()}


def test_lidar_reopens_with_ouster_sdk_with_column_timestamps(makalii):
    out, config, _ = makalii
    meta = open_recording(out).meta
    source = open_source(str(out / meta.streams.lidar.file), meta=[str(out / meta.streams.lidar.metadata)])
    scans = [frame_set[0] for frame_set in source]
    assert len(scans) == int(DURATION_S * config.lidar.fps)
    W = config.lidar.columns
    for k, scan in enumerate(scans):
        assert (scan.h, scan.w) == (128, W)
        expected_ns = np.rint((config.t0_s + (k + np.arange(W) / W) / config.lidar.fps) * 1e9)
        assert np.abs(scan.timestamp.astype(float) - expected_ns).max() <= 1.0
        assert 1_000 < np.count_nonzero(scan.field(core.ChanField.RANGE)) < 128 * W


def test_sbg_stream_decodes_back_to_the_generated_samples(makalii):
    out, config, mission = makalii
    logs, clock, truth = simulate_imu(mission.vessel, config.imu, config.t0_s, config.duration_s, config.seed)
    decoded = list(read_sbg_file(out / "imu.sbg"))
    assert [type(x) for x in decoded] == [type(x) for x in logs]
    imu = [x for x in decoded if isinstance(x, ImuShort)]
    assert len(imu) == len(truth.device_us) == pytest.approx(DURATION_S * config.imu.rate_hz, abs=1)
    assert [x.time_stamp_us for x in imu] == list(truth.device_us % (1 << 32))
    np.testing.assert_allclose([x.accel_mps2 for x in imu], truth.accel_frd_mps2, atol=2.0**-20)
    np.testing.assert_allclose([x.gyro_radps for x in imu], truth.gyro_frd_radps, atol=2.0**-26)
    # host times through the recording's clock map land on the 200 Hz grid inside the mission
    samples = list(open_recording(out).imu_samples())
    t_imu = np.array([s.t_s for s in samples if isinstance(s, ImuSample)])
    assert t_imu[0] >= config.t0_s and t_imu[-1] <= config.t0_s + DURATION_S
    np.testing.assert_allclose(np.diff(t_imu), 1.0 / config.imu.rate_hz, atol=5e-7)  # float64 at 1.7e9 s
    assert sum(isinstance(s, MagSample) for s in samples) == pytest.approx(DURATION_S * 50, abs=1)
    assert sum(isinstance(s, AttitudeSample) for s in samples) == pytest.approx(DURATION_S * 50, abs=1)


def test_imu_measures_the_truth_derivatives(makalii):
    """Specific force and rate against finite differences of the ground-truth pose (lever arm incl.)."""
    _, config, mission = makalii
    _, clock, truth = simulate_imu(mission.vessel, config.imu, config.t0_s, config.duration_s, config.seed)
    t = clock.host_s(truth.device_us)[::20]
    T_vs = config.imu.T_vehicle_sensor.matrix()
    h = 1e-3
    T = [mission.vessel.pose_at(t + k * h) @ T_vs for k in (-1, 0, 1)]
    accel_map = (T[0][:, :3, 3] - 2 * T[1][:, :3, 3] + T[2][:, :3, 3]) / h**2 + [0, 0, 9.80665]
    f_fd = np.einsum("nji,nj->ni", T[1][:, :3, :3], accel_map)
    dR = np.einsum("nji,njk->nik", T[1][:, :3, :3], T[2][:, :3, :3] - T[0][:, :3, :3]) / (2 * h)
    w_fd = np.stack([dR[:, 2, 1], dR[:, 0, 2], dR[:, 1, 0]], 1)
    f_err = truth.accel_frd_mps2[::20] - truth.accel_bias_mps2[::20] - f_fd
    w_err = truth.gyro_frd_radps[::20] - truth.gyro_bias_radps[::20] - w_fd
    assert np.abs(f_err).max() < 5 * 0.03 / 60 * np.sqrt(200) + 1e-3  # white noise only
    assert np.abs(w_err).max() < 5 * np.radians(0.15) / 60 * np.sqrt(200) + 1e-5
    assert np.linalg.norm(f_fd, axis=1).mean() == pytest.approx(9.81, abs=0.3)


def test_lowest_return_of_shore_columns_is_on_the_water_or_at_the_waterline(makalii):
    out, config, mission = makalii
    sim = LidarSimulator(mission.world, mission.vessel, config.lidar, config.seed)
    scans = list(open_recording(out).lidar_scans())
    assert len(scans) == int(DURATION_S * config.lidar.fps)
    waves = mission.world.waves
    a = 3.5 * waves.hs_m / 4 + 0.1  # wave band + noise
    beam_step = np.radians(45.0 / 127)
    checked, ok = 0, 0
    H, W = sim.shape
    for scan in scans[::4]:
        t_pix = np.asarray(scan.column_t_s)[sim.measurement_col].reshape(H, W)
        valid = scan.range_m > 0
        rows = np.where(valid.any(axis=0), H - 1 - np.argmax(valid[::-1], axis=0), -1)
        for c in np.nonzero(rows >= 0)[0]:
            r = rows[c]
            T = mission.vessel.pose_at(t_pix[r, c]) @ sim.T_vehicle_sensor
            p = T[:3, :3] @ scan.xyz_lidar_m[r, c] + T[:3, 3]
            rng_m = scan.range_m[r, c]
            if np.hypot(*(p[:2] - T[:2, 3])) < 3.0:
                continue
            checked += 1
            ok += -a <= p[2] <= a + 3 * beam_step * rng_m
    assert checked > 500
    assert ok / checked > 0.97, f"{ok} of {checked} lowest returns on the water plane or waterline"


def test_water_gives_no_return_beyond_wake_crests_and_surf(makalii):
    _, config, mission = makalii
    sim = LidarSimulator(mission.world, mission.vessel, config.lidar, config.seed)
    frame = sim.scan(7)
    kinds = np.bincount(frame.kind.ravel(), minlength=7)
    assert kinds[WAKE] > 50 and kinds[GROUND] + kinds[CANOPY] > 1000 and kinds[MIRROR] == 0
    assert kinds[NONE] > 0.5 * frame.kind.size  # open water and sky: mostly empty
    assert np.all(frame.range_m[frame.kind == NONE] == 0)
    assert np.all((frame.range_m[frame.kind != NONE] > 0) & (frame.range_m[frame.kind != NONE] <= 120))
    water = np.isin(frame.kind, (WAKE, CREST, SURF))
    assert frame.reflectivity[water].mean() < frame.reflectivity[frame.kind == CANOPY].mean()


def test_calm_river_mirrors_the_banks_below_the_water_plane():
    config = load_sim_config("anahulu-short", duration_s=1.0, seed=5)
    mission = build_mission(config)
    sim = LidarSimulator(mission.world, mission.vessel, config.lidar, config.seed)
    frame = sim.scan(3)
    _, dirs = sim.origins_sensor, sim.dirs_sensor
    mirror = np.nonzero(frame.kind.ravel() == MIRROR)[0]
    assert len(mirror) > 1000
    t_pix = frame.column_t_s[sim.measurement_col[mirror]]
    T = mission.vessel.state(t_pix).T_map_vehicle @ sim.T_vehicle_sensor
    p_sensor = sim.origins_sensor[mirror] + frame.range_m.ravel()[mirror, None] * dirs[mirror]
    p = np.einsum("nij,nj->ni", T[:, :3, :3], p_sensor) + T[:, :3, 3]
    assert np.mean(p[:, 2] < -0.05) > 0.95  # reported unfolded: below the water plane
    assert np.mean(_solid_near(mission.world, p[:, :2], -p[:, 2])) > 0.95  # the image is of the shore


def _solid_near(world, xy, z, tolerance_m: float = 0.3) -> np.ndarray:
    """(N,) a cell within one cell of xy holds ground or canopy at height z (within tolerance)."""
    rc = world.waterline_map.world_to_cell(xy)
    out = np.zeros(len(xy), bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r = np.clip(rc[:, 0] + dr, 0, world.shape[0] - 1)
            c = np.clip(rc[:, 1] + dc, 0, world.shape[1] - 1)
            ground, bottom, top = world.ground_m[r, c], world.canopy_bottom_m[r, c], world.canopy_top_m[r, c]
            out |= (z <= ground + tolerance_m) & (z >= ground - 1.0) | (
                (z >= bottom - tolerance_m) & (z <= top + tolerance_m)
            )
    return out


@pytest.mark.parametrize(
    "preset, roll_deg, heave_m",
    [("makalii-short", (2.0, 5.0), (0.1, 0.4)), ("anahulu-short", (0.05, 1.0), (0.0, 0.02))],
)
def test_wave_driven_motion_in_the_presets_range(preset, roll_deg, heave_m):
    mission = build_mission(load_sim_config(preset))
    stats = mission_stats(mission)
    assert roll_deg[0] < stats["roll_std_deg"] < roll_deg[1]
    assert heave_m[0] <= stats["heave_std_m"] < heave_m[1]
    assert stats["heave_std_m"] <= mission.world.waves.hs_m / 4 * 1.25  # the hull follows the sea (90 s sample)
    assert stats["speed_mps"] == pytest.approx(mission.config.route.speed_mps, rel=0.05)
    assert stats["shore_distance_min_m"] >= mission.config.route.min_shore_distance_m - 2.0


def test_river_route_keeps_the_mast_out_from_under_the_overhanging_canopy():
    """anahulu's banks overhang the water by 3.5 m at 1.2 m clearance, lower than the 1.6 m LiDAR;
    the route planned to the waterline alone went 0.01 m from the canopy's edge."""
    config = load_sim_config("anahulu")
    stats = mission_stats(build_mission(config))
    assert stats["canopy_distance_min_m"] >= config.route.min_canopy_distance_m - 0.75
    assert stats["shore_distance_mean_m"] == pytest.approx(config.route.mean_shore_distance_m, abs=1.5)


def _generate(out, seed: int) -> None:
    """`companion sim` in a fresh process (ouster-sdk's pcap writer numbers IP packets per process)."""
    cmd = [
        sys.executable,
        "-m",
        "companion",
        "sim",
        "makalii-short",
        "--out",
        str(out),
        "--seed",
        str(seed),
        "--duration",
        "0.5",
        "--no-cameras",
    ]
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        _generate(tmp_path / name, seed)
    a, b, c = (_digest(tmp_path / k) for k in "abc")
    assert a == b
    assert set(a) >= {"lidar.pcap", "lidar.json", "imu.sbg", "truth.tum", "map.tif", "recording.yaml"}
    for name in ("lidar.pcap", "imu.sbg", "truth.tum", "map.tif"):
        assert a[name] != c[name]


def test_world_overhead_map_differs_from_the_waterline_by_the_canopy_overhang(makalii):
    _, _, mission = makalii
    w = mission.world
    over_water = (w.map.land == 1) & (w.waterline_map.land == 0)
    assert over_water.sum() > 100
    assert np.all(np.isfinite(w.canopy_top_m[over_water]))  # only canopy makes the satellite coast differ
    assert np.all(w.ground_m[over_water] < 0) and np.all(w.canopy_bottom_m[over_water] > 0.2)
    assert np.all((w.ground_m > 0) == (w.waterline_map.land == 1))


def test_a_high_tide_floods_the_beach_inland_of_the_maps(makalii):
    """A 0.6 m tide against maps drawn at the datum: the maps are the same, the land under the water
    is not; on makalii's beaches the true waterline moves several metres inland, as a chart's does."""
    _, config, mission = makalii
    high = config.model_copy(update={"terrain": config.terrain.model_copy(update={"tide_m": 0.6})})
    w0, w = mission.world, build_mission(high).world
    assert np.array_equal(w.map.land, w0.map.land) and np.array_equal(w.waterline_map.land, w0.waterline_map.land)
    assert np.allclose(w.ground_m, w0.ground_m - 0.6)
    flooded = (w.waterline_map.land == 1) & (w.ground_m <= 0)
    shift_m = (
        flooded.sum() * w.resolution_m**2 / (np.count_nonzero(np.diff(w0.waterline_map.land, axis=0)) * w.resolution_m)
    )
    assert shift_m > 3.0  # mean inland shift of the waterline [m] (sand 1:12, rock 1:2)
    assert not np.any((w.ground_m > 0) & (w.waterline_map.land == 0))  # no land appears in the sea


def test_damaged_recording_degrades_gracefully(makalii, tmp_path):
    out, config, _ = makalii
    for name in ("recording.yaml", "lidar.pcap", "lidar.json", "truth.tum", "map.tif"):
        (tmp_path / name).write_bytes((out / name).read_bytes())
    data = (out / "imu.sbg").read_bytes()
    (tmp_path / "imu.sbg").write_bytes(data[: len(data) // 2] + b"\x00garbage" * 50 + data[len(data) // 2 + 7 :])
    rec = open_recording(tmp_path)
    imu = [s for s in rec.imu_samples() if isinstance(s, ImuSample)]
    assert 0.9 * DURATION_S * 200 < len(imu) < DURATION_S * 200  # one damaged frame lost, the rest read
    with pytest.raises(KeyError, match="no camera"):
        next(rec.camera_frames("cam7"))
    (tmp_path / "recording.yaml").write_text(
        (out / "recording.yaml").read_text().replace("format: pcap", "format: mp3")
    )
    with pytest.raises(ValueError, match="format"):
        open_recording(tmp_path)


def test_moored_boats_and_piers_stand_in_the_water_outside_both_maps(makalii):
    """terrain.unmapped_moorings_per_km: objects the LiDAR and cameras see that neither map has."""
    _, config, mission = makalii
    moored = config.model_copy(update={"terrain": config.terrain.model_copy(update={"unmapped_moorings_per_km": 20.0})})
    w0, w = mission.world, build_mission(moored).world
    assert np.array_equal(w.map.land, w0.map.land) and np.array_equal(w.waterline_map.land, w0.waterline_map.land)
    raised = (w.ground_m > 0) & (w.waterline_map.land == 0) & (w.map.land == 0)  # out of the water, in no map
    assert not np.any((w0.ground_m > 0) & (w0.waterline_map.land == 0))
    waterline_km = np.count_nonzero(np.diff(w0.waterline_map.land, axis=0)) * w.resolution_m / 1000.0
    per_km_m2 = raised.sum() * w.resolution_m**2 / waterline_km
    assert 20 * 20 < per_km_m2 < 20 * 60  # 20 per km of boats (18-36 m^2) and piers (25-63 m^2, partly over land)
    changed = w.ground_m != w0.ground_m
    tops = w.ground_m[changed]
    assert np.all(w.ground_m >= w0.ground_m) and np.all(np.isclose(tops, 1.2) | np.isclose(tops, 1.5))
    assert np.all(w.shore_distance_m[raised] < 25.0)  # along the shore, not out at sea
