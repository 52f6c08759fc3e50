"""Vision front-end: segmentation, boundary, horizon attitude and shoreline range on images with
known geometry (rendered here from a pinhole camera), and the horizon on the real photographs."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pydantic
import pytest

from companion.config import CpuSegmenterConfig, HorizonConfig, SegmenterConfig, ShorelineConfig, VisionConfig
from companion.frames import T_from_xyz_rpy, rot_from_rpy
from companion.vision import eval_seg
from companion.vision.boundary import COASTLINE, HORIZON, extract_boundary
from companion.vision.camera_model import R_FLU_OPTICAL, T_vehicle_optical_from_body, pinhole_camera
from companion.vision.horizon import HorizonEstimator, check_fit, fit_line_ransac, horizon_dip_rad
from companion.vision.seg_metrics import SegScores, horizon_rows_from_mask
from companion.vision.segment import get_segmenter
from companion.vision.segment.base import BACKGROUND, LAND, SKY, WATER, labels_from_water_sky
from companion.vision.shoreline import ShorelineProjector, vehicle_attitude_from_camera
from companion.vision.synthetic import LAND_BGR, SKY_BGR, render_scene

CAMERA = pinhole_camera(960, 600, 620.0, dist=(-0.12, 0.03, 0.0005, -0.0003))
render = render_scene


# ----- labels and boundary ------------------------------------------------------------------------


def test_background_strip_rule_keeps_thin_water_sky_gaps_only():
    water = np.zeros((20, 3), bool)
    sky = np.zeros((20, 3), bool)
    sky[:8], water[10:] = True, True  # column gap of 2 rows between sky and water
    water[:, 2], sky[:, 2] = False, False
    sky[:5, 2], water[12:, 2] = True, True  # gap of 7 rows: land
    labels = labels_from_water_sky(water, sky, strip_max_px=3)
    assert (labels[8:10, :2] == BACKGROUND).all()
    assert (labels[5:12, 2] == LAND).all()
    assert (labels[:8, 0] == SKY).all() and (labels[10:, 0] == WATER).all()


def test_boundary_is_midpoint_and_labelled_coast_or_horizon():
    labels = np.full((10, 4), WATER, np.uint8)
    labels[:4, 0] = SKY  # direct water-sky edge below row 3 -> 3.5, horizon
    labels[:2, 1], labels[2:5, 1] = SKY, LAND  # water-land below row 4 -> 4.5, coastline
    labels[:3, 2], labels[3:5, 2] = SKY, BACKGROUND  # strip: midpoint of sky bottom 2 and water top 5
    labels[:, 3] = LAND  # no water: no point
    b = extract_boundary(labels)
    assert b.cols.tolist() == [0, 1, 2]
    assert b.rows.tolist() == [3.5, 4.5, 3.5]
    assert b.kind.tolist() == [HORIZON, COASTLINE, HORIZON]


def test_water_margin_gives_sub_pixel_rows_where_the_edge_is_direct():
    """Margin = row - edge: the crossing is the edge itself (not the half-pixel midpoint); the
    column with a background strip keeps its midpoint."""
    edges = np.array([3.2, 6.7, 4.0])
    margin = (np.arange(10)[:, None] - edges[None, :]).astype(np.float32)
    labels = np.where(margin > 0, WATER, SKY).astype(np.uint8)
    labels[3:5, 2] = BACKGROUND  # strip above the water (top row 5) in column 2
    b = extract_boundary(labels, margin)
    assert b.rows == pytest.approx([3.2, 6.7, 3.5])
    assert extract_boundary(labels).rows.tolist() == [3.5, 6.5, 3.5]


# ----- horizon attitude ---------------------------------------------------------------------------


@pytest.mark.parametrize("roll_deg, pitch_deg", [(4.0, -2.0), (-7.5, 3.0)])
def test_horizon_gives_known_roll_and_pitch(roll_deg, pitch_deg):
    height_m = 2.5
    image, truth = render(CAMERA, np.radians(roll_deg), np.radians(pitch_deg), height_m)
    labels = get_segmenter(SegmenterConfig(backend="cpu")).segment(image)
    assert np.mean(labels == truth) > 0.995
    est = HorizonEstimator(HorizonConfig(), CAMERA, height_m).estimate(extract_boundary(labels))
    assert est.valid, est.reason
    sigma_deg = np.degrees(np.sqrt(np.diag(est.cov_rp_rad2)))
    assert abs(np.degrees(est.roll_rad) - roll_deg) < 0.1
    assert abs(np.degrees(est.pitch_rad) - pitch_deg) < 0.1
    assert (sigma_deg > 0).all() and (sigma_deg < 0.1).all()


def test_horizon_from_exact_points_includes_the_dip():
    height_m = 30.0  # dip 0.176 deg, well above the fit noise
    _, truth = render(CAMERA, np.radians(1.0), np.radians(0.5), height_m)
    est = HorizonEstimator(HorizonConfig(), CAMERA, height_m).estimate(extract_boundary(truth))
    assert est.valid
    assert abs(np.degrees(est.pitch_rad) - 0.5) < 0.02
    wrong = HorizonEstimator(HorizonConfig(), CAMERA, 0.0).estimate(extract_boundary(truth))
    assert abs(np.degrees(wrong.pitch_rad) - 0.5 + np.degrees(horizon_dip_rad(height_m))) < 0.02


def test_curved_or_sparse_boundary_is_rejected():
    cols = np.arange(960.0)
    bowed = np.column_stack([cols, 300 + 2e-4 * (cols - 480) ** 2])  # 46 px sagitta
    fit = fit_line_ransac(bowed, 2.0, 200)

    assert check_fit(fit, len(bowed), 960, HorizonConfig()) != ""
    labels = np.full((600, 960), LAND, np.uint8)
    labels[500:, :100] = WATER  # a corner of water: far too little horizon
    labels[:50] = SKY
    est = HorizonEstimator(HorizonConfig(), CAMERA, 2.0).estimate(extract_boundary(labels))
    assert not est.valid and est.reason


def test_straight_run_over_part_of_a_ragged_edge_is_rejected_by_the_inlier_fraction():
    """A harbour front or canal (real photos example_01 / example_05): the water's upper edge is
    straight over ~45 % of the width (a quay, a roofline, a clamp of the segmenter) and ragged
    elsewhere. The straight run alone passes the count, span, rms and sagitta checks; only the
    fraction of all boundary points keeps it from being reported as the horizon."""
    rng = np.random.default_rng(1)
    cols = np.arange(512.0)
    rows = 130 + 40 * np.sin(cols / 23.0) + rng.normal(0, 15, len(cols))  # ragged: boats, walls
    run = (cols >= 272) & (cols < 500)  # 228 columns, 45 %
    rows[run] = 217 + rng.normal(0, 0.3, run.sum())
    points = np.column_stack([cols, rows])
    fit = fit_line_ransac(points, 2.0, 200)
    n_in = int(fit.inliers.sum())
    assert fit.inliers[run].mean() > 0.95 and n_in < 0.5 * len(points)
    consensus_only = HorizonConfig(min_inlier_fraction=0.0)
    assert check_fit(fit, len(points), 512, consensus_only) == ""  # the consensus set looks perfect
    assert check_fit(fit, len(points), 512, HorizonConfig()).startswith("inlier fraction")


# ----- shoreline ------------------------------------------------------------------------------------


def test_shoreline_range_of_exact_coast_pixels():
    height_m, wall_x_m = 2.0, 60.0
    roll, pitch = np.radians(2.0), np.radians(1.5)
    _, truth = render(CAMERA, roll, pitch, height_m, wall_x_m=wall_x_m)
    coast = extract_boundary(truth).select(COASTLINE)
    projector = ShorelineProjector(
        ShorelineConfig(), CAMERA, T_vehicle_optical_from_body(T_from_xyz_rpy(0, 0, height_m, 0, 0, 0))
    )
    pts = projector.project(coast.uv, roll, pitch)
    assert len(pts) > 900
    # the half-pixel boundary sits on the wall foot within the range change of half a pixel
    assert np.median(np.abs(pts.p_level_m[:, 0] - wall_x_m)) < 0.02 * wall_x_m
    assert np.all(pts.range_sigma_m > 0)


def test_shoreline_pipeline_range_within_uncertainty_and_sigma_grows_with_range():
    height_m, wall_x_m = 2.0, 40.0
    image, _ = render(CAMERA, 0.0, np.radians(2.0), height_m, wall_x_m=wall_x_m)
    labels = get_segmenter(SegmenterConfig(backend="cpu")).segment(image)
    coast = extract_boundary(labels).select(COASTLINE)
    # camera pitched 2 deg down on a level vehicle: the mount carries the pitch
    T_vehicle_camera = T_vehicle_optical_from_body(T_from_xyz_rpy(0.3, 0, height_m, 0, np.radians(2.0), 0))
    pts = ShorelineProjector(ShorelineConfig(), CAMERA, T_vehicle_camera).project(coast.uv, 0.0, 0.0)
    x_err = pts.p_level_m[:, 0] - 0.3 - wall_x_m
    assert len(pts) > 900
    assert abs(np.median(x_err)) < 2 * np.median(pts.range_sigma_m)
    near = ShorelineProjector(ShorelineConfig(), CAMERA, T_vehicle_camera).project(np.array([[480.0, 500.0]]), 0, 0)
    far = ShorelineProjector(ShorelineConfig(), CAMERA, T_vehicle_camera).project(np.array([[480.0, 305.0]]), 0, 0)
    ratio = far.range_m[0] / near.range_m[0]
    assert ratio > 5 and far.range_sigma_m[0] / near.range_sigma_m[0] > 1.5 * ratio  # faster than range


def test_vehicle_attitude_from_a_pitched_camera_mount():
    R_vehicle_optical = rot_from_rpy(0.0, np.radians(5.0), 0.0) @ R_FLU_OPTICAL
    roll, pitch = vehicle_attitude_from_camera(np.radians(1.0), np.radians(7.0), R_vehicle_optical)
    assert abs(np.degrees(pitch) - 2.0) < 0.05 and abs(np.degrees(roll) - 1.0) < 0.05


# ----- failures -----------------------------------------------------------------------------------


def test_image_without_water_is_a_failure_not_a_crash():
    rng = np.random.default_rng(1)
    image = np.empty((600, 960, 3), np.uint8)
    image[:200] = SKY_BGR
    image[200:] = np.clip(LAND_BGR + rng.normal(0, 25, (400, 960, 3)) + np.array([0, 20, 40]), 0, 255)
    segmenter = get_segmenter(SegmenterConfig(backend="cpu"))
    labels = segmenter.segment(image)
    assert not (labels == WATER).any()
    boundary = extract_boundary(labels)
    assert len(boundary.cols) == 0
    assert not HorizonEstimator(HorizonConfig(), CAMERA, 2.0).estimate(boundary).valid
    projector = ShorelineProjector(ShorelineConfig(), CAMERA, T_vehicle_optical_from_body(np.eye(4)), 2.0)
    assert len(projector.project(boundary.uv, 0, 0)) == 0
    scores = SegScores()
    scores.add(labels, 0.01)
    assert scores.summary()["failure_rate"] == 1.0


def test_wrong_input_is_a_clear_error_and_a_tiny_image_is_background():
    segmenter = get_segmenter(SegmenterConfig(backend="cpu"))
    with pytest.raises(ValueError, match="uint8"):
        segmenter.segment(np.zeros((10, 10, 3), np.float32))
    labels = segmenter.segment(np.zeros((0, 960, 3), np.uint8))
    assert labels.shape == (0, 960) and segmenter.counters["bad_input"] == 1
    assert len(extract_boundary(labels).cols) == 0
    assert (segmenter.segment(np.zeros((8, 8, 3), np.uint8)) == BACKGROUND).all()


# ----- evaluation command ----------------------------------------------------------------------------


def test_eval_seg_on_rendered_frames(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    for i, (roll, wall) in enumerate([(3.0, 80.0), (-2.0, None)]):
        image, truth = render(CAMERA, np.radians(roll), np.radians(1.0), 2.0, wall_x_m=wall, seed=i)
        truth[truth == BACKGROUND] = 255
        cv2.imwrite(str(tmp_path / "images" / f"f{i}.png"), image)
        cv2.imwrite(str(tmp_path / "labels" / f"f{i}.png"), truth)
    parser = __import__("argparse").ArgumentParser()
    eval_seg.add_arguments(parser)
    assert eval_seg.run(parser.parse_args([str(tmp_path), "--json", "--backend", "cpu"])) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert summary["images"] == 2 and summary["failure_rate"] == 0.0
    assert summary["miou"] > 0.95 and summary["shoreline_p95_px"] < 3.0


def test_eval_seg_per_source_split_and_overlays(tmp_path, capsys):
    """A folder of sources: a table per source and subset, only the split's stems of a listed
    source, every image of an unlisted one, and an overlay per image with the wrong pixels red."""
    for source, stems in (("sea", ("d1", "d2", "n1")), ("lake", ("x",))):
        for folder in ("images", "labels"):
            (tmp_path / "data" / source / folder).mkdir(parents=True)
        for i, stem in enumerate(stems):
            image, truth = render(CAMERA, np.radians(2.0 * i), np.radians(1.0), 2.0, wall_x_m=60.0, seed=i)
            truth[truth == BACKGROUND] = 255
            truth[:40] = WATER  # a wrong label: the prediction disagrees there
            cv2.imwrite(str(tmp_path / "data" / source / "images" / f"{stem}.png"), image)
            cv2.imwrite(str(tmp_path / "data" / source / "labels" / f"{stem}.png"), truth)
    splits = {"sources": {"sea": {"train": ["d1"], "test": ["d2", "n1"]}}}
    splits["subsets"] = {"sea": {"d": "day", "n": "night"}}
    (tmp_path / "splits.json").write_text(json.dumps(splits))
    parser = __import__("argparse").ArgumentParser()
    eval_seg.add_arguments(parser)
    argv = [str(tmp_path / "data"), "--split", "test", "--splits", str(tmp_path / "splits.json"), "--backend", "cpu"]
    assert eval_seg.run(parser.parse_args([*argv, "--json", "--overlays", str(tmp_path / "ov")])) == 0
    out = json.loads(capsys.readouterr().out)
    groups = {name: g["images"] for name, g in out["groups"].items()}
    assert groups == {"all": 3, "sea": 2, "lake": 1, "sea day": 1, "day": 1, "sea night": 1, "night": 1}
    assert sorted(out["images"]) == ["lake/x.png", "sea/d2.png", "sea/n1.png"]
    assert out["groups"]["all"]["water_iou"] < 0.99  # the 40 wrong rows count
    overlay = cv2.imread(str(tmp_path / "ov" / "sea_d2.jpg"))
    assert overlay.shape == (400, 1280, 3)  # prediction | truth, each 640 wide
    red = (overlay[..., 2] > 200) & (overlay[..., 1] < 60) & (overlay[..., 0] < 60)
    assert red[:25, :640].mean() > 0.9 and red[100:, :640].mean() < 0.05


# ----- real photographs ---------------------------------------------------------------------------


def test_cpu_horizon_on_real_photographs(shared_data):
    """The IMU horizon of the ViCoS photos against the water's upper edge: where the far edge is a
    distant straight shore (example_03) it must meet the targets (row p95 <= 5 px, roll <= 1 deg);
    the harbour front (example_01, jagged reflections, 13 px below the IMU horizon on the left) and
    the canal (example_05, walls) are not horizons and must be rejected, not reported wrong."""
    summary, rows = eval_seg.evaluate_dir(
        shared_data / "maritime", get_segmenter(SegmenterConfig(backend="cpu")), HorizonConfig()
    )
    assert summary["failure_rate"] == 0.0
    assert rows["example_03.jpg"]["horizon_row_p95_px"] <= 5.0
    assert rows["example_03.jpg"]["horizon_roll_err_deg"] <= 1.0
    for name in ("example_01.jpg", "example_05.jpg"):
        assert rows[name]["horizon"].startswith("rejected"), rows[name]


def test_cpu_finds_a_hazy_sea_horizon_far_below_its_layer_split():
    """makalii at 62.5 s, starboard camera: open sea under a hazy sky. The layer split lies 40-100 px
    above the horizon in the middle columns; a search reaching only 3 % below it missed the horizon
    there (p95 242 px, 62 % of the columns)."""
    from companion.sim import camera as sim_camera
    from companion.sim.camera_model import default_cameras, get_render_style
    from companion.sim.config import load_sim_config
    from companion.sim.mission import build_mission
    from companion.vision.seg_metrics import shoreline_errors_px

    config = load_sim_config("makalii-short")
    mission = build_mission(config)
    rig = sim_camera.CameraRig(mission.world, default_cameras(3), get_render_style(config.preset), seed=config.seed)
    t_s = config.t0_s + 62.5
    frame = rig.render(t_s, mission.vessel.pose_at(t_s))[2]
    assert (extract_boundary(frame.labels).kind == HORIZON).mean() > 0.99  # sky on water only
    err, _ = shoreline_errors_px(get_segmenter(SegmenterConfig(backend="cpu")).segment(frame.image_bgr), frame.labels)
    assert len(err) == frame.labels.shape[1] and np.percentile(err, 95) <= 3.0


def test_horizon_mask_rows():
    mask = np.zeros((10, 5), np.uint8)
    mask[6:, :] = 1
    mask[:, 4] = 0
    rows = horizon_rows_from_mask(mask)
    assert rows[:4].tolist() == [5.5] * 4 and np.isnan(rows[4])


def test_horizon_scores_count_every_rejection_by_its_reason():
    mask = np.zeros((100, 200), np.uint8)
    mask[40:] = 1  # horizon at the edge between rows 39 and 40
    level = np.where(np.arange(100)[:, None] >= 40, WATER, SKY) * np.ones((1, 200), np.uint8)
    scores = SegScores()
    scores.add(level.astype(np.uint8), 0.01, horizon_mask=mask)
    scores.add(np.full((100, 200), WATER, np.uint8), 0.01, horizon_mask=mask)  # no boundary
    short = np.full((100, 200), LAND, np.uint8)
    short[40:, :40] = WATER  # a boundary over a fifth of the width
    row = scores.add(short, 0.01, horizon_mask=mask)
    summary = scores.summary()
    assert row["horizon"] == "rejected: inliers span 39 px < 0.40 of the width"
    assert summary["horizon_rejected"] == 2 and summary["horizon_row_p95_px"] == pytest.approx(0.0, abs=1e-6)
    assert summary["horizon_reject_reasons"] == {"inliers span": 1, "no line": 1}


def test_cpu_frame_rate_960x600():
    """Throughput on one core by the process's CPU time (other processes on a shared machine do not
    count); the >= 15 FPS target is measured in bench/bench_vision.py, here a floor with margin."""
    image, _ = render(CAMERA, 0.0, 0.0, 2.0, wall_x_m=100.0)
    segmenter = get_segmenter(SegmenterConfig(backend="cpu"))
    segmenter.segment(image)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        start = time.process_time()
        for _ in range(5):
            segmenter.segment(image)
        fps = 5 / (time.process_time() - start)
    finally:
        cv2.setNumThreads(threads)
    assert fps > 10.0, fps


def test_vision_config_defaults_validate():
    config = VisionConfig.model_validate({"segmenter": {"backend": "cpu", "cpu": {"work_width_px": 128}}})
    assert isinstance(config.segmenter.cpu, CpuSegmenterConfig)
    with pytest.raises(pydantic.ValidationError):
        VisionConfig.model_validate({"segmenter": {"backend": "yolo"}})
