"""Progress bars for a simulated recording being written (`companion sim`, `--sim`, the demo), with
totals, and what the cameras will cost before they start."""

from __future__ import annotations

import logging
import math

from tqdm import tqdm

from companion.sim.config import SimConfig

log = logging.getLogger(__name__)
# CPU seconds per rendered 960 x 600 frame with its video and labels, measured on makalii-short
# (companion/sim/CAMERA.md); other sizes scale with the pixel count
CAMERA_CPU_S_PER_FRAME_960x600 = 0.29


def camera_frames(config: SimConfig) -> tuple[int, float]:
    """(frames, CPU seconds to render them) of the mission's camera rig; (0, 0) without cameras."""
    if not config.cameras:
        return 0, 0.0
    from companion.sim.camera_model import get_cameras

    cameras = get_cameras(config.duration_s)
    frames = [math.floor(config.duration_s * c.fps) for c in cameras]
    cpu_s = sum(
        n * CAMERA_CPU_S_PER_FRAME_960x600 * c.model.width * c.model.height / (960 * 600)
        for n, c in zip(frames, cameras)
    )
    return sum(frames), cpu_s


def warn_camera_cost(config: SimConfig) -> None:
    frames, cpu_s = camera_frames(config)
    if frames:
        log.warning(
            "rendering %d camera frames too: about %.0f CPU-min on top of the LiDAR (--no-cameras skips them)",
            frames,
            cpu_s / 60.0,
        )


class SimProgress:
    """`progress(n, stream)` for write_recording: one bar per stream ("lidar", "camera"), each with its
    total. Use as a context manager (the bars are closed on exit)."""

    def __init__(self, config: SimConfig, enabled: bool = True):
        self.config, self.enabled = config, enabled
        lidar = int(config.duration_s * config.lidar.fps) if config.lidar.enabled else 0
        self.totals = {"lidar": lidar, "camera": camera_frames(config)[0]}
        self.bars: dict[str, tqdm] = {}

    def __call__(self, n: int, stream: str) -> None:
        if stream not in self.bars:
            self.bars[stream] = tqdm(
                total=self.totals.get(stream) or None,
                unit="scan" if stream == "lidar" else "frame",
                desc=f"sim {self.config.preset} {stream}",
                disable=not self.enabled,
            )
        self.bars[stream].update(n)

    def __enter__(self) -> SimProgress:
        return self

    def __exit__(self, *exc) -> None:
        for bar in self.bars.values():
            bar.close()
