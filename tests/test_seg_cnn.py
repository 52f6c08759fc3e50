"""The `cnn` segmenter: the shipped ONNX model on a real photograph, clear errors for a missing or
corrupt model file, determinism, the ONNX export equal to torch, the splits and the training command."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from companion.vision.boundary import extract_boundary
from companion.vision.camera_model import pinhole_camera
from companion.config import CnnSegmenterConfig, InputError, SegmenterConfig
from companion.vision.seg_metrics import SegScores
from companion.vision.segment import get_segmenter
from companion.vision.segment.base import WATER
from companion.vision.segment.cnn import DEFAULT_MODEL, CnnSegmenter, load_session
from companion.vision.segtrain.augment import augment
from companion.vision.segtrain.splits import DEFAULT_DATA, SPLITS, image_path, load_splits
from companion.vision.synthetic import render_scene

CAMERA = pinhole_camera(960, 600, 620.0, dist=(-0.12, 0.03, 0.0005, -0.0003))
REAL = DEFAULT_DATA
needs_real = pytest.mark.skipif(not (REAL / "oasis").is_dir(), reason=f"{REAL} (the real photographs) is absent")


@pytest.fixture(scope="module")
def segmenter() -> CnnSegmenter:
    return CnnSegmenter(CnnSegmenterConfig())


@needs_real
def test_shipped_model_segments_real_photographs(segmenter):
    """The first two validation photographs of each source (the old cpu backend scores mIoU ~0.6 on
    such photographs): pooled mIoU and water IoU, and water found in every one (the 5000-step model:
    0.847 at the least, modd_15)."""
    scores = SegScores()
    for source, by_split in load_splits()["sources"].items():
        for stem in by_split["val"][:2]:
            image = cv2.imread(str(image_path(REAL / source / "images", stem)))
            truth = cv2.imread(str(REAL / source / "labels" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            row = scores.add(segmenter.segment(image), 0.0, truth)
            assert row["water_iou"] > 0.8, (source, stem, row)
    summary = scores.summary()
    assert summary["images"] == 6 and summary["failure_rate"] == 0.0
    assert summary["miou"] > 0.85 and summary["water_iou"] > 0.9, summary


def test_shipped_model_finds_water_and_sky_on_a_rendered_scene(segmenter):
    image, truth = render_scene(CAMERA, 0.03, 0.01, 2.0, wall_x_m=150.0)
    scores = SegScores()
    scores.add(segmenter.segment(image), 0.0, truth)
    assert scores.summary()["water_iou"] > 0.9 and scores.summary()["sky_iou"] > 0.9


def test_water_margin_is_positive_exactly_on_water_and_refines_the_boundary(segmenter):
    image, truth = render_scene(CAMERA, 0.03, 0.01, 2.0)
    labels, margin = segmenter.segment_with_margin(image)
    assert margin.shape == labels.shape and np.array_equal(labels == WATER, margin >= 0)
    coarse, fine = extract_boundary(labels).rows, extract_boundary(labels, margin).rows
    assert np.abs(fine - coarse).max() <= 0.5 and np.mean(fine % 1 != 0.5) > 0.9


def test_flip_average_is_mirror_symmetric_and_differs_from_one_pass(segmenter):
    image = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    assert segmenter.flip_average  # the default
    logits = segmenter.logits(image)
    assert np.allclose(logits, segmenter.logits(np.ascontiguousarray(image[:, ::-1]))[..., ::-1], atol=1e-5)
    one_pass = CnnSegmenter(CnnSegmenterConfig(flip_average=False))
    assert np.abs(logits - one_pass.logits(image)).max() > 0.1


def test_segmentation_is_deterministic(segmenter):
    image, _ = render_scene(CAMERA, -0.05, 0.0, 3.0, seed=4)
    first = segmenter.segment(image)
    assert np.array_equal(first, segmenter.segment(image))
    assert np.array_equal(first, CnnSegmenter(CnnSegmenterConfig()).segment(image))


def test_the_default_backend_is_the_shipped_cnn():
    assert DEFAULT_MODEL.is_file() and DEFAULT_MODEL.stat().st_size < 20e6
    assert get_segmenter(SegmenterConfig()).name == "cnn"
    provenance = json.loads(DEFAULT_MODEL.with_suffix(".json").read_text())
    assert provenance["train_config"]["seed"] == 0 and provenance["split_hash"]


def test_missing_or_corrupt_model_file_is_a_clear_error_naming_it(tmp_path):
    missing = tmp_path / "nowhere.onnx"
    with pytest.raises(InputError, match="nowhere.onnx: no such file"):
        load_session(missing)
    with pytest.raises(ValidationError, match="nowhere.onnx"):
        CnnSegmenterConfig(model_path=missing)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(DEFAULT_MODEL.read_bytes()[:500])
    with pytest.raises(InputError, match=f"{corrupt}: not a loadable ONNX model"):
        CnnSegmenter(CnnSegmenterConfig(model_path=corrupt))


def test_a_tiny_image_is_background_with_a_counter(segmenter):
    labels = segmenter.segment(np.zeros((8, 8, 3), np.uint8))
    assert (labels == 3).all() and segmenter.counters["bad_input"] >= 1
    with pytest.raises(ValueError, match="uint8"):
        segmenter.segment(np.zeros((40, 40, 3), np.float32))


def test_augmentation_is_seeded_and_keeps_labels_on_the_image():
    image, labels = render_scene(CAMERA, 0.0, 0.0, 2.0, wall_x_m=100.0)
    a = augment(np.random.default_rng(5), image, labels, (128, 96))
    b = augment(np.random.default_rng(5), image, labels, (128, 96))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert a[0].shape == (96, 128, 3) and a[1].shape == (96, 128)
    assert set(np.unique(a[1])) <= {0, 1, 2, 3, 255}
    for seed in range(6):  # sky stays above water in every variant (tilt <= ~20 deg keeps the order per column)
        _, lab = augment(np.random.default_rng(seed), image, labels, (128, 96))
        rows = np.arange(96)[:, None]
        sky_rows, water_rows = np.where(lab == 1, rows, -1).max(axis=0), np.where(lab == 0, rows, 999).min(axis=0)
        both = (sky_rows >= 0) & (water_rows < 999)
        assert (sky_rows[both] < water_rows[both]).mean() > 0.9


def test_night_augmentation_darkens_and_the_default_keeps_earlier_seeds():
    image, labels = render_scene(CAMERA, 0.0, 0.0, 2.0, wall_x_m=100.0)
    day = [augment(np.random.default_rng(s), image, labels, (128, 96))[0].mean() for s in range(8)]
    night = [augment(np.random.default_rng(s), image, labels, (128, 96), night_p=1.0)[0].mean() for s in range(8)]
    assert np.median(night) < 0.5 * np.median(day)
    a = augment(np.random.default_rng(3), image, labels, (128, 96))
    b = augment(np.random.default_rng(3), image, labels, (128, 96), night_p=0.0, invert_p=0.0)
    assert np.array_equal(a[0], b[0])


def test_bad_class_weights_are_refused_before_any_work(tmp_path):
    from companion import cli

    assert cli.main(["train-seg", "--class-weights", "1,0,2", "--data", str(tmp_path / "none")]) == 2


def test_the_split_file_keeps_every_stem_in_one_split():
    splits = load_splits()
    for source, by_split in splits["sources"].items():
        stems = [s for split in SPLITS for s in by_split[split]]
        assert len(stems) == len(set(stems)), source
        assert by_split["test"] and by_split["train"]
    assert "infml-hdd-ir" not in splits["sources"]  # infrared: never trained on


def test_an_unknown_split_is_an_error_naming_the_file(tmp_path):
    bad = tmp_path / "s.json"
    bad.write_text(json.dumps({"sources": {"oasis": {"training": ["type1_001"]}}}))
    with pytest.raises(InputError, match=r"s\.json: source oasis has unknown splits \['training'\]"):
        load_splits(bad)


@needs_real
def test_every_listed_stem_has_its_photograph_and_labels():
    for source, by_split in load_splits()["sources"].items():
        images = {p.stem for p in (REAL / source / "images").iterdir()}
        labels = {p.stem for p in (REAL / source / "labels").iterdir()}
        listed = {s for split in SPLITS for s in by_split[split]}
        assert listed <= images & labels and listed == images, source


def test_train_seg_writes_a_model_equal_to_torch_and_its_provenance(tmp_path):
    torch = pytest.importorskip("torch", reason="torch is only in the optional 'models' extra")
    pytest.importorskip("onnx", reason="the ONNX export needs the onnx package (the 'models' extra)")
    from companion import cli
    from companion.vision.segtrain.model import SegNet

    for i, split in enumerate(("train", "val")):  # a source of rendered scenes, one per split
        image, labels = render_scene(CAMERA, 0.02 * i, 0.0, 2.0, wall_x_m=80.0, seed=i)
        for folder, data in (("images", image), ("labels", np.where(labels == 3, 255, labels).astype(np.uint8))):
            (tmp_path / "src" / folder).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(tmp_path / "src" / folder / f"{split}.png"), data)
    (tmp_path / "splits.json").write_text(json.dumps({"sources": {"src": {"train": ["train"], "val": ["val"]}}}))
    argv = ["train-seg", "--data", str(tmp_path), "--splits", str(tmp_path / "splits.json"), "--out", str(tmp_path)]
    argv += ["--steps", "2", "--batch", "2", "--input", "64x48", "--sim-instants", "0", "--synthetic", "1"]
    argv += ["--class-weights", "1,1,2", "--night-share", "0.5", "--invert-grey", "0.5"]
    assert cli.main(argv) == 0
    record = json.loads((tmp_path / "segnet.json").read_text())
    assert record["train_config"]["steps"] == 2 and record["train_images"] == {"real": 1, "simulator": 1}
    assert record["train_config"]["class_weights"] == [1.0, 1.0, 2.0] and record["train_config"]["night_share"] == 0.5
    assert record["command"].startswith("companion train-seg --data") and "--night-share 0.5" in record["command"]
    assert set(record["validation"]) == {"all", "src"} and record["validation"]["src"]["images"] == 1
    segmenter = CnnSegmenter(CnnSegmenterConfig(model_path=tmp_path / "segnet.onnx"))
    assert segmenter.input_wh == (64, 48) and segmenter.segment(np.zeros((60, 80, 3), np.uint8)).shape == (60, 80)
    # the ONNX Runtime path equals torch on the trained weights (the final checkpoint)
    model = SegNet()
    model.load_state_dict(torch.load(tmp_path / "segnet.ckpt.pt"))
    x = np.random.default_rng(0).random((1, 3, 48, 64), dtype=np.float32)
    with torch.no_grad():
        expected = model.eval()(torch.from_numpy(x)).numpy()
    got = segmenter.session.run(None, {segmenter.input_name: x})[0]
    assert got.shape == (1, 3, 48, 64) and np.abs(expected).max() > 0.1
    assert np.abs(got - expected).max() < 1e-4 * max(1.0, np.abs(expected).max())
