"""Train / validation / test splits of the real photographs (`../shared/data/maritime-real`), by
source sequence: the split file lists image stems per source folder and split, and names the
subsets reported apart (e.g. oasis type3 = night). No image or label is in the repository."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from companion.config import InputError

DEFAULT_SPLITS = Path(__file__).with_name("splits") / "maritime_real.json"
DEFAULT_DATA = Path(__file__).resolve().parents[4] / "shared" / "data" / "maritime-real"
SPLITS = ("train", "val", "test")


def load_splits(path: Path = DEFAULT_SPLITS) -> dict:
    """The split file: {"sources": {source: {split: [stem, ...]}}, "subsets": {source: {prefix: name}}}."""
    try:
        splits = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"split file {path}: {exc}") from None
    for source, by_split in splits.get("sources", {}).items():
        unknown = set(by_split) - set(SPLITS)
        if unknown:
            raise InputError(
                f"split file {path}: source {source} has unknown splits {sorted(unknown)} (allowed {SPLITS})"
            )
    return splits


def split_hash(splits: dict) -> str:
    """sha256 (first 16 hex digits) of the stems per source and split, order-independent."""
    canon = {src: {k: sorted(v) for k, v in by.items()} for src, by in splits["sources"].items()}
    return hashlib.sha256(json.dumps(canon, sort_keys=True).encode()).hexdigest()[:16]


def subset_of(splits: dict, source: str, stem: str) -> str | None:
    """The named subset (e.g. 'night') of a stem, from the split file's prefix table, or None."""
    return next(
        (name for prefix, name in splits.get("subsets", {}).get(source, {}).items() if stem.startswith(prefix)), None
    )


def image_path(folder: Path, stem: str) -> Path:
    for suffix in (".jpg", ".png", ".jpeg"):
        if (folder / f"{stem}{suffix}").is_file():
            return folder / f"{stem}{suffix}"
    raise InputError(f"{folder}: no image for stem {stem}")


def load_pairs(data: Path, splits: dict, split: str) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(image BGR, labels, 'source/stem') of every stem of the split."""
    pairs = []
    for source, by_split in splits["sources"].items():
        for stem in by_split.get(split, []):
            image = cv2.imread(str(image_path(Path(data) / source / "images", stem)), cv2.IMREAD_COLOR)
            labels = cv2.imread(str(Path(data) / source / "labels" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            if image is None or labels is None or labels.shape != image.shape[:2]:
                raise InputError(f"{data / source}: unreadable or mismatched image / labels for {stem}")
            pairs.append((image, labels, f"{source}/{stem}"))
    return pairs
