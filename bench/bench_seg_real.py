"""Segmentation and horizon on real photographs: the TEST split of ../shared/data/maritime-real.

  PYTHONPATH=. python bench/bench_seg_real.py [--backends cnn cpu] [--sim-frames 4] [--out FILE]

Sections (printed, all written to bench/results/seg_real.json):
- test: per backend, the eval-seg table per source and subset (day / adverse weather / night) of
  the test split (never trained or tuned on): mIoU, class IoU, shoreline p95 / median (native and
  scaled to a 512 px wide image), failure rate; infml-hdd-ir (infrared, horizon masks) whole;
- maritime: the three WaSR photographs of ../shared/data/maritime, horizon row / roll error;
- fps_960x600_one_core: the full pipeline (segmentation + sub-pixel boundary + horizon), test photographs
  resized to 960x600, OpenCV and ONNX Runtime on one thread, frames/s by the process's CPU time,
  cold (state reset every frame; and the first frame after loading) and warm;
- sim: simulator frames at held-out instants (12.5 s + k * 10 s, none a training instant): mIoU.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
from bench_vision import CAMERA, SIM_PRESETS, render_sim  # bench/bench_vision.py
from provenance import write_stamped  # bench/provenance.py

from companion.config import load_config
from companion.vision.boundary import extract_boundary
from companion.vision.eval_seg import evaluate_dir, evaluate_images, format_groups, source_items
from companion.vision.horizon import HorizonEstimator
from companion.vision.segment import get_segmenter
from companion.vision.segtrain.splits import DEFAULT_DATA, load_splits

ROOT = Path(__file__).resolve().parents[1]
MARITIME = ROOT.parent / "shared" / "data" / "maritime"


def bench_fps(vision, images: list, frames: int = 30) -> dict:
    """Full pipeline frame rate at 960x600 on one core by CPU time, cold and warm."""
    cv2.setNumThreads(1)
    start_cpu = time.process_time()
    seg = get_segmenter(vision.segmenter)
    horizon = HorizonEstimator(vision.horizon, CAMERA, 2.0)
    horizon.estimate(extract_boundary(*seg.segment_with_margin(images[0])))
    out = {"first_frame_with_load_ms": 1e3 * (time.process_time() - start_cpu)}
    for mode in ("cold", "warm"):
        start_cpu = time.process_time()
        for i in range(frames):
            if mode == "cold":
                seg.reset()
            horizon.estimate(extract_boundary(*seg.segment_with_margin(images[i % len(images)])))
        out[f"{mode}_fps_cpu_time"] = frames / (time.process_time() - start_cpu)
    return out


def model_entry(path: Path) -> dict:
    """Size and training record of the cnn backend's model file (its provenance JSON beside it)."""
    record = json.loads(path.with_suffix(".json").read_text())
    config = record["train_config"]
    return {
        "file": path.name,
        "size_mb": path.stat().st_size / 1e6,
        "parameters": record["parameters"],
        "steps": config["steps"],
        "seed": config["seed"],
        "threads": config["threads"],
        "train_minutes": record["train_seconds"] / 60,
    }


def render_sim_folders(root: Path, frames: int) -> list[Path]:
    """Rendered frames of every preset at held-out instants, one folder (images/, labels/) each."""
    for preset in SIM_PRESETS:
        render_sim(root / preset, preset, frames, start_s=12.5, span_s=10.0 * frames)
    return [root / preset for preset in SIM_PRESETS]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="+", default=["cnn", "cpu"], choices=["cnn", "cpu", "grounded-sam2"])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--config", type=Path)
    parser.add_argument("--sim-frames", type=int, default=4, help="held-out instants per preset (0: none)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "seg_real.json")
    args = parser.parse_args()
    splits = load_splits()
    items = source_items(args.data, splits, "test")
    results: dict = {"machine_load_1min": os.getloadavg()[0], "data": str(args.data), "backends": {}}
    tmp = tempfile.TemporaryDirectory()
    sim_folders = render_sim_folders(Path(tmp.name), args.sim_frames) if args.sim_frames > 0 else []
    for backend in args.backends:
        vision = load_config(args.config).vision
        vision.segmenter.backend = backend
        seg = get_segmenter(vision.segmenter)
        scores, _ = evaluate_images(items, seg, vision.horizon)
        entry: dict = {"test": {g: scores[g].summary() for g in sorted(scores, key=lambda g: (g != "all", g))}}
        print(format_groups(f"{backend}: real test split", entry["test"]))
        if MARITIME.is_dir():
            entry["maritime"] = evaluate_dir(MARITIME, seg, vision.horizon)[0]
            print(format_groups(f"{backend}: ../shared/data/maritime (horizon)", {"maritime": entry["maritime"]}))
        photos = [
            cv2.resize(cv2.imread(str(path)), (960, 600)) for path, groups in items if "infml-hdd-ir" not in groups
        ]
        entry["fps_960x600_one_core"] = bench_fps(vision, photos[::4])
        print(f"{backend} 960x600 one core:", {k: round(v, 1) for k, v in entry["fps_960x600_one_core"].items()})
        if sim_folders:
            entry["sim"] = {folder.name: evaluate_dir(folder, seg, vision.horizon)[0] for folder in sim_folders}
            print(format_groups(f"{backend}: simulator frames (held-out instants)", entry["sim"]))
        if backend == "cnn":
            entry["model"] = model_entry(seg.path)
        results["backends"][backend] = entry
    tmp.cleanup()
    write_stamped(args.out, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
