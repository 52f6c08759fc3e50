"""Segmenters: image (BGR uint8) in, label image (companion.vision.segment.base labels) out."""

from companion.vision.segment.base import BACKGROUND, IGNORE, LAND, SKY, WATER, Segmenter
from companion.vision.segment.factory import get_segmenter

__all__ = ["BACKGROUND", "IGNORE", "LAND", "SKY", "WATER", "Segmenter", "get_segmenter"]
