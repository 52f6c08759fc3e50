"""`get_segmenter(config)`: the segmenter backend named by `config.backend`.

The backends import `segment.base` (labels, the Segmenter interface); this factory sits beside them
and imports each backend only when it is chosen (grounded-sam2 pulls in torch), so `base.py`
imports none of its own backends.
"""

from __future__ import annotations

from companion.config import SegmenterConfig
from companion.vision.segment.base import Segmenter


def get_segmenter(config: SegmenterConfig) -> Segmenter:
    """The backend named by `config.backend`; cnn imports onnxruntime, grounded-sam2 torch, lazily."""
    if config.backend == "cpu":
        from companion.vision.segment.cpu import CpuSegmenter

        return CpuSegmenter(config.cpu, strip_max_px=config.strip_max_px)
    if config.backend == "cnn":
        from companion.vision.segment.cnn import CnnSegmenter

        return CnnSegmenter(config.cnn, strip_max_px=config.strip_max_px)
    if config.backend == "grounded-sam2":
        from companion.vision.segment.grounded_sam2 import GroundedSam2Segmenter

        return GroundedSam2Segmenter(config.grounded_sam2, strip_max_px=config.strip_max_px)
    raise ValueError(f"unknown segmenter backend {config.backend!r}")
