"""CNN segmenter: a compact encoder-decoder (segtrain.model) trained on real boat photographs and
simulator frames (`companion train-seg`), run by ONNX Runtime on the CPU.

The image is resized to the model's input size, the logits are upsampled bilinearly to the image
size and the label is their argmax (the water margin, water logit minus the best other, gives the
boundary its sub-pixel rows); thin unlabelled strips between sky and water stay background as
with the other backends. The shipped model is models/segnet.onnx, its provenance (training config,
seed, split hash, validation table, time, versions) in models/segnet.json.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from companion.config import CnnSegmenterConfig, InputError
from companion.vision.segment.base import LAND, SKY, WATER, Segmenter, labels_from_water_sky, reject_input

DEFAULT_MODEL = Path(__file__).with_name("models") / "segnet.onnx"


def load_session(path: Path, threads: int = 1):
    """An ONNX Runtime session of the model file; InputError naming the path if it is missing or bad."""
    import onnxruntime as ort

    if not path.is_file():
        raise InputError(f"segmenter model {path}: no such file")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for bad protobufs and graphs
        raise InputError(f"segmenter model {path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from None


def to_input(image_bgr: np.ndarray, input_wh: tuple[int, int]) -> np.ndarray:
    """(1, 3, H, W) float32 RGB in [0, 1] at the model's input size (the training preprocessing)."""
    small = cv2.resize(image_bgr, input_wh, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small[..., ::-1].transpose(2, 0, 1)[None], dtype=np.float32) / 255.0


class CnnSegmenter(Segmenter):
    name = "cnn"

    def __init__(self, config: CnnSegmenterConfig, strip_max_px: int = 3):
        self.path = Path(config.model_path).expanduser() if config.model_path else DEFAULT_MODEL
        self.session = load_session(self.path, config.threads)
        model_input = self.session.get_inputs()[0]
        self.input_name = model_input.name
        self.input_wh = (int(model_input.shape[3]), int(model_input.shape[2]))
        self.strip_max_px = strip_max_px
        self.flip_average = config.flip_average
        self.counters = {"frames": 0, "bad_input": 0}

    def logits(self, image_bgr: np.ndarray) -> np.ndarray:
        """(3, H, W) logits at the model's input size (with flip_average, the mean of the image's and
        its mirror's, mirrored back)."""
        x = to_input(image_bgr, self.input_wh)
        logits = self.session.run(None, {self.input_name: x})[0][0]
        if not self.flip_average:
            return logits
        mirrored = self.session.run(None, {self.input_name: np.ascontiguousarray(x[..., ::-1])})[0][0]
        return 0.5 * (logits + mirrored[..., ::-1])

    def segment(self, image_bgr: np.ndarray) -> np.ndarray:
        return self._segment(image_bgr, with_margin=False)[0]

    def segment_with_margin(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        return self._segment(image_bgr, with_margin=True)

    def _segment(self, image_bgr: np.ndarray, with_margin: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Labels and, when asked, the water margin (full resolution) of one image."""
        rejected = reject_input(image_bgr, self.counters)
        if rejected is not None:
            return rejected, None
        height, width = image_bgr.shape[:2]
        full = cv2.resize(self.logits(image_bgr).transpose(1, 2, 0), (width, height), interpolation=cv2.INTER_LINEAR)
        labels = np.argmax(full, axis=2)
        margin = full[..., WATER] - np.maximum(full[..., SKY], full[..., LAND]) if with_margin else None
        return labels_from_water_sky(labels == WATER, labels == SKY, self.strip_max_px), margin
