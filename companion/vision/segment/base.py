"""The one segmenter interface, its label values and the factory over the backends."""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from companion.config import SegmenterConfig

# Label values of every label image in the project (simulator labels, evaluation files, segmenters).
WATER, SKY, LAND, BACKGROUND = 0, 1, 2, 3
IGNORE = 255  # evaluation labels only: pixels not scored
CLASS_NAMES = {WATER: "water", SKY: "sky", LAND: "land", BACKGROUND: "background"}


class Segmenter(ABC):
    """Image (H, W, 3) BGR uint8 in, label image (H, W) uint8 (WATER/SKY/LAND/BACKGROUND) out.

    Segmenters may keep state across calls (temporal smoothing, tracking); `reset()` forgets it,
    e.g. between unrelated images.
    """

    name: str = ""

    @abstractmethod
    def segment(self, image_bgr: np.ndarray) -> np.ndarray: ...

    def reset(self) -> None:
        """Forget the state carried from earlier frames."""


def labels_from_water_sky(water: np.ndarray, sky: np.ndarray, strip_max_px: int) -> np.ndarray:
    """Compose a label image from water and sky masks (H, W) bool: every other pixel is land, except
    vertical gaps of at most `strip_max_px` rows with sky directly above and water directly below,
    which stay BACKGROUND (the unlabelled strip a segmenter leaves along a water-sky horizon)."""
    labels = np.full(water.shape, LAND, np.uint8)
    labels[sky] = SKY
    labels[water] = WATER  # water wins where masks overlap
    if strip_max_px <= 0:
        return labels
    neither = labels == LAND
    height = labels.shape[0]
    for gap in range(1, strip_max_px + 1):
        if gap + 1 >= height:
            break
        # rows r..r+gap-1 neither, row r-1 sky, row r+gap water
        above = labels[: height - gap - 1] == SKY
        below = labels[gap + 1 :] == WATER
        run = np.ones_like(above)
        for k in range(gap):
            run &= neither[1 + k : height - gap + k]
        starts = np.nonzero(above & below & run)
        for k in range(gap):
            labels[starts[0] + 1 + k, starts[1]] = BACKGROUND
    return labels


def get_segmenter(config: SegmenterConfig) -> Segmenter:
    """The backend named by `config.backend`; grounded-sam2 imports torch lazily."""
    if config.backend == "cpu":
        from companion.vision.segment.cpu import CpuSegmenter

        return CpuSegmenter(config.cpu, strip_max_px=config.strip_max_px)
    if config.backend == "grounded-sam2":
        from companion.vision.segment.grounded_sam2 import GroundedSam2Segmenter

        return GroundedSam2Segmenter(config.grounded_sam2, strip_max_px=config.strip_max_px)
    raise ValueError(f"unknown segmenter backend {config.backend!r}")
