"""The visual estimator as the daemon runs it: camera frames -> label images -> VisualEstimator.

A frame is segmented (config.vision.segmenter, built at the first frame that needs it) unless it
carries its own ground-truth label image (simulation); its shoreline and horizon go to the visual
estimator (companion/visual), whose estimates come out of `add_imu` at its keyframe rate. Plain and
synchronous like the other estimators: the daemon runs it in its own process (companion/workers.py).
`initialize` starts a new estimator (the daemon re-initialises a fallback it hands over to cold);
one whose solver fails is logged, counted and replaced by a new one started from its last estimate.
"""

from __future__ import annotations

import logging

import numpy as np

from companion.config import Config
from companion.replay_visual import restarted
from companion.types import AttitudeSample, CameraFrame, ImuSample, PoseEstimate

log = logging.getLogger(__name__)


class VisualPipeline:
    """The visual estimator behind the daemon (named "visual": it gets the camera frames): segments
    each frame and restarts the estimator from its last estimate when gtsam fails."""

    def __init__(self, make_estimator, make_segmenter):
        """make_estimator() -> a companion.visual VisualEstimator; make_segmenter() -> a Segmenter."""
        self._make_estimator, self._make_segmenter = make_estimator, make_segmenter
        self.estimator, self._segmenter = make_estimator(), None
        self._last: PoseEstimate | None = None  # the latest estimate (or the initial pose), to restart from
        self.stats = {"frames_segmented": 0, "frames_labelled": 0, "frames_unknown_camera": 0, "restarts": 0}

    def initialize(
        self, t_s: float, T_map_vehicle: np.ndarray, v_map_mps: np.ndarray | None = None, cov_6x6=None
    ) -> None:
        """(Re)start at a map pose; the visual estimator keeps its configured start prior (cov_6x6, the
        pose's own covariance, is part of the daemon's contract and not used here)."""
        if self.estimator.initialized:
            self.estimator = self._make_estimator()
        self.estimator.initialize(t_s, T_map_vehicle, v_map_mps)
        v = np.zeros(3) if v_map_mps is None else np.asarray(v_map_mps, dtype=float)
        self._last = PoseEstimate(t_s, np.asarray(T_map_vehicle, dtype=float), v, np.eye(6), 0)

    def add_imu(self, sample: ImuSample) -> list[PoseEstimate]:
        try:
            estimates = self.estimator.add_imu(sample)
        except Exception as exc:  # gtsam: RuntimeError, IndexError (map::at), ValueError
            return self._restart(sample.t_s, exc)
        self._last = estimates[-1] if estimates else self._last
        return estimates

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
        try:
            self.estimator.add_labels(frame.t_s, frame.camera, labels)
        except Exception as exc:
            return self._restart(frame.t_s, exc)
        return []

    def _restart(self, t_s: float, exc: Exception) -> list[PoseEstimate]:
        if self._last is None:  # never initialised: nothing to start from
            raise exc
        self.stats["restarts"] += 1
        self.estimator = restarted(self._make_estimator, self._last, max(t_s, self._last.t_s), exc)
        return []


def get_visual_pipeline(config: Config, coastline_map, cameras: dict, T_vehicle_imu) -> VisualPipeline:
    """cameras: name -> (drivers.camera.CameraModel, T_vehicle_optical (4, 4))."""
    from companion.vision.segment.factory import get_segmenter
    from companion.visual.estimator import get_estimator

    return VisualPipeline(
        lambda: get_estimator(config.estimator.visual, config.vision, coastline_map, cameras, T_vehicle_imu),
        lambda: get_segmenter(config.vision.segmenter),
    )
