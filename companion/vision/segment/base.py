"""The one segmenter interface and its label values (the factory is `segment.factory`)."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod

import numpy as np

log = logging.getLogger(__name__)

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

    def segment_with_margin(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The label image and, for a backend with class scores, the water margin (H, W) float32:
        water score minus the best other score, > 0 on water (None without scores). The boundary
        uses it for sub-pixel rows (boundary.extract_boundary)."""
        return self.segment(image_bgr), None

    def reset(self) -> None:
        """Forget the state carried from earlier frames."""


def reject_input(image_bgr: np.ndarray, counters: dict[str, int], min_side_px: int = 32) -> np.ndarray | None:
    """Check a frame before segmenting it: ValueError unless (H, W, 3) uint8; counts it in
    counters['frames']. Returns None for a frame to segment, or, for one under min_side_px on a side,
    its all-BACKGROUND label image (counted in counters['bad_input'], with one log line)."""
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
        raise ValueError(f"expected (H, W, 3) uint8 BGR, got {image_bgr.shape} {image_bgr.dtype}")
    counters["frames"] += 1
    height, width = image_bgr.shape[:2]
    if height >= min_side_px and width >= min_side_px:
        return None
    counters["bad_input"] += 1
    log.warning("image of %dx%d px is too small to segment; labelled background", width, height)
    return np.full((height, width), BACKGROUND, np.uint8)


def labels_from_water_sky(water: np.ndarray, sky: np.ndarray, strip_max_px: int) -> np.ndarray:
    """Compose a label image from water and sky masks (H, W) bool: every other pixel is land, except
    vertical runs of at most `strip_max_px` such pixels with sky directly above and water directly
    below, which stay BACKGROUND (the unlabelled strip a segmenter leaves along a water-sky horizon)."""
    labels = np.full(water.shape, LAND, np.uint8)
    labels[sky] = SKY
    labels[water] = WATER  # water wins where masks overlap
    if strip_max_px <= 0:
        return labels
    neither = np.pad(labels.T == LAND, ((0, 0), (1, 1)))  # column-major, padded rows
    edges = np.diff(neither.astype(np.int8), axis=1)
    col_s, start = np.nonzero(edges == 1)  # run [start, end) in image rows; same order as ends
    _, end = np.nonzero(edges == -1)
    length = end - start
    height = labels.shape[0]
    inner = (length <= strip_max_px) & (start > 0) & (end < height)
    col, start, length = col_s[inner], start[inner], length[inner]
    thin = (labels[start - 1, col] == SKY) & (labels[start + length, col] == WATER)
    col, start, length = col[thin], start[thin], length[thin]
    for k in range(strip_max_px):
        run = length > k
        labels[start[run] + k, col[run]] = BACKGROUND
    return labels
