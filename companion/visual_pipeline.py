"""The visual estimator as the daemon runs it: camera frames -> label images -> VisualEstimator.

A frame is segmented (config.vision.segmenter, built at the first frame that needs it) unless it
carries its own ground-truth label image (simulation); its shoreline and horizon go to the visual
estimator (companion/visual), whose estimates come out of `add_imu` at its keyframe rate. Plain and
synchronous like the other estimators: the daemon runs it in its own process (companion/workers.py).
"""

from __future__ import annotations

import logging

import numpy as np

from companion.config import Config
from companion.types import AttitudeSample, CameraFrame, ImuSample, PoseEstimate

log = logging.getLogger(__name__)


class VisualPipeline:
    sensor = "CameraFrame"  # the measurement it cannot work without (the daemon routes these to it)

    def __init__(self, estimator, make_segmenter):
        """estimator: a companion.visual VisualEstimator; make_segmenter() -> a Segmenter."""
        self.estimator, self._make_segmenter, self._segmenter = estimator, make_segmenter, None
        self.stats = {"frames_segmented": 0, "frames_labelled": 0, "frames_unknown_camera": 0}

    def initialize(self, t_s: float, T_map_vehicle: np.ndarray, v_map_mps: np.ndarray | None = None) -> None:
        self.estimator.initialize(t_s, T_map_vehicle, v_map_mps)

    def add_imu(self, sample: ImuSample) -> list[PoseEstimate]:
        return self.estimator.add_imu(sample)

    def add_attitude(self, sample: AttitudeSample) -> None:
        self.estimator.add_attitude(sample)

    def add_frame(self, frame: CameraFrame) -> list[PoseEstimate]:
        """Segment and observe one frame; the estimates come with the IMU (none here)."""
        if frame.camera not in self.estimator.front_ends:
            if not self.stats["frames_unknown_camera"]:
                log.error("frame from camera %r, which has no calibration here: ignored (counted)", frame.camera)
            self.stats["frames_unknown_camera"] += 1
            return []
        labels = frame.labels
        if labels is None:
            self._segmenter = self._segmenter or self._make_segmenter()
            labels = self._segmenter.segment(frame.image_bgr)
            self.stats["frames_segmented"] += 1
        else:
            self.stats["frames_labelled"] += 1
        self.estimator.add_labels(frame.t_s, frame.camera, labels)
        return []


def get_visual_pipeline(config: Config, coastline_map, cameras: dict, T_vehicle_imu) -> VisualPipeline:
    """cameras: name -> (drivers.camera.CameraModel, T_vehicle_optical (4, 4))."""
    from companion.vision.segment.factory import get_segmenter
    from companion.visual.estimator import get_estimator

    visual = get_estimator(config.estimator.visual, config.vision, coastline_map, cameras, T_vehicle_imu)
    return VisualPipeline(visual, lambda: get_segmenter(config.vision.segmenter))
