"""Training loop of the `cnn` segmenter (torch): augmented batches of real and simulator frames,
cross-entropy (IGNORE pixels left out), AdamW with a one-cycle schedule, ONNX export, and the
validation table of the exported model (the product's inference path) per source."""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from companion.vision.segtrain.augment import augment
from companion.vision.segment.base import IGNORE
from companion.vision.segment.cnn import to_input
from companion.vision.segtrain.model import SegNet, export_onnx
from companion.vision.seg_metrics import SegScores

Pair = tuple[np.ndarray, np.ndarray]


@dataclass
class TrainConfig:
    steps: int = 1500
    batch: int = 8
    lr: float = 4e-3
    weight_decay: float = 1e-4
    seed: int = 0
    input_wh: tuple[int, int] = (256, 192)
    sim_share: float = 0.25  # share of simulator frames in a batch
    threads: int = 1  # one thread: on a shared 2-core machine two ran at less than half the speed
    print_every: int = 100
    checkpoint_every: int = 500  # torch state dict beside the output (OUT.ckpt.pt; also the final one)
    init: str | None = None  # start from this state dict (an earlier run's checkpoint) instead of at random
    class_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # cross-entropy weight of water, sky, land
    night_share: float = 0.0  # probability of the night augmentation (segtrain.augment.night)
    invert_grey: float = 0.0  # probability that a grey (infrared-like) frame is inverted


def batch(rng: np.random.Generator, real: list[Pair], sim: list[Pair], config: TrainConfig):
    """(images (B, 3, H, W) float32, labels (B, H, W) int64) of augmented random frames."""
    images, labels = [], []
    for _ in range(config.batch):
        pool = sim if sim and rng.random() < config.sim_share else real
        image, lab = pool[int(rng.integers(len(pool)))]
        image, lab = augment(rng, image, lab, config.input_wh, config.night_share, config.invert_grey)
        images.append(to_input(image, config.input_wh)[0])
        labels.append(lab)
    return torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(labels).astype(np.int64))


def validate(model_path: Path, pairs: list[tuple[np.ndarray, np.ndarray, str]]) -> dict:
    """Per source and overall: the SegScores summary of the exported model on (image, labels, name)."""
    from companion.config import CnnSegmenterConfig
    from companion.vision.segment.cnn import CnnSegmenter

    segmenter = CnnSegmenter(CnnSegmenterConfig(model_path=model_path))
    scores: dict[str, SegScores] = {"all": SegScores()}
    for image, labels, name in pairs:
        start = time.perf_counter()
        pred, margin = segmenter.segment_with_margin(image)
        seconds = time.perf_counter() - start
        for key in ("all", name.split("/")[0]):
            scores.setdefault(key, SegScores()).add(pred, seconds, labels, water_margin=margin)
    return {key: s.summary() for key, s in scores.items()}


def train(config: TrainConfig, real: list[Pair], sim: list[Pair], val, out: Path) -> dict:
    """Train, export to `out` (ONNX) and return the provenance record with the validation table."""
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = SegNet()
    if config.init:
        model.load_state_dict(torch.load(config.init))
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.lr, total_steps=config.steps)
    weights = torch.tensor(config.class_weights, dtype=torch.float32)
    start, running = time.perf_counter(), 0.0
    model.train()
    for step in range(1, config.steps + 1):
        images, labels = batch(rng, real, sim, config)
        loss = F.cross_entropy(model(images), labels, weight=weights, ignore_index=IGNORE)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        running += float(loss.detach())
        if step % config.print_every == 0 or step == config.steps:
            n = step % config.print_every or config.print_every
            elapsed = time.perf_counter() - start
            print(f"step {step}/{config.steps}: loss {running / n:.3f}, {elapsed:.0f} s", flush=True)
            running = 0.0
        if step % config.checkpoint_every == 0 or step == config.steps:
            torch.save(model.state_dict(), out.with_suffix(".ckpt.pt"))
    train_s = time.perf_counter() - start
    export_onnx(model, out, config.input_wh[::-1])
    table = validate(out, val)
    print("validation:", {k: round(v["miou"], 3) for k, v in table.items()})
    return {
        "model": out.name,
        "architecture": "SegNet (companion.vision.segtrain.model)",
        "parameters": sum(p.numel() for p in model.parameters()),
        "train_config": asdict(config),
        "train_seconds": round(train_s, 1),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "validation": table,
    }
