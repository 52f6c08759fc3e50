"""Grounded-SAM 2 backend on tiny randomly initialised models (saved with save_pretrained and loaded
through the real loading code): loading, prompting, tracking schedule and label semantics. Accuracy
is not tested here (random weights); the real checkpoints run through bench/bench_vision.py."""

from __future__ import annotations

import contextlib
import subprocess
import sys

import numpy as np
import pytest

from companion.config import GroundedSam2Config, SegmenterConfig
from companion.vision.segment import get_segmenter
from companion.vision.segment.base import BACKGROUND, LAND, SKY, WATER


def test_module_imports_without_torch_and_names_the_extra():
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['transformers'] = None\n"
        "import companion.vision.segment.grounded_sam2 as g\n"
        "from companion.config import SegmenterConfig\n"
        "from companion.vision.segment import get_segmenter\n"
        "try:\n    get_segmenter(SegmenterConfig(backend='grounded-sam2'))\n"
        "except ImportError as e:\n    print('IMPORT-ERROR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "IMPORT-ERROR" in out.stdout and "models" in out.stdout, out.stdout + out.stderr


torch = pytest.importorskip("torch", reason="torch is not installed (the optional 'models' extra)")
transformers = pytest.importorskip("transformers", reason="transformers is not installed (the 'models' extra)")

VOCAB = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "water", "sky"]


@pytest.fixture(scope="module")
def model_dirs(tmp_path_factory):
    """Tiny Grounding DINO (Swin + BERT) and SAM 2 video (Hiera) models with their processors."""
    root = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    vocab_file = root / "vocab.txt"
    vocab_file.write_text("\n".join(VOCAB) + "\n")
    tokenizer = transformers.BertTokenizerFast(str(vocab_file))  # 4.x: vocab_file, 5.x: vocab path
    detector_config = transformers.GroundingDinoConfig(
        backbone_config=dict(
            model_type="swin",
            embed_dim=16,
            depths=[1, 1, 1, 1],
            num_heads=[1, 1, 2, 2],
            window_size=4,
            image_size=64,
            out_features=["stage2", "stage3", "stage4"],
        ),
        text_config=dict(
            model_type="bert",
            vocab_size=len(VOCAB),
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            max_position_embeddings=64,
        ),
        num_queries=20,
        encoder_layers=1,
        decoder_layers=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        d_model=32,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=16,
    )
    transformers.GroundingDinoForObjectDetection(detector_config).save_pretrained(root / "gdino")
    transformers.GroundingDinoProcessor(
        image_processor=transformers.GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 96}),
        tokenizer=tokenizer,
    ).save_pretrained(root / "gdino")
    hidden = 128  # >= 2 x the 64-channel memory (transformers' pointer split needs hidden > mem_dim)
    tracker_config = transformers.Sam2VideoConfig(
        vision_config=dict(
            model_type="sam2_vision_model",
            backbone_config=dict(
                model_type="sam2_hiera_det_model",
                hidden_size=16,
                image_size=[128, 128],
                blocks_per_stage=[1, 1, 2, 1],
                embed_dim_per_stage=[16, 32, 64, 128],
                num_attention_heads_per_stage=[1, 1, 2, 2],
                window_size_per_stage=[4, 4, 4, 4],
                global_attention_blocks=[3],
                window_positional_embedding_background_size=[2, 2],
            ),
            backbone_channel_list=[128, 64, 32, 16],
            backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]],
            fpn_hidden_size=hidden,
        ),
        prompt_encoder_config=dict(hidden_size=hidden, image_size=128, patch_size=16, mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=hidden, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32),
        image_size=128,
        num_maskmem=3,
        memory_attention_hidden_size=hidden,
        memory_attention_num_layers=1,
        memory_attention_feed_forward_hidden_size=64,
        memory_attention_rope_feat_sizes=[8, 8],
        memory_encoder_hidden_size=hidden,
        memory_encoder_output_channels=64,
        mask_downsampler_embed_dim=hidden,
        memory_fuser_embed_dim=hidden,
        memory_fuser_intermediate_dim=64,
        memory_fuser_num_layers=1,
        max_object_pointers_in_encoder=4,
    )
    transformers.Sam2VideoModel(tracker_config).save_pretrained(root / "sam2")
    return root / "gdino", root / "sam2"


def make(model_dirs, **overrides):
    config = GroundedSam2Config(
        grounding_dino_dir=model_dirs[0],
        sam2_dir=model_dirs[1],
        device="cpu",
        box_threshold=0.0,
        text_threshold=0.0,
        **overrides,
    )
    return get_segmenter(SegmenterConfig(backend="grounded-sam2", strip_max_px=3, grounded_sam2=config))


@pytest.fixture(scope="module")
def loaded(model_dirs):
    """One segmenter loaded through get_segmenter, shared (loading dominates the run time)."""
    return make(model_dirs)


def configured(seg, **settings):
    """The shared segmenter with these schedule settings, its state reset and its counters zeroed."""
    for key, value in settings.items():
        setattr(seg.config, key, value)
    seg.reset()
    seg.counters = dict.fromkeys(seg.counters, 0)
    return seg


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (48, 80, 3), dtype=np.uint8) for _ in range(n)]


def test_missing_model_directory_is_named(tmp_path, model_dirs):
    missing = tmp_path / "no-such-sam2"
    with pytest.raises(FileNotFoundError, match="no-such-sam2"):
        make((model_dirs[0], missing))
    with pytest.raises(FileNotFoundError, match="grounding_dino_dir is not set"):
        get_segmenter(SegmenterConfig(backend="grounded-sam2"))


def test_prompts_initialise_tracked_objects_and_labels_follow_the_masks(loaded):
    seg = configured(loaded, frame_stride=1, reinit_every=100, min_mask_fraction=0.0)
    for image in frames(3):
        labels = seg.segment(image)
        assert labels.shape == image.shape[:2] and labels.dtype == np.uint8
        water, sky = seg.last_masks["water"], seg.last_masks["sky"]
        assert ((labels == WATER) == water).all()
        assert ((labels == SKY) == (sky & ~water)).all()
        assert set(np.unique(labels)) <= {WATER, SKY, LAND, BACKGROUND}
        neither = ~water & ~sky
        assert ((labels == LAND) | (labels == BACKGROUND))[neither].all()
        for r, c in zip(*np.nonzero(labels == BACKGROUND)):  # only thin strips with sky above, water below
            column = labels[:, c]
            above, below = column[:r][::-1], column[r + 1 :]
            up = next(v for v in above if v != BACKGROUND)
            down_gap = np.argmax(below != BACKGROUND)
            assert up == SKY and below[down_gap] == WATER and down_gap + 1 <= 3
    assert seg.session is not None and sorted(seg.session.obj_ids) == [1, 2]
    assert seg.counters["detector_runs"] == 1 and seg.counters["processed"] == 3


def test_one_frame_in_four_is_processed_and_skipped_frames_repeat_the_last_labels(loaded):
    seg = configured(loaded, frame_stride=4, reinit_every=100, min_mask_fraction=0.0)
    outputs = [seg.segment(image) for image in frames(9)]
    assert seg.counters["processed"] == 3 and seg.counters["skipped"] == 6
    for i in (1, 2, 3):
        assert (outputs[i] == outputs[0]).all()
    assert (outputs[5] == outputs[4]).all()


def test_grounding_dino_reinitialises_on_schedule(loaded):
    seg = configured(loaded, frame_stride=1, reinit_every=3, min_mask_fraction=0.0)
    for image in frames(7):
        seg.segment(image)
    # processed frames 0, 3, 6 are initialisations
    assert seg.counters["detector_runs"] == 3 and seg.counters["reinit_scheduled"] == 2
    assert seg.counters["reinit_lost"] == 0


def test_lost_mask_triggers_reinitialisation(loaded):
    seg = configured(loaded, frame_stride=1, reinit_every=100, min_mask_fraction=1.0)  # short of full: lost
    for image in frames(3):
        seg.segment(image)
    assert all(m.mean() < 1.0 for m in seg.last_masks.values())
    assert seg.counters["reinit_lost"] == 2 and seg.counters["detector_runs"] == 3
    seg.reset()
    seg.segment(frames(1)[0])
    assert seg.counters["detector_runs"] == 4  # a reset starts with a detection


@contextlib.contextmanager
def object_scores(seg, logit):
    """SAM 2's object-score head gives every object this logit (> 0: present, < 0: absent)."""
    head = seg.tracker.mask_decoder.pred_obj_score_head
    original = head.proj_out
    head.proj_out = torch.nn.Linear(original.in_features, 1)
    torch.nn.init.zeros_(head.proj_out.weight)
    torch.nn.init.constant_(head.proj_out.bias, logit)
    try:
        yield
    finally:
        head.proj_out = original


def test_objects_sam2_scores_absent_have_empty_masks_and_are_reinitialised(loaded, monkeypatch):
    seg = configured(loaded, frame_stride=1, reinit_every=100, min_mask_fraction=0.01)
    monkeypatch.setattr(seg.config, "mask_threshold", -100.0)  # below any mask logit of a present object
    image = frames(1)[0]
    with object_scores(seg, 50.0):
        seg.segment(image)
    assert all(m.all() for m in seg.last_masks.values())
    configured(seg)
    with object_scores(seg, -50.0):
        labels = seg.segment(image)
        assert not any(m.any() for m in seg.last_masks.values()) and (labels == LAND).all()
        seg.segment(image)
    assert seg.counters["reinit_lost"] == 1 and seg.counters["detector_runs"] == 2
