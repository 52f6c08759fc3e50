"""`companion eval-seg DIR`: the paper's segmentation table on a folder of labelled images.

DIR/images/*.jpg|png, with under the same stem DIR/labels/*.png (0 water, 1 sky, 2 land, 255 ignore)
and/or DIR/horizon_masks/*.png (1 below the horizon, 0 above).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import cv2

from companion.config import HorizonConfig, load_config
from companion.vision.segment import Segmenter, get_segmenter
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
    ("failure_rate", "fail %", "{:.0%}"),
    ("fps", "FPS", "{:.1f}"),
    ("horizon_row_p95_px", "hz row p95 px", "{:.1f}"),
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


def evaluate_dir(
    root: str | Path,
    segmenter: Segmenter,
    horizon_config: HorizonConfig | None = None,
    sequence: bool = False,
    limit: int | None = None,
) -> tuple[dict, dict]:
    """Segment every image of root/images and score it. Returns (summary, per-image rows).
    Unrelated images (sequence=False) reset the segmenter's temporal state before each image."""
    root = Path(root)
    scores, rows = SegScores(), {}
    for path in image_paths(root)[:limit]:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("%s: unreadable image, skipped", path)
            continue
        truth = _read_gray(root / "labels" / f"{path.stem}.png")
        horizon = _read_gray(root / "horizon_masks" / f"{path.stem}.png")
        for name, mask in (("labels", truth), ("horizon mask", horizon)):
            if mask is not None and mask.shape[:2] != image.shape[:2]:
                log.warning("%s: %s shape %s differs from the image %s, ignored", path, name, mask.shape, image.shape)
        truth = truth if truth is not None and truth.shape == image.shape[:2] else None
        horizon = horizon if horizon is not None and horizon.shape == image.shape[:2] else None
        if not sequence:
            segmenter.reset()
        start = time.perf_counter()
        pred = segmenter.segment(image)
        seconds = time.perf_counter() - start
        rows[path.name] = scores.add(pred, seconds, truth, horizon, horizon_config)
    return scores.summary(), rows


def format_table(title: str, summary: dict) -> str:
    cols = [(key, head, fmt) for key, head, fmt in COLUMNS if key in summary]
    cells = [fmt.format(summary[k]) if summary[k] is not None else "-" for k, _, fmt in cols]
    widths = [max(len(h), len(c)) for (_, h, _), c in zip(cols, cells)]
    head = " | ".join(h.rjust(w) for (_, h, _), w in zip(cols, widths))
    line = " | ".join(c.rjust(w) for c, w in zip(cells, widths))
    return f"{title} ({summary['images']} images)\n{head}\n{line}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, help="folder with images/ and labels/ and/or horizon_masks/")
    parser.add_argument("--backend", choices=["cpu", "grounded-sam2"], help="segmenter (default: config)")
    parser.add_argument("--config", type=Path, help="config.yaml (vision section; default built-in)")
    parser.add_argument("--sequence", action="store_true", help="images are consecutive frames: keep temporal state")
    parser.add_argument("--limit", type=int, help="evaluate the first N images only")
    parser.add_argument("--json", action="store_true", help="print JSON (summary and per-image rows)")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config).vision
    if args.backend:
        config.segmenter.backend = args.backend
    try:
        segmenter = get_segmenter(config.segmenter)
        summary, rows = evaluate_dir(args.dir, segmenter, config.horizon, args.sequence, args.limit)
    except (FileNotFoundError, ImportError) as exc:
        log.error("%s", exc)
        return 2
    if args.json:
        print(json.dumps({"backend": segmenter.name, "summary": summary, "images": rows}, indent=2))
    else:
        print(format_table(f"{segmenter.name} on {args.dir}", summary))
        for name, row in rows.items():
            print(
                f"  {name}: "
                + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items())
            )
    return 0
