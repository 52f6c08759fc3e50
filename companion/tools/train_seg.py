"""`companion train-seg`: train the `cnn` segmenter from scratch on the real TRAIN split plus
simulator frames, export it to ONNX and write its provenance and validation table.

  nice -n 19 companion train-seg [--data ../shared/data/maritime-real] [--steps N] [--seed S]

Deterministic for a seed and thread count (--threads, default 1). The real photographs come from
the split file (segtrain/splits/maritime_real.json, train stems only); the simulator frames are
rendered here for each preset at instants none of bench/bench_vision.py's tuning or held-out sets use
(9 s + k * 15 s), plus analytic horizon scenes (vision.synthetic). Writes OUT/segnet.onnx and
OUT/segnet.json (config, seed, split hash, timings, versions, the validation table per source).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import logging
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np

from companion.config import InputError
from companion.vision.segment.base import BACKGROUND, IGNORE
from companion.vision.segtrain.splits import DEFAULT_DATA, DEFAULT_SPLITS, load_pairs, load_splits, split_hash

log = logging.getLogger(__name__)
OUT = Path(__file__).resolve().parents[1] / "vision" / "segment" / "models"
SIM_PRESETS = ("makalii-short", "kaneohe-short", "anahulu-short")
MAX_SIDE_PX = 640  # training photographs are stored at most this wide (the crops are smaller)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="maritime-real folder (one folder per source)")
    parser.add_argument("--splits", type=Path, default=DEFAULT_SPLITS, help="split file (stems per source and split)")
    parser.add_argument("--out", type=Path, default=OUT, help="folder for segnet.onnx and segnet.json")
    parser.add_argument("--steps", type=int, default=1500, help="optimiser steps")
    parser.add_argument("--batch", type=int, default=8, help="images per step")
    parser.add_argument("--lr", type=float, default=4e-3, help="peak learning rate (one-cycle)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--init", type=Path, help="start from this checkpoint (OUT/segnet.ckpt.pt of an earlier run)")
    parser.add_argument("--input", default="256x192", help="model input WxH")
    parser.add_argument("--sim-instants", type=int, default=4, help="simulator instants per preset (3 cameras each)")
    parser.add_argument("--synthetic", type=int, default=24, help="analytic horizon scenes")
    parser.add_argument("--sim-share", type=float, default=0.25, help="share of simulator frames in a batch")
    parser.add_argument("--class-weights", default="1,1,1", help="cross-entropy weights of water,sky,land")
    parser.add_argument("--night-share", type=float, default=0.0, help="probability of the night augmentation")
    parser.add_argument(
        "--invert-grey", type=float, default=0.0, help="probability that a grey (infrared-like) frame is inverted"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (2 were slower than 1 on a busy 2-core machine)"
    )


def shrink(image: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image and labels at most MAX_SIDE_PX wide (area / nearest interpolation)."""
    h, w = labels.shape
    if w <= MAX_SIDE_PX:
        return image, labels
    size = (MAX_SIDE_PX, round(h * MAX_SIDE_PX / w))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), cv2.resize(
        labels, size, interpolation=cv2.INTER_NEAREST
    )


def simulator_frames(instants: int, synthetic: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rendered (image, labels) pairs: every preset at 9 s + k * 15 s (3 cameras), and analytic
    horizon scenes at random attitude; simulator background pixels are IGNORE."""
    from companion.vision.camera_model import pinhole_camera
    from companion.vision.synthetic import render_scene

    frames = []
    if instants:
        from companion.sim.camera import CameraRig
        from companion.sim.camera_model import default_cameras, get_render_style
        from companion.sim.config import load_sim_config
        from companion.sim.mission import build_mission

        for preset in SIM_PRESETS:
            config = load_sim_config(preset)
            mission = build_mission(config)
            rig = CameraRig(mission.world, default_cameras(3), get_render_style(config.preset), seed=config.seed)
            for k in range(instants):
                t_s = config.t0_s + 9.0 + 15.0 * k
                frames += [(f.image_bgr, f.labels) for f in rig.render(t_s, mission.vessel.pose_at(t_s))]
    rng = np.random.default_rng(seed)
    camera = pinhole_camera(960, 600, 620.0, dist=(-0.12, 0.03, 0.0005, -0.0003))
    for i in range(synthetic):
        roll, pitch = np.radians(rng.uniform(-8, 8)), np.radians(rng.uniform(-4, 4))
        wall = float(rng.uniform(40, 400)) if i % 2 else None
        frames.append(render_scene(camera, roll, pitch, float(rng.uniform(1, 4)), wall_x_m=wall, seed=1000 + i))
    return [shrink(img, np.where(lab == BACKGROUND, IGNORE, lab).astype(np.uint8)) for img, lab in frames]


def source_commit() -> str | None:
    """The repository's commit (with '+dirty' for uncommitted changes to tracked files), if in a clone."""
    root = Path(__file__).resolve().parents[2]

    def git(*cmd: str) -> str:
        return subprocess.run(["git", *cmd], cwd=root, capture_output=True, text=True, check=False).stdout.strip()

    commit = git("rev-parse", "--short", "HEAD")
    return (commit + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")) or None


def command_line(args: argparse.Namespace) -> str:
    """The train-seg command with every option as this run resolved it (defaults included)."""
    options = {k: v for k, v in vars(args).items() if not k.startswith("_") and k not in ("command", "verbose")}
    words = [f"--{k.replace('_', '-')} {v}" for k, v in options.items() if v is not None]
    return "companion train-seg " + " ".join(words)


def class_weights(text: str) -> tuple[float, float, float]:
    """'W,S,L' -> three positive cross-entropy weights; InputError naming the value otherwise."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or min(values) <= 0:
        raise InputError(f"--class-weights {text!r}: expected three positive numbers water,sky,land")
    return values[0], values[1], values[2]


def run(args: argparse.Namespace) -> int:
    try:
        import onnx  # noqa: F401  (the export)
        from companion.vision.segtrain.trainer import TrainConfig, train
    except ImportError as exc:
        raise InputError(
            f"train-seg needs torch and onnx, the 'models' extra: pip install -e '.[models]' ({exc})"
        ) from None

    width, height = (int(v) for v in args.input.lower().split("x"))
    weights = class_weights(args.class_weights)
    commit = source_commit()  # at the start: commits made while it trains are not this run's code
    splits = load_splits(args.splits)
    start = time.perf_counter()
    real = [shrink(img, lab) for img, lab, _ in load_pairs(args.data, splits, "train")]
    val = load_pairs(args.data, splits, "val")
    sim = simulator_frames(args.sim_instants, args.synthetic, args.seed)
    print(
        f"data: {len(real)} real train, {len(val)} real val, {len(sim)} simulator ({time.perf_counter() - start:.0f} s)"
    )
    config = TrainConfig(
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        input_wh=(width, height),
        sim_share=args.sim_share,
        threads=args.threads,
        init=str(args.init) if args.init else None,
        class_weights=weights,
        night_share=args.night_share,
        invert_grey=args.invert_grey,
    )
    # hashed before this run's checkpoints may overwrite it
    init_sha256 = hashlib.sha256(args.init.read_bytes()).hexdigest()[:16] if args.init else None
    args.out.mkdir(parents=True, exist_ok=True)
    record = train(config, real, sim, val, args.out / "segnet.onnx")
    record.update(
        commit=commit,
        command=command_line(args),
        date_utc=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        data=str(args.data),
        split_file=args.splits.name,
        split_hash=split_hash(splits),
        init_sha256=init_sha256,
        train_images={"real": len(real), "simulator": len(sim)},
        simulator={"presets": list(SIM_PRESETS), "instants": args.sim_instants, "synthetic": args.synthetic},
    )
    (args.out / "segnet.json").write_text(json.dumps(record, indent=2) + "\n")
    print(
        f"wrote {args.out / 'segnet.onnx'} ({(args.out / 'segnet.onnx').stat().st_size / 1e6:.2f} MB) and segnet.json"
    )
    return 0
