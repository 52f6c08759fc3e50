"""Simulated cameras: geometry against analytic projections, labels, texture, determinism, writers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from camera_scenes import make_world, river_chop, sine_waves
from companion.frames import T_from_xyz_rpy, invert_T
from companion.sim import camera as sim_camera
from companion.sim import camera_sky
from companion.sim.camera import BACKGROUND, LAND, SKY, WATER, CameraRig, record_cameras
from companion.sim.camera_model import (
    EARTH_RADIUS_M,
    Box,
    PinholeRadtan,
    SimCamera,
    default_cameras,
    get_cameras,
    get_render_style,
    horizon_dip_rad,
    horizon_pixels,
)
from companion.config import Extrinsics
from companion.sim.world import WaveField


def open_sea():
    return make_world(lambda X, Y: np.full_like(X, -20.0))


def camera(rpy_deg=(0.0, 0.0, 0.0), **kw):
    return SimCamera(name="cam0", mount=Extrinsics(xyz_m=(0.0, 0.0, 0.0), rpy_deg=rpy_deg), **kw)


def project_map_points(spec: SimCamera, T_map_vehicle, p_map):
    """Pixels of map points through the camera model, with a mask of those in front of it."""
    T_cam_map = invert_T(T_map_vehicle @ spec.T_vehicle_cam())
    p_cam = p_map @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]
    front = p_cam[:, 2] > 0.1
    return spec.model.project(p_cam[front]), front


def boundary_rows(labels, below: int, above: tuple[int, ...]):
    """Per column, the sub-pixel row of the lowest transition from class `below` (bottom) to
    `above` classes: midway between the last `below` pixel and the pixel above it; NaN if none."""
    H, W = labels.shape
    out = np.full(W, np.nan)
    for u in range(W):
        col = labels[:, u]
        not_below = np.nonzero(col != below)[0]
        if not_below.size == 0 or not_below[-1] == H - 1:
            continue
        v = not_below[-1]  # the first non-`below` pixel above the bottom run of `below`
        if col[v] in above:
            out[u] = v + 0.5
    return out


def analytic_curve_rows(uv, width):
    """Rows of a projected curve at integer columns (linear interpolation along u)."""
    order = np.argsort(uv[:, 0])
    u, v = uv[order, 0], uv[order, 1]
    cols = np.arange(width, dtype=float)
    rows = np.interp(cols, u, v, left=np.nan, right=np.nan)
    return rows


@pytest.mark.parametrize("height_m, rpy_deg", [(2.0, (4.0, -2.0, 30.0)), (40.0, (-7.0, 18.0, -60.0))])
def test_horizon_row_matches_analytic_dip_within_one_pixel(height_m, rpy_deg):
    spec = camera(model=PinholeRadtan().scaled(0.5))
    rig = CameraRig(open_sea(), [spec], get_render_style("makalii"), seed=3)
    T = T_from_xyz_rpy(5.0, -3.0, height_m, *np.radians(rpy_deg))
    frame = rig.render(0.0, T)[0]
    assert set(np.unique(frame.labels)) == {WATER, SKY}

    dip = horizon_dip_rad(height_m)
    assert dip == pytest.approx(np.sqrt(2 * height_m / EARTH_RADIUS_M), rel=1e-4)
    az = np.linspace(-np.pi, np.pi, 20001)
    dirs = np.stack([np.cos(az) * np.cos(dip), np.sin(az) * np.cos(dip), -np.full_like(az, np.sin(dip))], 1)
    uv, _ = project_map_points(spec, T, T[:3, 3] + 1e6 * dirs)
    inside = (uv[:, 0] > -1) & (uv[:, 0] < spec.model.width) & (uv[:, 1] > 0) & (uv[:, 1] < spec.model.height)
    expected = analytic_curve_rows(uv[inside], spec.model.width)
    measured = boundary_rows(frame.labels, WATER, (SKY,))
    ok = np.isfinite(expected) & np.isfinite(measured)
    assert ok.sum() > 0.9 * spec.model.width
    err = measured[ok] - expected[ok]
    assert np.abs(err).max() <= 1.0, f"horizon off by up to {np.abs(err).max():.2f} px"
    # the module's helpers for the vision side agree: analytic horizon pixels and below-horizon mask
    helper = analytic_curve_rows(horizon_pixels(spec, T), spec.model.width)
    both = ok & np.isfinite(helper)
    assert both.sum() > 0.9 * ok.sum()
    np.testing.assert_allclose(helper[both], expected[both], atol=0.02)
    assert np.array_equal(rig.below_horizon(0, T), frame.labels == WATER)
    # the dip matters at 40 m (about 1.7 px at full resolution): a flat-sea horizon would be off
    if height_m > 10:
        flat = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1)
        uv0, _ = project_map_points(spec, T, T[:3, 3] + 1e6 * flat)
        ok0 = (uv0[:, 0] > -1) & (uv0[:, 0] < spec.model.width)
        shift = np.nanmean(analytic_curve_rows(uv0[ok0], spec.model.width)[ok] - expected[ok])
        assert abs(shift) > 0.6 and abs(np.mean(err)) < 0.3


def shore_world(shore_x=20.0, overhang_m=4.0):
    """Straight north-south shore at x = shore_x (slope 0.3 through the waterline, linear across it so
    that the bilinear raster crosses z = 0 exactly there), canopy overhanging the water."""

    def ground(X, Y):
        return np.clip((X - shore_x) * 0.3, -6.0, 12.0)

    def canopy(X, Y):
        mask = (shore_x - overhang_m < X) & (shore_x + 40.0 > X)
        return mask, 4.5, 16.0 + 2.0 * np.sin(Y[mask] / 5.0)

    return make_world(ground, canopy)


def test_shoreline_under_overhanging_canopy_appears_at_the_waterline():
    spec = camera(model=PinholeRadtan().scaled(0.5))
    rig = CameraRig(shore_world(), [spec], get_render_style("kaneohe", breaking_waves=False), seed=1)
    T = T_from_xyz_rpy(0.0, 0.0, 2.0, np.radians(6.0), np.radians(2.0), np.radians(8.0))
    frame = rig.render(0.0, T)[0]
    y = np.linspace(-200, 200, 40001)
    for x_line, name in [(20.0, "waterline"), (16.0, "canopy edge")]:
        d = np.hypot(x_line, y)
        pts = np.stack([np.full_like(y, x_line), y, -(d**2) / (2 * EARTH_RADIUS_M)], 1)
        uv, _ = project_map_points(spec, T, pts)
        rows = analytic_curve_rows(uv, spec.model.width)
        if name == "waterline":
            expected = rows
        else:
            canopy_rows = rows
    measured = boundary_rows(frame.labels, WATER, (LAND,))
    ok = np.isfinite(expected) & np.isfinite(measured)
    assert ok.sum() > 0.9 * spec.model.width
    err = measured[ok] - expected[ok]
    assert np.abs(err).max() <= 1.0, f"shoreline off by up to {np.abs(err).max():.2f} px"
    # the overhead (canopy) edge is nearer, so it would project several pixels lower: not where labels are
    assert np.nanmean(canopy_rows - expected) > 4.0
    # nothing but land above the waterline in the middle column (beach, then the canopy's face)
    u = spec.model.width // 2
    col = frame.labels[:, u]
    assert (col[: int(measured[u])] == LAND).all()
    assert np.isfinite(frame.range_m[frame.labels == LAND]).all()


def test_beach_keeps_its_colour_down_to_the_waterline():
    """Land pixels just above the waterline are sand, not sand mixed with the water material's blue
    (the per-cell albedo is sampled bilinearly across the waterline)."""
    spec = camera(model=PinholeRadtan().scaled(0.5))
    world = make_world(lambda X, Y: np.clip((X - 8.0) * 0.05, -3.0, 1.5))  # a 1:20 sand beach at x = 8 m
    frame = CameraRig(world, [spec], get_render_style("kaneohe", breaking_waves=False), seed=4).render(
        0.0, T_from_xyz_rpy(0.0, 0.0, 2.0, 0.0, np.radians(8.0), 0.0)
    )[0]
    lab = cv2.cvtColor(frame.image_bgr, cv2.COLOR_BGR2Lab).astype(float)  # b* + 128
    rows = boundary_rows(frame.labels, WATER, (LAND,))
    cols = np.nonzero(np.isfinite(rows))[0][::4]

    def b_star(dr):
        return np.median([lab[int(rows[u]) - dr, u, 2] for u in cols])

    assert len(cols) > 0.2 * spec.model.width
    assert max(abs(b_star(0) - b_star(12)), abs(b_star(1) - b_star(12))) < 3.0  # was 13 and 6 lower


def test_image_has_texture_in_every_class_and_exposure_drifts():
    spec = camera(model=PinholeRadtan().scaled(0.5))
    rig = CameraRig(shore_world(60.0), [spec], get_render_style("makalii"), seed=2)
    T = T_from_xyz_rpy(0.0, 0.0, 2.0, 0.0, 0.0, np.radians(20.0))
    for t_s in (1.0, 1_755_000_001.0):  # also at host-time magnitudes (float32 texture maths)
        frame = rig.render(t_s, T)[0]
        grey = cv2.cvtColor(frame.image_bgr, cv2.COLOR_BGR2GRAY).astype(float)
        lab = frame.labels
        for cls, min_std in [(WATER, 4.0), (SKY, 3.0), (LAND, 6.0)]:
            assert (lab == cls).sum() > 1000
            # local texture: std of the difference to a 9x9 box blur, inside the class
            detail = grey - cv2.blur(grey, (9, 9))
            inner = cv2.erode((lab == cls).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
            assert detail[inner].std() > min_std / 3, (t_s, cls)
            assert grey[inner].std() > min_std, (t_s, cls)
    # water is darker than the sky just above the horizon, on average
    assert grey[lab == WATER].mean() < grey[lab == SKY].mean()
    means = [rig.render(t, T)[0].image_bgr.mean() for t in (0.0, 6.0, 12.0)]
    assert np.ptp(means) > 3.0


def test_footprint_gradient_is_the_gaussian_average_of_the_slope_and_its_lost_variance():
    waves, rng = sine_waves(), np.random.default_rng(5)
    xy, along = np.array([[3.0, -2.0], [40.0, 10.0]]), np.array([[1.0, 0.0], [0.6, 0.8]])
    sigma_along, sigma_across = np.array([0.5, 4.0]), np.array([0.2, 1.0])
    slope, lost_sq = waves.footprint_gradient(xy, 7.0, along, sigma_along, sigma_across)
    for i in range(2):  # Monte Carlo over the footprint
        across = np.array([-along[i, 1], along[i, 0]])
        g = rng.standard_normal((200_000, 2))
        pts = xy[i] + g[:, :1] * sigma_along[i] * along[i] + g[:, 1:] * sigma_across[i] * across
        s = waves.gradient(pts, 7.0)
        np.testing.assert_allclose(slope[i], s.mean(axis=0), atol=3e-4)
        # the lost variance is phase-averaged: compare with the spread averaged over many centres
        assert lost_sq[i] == pytest.approx(
            _mean_footprint_variance(waves, along[i], sigma_along[i], sigma_across[i], rng), rel=0.05
        )
    assert lost_sq[1] > 3 * lost_sq[0]  # the wider footprint averages more away


def test_footprint_gradient_kernel_matches_the_closed_form_at_large_phases():
    """The vectorised kernel (its own sin and exp) against numpy's, per component summed: points
    kilometres out, an hour into the mission, ripples 0.3 m long, footprints from mm to 100 m."""
    waves = WaveField.ripples(0.09, np.random.default_rng(1), t0_s=1_755_000_000.0)
    rng = np.random.default_rng(2)
    xy = rng.uniform(-1500.0, 1500.0, (5000, 2))
    heading = rng.uniform(0.0, 2 * np.pi, 5000)
    along = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    sigma_along, sigma_across = np.exp(rng.uniform(-7, 4.6, (2, 5000)))
    t_s = waves.t0_s + 3600.0
    slope, lost_sq = waves.footprint_gradient(xy, t_s, along, sigma_along, sigma_across)
    k_along = along @ waves.k_radpm.T
    k_across = along[:, :1] * waves.k_radpm[:, 1] - along[:, 1:] * waves.k_radpm[:, 0]
    kept = np.exp(-0.5 * ((k_along * sigma_along[:, None]) ** 2 + (k_across * sigma_across[:, None]) ** 2))
    s = -waves.amplitude_m * kept * np.sin(waves._phase(xy, t_s))
    np.testing.assert_allclose(slope, s @ waves.k_radpm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(lost_sq, (0.5 * (waves.amplitude_m * k_along) ** 2 * (1 - kept**2)).sum(1), rtol=1e-9)
    assert np.abs(slope).max() > 0.05 and (kept < 1e-6).any() and (kept > 0.99).any()  # both regimes met


def test_fused_sky_spread_is_the_weighted_mean_of_the_tilted_clear_sky():
    """clear_sky_spread (one kernel) = sum_j w_j clear_sky(tilt_elevation(rays, x_j spread)); tilting
    keeps the azimuth and unit length, raises the elevation by the offset, folds at the horizon."""
    rng = np.random.default_rng(3)
    az, el = rng.uniform(-np.pi, np.pi, 4000), rng.uniform(0.0, 0.6, 4000)
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1).astype(np.float32)
    dirs[:50] = np.array([np.cos(0.6) * np.cos(2.1), np.cos(0.6) * np.sin(2.1), np.sin(0.6)])  # the sun
    spread = rng.uniform(0.0, 0.2, 4000)
    sun = dirs[0].copy()
    fused = camera_sky.clear_sky_spread(dirs, spread, sun, sim_camera.NORMAL_NODES, sim_camera.NORMAL_WEIGHTS)
    mean = sum(
        w * camera_sky.clear_sky(camera_sky.tilt_elevation(dirs, x * spread), sun)
        for x, w in zip(sim_camera.NORMAL_NODES, sim_camera.NORMAL_WEIGHTS)
    )
    np.testing.assert_allclose(fused, mean, atol=1e-5)
    assert fused[:50].max() > 1.0 and np.ptp(fused[50:, 0]) > 0.05  # sun glow and the gradient both there
    tilted = camera_sky.tilt_elevation(dirs, np.full(4000, -0.1))
    np.testing.assert_allclose(np.linalg.norm(tilted, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.arctan2(tilted[:, 1], tilted[:, 0]), np.arctan2(dirs[:, 1], dirs[:, 0]), atol=1e-5)
    np.testing.assert_allclose(np.arcsin(tilted[:, 2]), np.abs(np.arcsin(dirs[:, 2]) - 0.1), atol=1e-5)


def _mean_footprint_variance(waves, along, sigma_along, sigma_across, rng, centres=400, n=2000):
    across = np.array([-along[1], along[0]])
    out = []
    for c in rng.uniform(-500, 500, (centres, 2)):
        g = rng.standard_normal((n, 2))
        s = waves.gradient(c + g[:, :1] * sigma_along * along + g[:, 1:] * sigma_across * across, 7.0) @ along
        out.append(s.var())
    return np.mean(out)


def _water_error_dn(frame, reference) -> float:
    inner = cv2.erode((frame.labels == WATER).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return float(np.abs(frame.image_bgr.astype(float) - reference)[inner].mean())


@pytest.mark.parametrize(
    "preset, world_fn", [("kaneohe", open_sea), ("anahulu", lambda: river_chop(shore_world(35.0)))]
)
def test_water_matches_a_supersampled_render(monkeypatch, preset, world_fn):
    """A pixel sees the average of the water over its footprint: the rendered water is closer to
    a point-sampled render with 16 rows per pixel, averaged, than a point-sampled render is."""
    world, lens = world_fn(), PinholeRadtan().scaled(0.25)
    style = get_render_style(preset, noise_dn=0.0, breaking_waves=False)
    T = T_from_xyz_rpy(0.0, 0.0, 2.0, 0.0, np.radians(3.0), 0.0)

    def render(model):
        return CameraRig(world, [camera(model=model)], style, seed=1).render(4.0, T, frame_index=0)[0]

    filtered = render(lens)
    monkeypatch.setattr(sim_camera, "_pixel_footprint_m", lambda d, h, K: (0 * d, 0 * d))
    point = render(lens)
    rows = 16
    fine = sim_camera._rows_supersampled(camera(model=lens), rows).model
    reference = render(fine).image_bgr.astype(float).reshape(lens.height, rows, lens.width, 3).mean(axis=1)
    err_filtered, err_point = _water_error_dn(filtered, reference), _water_error_dn(point, reference)
    assert err_filtered < min(0.6 * err_point, 5.0), (err_filtered, err_point)  # 1.4 / 5.7, 3.5 / 6.9 DN


def test_calm_reflection_just_below_the_waterline_is_the_banks_foot():
    """Rays leaving the water next to a bank meet the bank's foot (here sand, vegetation from 2 m up)
    whatever the chop tilts them by; also the first water row under a land pixel gets the bank."""
    world = river_chop(make_world(lambda X, Y: np.clip((X - 30.0) * 0.3, -6.0, 12.0)))
    spec = camera(model=PinholeRadtan().scaled(0.5))
    frame = CameraRig(world, [spec], get_render_style("anahulu", noise_dn=0.0), seed=2).render(
        3.0, T_from_xyz_rpy(0.0, 0.0, 2.0, 0.0, np.radians(2.0), 0.0)
    )[0]
    rows = boundary_rows(frame.labels, WATER, (LAND,))
    cols = np.nonzero(np.isfinite(rows))[0]
    assert len(cols) > 0.8 * spec.model.width
    bgr = frame.image_bgr.astype(float)
    for below in (1, 2, 3):  # rows under the waterline: warm like the sand (R > G), not green or sky
        px = bgr[(rows[cols] + below).astype(int), cols]
        assert np.mean(px[:, 2] - px[:, 1]) > 5.0, below
    sand = bgr[(rows[cols] - 3).astype(int), cols]
    assert np.mean(sand[:, 2] - sand[:, 1]) > 10.0


def test_same_seed_same_pixels_other_seed_other_noise():
    world = shore_world()
    T = T_from_xyz_rpy(0.0, 0.0, 2.0, 0.02, 0.01, 0.3)
    cams = default_cameras(2, scale=0.25)
    a = CameraRig(world, cams, get_render_style("anahulu"), seed=11).render(2.0, T)
    b = CameraRig(world, cams, get_render_style("anahulu"), seed=11).render(2.0, T)
    c = CameraRig(world, cams, get_render_style("anahulu"), seed=12).render(2.0, T)
    for fa, fb, fc in zip(a, b, c):
        assert np.array_equal(fa.image_bgr, fb.image_bgr)
        assert np.array_equal(fa.labels, fc.labels)  # geometry does not depend on the seed
        assert not np.array_equal(fa.image_bgr, fc.image_bgr)


def test_pixel_rays_invert_the_radtan_projection():
    model = PinholeRadtan()
    rays = model.pixel_rays()
    uv = model.project(rays.reshape(-1, 3))
    u, v = np.meshgrid(np.arange(model.width), np.arange(model.height))
    err = np.hypot(uv[:, 0] - u.ravel(), uv[:, 1] - v.ravel())
    assert err.max() < 1e-6
    # distortion is real: the corner ray differs from the pinhole ray by many pixels
    fu, fv, pu, pv = model.intrinsics
    pinhole = np.array([(0 - pu) / fu, (0 - pv) / fv])
    assert np.hypot(*(rays[0, 0, :2] / rays[0, 0, 2] - pinhole)) * fu > 20
    # scaled model keeps the field of view
    half = model.scaled(0.5)
    r2 = half.pixel_rays()
    assert r2.shape == (300, 480, 3)
    edge_full = np.degrees(np.arctan2(-rays[300, 0, 0], rays[300, 0, 2]))
    edge_half = np.degrees(np.arctan2(-r2[150, 0, 0], r2[150, 0, 2]))
    assert edge_half == pytest.approx(edge_full, abs=0.15)


def test_own_boat_box_is_background():
    spec = SimCamera(
        name="cam0",
        model=PinholeRadtan().scaled(0.25),
        mount=Extrinsics(xyz_m=(0.0, 0.0, 2.0), rpy_deg=(0.0, 25.0, 0.0)),
        own_boat=[Box(min_m=(0.5, -1.0, 0.0), max_m=(2.5, 1.0, 0.6))],
    )
    frame = CameraRig(open_sea(), [spec], seed=0).render(0.0, np.eye(4))[0]
    bg = frame.labels == BACKGROUND
    assert 0.02 < bg.mean() < 0.6
    assert bg[-1, spec.model.width // 2] and not bg[0].any()


def test_record_cameras_writes_video_labels_times_and_camchain(tmp_path):
    world = shore_world()
    cams = default_cameras(2, scale=0.25)
    T_vehicle_imu = T_from_xyz_rpy(0.0, 0.0, 0.5, np.pi, 0.0, 0.0)

    t0 = 1_755_000_000.0  # host seconds, as the simulator's vessel and waves use

    def pose(t):
        return T_from_xyz_rpy(-5.0 + 1.5 * (t - t0), 0.0, 2.0, 0.03 * np.sin(t - t0), 0.02, 0.1)

    outs = []
    for run in range(2):
        out = tmp_path / f"run{run}"
        entries = record_cameras(
            CameraRig(world, cams, get_render_style("makalii"), seed=5), pose, t0, 0.4, out, T_vehicle_imu
        )
        outs.append(out)
    assert [e["name"] for e in entries] == ["cam0", "cam1"]
    for e in entries:
        # same seed, same bytes
        assert (outs[0] / e["file"]).read_bytes() == (outs[1] / e["file"]).read_bytes()
        cap = cv2.VideoCapture(str(outs[0] / e["file"]))
        n = 0
        while cap.read()[0]:
            n += 1
        assert n == 6
        times = np.loadtxt(outs[0] / e["times"], dtype=np.float64)
        np.testing.assert_allclose(times - t0, np.arange(6) / 15.0, atol=2e-6)
        label = cv2.imread(str(outs[0] / e["labels_dir"] / "000003.png"), cv2.IMREAD_UNCHANGED)
        t3 = t0 + 3 / 15.0  # the frame time record_cameras used
        ref = CameraRig(world, cams, get_render_style("makalii"), seed=5).render(t3, pose(t3))
        assert np.array_equal(label, ref[entries.index(e)].labels)
    chain = yaml.safe_load((outs[0] / "camchain.yaml").read_text())
    c1 = chain["cam1"]
    assert c1["camera_model"] == "pinhole" and c1["distortion_model"] == "radtan"
    assert c1["resolution"] == [240, 150]
    np.testing.assert_allclose(c1["intrinsics"], cams[1].model.intrinsics)
    np.testing.assert_allclose(c1["T_cam_imu"], invert_T(cams[1].T_vehicle_cam()) @ T_vehicle_imu, atol=1e-12)
    # the port camera looks left: its optical axis is the vehicle's +y
    np.testing.assert_allclose(np.asarray(entries[1]["T_vehicle_sensor"])[:3, 2], [0, 1, 0], atol=0.06)


def test_non_finite_pose_gives_a_black_background_frame_and_a_count():
    rig = CameraRig(open_sea(), default_cameras(1, scale=0.25), seed=0)
    T = np.eye(4)
    T[0, 3] = np.nan
    frame = rig.render(0.0, T)[0]
    assert rig.counters["bad_pose"] == 1
    assert (frame.labels == BACKGROUND).all() and not frame.image_bgr.any()
    good = rig.render(0.0, np.eye(4))[0]
    assert set(np.unique(good.labels)) == {WATER, SKY}


def test_png_mode_is_lossless_and_opens_like_a_video(tmp_path):
    world = shore_world()
    cams = default_cameras(1, scale=0.25)
    rig = CameraRig(world, cams, get_render_style("anahulu"), seed=9)
    pose = lambda t: T_from_xyz_rpy(0.5 * t, 0.0, 2.0, 0.0, 0.0, 0.05)  # noqa: E731
    entry = record_cameras(rig, pose, 0.0, 0.2, tmp_path, np.eye(4), video="png", label_every=2)[0]
    assert entry["file"] == "cam0/%06d.png" and entry["label_every"] == 2
    cap = cv2.VideoCapture(str(tmp_path / entry["file"]))
    frames = []
    while True:
        ok, image = cap.read()
        if not ok:
            break
        frames.append(image)
    assert len(frames) == 3
    rig2 = CameraRig(world, cams, get_render_style("anahulu"), seed=9)
    again = rig2.render_camera(0, 2 / 15.0, pose(2 / 15.0), frame_index=2)
    assert np.array_equal(frames[2], again.image_bgr)
    assert sorted(p.name for p in (tmp_path / "cam0_labels").iterdir()) == ["000000.png", "000002.png"]


def test_long_missions_get_the_reduced_rig():
    short, long = get_cameras(120.0), get_cameras(18 * 60.0, count=1)
    assert [c.name for c in short] == ["cam0", "cam1", "cam2"]
    assert (short[0].model.width, short[0].model.height, short[0].fps) == (960, 600, 15.0)
    assert len(long) == 1 and (long[0].model.width, long[0].model.height, long[0].fps) == (480, 300, 3.75)
    # same lens: the principal ray and the horizontal field of view are kept
    fu, _, pu, _ = long[0].model.intrinsics
    assert fu == pytest.approx(280.0) and pu == pytest.approx((481.3 + 0.5) / 2 - 0.5)
