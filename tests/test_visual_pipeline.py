"""The visual estimator as the daemon runs it (companion/visual_pipeline.py): label frames in,
re-initialisation, a failing solver replaced from its last estimate, frames of unknown cameras."""

from __future__ import annotations

import numpy as np

from companion.config import Config
from companion.frames import T_from_xyz_rpy
from companion.types import CameraFrame, ImuSample, PoseEstimate
from companion.visual_pipeline import VisualPipeline, get_visual_pipeline


def imu(t_s: float) -> ImuSample:  # level, at rest or at constant velocity: the specific force of gravity (FRD)
    return ImuSample(t_s, 0, np.array([0.0, 0.0, -9.80665]), np.zeros(3))


def run(pipeline, t0_s: float, seconds: float) -> list:
    out = []
    for j in range(1, int(seconds * 200) + 1):
        out += pipeline.add_imu(imu(t0_s + j / 200))
    return out


def test_initialize_again_starts_a_new_estimator_where_it_is_told():
    pipeline = get_visual_pipeline(Config(), None, {}, None)
    pipeline.initialize(0.0, np.eye(4), np.array([2.0, 0.0, 0.0]))
    first = run(pipeline, 0.0, 2.0)
    assert len(first) == 20 and abs(first[-1].T_map_vehicle[0, 3] - 4.0) < 0.1  # 2 m/s east for 2 s
    old = pipeline.estimator
    pipeline.initialize(2.0, T_from_xyz_rpy(100.0, 50.0, 0.0, 0.0, 0.0, np.pi / 2), np.array([0.0, 2.0, 0.0]))
    assert pipeline.estimator is not old  # (initialising the same smoother twice broke gtsam's keys)
    second = run(pipeline, 2.0, 1.0)
    assert len(second) == 10
    np.testing.assert_allclose(second[-1].T_map_vehicle[:2, 3], [100.0, 52.0], atol=0.1)


class FailingAt:
    """A stand-in estimator: a keyframe every 10th sample at its initial pose moved on at its
    velocity; its solver fails (as gtsam's map::at) at the `fail_at`-th sample."""

    def __init__(self, fail_at: int | None):
        self.fail_at, self.n, self.initialized, self.front_ends = fail_at, 0, False, {"cam0": None}

    def initialize(self, t_s, T, v):
        self.t0, self.T, self.v, self.initialized = t_s, np.array(T), np.asarray(v), True

    def add_imu(self, sample):
        self.n += 1
        if self.n == self.fail_at:
            raise IndexError("map::at")
        if self.n % 10:
            return []
        T = self.T.copy()
        T[:3, 3] += self.v * (sample.t_s - self.t0)
        return [PoseEstimate(sample.t_s, T, self.v, np.eye(6), 50)]

    def add_labels(self, t_s, camera, labels):
        return 0


def test_a_failing_solver_is_replaced_from_its_last_estimate(caplog):
    made = []

    def make():
        made.append(FailingAt(25 if not made else None))
        return made[-1]

    pipeline = VisualPipeline(make, lambda: None)
    pipeline.initialize(0.0, np.eye(4), np.array([1.0, 0.0, 0.0]))
    out = run(pipeline, 0.0, 0.5)  # 100 samples
    assert pipeline.stats["restarts"] == 1 and len(made) == 2
    assert "visual estimator failed at t = 0.12 s (map::at)" in caplog.text
    assert len(out) == 2 + 7  # two keyframes before the failure, seven from the new estimator
    # the new one started at 0.125 s from the last estimate (0.1 m at 0.1 s) moved on at its 1 m/s
    np.testing.assert_allclose(out[-1].T_map_vehicle[0, 3], 0.475, atol=1e-9)


def test_label_frames_skip_the_segmenter_and_unknown_cameras_are_counted(caplog):
    segmented = []
    pipeline = VisualPipeline(lambda: FailingAt(None), lambda: segmented.append(1))
    pipeline.initialize(0.0, np.eye(4), np.zeros(3))
    labels = np.zeros((4, 4), np.uint8)
    pipeline.add_frame(CameraFrame(0.1, 0.1, "cam0", np.zeros((4, 4, 3), np.uint8), 0, labels))
    pipeline.add_frame(CameraFrame(0.2, 0.2, "cam9", np.zeros((4, 4, 3), np.uint8), 0, labels))
    pipeline.add_frame(CameraFrame(0.3, 0.3, "cam9", np.zeros((4, 4, 3), np.uint8), 1, labels))
    assert pipeline.stats["frames_labelled"] == 1 and pipeline.stats["frames_unknown_camera"] == 2
    assert not segmented and caplog.text.count("has no calibration here") == 1
