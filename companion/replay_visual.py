"""`companion replay RECORDING --estimator visual [--mode M] [--labels] --out est.tum`.

Runs the visual estimator (companion/visual) offline over a recording read through the real parsers:
the sbgECom IMU stream, each camera's video (drivers/recording.py, OpenCV) and the Kalibr camchain;
with --labels the recording's ground-truth label images replace the segmenter, to split perception
error from estimation error. Each camera is used at estimator.visual.frame_rate_hz. The estimator
starts from the truth pose and velocity at the first IMU sample (a real user gives them from GPS at
the start). Writes the trajectory as TUM, a per-frame timing log `<out>.timing.csv` (segmentation,
front-end, the back end's IMU / smoother / registration work since the previous frame) and a summary
`<out>.summary.json`.
"""

from __future__ import annotations

import heapq
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from companion.config import Config, InputError, user_file
from companion.replay import ReplayResult, T_vehicle_imu, check_imu, interpolate_pose, interpolate_velocity, load_truth
from companion.types import AttitudeSample, ImuSample

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frame:
    t_s: float
    camera: str
    index: int
    pixels: np.ndarray  # a label image with labels, else the BGR image
    is_labels: bool


def camera_models(rec) -> dict:
    """name -> (CameraModel from the camchain, T_vehicle_optical) of every camera of the recording."""
    from drivers.camera import load_camchain

    cameras = {}
    for cam in rec.meta.streams.cameras:
        path = rec.dir / cam.camchain
        with user_file(path, "the cameras' calibration"):
            chain = load_camchain(path)
        key = getattr(cam, "camchain_key", cam.name)
        if key not in chain:
            raise InputError(f"{path}: no {key!r} for camera {cam.name!r}; it holds {sorted(chain)}")
        cameras[cam.name] = (chain[key], np.asarray(cam.T_vehicle_sensor, dtype=float))
    return cameras


def camera_stream(rec, name: str, labels: bool, rate_hz: float) -> Iterator[Frame]:
    """One camera's frames (label images with `labels`), thinned to at most rate_hz."""
    if labels:
        source = rec.camera_labels(name)
    else:
        source = ((f.t_s, f.frame_index, f.image_bgr) for f in rec.camera_frames(name))
    last_s = -np.inf
    for t_s, index, pixels in source:
        if t_s - last_s >= 1.0 / rate_hz - 1e-6:
            last_s = t_s
            yield Frame(t_s, name, index, pixels, labels)


def replay_visual(
    recording_dir, config: Config, mode: str, labels: bool, duration_s: float | None = None, progress: bool = True
) -> ReplayResult:
    """The visual estimator in `mode` over a recording (its first duration_s seconds when given)."""
    from companion.recording_map import recording_coastline_map
    from companion.vision.segment.factory import get_segmenter
    from companion.visual.estimator import get_estimator
    from drivers.recording import META_FILE, open_recording

    with user_file(Path(recording_dir) / META_FILE):
        rec = open_recording(recording_dir)
    check_imu(rec)
    if not rec.meta.streams.cameras:
        raise InputError(f"{rec.dir}: the recording has no camera stream; the visual estimator needs one")
    truth = load_truth(rec)
    with user_file(rec.dir / rec.meta.map.path, "the coastline map of the recording"):
        cmap = recording_coastline_map(rec)
    visual = config.estimator.visual.model_copy(update={"mode": mode})
    cameras, T_imu = camera_models(rec), T_vehicle_imu(rec)
    segmenter = None if labels else get_segmenter(config.vision.segmenter)
    frames = [camera_stream(rec, c.name, labels, visual.frame_rate_hz) for c in rec.meta.streams.cameras]
    inputs = heapq.merge(rec.imu_samples(), *frames, key=lambda m: m.t_s)
    return _run(
        lambda: get_estimator(visual, config.vision, cmap, cameras, T_imu),
        segmenter,
        inputs,
        truth,
        rec,
        duration_s,
        progress,
        f"visual {mode}",
    )


def _run(make_estimator, segmenter, inputs, truth, rec, duration_s, progress, desc) -> ReplayResult:
    """An estimator whose solver fails (gtsam raises RuntimeError) is logged, counted and replaced by
    a new one started from the last estimate."""
    total = rec.meta.duration_s if duration_s is None else min(duration_s, rec.meta.duration_s)
    bar = tqdm(total=total, unit="s", disable=not progress, desc=desc, bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s")
    estimates, rows, back = [], [], np.zeros(2)  # back end (wall, cpu) [s] since the last frame
    t_first, wall0, restarts = None, time.perf_counter(), 0
    estimator = make_estimator()
    for item in inputs:
        if t_first is None:
            t_first = item.t_s
            estimator.initialize(t_first, interpolate_pose(truth, t_first), interpolate_velocity(truth, t_first))
        if duration_s is not None and item.t_s - t_first > duration_s:
            break
        if isinstance(item, ImuSample):
            t0 = np.array([time.perf_counter(), time.process_time()])
            try:
                estimates.extend(estimator.add_imu(item))
            except RuntimeError as exc:
                if not estimates:
                    raise
                estimator, restarts = restarted(make_estimator, estimates[-1], item.t_s, exc), restarts + 1
            back += np.array([time.perf_counter(), time.process_time()]) - t0
        elif isinstance(item, AttitudeSample):
            estimator.add_attitude(item)
        elif isinstance(item, Frame):
            rows.append(_frame_row(estimator, segmenter, item, back))
            back = np.zeros(2)
            bar.update(min(item.t_s - t_first, total) - bar.n)
    bar.close()
    span_s = (estimates[-1].t_s - estimates[0].t_s) if estimates else 0.0
    return ReplayResult(
        estimates,
        rows,
        {**estimator.stats, "restarts": restarts, "registrations_log": estimator.registrations},
        truth,
        time.perf_counter() - wall0,
        span_s,
        {"preset": rec.meta.preset},
    )


def restarted(make_estimator, last, t_s: float, exc: Exception):
    first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    log.error("visual estimator failed at t = %.2f s (%s): restarted from its last estimate", t_s, first_line)
    T = np.array(last.T_map_vehicle, dtype=float, copy=True)
    T[:3, 3] += np.asarray(last.velocity_map_mps, dtype=float) * (t_s - last.t_s)  # moved on to t_s
    estimator = make_estimator()
    estimator.initialize(t_s, T, last.velocity_map_mps)
    return estimator


def _frame_row(estimator, segmenter, frame: Frame, back: np.ndarray) -> dict:
    """Segment (unless labels) and observe one frame; its timing row [ms]."""
    t0 = np.array([time.perf_counter(), time.process_time()])
    labels = frame.pixels if frame.is_labels else segmenter.segment(frame.pixels)
    t1 = np.array([time.perf_counter(), time.process_time()])
    n_points = estimator.add_labels(frame.t_s, frame.camera, labels)
    t2 = np.array([time.perf_counter(), time.process_time()])
    segment, front = 1e3 * (t1 - t0), 1e3 * (t2 - t1)
    total = segment + front + 1e3 * back
    return {
        "t_s": frame.t_s,
        "camera": frame.camera,
        "frame_index": frame.index,
        "n_points": n_points,
        "segment_ms": round(float(segment[0]), 3),
        "front_end_ms": round(float(front[0]), 3),
        "back_end_ms": round(float(1e3 * back[0]), 3),
        "total_ms": round(float(total[0]), 3),
        "segment_cpu_ms": round(float(segment[1]), 3),
        "front_end_cpu_ms": round(float(front[1]), 3),
        "back_end_cpu_ms": round(float(1e3 * back[1]), 3),
        "total_cpu_ms": round(float(total[1]), 3),
    }
