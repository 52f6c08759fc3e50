"""Grounded-SAM 2 segmenter: Grounding DINO boxes for "water" and "sky" prompt SAM 2, whose video
memory then tracks both masks from frame to frame (Hugging Face transformers implementations).

Schedule (the paper's): one camera frame in `frame_stride` is processed (the others return the last
labels); Grounding DINO re-initialises the tracker every `reinit_every` processed frames and whenever
a tracked mask is lost (falls below `min_mask_fraction` of the image). Every pixel that is neither
water nor sky is land, except thin unlabelled strips between sky and water (background).

Weights are read only from the local directories named in the config (save_pretrained layout);
nothing is downloaded. torch and transformers (the `models` extra) are imported when the segmenter
is built, so the rest of the package works without them. The SAM 2 frames are preprocessed here
(resize to the model's square input, ImageNet normalisation) because transformers' SAM 2 image
processors need torchvision, which the CPU torch build does not pair with.

Written for transformers 4.56-4.57 (the `models` extra: transformers 5 needs a click that ouster-sdk
excludes); the same code runs on 5.x.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from companion.config import GroundedSam2Config
from companion.vision.segment.base import Segmenter, labels_from_water_sky

log = logging.getLogger(__name__)

OBJECT_IDS = {"water": 1, "sky": 2}
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
_CONFIG_KEY = "vision.segmenter.grounded_sam2"


def _import_models():
    try:
        import torch
        import transformers
    except ImportError as exc:
        raise ImportError(
            f"the grounded-sam2 segmenter needs torch and transformers (the 'models' extra: "
            f"pip install 'coastal-companion[models]'); {exc}"
        ) from None
    return torch, transformers


def _model_dir(path: Path | None, key: str) -> Path:
    if path is None:
        raise FileNotFoundError(f"{_CONFIG_KEY}.{key} is not set: name a local model directory (nothing is downloaded)")
    path = Path(path).expanduser()
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{_CONFIG_KEY}.{key} = {path}: no model there (missing {path / 'config.json'})")
    return path


class GroundedSam2Segmenter(Segmenter):
    name = "grounded-sam2"

    def __init__(self, config: GroundedSam2Config, strip_max_px: int = 3):
        torch, transformers = _import_models()
        self._torch = torch
        self.config = config
        self.strip_max_px = strip_max_px
        detector_dir = _model_dir(config.grounding_dino_dir, "grounding_dino_dir")
        tracker_dir = _model_dir(config.sam2_dir, "sam2_dir")
        self.device = (
            "cuda"
            if config.device == "auto" and torch.cuda.is_available()
            else ("cpu" if config.device == "auto" else config.device)
        )
        self.detector = (
            transformers.GroundingDinoForObjectDetection.from_pretrained(detector_dir, local_files_only=True)
            .to(self.device)
            .eval()
        )
        self.detector_processor = transformers.AutoProcessor.from_pretrained(detector_dir, local_files_only=True)
        self.tracker = (
            transformers.Sam2VideoModel.from_pretrained(tracker_dir, local_files_only=True).to(self.device).eval()
        )
        self._mean, self._std = self._normalisation(tracker_dir)
        self.counters = {
            "frames": 0,
            "processed": 0,
            "skipped": 0,
            "detector_runs": 0,
            "reinit_scheduled": 0,
            "reinit_lost": 0,
            "no_prompt": 0,
        }
        self.last_masks: dict[str, np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        self.session = None
        self._frame_number = 0
        self._since_init = 0
        self._tracked: list[str] = []
        self._last_labels: np.ndarray | None = None

    # ----- Segmenter ------------------------------------------------------------------------------

    def segment(self, image_bgr: np.ndarray) -> np.ndarray:
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"expected (H, W, 3) uint8 BGR, got {image_bgr.shape} {image_bgr.dtype}")
        self.counters["frames"] += 1
        number, self._frame_number = self._frame_number, self._frame_number + 1
        last = self._last_labels
        if number % self.config.frame_stride and last is not None and last.shape == image_bgr.shape[:2]:
            self.counters["skipped"] += 1
            return last.copy()
        self.counters["processed"] += 1
        rgb = np.ascontiguousarray(image_bgr[..., ::-1])
        pixels = self._tracker_pixels(rgb)
        if self.session is None or self._since_init >= self.config.reinit_every:
            self.counters["reinit_scheduled"] += self.session is not None
            masks = self._initialise(rgb, pixels)
        else:
            masks = self._track(pixels, rgb.shape[:2])
            lost = [name for name in self._tracked if masks[name].mean() < self.config.min_mask_fraction]
            if lost:
                log.debug("masks lost (%s): re-initialising", ", ".join(lost))
                self.counters["reinit_lost"] += 1
                masks = self._initialise(rgb, pixels)
        self.last_masks = masks
        self._last_labels = labels_from_water_sky(masks["water"], masks["sky"], self.strip_max_px)
        return self._last_labels.copy()

    # ----- Grounding DINO -------------------------------------------------------------------------

    def detect(self, rgb: np.ndarray) -> dict[str, np.ndarray]:
        """Best box (x0, y0, x1, y1) in pixels per prompt that Grounding DINO finds above threshold."""
        torch, cfg = self._torch, self.config
        self.counters["detector_runs"] += 1
        boxes = {}
        for name, prompt in cfg.prompts.items():
            text = prompt.strip().lower().rstrip(".") + "."
            inputs = self.detector_processor(images=rgb, text=text, return_tensors="pt").to(self.device)
            with torch.inference_mode():
                outputs = self.detector(**inputs)
            result = self.detector_processor.post_process_grounded_object_detection(
                outputs,
                inputs["input_ids"],
                threshold=cfg.box_threshold,
                text_threshold=cfg.text_threshold,
                target_sizes=[rgb.shape[:2]],
            )[0]
            if len(result["scores"]):
                boxes[name] = result["boxes"][int(result["scores"].argmax())].float().cpu().numpy()
        return boxes

    # ----- SAM 2 ----------------------------------------------------------------------------------

    def _initialise(self, rgb: np.ndarray, pixels) -> dict[str, np.ndarray]:
        """New tracking session prompted with this frame's Grounding DINO boxes."""
        torch = self._torch
        from transformers.models.sam2_video.modeling_sam2_video import Sam2VideoInferenceSession

        height, width = rgb.shape[:2]
        boxes = self.detect(rgb)
        self._since_init = 0
        self._tracked = list(boxes)
        if not boxes:
            self.counters["no_prompt"] += 1
            self.session = None
            return {name: np.zeros((height, width), bool) for name in OBJECT_IDS}
        self.session = Sam2VideoInferenceSession(
            video_height=height,
            video_width=width,
            inference_device=self.device,
            inference_state_device=self.device,
            video_storage_device=self.device,
            dtype=torch.float32,
        )
        size = self.tracker.config.image_size
        for name, box in boxes.items():
            obj_idx = self.session.obj_id_to_idx(OBJECT_IDS[name])
            corners = torch.tensor(box, dtype=torch.float32).reshape(1, 1, 2, 2)
            corners[..., 0] *= size / width
            corners[..., 1] *= size / height
            labels = torch.tensor([[[2, 3]]], dtype=torch.int32)  # SAM box-corner point labels
            self.session.add_point_inputs(obj_idx, 0, {"point_coords": corners, "point_labels": labels})
            self.session.remove_mask_inputs(obj_idx, 0)
        self.session.obj_with_new_inputs = [OBJECT_IDS[name] for name in boxes]
        return self._track(pixels, (height, width))

    def _track(self, pixels, shape: tuple[int, int]) -> dict[str, np.ndarray]:
        """Propagate the session to this frame: boolean masks at the image size per prompt.

        The masks come in the session's object order; SAM 2 itself fills the mask logits of an object
        it scores absent with -1024, so an absent object's mask is empty.
        """
        torch = self._torch
        with torch.inference_mode():
            out = self.tracker(inference_session=self.session, frame=pixels)
            logits = torch.nn.functional.interpolate(
                out.pred_masks.float(), size=shape, mode="bilinear", align_corners=False
            )[:, 0]
            masks = (logits > self.config.mask_threshold).cpu().numpy()
        self._since_init += 1
        by_id = dict(zip(self.session.obj_ids, masks))
        return {name: by_id.get(obj_id, np.zeros(shape, bool)) for name, obj_id in OBJECT_IDS.items()}

    def _tracker_pixels(self, rgb: np.ndarray):
        size = self.tracker.config.image_size
        resized = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        normalised = (resized - self._mean) / self._std
        return self._torch.from_numpy(normalised.transpose(2, 0, 1).copy()).to(self.device)

    @staticmethod
    def _normalisation(tracker_dir: Path) -> tuple[np.ndarray, np.ndarray]:
        """image_mean/std of the checkpoint's preprocessor_config.json, else ImageNet's."""
        path = tracker_dir / "preprocessor_config.json"
        conf = json.loads(path.read_text()) if path.is_file() else {}
        return (
            np.asarray(conf.get("image_mean", IMAGENET_MEAN), np.float32),
            np.asarray(conf.get("image_std", IMAGENET_STD), np.float32),
        )
