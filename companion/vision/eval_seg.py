"""`companion eval-seg DIR`: the paper's segmentation table on a folder of labelled images.

DIR/images/*.jpg|png, with under the same stem DIR/labels/*.png (0 water, 1 sky, 2 land, 255 ignore)
and/or DIR/horizon_masks/*.png (1 below the horizon, 0 above); or a folder of such folders, one per
source (../shared/data/maritime-real): then a table per source and per named subset (oasis day /
adverse weather / night), with --split only that split of the split file (segtrain/splits/).
--overlays DIR writes every prediction over its photo, wrong pixels red, beside the truth.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import cv2
import numpy as np

from companion.config import HorizonConfig, load_config
from companion.vision.segment import IGNORE, LAND, SKY, WATER, Segmenter, get_segmenter
from companion.vision.segtrain.splits import DEFAULT_SPLITS, SPLITS, load_splits, subset_of
from companion.vision.seg_metrics import SegScores

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
COLUMNS = [
    ("miou", "mIoU", "{:.3f}"),
    ("water_iou", "water", "{:.3f}"),
    ("sky_iou", "sky", "{:.3f}"),
    ("land_iou", "land", "{:.3f}"),
    ("shoreline_p95_px", "shore p95 px", "{:.1f}"),
    ("shoreline_median_px", "shore med px", "{:.1f}"),
    ("shoreline_p95_512w_px", "shore p95 @512w", "{:.1f}"),
    ("failure_rate", "fail %", "{:.0%}"),
    ("fps", "FPS", "{:.1f}"),
    ("horizon_row_p95_px", "hz row p95 px", "{:.1f}"),
    ("horizon_roll_err_p95_deg", "hz roll p95 deg", "{:.2f}"),
    ("horizon_roll_err_max_deg", "hz roll max deg", "{:.2f}"),
    ("horizon_rejected", "hz rejected", "{}"),
]


def image_paths(root: Path) -> list[Path]:
    folder = root / "images"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no images folder")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _read_gray(path: Path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None


def evaluate_images(
    items: list[tuple[Path, tuple[str, ...]]],
    segmenter: Segmenter,
    horizon_config: HorizonConfig | None = None,
    sequence: bool = False,
    overlays: Path | None = None,
) -> tuple[dict[str, SegScores], dict]:
    """Segment and score every (image path, groups) item; its labels and horizon mask are under the
    same stem in ../labels and ../horizon_masks. Returns the scores per group and the per-image rows
    (keyed by the path relative to the images' grandparent's parent). Unrelated images
    (sequence=False) reset the segmenter's temporal state before each image."""
    scores: dict[str, SegScores] = {}
    rows = {}
    for path, groups in items:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("%s: unreadable image, skipped", path)
            continue
        folder = path.parent.parent
        truth = _read_gray(folder / "labels" / f"{path.stem}.png")
        horizon = _read_gray(folder / "horizon_masks" / f"{path.stem}.png")
        for name, mask in (("labels", truth), ("horizon mask", horizon)):
            if mask is not None and mask.shape[:2] != image.shape[:2]:
                log.warning("%s: %s shape %s differs from the image %s, ignored", path, name, mask.shape, image.shape)
        truth = truth if truth is not None and truth.shape == image.shape[:2] else None
        horizon = horizon if horizon is not None and horizon.shape == image.shape[:2] else None
        if not sequence:
            segmenter.reset()
        start = time.perf_counter()
        pred, margin = segmenter.segment_with_margin(image)
        seconds = time.perf_counter() - start
        key = path.name if groups == ("all",) else f"{folder.name}/{path.name}"
        for group in groups:
            row = scores.setdefault(group, SegScores()).add(pred, seconds, truth, horizon, horizon_config, margin)
        rows[key] = row
        if overlays is not None:
            write_overlay(overlays / f"{key.replace('/', '_').rsplit('.', 1)[0]}.jpg", image, pred, truth)
    return scores, rows


def evaluate_dir(
    root: str | Path,
    segmenter: Segmenter,
    horizon_config: HorizonConfig | None = None,
    sequence: bool = False,
    limit: int | None = None,
    overlays: Path | None = None,
) -> tuple[dict, dict]:
    """Segment every image of root/images and score it. Returns (summary, per-image rows)."""
    groups: tuple[str, ...] = ("all",)
    items = [(p, groups) for p in image_paths(Path(root))[:limit]]
    scores, rows = evaluate_images(items, segmenter, horizon_config, sequence, overlays)
    return scores.get("all", SegScores()).summary(), rows


def source_items(root: Path, splits: dict | None, split: str | None) -> list[tuple[Path, tuple[str, ...]]]:
    """Images of every source folder root/SOURCE/images with their groups: 'all', the source and its
    named subset (the split file's, e.g. 'night' and 'oasis night'). With a split, a source the split file lists
    contributes that split's stems; a source it does not list (never trained on) all its images."""
    folders = sorted(p.parent for p in root.glob("*/images") if p.is_dir())
    if not folders:
        raise FileNotFoundError(f"{root}: no images folder, and no SOURCE/images folders under it")
    items = []
    for folder in folders:
        listed = (splits or {}).get("sources", {}).get(folder.name)
        stems = set(listed.get(split, [])) if listed is not None and split else None
        for path in image_paths(folder):
            if stems is not None and path.stem not in stems:
                continue
            items.append((path, ("all", folder.name) + subset_groups(splits or {}, folder.name, path.stem)))
    return items


def subset_groups(splits: dict, source: str, stem: str) -> tuple[str, ...]:
    """The groups of the stem's named subset: the subset over all sources ('night') and, where the
    source has several subsets, the source's own ('oasis night')."""
    subset = subset_of(splits, source, stem)
    if subset is None:
        return ()
    several = len(set(splits.get("subsets", {}).get(source, {}).values())) > 1
    return (f"{source} {subset}", subset) if several else (subset,)


def write_overlay(path: Path, image: np.ndarray, pred: np.ndarray, truth: np.ndarray | None) -> None:
    """The prediction over the photo (water blue, sky magenta, land yellow), wrong pixels red;
    beside it the truth the same way (ignore pixels grey), at most 640 px wide each."""
    panels = [_tint(image, pred, None if truth is None else (truth != IGNORE) & (pred != truth))]
    if truth is not None:
        panels.append(_tint(image, truth, None))
    scale = min(1.0, 640 / image.shape[1])
    size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.hstack([cv2.resize(p, size, interpolation=cv2.INTER_AREA) for p in panels]))


def _tint(image: np.ndarray, labels: np.ndarray, wrong: np.ndarray | None) -> np.ndarray:
    colour = np.full((256, 3), 128, np.uint8)
    colour[[WATER, SKY, LAND]] = [(255, 120, 0), (255, 0, 255), (0, 220, 255)]
    out = cv2.addWeighted(image, 0.55, colour[labels], 0.45, 0.0)
    if wrong is not None:
        out[wrong] = (0, 0, 255)
    return out


def format_table(title: str, summary: dict) -> str:
    return format_groups(title, {"": summary})


def format_groups(title: str, summaries: dict[str, dict]) -> str:
    """One table row per group (first column the group name, left out when it is a single '')."""
    first = next(iter(summaries.values()))
    cols = [(key, head, fmt) for key, head, fmt in COLUMNS if key in first]
    cells = [[fmt.format(s[k]) if s.get(k) is not None else "-" for k, _, fmt in cols] for s in summaries.values()]
    heads = [h for _, h, _ in cols]
    names = list(summaries)
    if names != [""]:
        heads = ["set", "images"] + heads
        cells = [[name, str(s["images"])] + row for name, s, row in zip(names, summaries.values(), cells)]
    widths = [max(len(h), *(len(row[i]) for row in cells)) for i, h in enumerate(heads)]
    lines = [" | ".join(h.rjust(w) for h, w in zip(heads, widths))]
    lines += [" | ".join(c.rjust(w) for c, w in zip(row, widths)) for row in cells]
    images = f" ({first['images']} images)" if names == [""] else ""
    return "\n".join([f"{title}{images}", *lines])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "dir",
        type=Path,
        help="folder with images/ and labels/ and/or horizon_masks/, or of such folders (one per source)",
    )
    parser.add_argument("--backend", choices=["cpu", "cnn", "grounded-sam2"], help="segmenter (default: config)")
    parser.add_argument("--config", type=Path, help="config.yaml (vision section; default built-in)")
    parser.add_argument("--sequence", action="store_true", help="images are consecutive frames: keep temporal state")
    parser.add_argument("--limit", type=int, help="evaluate the first N images only (single folder)")
    parser.add_argument("--split", choices=SPLITS, help="only this split of the sources the split file lists")
    parser.add_argument("--splits", type=Path, default=DEFAULT_SPLITS, help="split file (default: the shipped one)")
    parser.add_argument("--overlays", type=Path, help="write prediction-over-photo images (errors red) here")
    parser.add_argument("--json", action="store_true", help="print JSON (summary, per-group tables, per-image rows)")


def evaluate(args: argparse.Namespace, segmenter: Segmenter, horizon_config: HorizonConfig) -> tuple[dict, dict]:
    """{group: summary} and per-image rows of DIR: one folder ('all'), or one group per source and subset."""
    if (args.dir / "images").is_dir() and args.split is None:
        summary, rows = evaluate_dir(args.dir, segmenter, horizon_config, args.sequence, args.limit, args.overlays)
        return {"all": summary}, rows
    splits = load_splits(args.splits)
    root = args.dir.parent if (args.dir / "images").is_dir() else args.dir
    items = source_items(root, splits, args.split)
    if root != args.dir:
        items = [(p, groups) for p, groups in items if p.parent.parent == args.dir]
    scores, rows = evaluate_images(items, segmenter, horizon_config, args.sequence, args.overlays)
    return {group: scores[group].summary() for group in sorted(scores, key=lambda g: (g != "all", g))}, rows


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config).vision
    if args.backend:
        config.segmenter.backend = args.backend
    try:
        segmenter = get_segmenter(config.segmenter)
        tables, rows = evaluate(args, segmenter, config.horizon)
    except (FileNotFoundError, ImportError) as exc:
        log.error("%s", exc)
        return 2
    split = f", {args.split} split" if args.split else ""
    if args.json:
        print(
            json.dumps(
                {"backend": segmenter.name, "summary": tables["all"], "groups": tables, "images": rows}, indent=2
            )
        )
    else:
        if len(tables) == 1:
            print(format_table(f"{segmenter.name} on {args.dir}{split}", tables["all"]))
        else:
            print(format_groups(f"{segmenter.name} on {args.dir}{split}", tables))
        for name, row in rows.items():
            print(
                f"  {name}: "
                + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items())
            )
    return 0
