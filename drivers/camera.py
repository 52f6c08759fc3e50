"""Cameras: Kalibr camchain intrinsics and OpenCV capture (V4L2 device, GStreamer pipeline, video file).

`CameraModel` holds a Kalibr camera (pinhole with radtan or equidistant distortion) and projects
and undistorts with OpenCV. `CameraSource` yields `companion.types.CameraFrame`s stamped with the
host-monotonic clock at capture (`t_s`) and the source's own time (`t_source_s`:
CAP_PROP_POS_MSEC, the position in a file or the driver's timestamp; NaN where there is none).
Dropped frames are counted from gaps in the source time (frame index for files). A device that
does not open or stops delivering frames gets a log line, a counter and `healthy = False`.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from companion.types import CameraFrame

log = logging.getLogger(__name__)

DISTORTION_MODELS = ("radtan", "equidistant", "none")
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: K (3x3) [px], distortion coefficients, image size (width, height) [px].

    radtan: dist = (k1, k2, p1, p2) [OpenCV order]; equidistant: dist = (k1, k2, k3, k4).
    T_cam_imu: the IMU's pose in the camera frame (Kalibr), None where the camchain has none.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    distortion_model: str = "radtan"
    T_cam_imu: np.ndarray | None = None
    timeshift_cam_imu_s: float = 0.0
    extra: dict = field(default_factory=dict)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N,3) [m] (z forward) -> distorted pixels (N,2); NaN behind the camera."""
        points = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        px = np.full((len(points), 2), np.nan)
        front = points[:, 2] > 1e-9
        if front.any():
            obj = points[front].reshape(-1, 1, 3)
            zero = np.zeros(3)
            if self.distortion_model == "equidistant":
                img, _ = cv2.fisheye.projectPoints(obj, zero, zero, self.K, self.dist)
            else:
                img, _ = cv2.projectPoints(obj, zero, zero, self.K, self._cv_dist())
            px[front] = img.reshape(-1, 2)
        return px

    def undistort_points(self, px: np.ndarray) -> np.ndarray:
        """Distorted pixels (N,2) -> the pixels an ideal pinhole camera with the same K would see."""
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        if self.distortion_model == "equidistant":
            out = cv2.fisheye.undistortPoints(pts, self.K, self.dist, P=self.K)
        else:
            out = cv2.undistortPoints(pts, self.K, self._cv_dist(), R=None, P=self.K, criteria=_UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)

    def _cv_dist(self) -> np.ndarray:
        return self.dist if self.distortion_model == "radtan" else np.zeros(4)


def camera_model_from_kalibr(name: str, entry: dict) -> CameraModel:
    """One `camN` entry of a Kalibr camchain -> CameraModel (raises ValueError naming the problem)."""
    if entry.get("camera_model", "pinhole") != "pinhole":
        raise ValueError(f"{name}: camera_model {entry['camera_model']!r} is not supported (pinhole only)")
    model = entry.get("distortion_model", "none")
    if model not in DISTORTION_MODELS:
        raise ValueError(f"{name}: distortion_model {model!r} is not one of {DISTORTION_MODELS}")
    try:
        fu, fv, pu, pv = (float(v) for v in entry["intrinsics"])
        width, height = (int(v) for v in entry["resolution"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{name}: intrinsics [fu, fv, pu, pv] and resolution [w, h] are required ({exc})") from None
    dist = np.asarray(entry.get("distortion_coeffs", [0.0] * 4), dtype=np.float64)
    if model != "none" and dist.size != 4:
        raise ValueError(f"{name}: {model} needs 4 distortion_coeffs, got {dist.size}")
    T_cam_imu = np.asarray(entry["T_cam_imu"], dtype=np.float64) if "T_cam_imu" in entry else None
    if T_cam_imu is not None and T_cam_imu.shape != (4, 4):
        raise ValueError(f"{name}: T_cam_imu must be 4x4, got shape {T_cam_imu.shape}")
    return CameraModel(
        name=name,
        K=np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]]),
        dist=dist if model != "none" else np.zeros(4),
        size=(width, height),
        distortion_model="radtan" if model == "none" else model,
        T_cam_imu=T_cam_imu,
        timeshift_cam_imu_s=float(entry.get("timeshift_cam_imu", 0.0)),
        extra={k: v for k, v in entry.items() if k in ("rostopic", "cam_overlaps", "T_cn_cnm1")},
    )


def load_camchain(path: str | Path) -> dict[str, CameraModel]:
    """All cameras of a Kalibr camchain YAML, keyed cam0, cam1, ..."""
    data = yaml.safe_load(Path(path).read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a Kalibr camchain is a mapping of cam0, cam1, ...")
    return {name: camera_model_from_kalibr(name, entry) for name, entry in data.items()}


# ----- capture ------------------------------------------------------------------------------------


def device_kind(device: str) -> str:
    """'v4l2' (index, /dev/videoN or a udev link to one), 'gstreamer' (a pipeline with '!') or 'file'."""
    if device.isdigit() or device.startswith("/dev/"):
        return "v4l2"
    return "gstreamer" if "!" in device else "file"


def open_capture(device: str) -> cv2.VideoCapture:
    """Open a V4L2 device, a GStreamer pipeline or a video file with OpenCV."""
    kind = device_kind(device)
    if kind == "v4l2":  # OpenCV's V4L2 backend opens by index only
        name = device if device.isdigit() else Path(device).resolve().name.removeprefix("video")
        return cv2.VideoCapture(int(name), cv2.CAP_V4L2) if name.isdigit() else cv2.VideoCapture()
    if kind == "gstreamer":
        return cv2.VideoCapture(device, cv2.CAP_GSTREAMER)
    return cv2.VideoCapture(device)


def _has_gstreamer() -> bool:
    return any(
        line.split(":")[0].strip() == "GStreamer" and "YES" in line for line in cv2.getBuildInformation().splitlines()
    )


class CameraSource:
    """Frames from one camera (companion.config.CameraSensor) as CameraFrames; sync or async iteration.

    `counters`: frames, dropped_frames, read_failures, open_errors, size_mismatch.
    Iteration ends at the end of a file, or after `max_failures` reads in a row return nothing
    (then `healthy` is False).
    """

    def __init__(
        self,
        config,
        model: CameraModel | None = None,
        max_failures: int = 30,
        opener: Callable[[str], cv2.VideoCapture] = open_capture,
    ):
        self.config, self.model = config, model
        self.name = config.name
        self.max_failures = max_failures
        self._opener = opener
        self.counters: collections.Counter = collections.Counter()
        self.healthy = False
        self._capture: cv2.VideoCapture | None = None
        self._kind = device_kind(config.device)
        self._is_file = self._kind == "file"
        self._last_source_s = math.nan
        self._index = 0

    def open(self) -> bool:
        if self._is_file and not Path(self.config.device).is_file():
            return self._fail_open("no such video file")
        if self._kind == "gstreamer" and not _has_gstreamer():
            return self._fail_open("this OpenCV build has no GStreamer support")
        capture = self._opener(self.config.device)
        if not capture.isOpened():
            return self._fail_open(f"OpenCV cannot open it as a {self._kind} source (no such device?)")
        if not self._is_file:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.config.width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.config.height)
            capture.set(cv2.CAP_PROP_FPS, self.config.fps)
        self._capture, self.healthy = capture, True
        return True

    def _fail_open(self, why: str) -> bool:
        self.counters["open_errors"] += 1
        self.healthy = False
        log.error("camera %s: cannot open %r: %s", self.name, self.config.device, why)
        return False

    def read(self) -> CameraFrame | None:
        """The next frame, or None at the end of a file or when the camera has gone silent."""
        if self._capture is None and not self.open():
            return None
        for _ in range(self.max_failures):
            ok, image = self._capture.read()
            t_s = time.monotonic()
            if ok and image is not None:
                return self._frame(image, t_s)
            if self._is_file:
                log.info("camera %s: end of %s after %d frames", self.name, self.config.device, self._index)
                return None
            self.counters["read_failures"] += 1
        self.healthy = False
        log.error("camera %s: %d reads in a row returned no frame; marking unhealthy", self.name, self.max_failures)
        return None

    def _frame(self, image: np.ndarray, t_s: float) -> CameraFrame:
        pos_ms = self._capture.get(cv2.CAP_PROP_POS_MSEC)
        source_s = pos_ms * 1e-3 if self._is_file or pos_ms > 0 else math.nan
        if self._is_file:
            index = int(self._capture.get(cv2.CAP_PROP_POS_FRAMES)) - 1
            self._count_dropped(index - self._index)
            self._index = index
        else:
            self._count_dropped(self._frames_missed(source_s))
        self._check_size(image)
        self._last_source_s = source_s
        self.counters["frames"] += 1
        frame = CameraFrame(t_s=t_s, t_source_s=source_s, camera=self.name, image_bgr=image, frame_index=self._index)
        self._index += 1
        return frame

    def _frames_missed(self, source_s: float) -> int:
        if math.isnan(source_s) or math.isnan(self._last_source_s):
            return 0
        return max(0, round((source_s - self._last_source_s) * self.config.fps) - 1)

    def _count_dropped(self, n: int) -> None:
        if n > 0:
            self.counters["dropped_frames"] += n
            log.warning(
                "camera %s: %d frames dropped before frame %d (%d so far)",
                self.name,
                n,
                self._index + n,
                self.counters["dropped_frames"],
            )

    def _check_size(self, image: np.ndarray) -> None:
        if self.model is not None and (image.shape[1], image.shape[0]) != self.model.size:
            self.counters["size_mismatch"] += 1
            if self.counters["size_mismatch"] == 1:
                log.warning(
                    "camera %s: frames are %dx%d but the calibration is %dx%d",
                    self.name,
                    image.shape[1],
                    image.shape[0],
                    *self.model.size,
                )

    def __iter__(self) -> Iterator[CameraFrame]:
        while (frame := self.read()) is not None:
            yield frame
        self.close()

    async def __aiter__(self) -> AsyncIterator[CameraFrame]:
        while (frame := await asyncio.to_thread(self.read)) is not None:
            yield frame
        self.close()

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


def get_camera_source(config) -> CameraSource:
    """CameraSource for a CameraSensor config, with its camchain model when one is named."""
    model = load_camchain(config.camchain)[config.camchain_key] if config.camchain else None
    return CameraSource(config, model)
