"""CPU segmenter boundaries: the sea horizon on the sky-water step when the water darkens and roughens
below it (as the simulator and real seas render it), and the waterline as one curve across columns."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.config import HorizonConfig, SegmenterConfig
from companion.vision.boundary import HORIZON, extract_boundary
from companion.vision.camera_model import pinhole_camera
from companion.vision.horizon import HorizonEstimator, horizon_dip_rad
from companion.vision.segment.cpu import _smooth_argmax, column_layers, reflection_gain
from companion.vision.segment import get_segmenter
from companion.vision.segment.base import LAND, SKY, WATER
from companion.vision.synthetic import level_rays, render_scene

CAMERA = pinhole_camera(960, 600, 560.0, dist=(-0.2, 0.05, 1e-4, -2e-4))


def graded_sea(roll_rad: float, pitch_rad: float, height_m: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sky brightening towards the horizon; below it water a step darker that keeps darkening with
    the depression angle (falling Fresnel reflectance) under ripples that grow towards the camera.
    Returns (image BGR, first water row per column)."""
    rays = level_rays(CAMERA, roll_rad, pitch_rad)
    elevation = np.arctan2(rays[..., 2], np.hypot(rays[..., 0], rays[..., 1]))
    below = -elevation - horizon_dip_rad(height_m)  # rad below the sea horizon (> 0: water)
    water = below > 0
    deg = np.degrees(np.abs(below))[..., None]
    rng = np.random.default_rng(seed)
    sky = np.array([200.0, 185.0, 170.0]) - 3.0 * deg
    ripple = cv2.GaussianBlur(rng.normal(0, 1, water.shape), (0, 0), 1.0)[..., None] * np.minimum(30.0, 15.0 * deg)
    sea = np.array([190.0, 175.0, 160.0]) - 25.0 * np.minimum(deg, 3.0) + ripple
    image = np.where(water[..., None], sea, sky) + rng.normal(0, 1.5, water.shape + (3,))
    return np.clip(image, 0, 255).astype(np.uint8), np.argmax(water, axis=0)


def test_sea_horizon_on_the_step_not_inside_the_darkening_water():
    """A constant-colour water model pulls the split several px into the darkening water (a pitch
    bias of -0.3..-0.5 deg on the simulator frames); the edge is where the smooth sky ends."""
    roll, pitch, height_m = np.radians(3.0), np.radians(-2.0), 2.0
    image, first_water = graded_sea(roll, pitch, height_m)
    labels = get_segmenter(SegmenterConfig(backend="cpu")).segment(image)
    boundary = extract_boundary(labels)
    horizon = boundary.select(HORIZON)
    assert len(horizon.cols) > 900
    row_err = horizon.rows - (first_water[horizon.cols] - 0.5)  # truth: edge between the two rows
    assert abs(np.median(row_err)) <= 0.5 and np.percentile(np.abs(row_err), 95) <= 1.5
    est = HorizonEstimator(HorizonConfig(), CAMERA, height_m).estimate(boundary)
    assert est.valid, est.reason
    assert abs(np.degrees(est.pitch_rad - pitch)) < 0.06 and abs(np.degrees(est.roll_rad - roll)) < 0.06


def _brute_force_path(score: np.ndarray, jump_cost: float, break_cost: float) -> np.ndarray:
    n, width = score.shape
    r = np.arange(n)
    penalty = np.minimum(jump_cost * np.abs(r[:, None] - r[None, :]), break_cost)
    value, back = score[:, 0].copy(), np.zeros((width, n), int)
    for c in range(1, width):
        cand = value[None, :] - penalty
        back[c] = np.argmax(cand, axis=1)
        value = cand[r, back[c]] + score[:, c]
    path = np.zeros(width, int)
    path[-1] = np.argmax(value)
    for c in range(width - 1, 0, -1):
        path[c - 1] = back[c, path[c]]
    return path


def _objective(score, path, jump_cost, break_cost) -> float:
    steps = np.minimum(jump_cost * np.abs(np.diff(path)), break_cost)
    return float(score[path, np.arange(score.shape[1])].sum() - steps.sum())


def test_smooth_waterline_is_the_optimal_path():
    rng = np.random.default_rng(3)
    for _ in range(5):
        score = rng.normal(0, 4, (41, 60)).cumsum(axis=0)
        fast = _smooth_argmax(score, 1.0, 15.0)
        best = _brute_force_path(score, 1.0, 15.0)
        assert abs(_objective(score, fast, 1.0, 15.0) - _objective(score, best, 1.0, 15.0)) < 1e-9


def test_waterline_one_curve_across_columns_but_occlusion_steps_stay():
    """Columns whose pixels wrongly favour land for 20 rows below the waterline (wave shadow, dark
    rock reflections) follow the coast when the step cost exceeds their gain; a headland that really
    steps the waterline 30 rows over a run of columns is kept."""
    h, width = 100, 80
    rows = np.arange(h)[:, None]
    coast = np.where(np.arange(width) < 50, 50, 20)  # occlusion step at column 50
    truth = np.where(rows < 10, 0, np.where(rows < coast, 1, 2))  # sky / land / water layers
    ll = np.stack([np.where(truth == k, 0.0, -1.0) for k in range(3)])
    for col in (12, 30):  # isolated columns: land-like water in rows [50, 70)
        ll[1, 50:70, col], ll[2, 50:70, col] = 0.0, -1.0
    _, w_free = column_layers(ll)
    _, w_smooth = column_layers(ll, jump_cost=1.0, break_cost=15.0)
    assert w_free[12] == 70 and w_free[30] == 70
    assert np.array_equal(w_smooth, coast)


@pytest.mark.parametrize(
    "foot_bgr, foot_top_m, water_bgr",
    [
        ((50.0, 60.0, 72.0), 2.0, None),  # dark rock under vegetation, deep blue water
        ((125.0, 150.0, 160.0), 0.6, (160.0, 150.0, 140.0)),  # thin beach over bright far water
    ],
    ids=["dark-rock", "thin-beach"],
)
def test_waterline_at_the_foot_of_rock_or_beach(foot_bgr, foot_top_m, water_bgr):
    """A band of dark grey-brown rock (Lab b* about +5: far from the vegetation colour, yet no
    daylight water is yellowish) or a thin sand beach above bright water (the vegetation-sand edge
    is stronger than the sand-water one) at the foot of the land: the waterline is the foot of the
    band, not its top."""
    height_m, wall_x_m = 2.0, 40.0
    image, truth = render_scene(CAMERA, 0.0, np.radians(1.0), height_m, wall_x_m=wall_x_m, seed=2)
    rays = level_rays(CAMERA, 0.0, np.radians(1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        z_at_wall_m = height_m + wall_x_m * rays[..., 2] / rays[..., 0]
    foot = (truth == LAND) & (z_at_wall_m < foot_top_m)
    rng = np.random.default_rng(5)
    if water_bgr is not None:
        water = truth == WATER
        image[water] = np.clip(np.array(water_bgr) + rng.normal(0, 8, (water.sum(), 1)), 0, 255).astype(np.uint8)
    image[foot] = np.clip(np.array(foot_bgr) + rng.normal(0, 6, (foot.sum(), 3)), 0, 255).astype(np.uint8)
    assert foot.sum() > 960 * 6  # a band 7-20 rows tall
    labels = get_segmenter(SegmenterConfig(backend="cpu")).segment(image)
    err = np.abs(extract_boundary(labels).rows_by_column() - extract_boundary(truth).rows_by_column())
    assert np.nanmedian(err) <= 1.0 and np.nanpercentile(err, 95) <= 3.0


def mirrored_bank(fresnel: float, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A vegetated bank 4 m tall with a sand beach at its foot standing in calm water 60 m off, and its
    mirror image in the water: row wl + j shows the water body mixed by the Fresnel reflectance
    with the bank pixel at wl - 1 - j, beyond it with the sky, broken by ripples into patches
    (blocks of about 12 x 6 px) that reflect the sky instead of the bank and the dark water body
    instead of the sky. Returns (image BGR, labels)."""
    height_m, wall_x_m = 2.0, 60.0
    image, truth = render_scene(CAMERA, 0.0, np.radians(1.0), height_m, wall_x_m=wall_x_m, wall_top_m=4.0, seed=seed)
    rays = level_rays(CAMERA, 0.0, np.radians(1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        z_at_wall_m = height_m + wall_x_m * rays[..., 2] / rays[..., 0]
    rng = np.random.default_rng(seed)
    sand = (truth == LAND) & (z_at_wall_m < 1.5)
    image[sand] = np.clip(np.array([150.0, 195.0, 215.0]) + rng.normal(0, 6, (sand.sum(), 3)), 0, 255).astype(np.uint8)
    height, width = truth.shape
    waterline = extract_boundary(truth).rows_by_column()
    rows = np.arange(height)[:, None]
    first_water = np.ceil(waterline).astype(int)[None, :]
    source_row = np.clip(2 * first_water - 1 - rows, 0, height - 1)
    source = image[source_row, np.arange(width)[None, :]].astype(float)
    body = np.array([60.0, 70.0, 35.0])
    sky = np.array([235.0, 200.0, 160.0])
    ripple = cv2.resize(rng.random((height // 6, width // 12)), (width, height), interpolation=cv2.INTER_NEAREST) < 0.35
    mirrored = (truth[source_row, np.arange(width)[None, :]] == LAND)[..., None]
    reflected = np.where(mirrored, np.where(ripple[..., None], sky, source), np.where(ripple[..., None], body, sky))
    water = body + fresnel * (reflected - body) + rng.normal(0, 3, image.shape)
    image = np.where((truth == WATER)[..., None], np.clip(water, 0, 255), image).astype(np.uint8)
    return image, truth


def test_waterline_above_the_calm_water_mirror_image_of_the_bank():
    """Calm water mirrors the bank about the waterline, near the camera as a darker, duller copy
    (Fresnel reflectance about 0.45: grey, between the sand and the water body), patchy with
    reflected sky. Without the mirror term the boundary lies at the bottom of the mirror image
    (median 27 px, p95 37 px below the waterline); with it the bulk of the waterline is exact, while
    ripple-free stretches of the mirrored beach still pull single columns down (p95 about 14 px)."""
    image, truth = mirrored_bank(0.45)
    labels = get_segmenter(SegmenterConfig(backend="cpu")).segment(image)
    err = extract_boundary(labels).rows_by_column() - extract_boundary(truth).rows_by_column()
    assert np.isfinite(err).mean() > 0.95
    assert np.nanmedian(np.abs(err)) <= 3.0 and np.nanpercentile(np.abs(err), 95) <= 16.0, np.nanpercentile(
        err, [5, 50, 95]
    )
    assert np.mean(np.abs(err) <= 3.0) >= 0.6


def test_mirror_gain_peaks_at_the_mirror_row_and_ignores_uniform_or_unfit_columns():
    """reflection_gain on single columns (Lab, water body 0, unit water covariance): a textured land
    profile above row 20 and its Fresnel-darkened copy below it gain most at split 20; a uniform
    column (mirror-symmetric about any row) gains nothing, a brighter-than-its-source 'reflection'
    only where single pixels of the random texture happen to match (far below the true mirror)."""
    rng = np.random.default_rng(1)
    k = 40
    land = np.column_stack([rng.uniform(5, 15, k), rng.uniform(-8, 8, k), rng.uniform(6, 14, k)])
    textured = land.copy()
    textured[20:] = 0.45 * land[19::-1][: k - 20]  # row 20 + j mirrors row 19 - j
    uniform = np.tile([10.0, 0.0, 10.0], (k, 1))
    brighter = land.copy()
    brighter[20:] = 1.6 * land[19::-1][: k - 20]
    x = np.stack([textured, uniform, brighter], axis=1)  # (k, 3 columns, 3)
    gain = reflection_gain(x, np.zeros_like(x), np.eye(3), 0.6, 0.5, 12, np.ones((k, 3), bool), 4.5)
    assert np.argmax(gain[:, 0]) == 20 and gain[20, 0] > 12 * 5.0
    assert np.all(gain[:, 1] == 0.0)
    assert gain[15:26, 2].max() == 0.0 and gain[:, 2].max() < 0.25 * gain[20, 0]


def close_sunlit_beach(seed: int = 3, wet_rows: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A close view of a bank with no sky in view: vegetation over a tall sunlit sand beach (110 rows,
    bright at the top, darker towards the waterline) over dark calm water; with wet_rows > 0 the
    beach's last wet_rows rows instead darken and grey linearly to wet sand (Lab L* 46, b* 6 at the
    waterline, against L* 88, b* 25 dry). Returns (image, labels)."""
    rng = np.random.default_rng(seed)
    height, width = 600, 960
    cols, rows = np.arange(width), np.arange(height)[:, None]
    sand_top = (330 + 8 * np.sin(cols / 90.0)).astype(int)[None, :]
    waterline = (440 + 12 * np.sin(cols / 150.0 + 1.0)).astype(int)[None, :]
    truth = np.where(rows < waterline, LAND, WATER).astype(np.uint8)
    vegetation = np.array([45.0, 105.0, 50.0]) * (1 + 0.15 * rng.standard_normal((height, width, 1)))
    dry = np.array([175.0, 222.0, 235.0])
    if wet_rows > 0:
        wet = np.clip((rows - (waterline - wet_rows)) / wet_rows, 0, 1)[..., None]
        sand = dry + wet * (np.array([100.0, 110.0, 112.0]) - dry)
    else:
        sand = dry * (1 - 0.45 * np.clip((rows - sand_top) / (waterline - sand_top), 0, 1)[..., None] ** 2)
    sand = sand + rng.normal(0, 6, (height, width, 3))
    depth = np.clip((rows - waterline) / 160.0, 0, 1)[..., None]
    water = np.array([80.0, 88.0, 62.0]) * (1 - 0.2 * depth) + rng.normal(0, 4, (height, width, 3))
    image = np.where((rows < sand_top)[..., None], vegetation, np.where(truth[..., None] == LAND, sand, water))
    return np.clip(image, 0, 255).astype(np.uint8), truth


def test_close_sunlit_beach_without_sky_stays_land():
    """With no sky in view, the top layer (vegetation) is dropped as implausible sky; the river's
    beach below must not then be taken for water: the water model's colour trend is fitted to the
    water-coloured pixels only (with the sand in, it bent towards the beach and took it whole:
    median 112 px above the waterline before)."""
    image, truth = close_sunlit_beach()
    labels = get_segmenter(SegmenterConfig(backend="cpu")).segment(image)
    err = np.abs(extract_boundary(labels).rows_by_column() - extract_boundary(truth).rows_by_column())
    assert np.isfinite(err).mean() > 0.95
    assert np.nanmedian(err) <= 1.0 and np.nanpercentile(err, 95) <= 3.0, np.nanpercentile(err, [50, 95])
    sand_fit = SegmenterConfig(backend="cpu", cpu={"water_fit_max_b": 1e9})  # the old refit, for contrast
    old = extract_boundary(get_segmenter(sand_fit).segment(image)).rows_by_column()
    assert np.nanmedian(np.abs(old - extract_boundary(truth).rows_by_column())) > 50


def test_land_warmth_prior_ignores_a_dropped_sky_layer():
    """The land-warmth prior compares with the sky and water the frame has: a 'sky' layer that was
    dropped (vegetation filling the top of a close view, Lab b* 24) must not make sand (b* 20) pay."""
    from companion.vision.segment.cpu import CpuSegmenter, Gaussian

    seg = CpuSegmenter(SegmenterConfig(backend="cpu").cpu)
    model = lambda b: Gaussian(np.zeros((3, 4)), np.eye(4), np.array([50.0, 0.0, b, 2.0]))  # noqa: E731
    models = [model(24.0), model(20.0), model(5.0)]
    sand_b = np.array([20.0, 8.0])
    with_sky = seg._warmth_prior(sand_b, models, {0: True, 1: True, 2: True})
    without_sky = seg._warmth_prior(sand_b, models, {0: False, 1: True, 2: True})
    assert with_sky[0] < -10 and without_sky[0] == 0.0
    assert without_sky[1] == pytest.approx(-0.5 * (5.0 + 4.0 - 8.0) ** 2)


def test_dark_wet_beach_band_above_the_waterline_stays_land():
    """A beach that darkens and greys over its last 24 rows towards the water (wet sand, as the river
    renders show: L* 36-45, b* 5-10 within a few px of the waterline) is land down to the colour step
    into the water: the class models alone put the boundary 9 px up inside the wet band (median)."""
    image, truth = close_sunlit_beach(wet_rows=24)
    gt = extract_boundary(truth).rows_by_column()
    labels = get_segmenter(SegmenterConfig(backend="cpu")).segment(image)
    err = extract_boundary(labels).rows_by_column() - gt
    assert np.isfinite(err).mean() > 0.95
    assert np.nanmedian(np.abs(err)) <= 1.0 and np.nanpercentile(np.abs(err), 95) <= 3.0, np.nanpercentile(
        err, [5, 50, 95]
    )
    no_step = SegmenterConfig(backend="cpu", cpu={"waterline_step_ratio": 0.0})
    err_no_step = extract_boundary(get_segmenter(no_step).segment(image)).rows_by_column() - gt
    assert np.nanmedian(err_no_step) < -5.0


def test_cut_excursions_removes_narrow_drops_and_keeps_wide_steps():
    """A waterline with a 10-column drop of 25 rows (a mirror-image patch taken for land) and a
    200-column step of 40 rows (a nearer bank): opening at 15 columns removes the drop only; closing
    fills a 10-column notch; columns that are not valid are left alone."""
    from companion.vision.segment.cpu import cut_excursions

    rows = np.full(400, 300.0)
    rows[100:110] += 25.0
    rows[200:400] += 40.0
    valid = np.ones(400, bool)
    valid[50] = False
    rows[50] = 10.0
    opened = cut_excursions(rows, valid, 15)
    assert np.all(opened[95:115] == 300.0) and np.all(opened[200:] == 340.0) and opened[50] == 10.0
    notched = np.full(400, 300.0)
    notched[150:160] -= 20.0
    assert np.all(cut_excursions(notched, valid, 15, notches=True)[valid] == 300.0)
    assert np.array_equal(cut_excursions(rows, valid, 0), rows)


def test_waterline_under_a_calm_banks_mirror_image():
    """On the river the bank's foot continues below the waterline as its darkened mirror image; the
    full-res mirror term puts the waterline at the symmetry axis, not at the bottom of the image."""
    from companion.config import CpuSegmenterConfig
    from companion.sim.camera import CameraRig
    from companion.sim.camera_model import default_cameras, get_render_style
    from companion.sim.config import load_sim_config
    from companion.sim.mission import build_mission
    from companion.vision.seg_metrics import shoreline_errors_px

    config = load_sim_config("anahulu-short")
    mission = build_mission(config)
    t_s = config.t0_s + 20.0  # a tuning instant of bench/bench_vision.py
    rig = CameraRig(mission.world, default_cameras(1), get_render_style(config.preset), seed=config.seed)
    frame = rig.render(t_s, mission.vessel.pose_at(t_s))[0]
    p95 = {}
    for reach in (0, 10):
        seg = get_segmenter(SegmenterConfig(backend="cpu", cpu=CpuSegmenterConfig(reflection_refine_px=reach)))
        err, _ = shoreline_errors_px(seg.segment(frame.image_bgr), frame.labels)
        p95[reach] = float(np.percentile(err, 95))
    assert p95[10] <= 8.0 and p95[0] >= 2 * p95[10], p95  # 4 and 40 px


def test_a_dark_cliff_filling_the_top_of_the_view_is_land_not_sky():
    """A cliff face in its own shadow is smooth and grey like an overcast sky but far darker (a
    makalii frame's: L* 17, the skies of the simulator and the photographs 53-88): it stays land."""
    from camera_scenes import make_world
    from companion.config import CpuSegmenterConfig
    from companion.frames import T_from_xyz_rpy
    from companion.sim.camera import CameraRig
    from companion.sim.camera_model import PinholeRadtan, SimCamera, get_render_style

    world = make_world(lambda X, Y: np.clip((X - 14.0) * 6.0, -6.0, 80.0))
    world.material = np.where(world.ground_m > 0, 4, 0).astype(np.uint8)  # cliff rock
    spec = SimCamera(name="cam0", model=PinholeRadtan().scaled(0.5))
    style = get_render_style("makalii", sun_azimuth_enu_deg=0.0, sun_elevation_deg=20.0)  # behind the cliff
    frame = CameraRig(world, [spec], style, seed=3).render(2.0, T_from_xyz_rpy(0.0, 0.0, 2.0, 0.0, 0.0, 0.0))[0]
    cliff = frame.labels == LAND
    assert cliff.mean() > 0.4

    def sky_share(min_sky_lightness):
        seg = get_segmenter(SegmenterConfig(backend="cpu", cpu=CpuSegmenterConfig(min_sky_lightness=min_sky_lightness)))
        return float((seg.segment(frame.image_bgr)[cliff] == SKY).mean())

    assert sky_share(35.0) <= 0.01  # 0.0
    assert sky_share(0.0) > 0.5  # the rule off: 1.0, all sky
