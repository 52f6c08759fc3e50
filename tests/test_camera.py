"""Kalibr camchain parsing, projection against the closed-form models, and OpenCV capture."""

from __future__ import annotations

import asyncio
import logging
import math

import cv2
import numpy as np
import pytest
import yaml

from companion.config import CameraSensor
from drivers.camera import CameraSource, _has_gstreamer, get_camera_source, load_camchain

T_CAM_IMU = [[0.0, -1.0, 0.0, 0.05], [0.0, 0.0, -1.0, 0.10], [1.0, 0.0, 0.0, -0.02], [0.0, 0.0, 0.0, 1.0]]
CAMCHAIN = {
    "cam0": {
        "camera_model": "pinhole",
        "intrinsics": [461.6, 460.3, 363.0, 248.1],
        "distortion_model": "radtan",
        "distortion_coeffs": [-0.2917, 0.08228, 5.333e-05, -1.578e-04],
        "resolution": [752, 480],
        "T_cam_imu": T_CAM_IMU,
        "timeshift_cam_imu": 0.0042,
        "rostopic": "/cam0/image_raw",
    },
    "cam1": {
        "camera_model": "pinhole",
        "intrinsics": [380.0, 381.0, 480.0, 300.0],
        "distortion_model": "equidistant",
        "distortion_coeffs": [0.012, -0.004, 0.0011, -0.0002],
        "resolution": [960, 600],
    },
}


@pytest.fixture
def camchain_path(tmp_path):
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(CAMCHAIN))
    return path


def _radtan(points, fu, fv, pu, pv, k1, k2, p1, p2):
    x, y = points[:, 0] / points[:, 2], points[:, 1] / points[:, 2]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fu * xd + pu, fv * yd + pv], axis=1)


def _equidistant(points, fu, fv, pu, pv, k1, k2, k3, k4):
    x, y = points[:, 0] / points[:, 2], points[:, 1] / points[:, 2]
    r = np.hypot(x, y)
    theta = np.arctan(r)
    theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    return np.stack([fu * theta_d / r * x + pu, fv * theta_d / r * y + pv], axis=1)


def test_camchain_parsing(camchain_path):
    cams = load_camchain(camchain_path)
    assert set(cams) == {"cam0", "cam1"}
    cam0, cam1 = cams["cam0"], cams["cam1"]
    assert cam0.K[0, 0] == 461.6 and cam0.K[1, 2] == 248.1 and cam0.size == (752, 480)
    assert cam0.distortion_model == "radtan" and cam1.distortion_model == "equidistant"
    assert np.array_equal(cam0.T_cam_imu, np.array(T_CAM_IMU)) and cam1.T_cam_imu is None
    assert cam0.timeshift_cam_imu_s == 0.0042


@pytest.mark.parametrize("key, closed_form", [("cam0", _radtan), ("cam1", _equidistant)])
def test_project_matches_closed_form_and_undistort_inverts(camchain_path, key, closed_form):
    cam = load_camchain(camchain_path)[key]
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-4, 4, 200), rng.uniform(-2.5, 2.5, 200), rng.uniform(5, 50, 200)])
    px = cam.project(points)
    entry = CAMCHAIN[key]
    assert np.abs(px - closed_form(points, *entry["intrinsics"], *entry["distortion_coeffs"])).max() < 1e-6
    pinhole = (cam.K @ (points / points[:, 2:3]).T).T[:, :2]
    assert np.abs(cam.undistort_points(px) - pinhole).max() < 1e-4  # px


def test_project_behind_camera_is_nan(camchain_path):
    cam = load_camchain(camchain_path)["cam0"]
    px = cam.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 10.0]]))
    assert np.isnan(px[0]).all() and px[1] == pytest.approx([363.0, 248.1])


def test_bad_camchain_entry_is_named(tmp_path):
    bad = dict(CAMCHAIN["cam0"], distortion_model="fov")
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump({"cam0": bad}))
    with pytest.raises(ValueError, match="cam0: distortion_model 'fov'"):
        load_camchain(path)


def _write_video(path, n=20, fps=15.0, size=(160, 120)):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for i in range(n):
        writer.write(np.full((size[1], size[0], 3), 10 * i, np.uint8))
    writer.release()


def test_video_file_replay(tmp_path, camchain_path):
    _write_video(tmp_path / "cam0.mp4")
    config = CameraSensor(name="bow", device=str(tmp_path / "cam0.mp4"), camchain=camchain_path, fps=15)
    source = get_camera_source(config)
    frames = list(source)
    assert len(frames) == 20 and source.healthy
    assert [f.frame_index for f in frames] == list(range(20))
    assert np.allclose([f.t_source_s for f in frames], np.arange(20) / 15.0, atol=1e-3)
    assert np.all(np.diff([f.t_s for f in frames]) >= 0)
    assert frames[0].image_bgr.shape == (120, 160, 3) and frames[0].camera == "bow"
    brightness = [f.image_bgr.mean() for f in frames]
    assert np.all(np.diff(brightness) > 0) and abs(brightness[10] - 100) < 5
    assert source.counters["frames"] == 20 and source.counters["dropped_frames"] == 0
    assert source.counters["size_mismatch"] == 20  # 160x120 video, 752x480 calibration


def test_video_file_async(tmp_path):
    _write_video(tmp_path / "cam0.mp4", n=5)
    source = CameraSource(CameraSensor(name="c", device=str(tmp_path / "cam0.mp4")))

    async def collect():
        return [frame async for frame in source]

    assert [f.frame_index for f in asyncio.run(collect())] == list(range(5))


@pytest.mark.parametrize("device", ["/dev/video99", "/nonexistent/cam.mp4"])
def test_missing_device_is_unhealthy(device, caplog):
    source = CameraSource(CameraSensor(name="mast", device=device))
    with caplog.at_level(logging.ERROR):
        assert list(source) == []
    assert not source.healthy and source.counters["open_errors"] == 1
    assert "camera mast: cannot open" in caplog.text


class _FakeLiveCapture:
    """A live camera stand-in: frames at the given driver timestamps [ms], then nothing."""

    def __init__(self, times_ms):
        self._times_ms, self._now_ms = list(times_ms), math.nan

    def isOpened(self):
        return True

    def set(self, *_):
        return True

    def read(self):
        if not self._times_ms:
            return False, None
        self._now_ms = self._times_ms.pop(0)
        return True, np.zeros((600, 960, 3), np.uint8)

    def get(self, prop):
        return self._now_ms if prop == cv2.CAP_PROP_POS_MSEC else 0.0

    def release(self):
        pass


def test_live_gaps_count_dropped_frames_and_silence_is_unhealthy(caplog):
    period_ms = 1000 / 15
    times_ms = [1000 + k * period_ms for k in (0, 1, 2, 5, 6)]  # frames 3 and 4 never arrive
    source = CameraSource(
        CameraSensor(name="port", device="0", fps=15), max_failures=5, opener=lambda device: _FakeLiveCapture(times_ms)
    )
    with caplog.at_level(logging.WARNING):
        frames = list(source)
    assert len(frames) == 5 and source.counters["dropped_frames"] == 2
    assert frames[3].t_source_s == pytest.approx(1000e-3 + 5 * period_ms * 1e-3)
    assert not source.healthy and source.counters["read_failures"] == 5
    assert "reads in a row returned no frame" in caplog.text


def test_gstreamer_pipeline(caplog):
    source = CameraSource(CameraSensor(name="gst", device="videotestsrc num-buffers=3 ! videoconvert ! appsink"))
    with caplog.at_level(logging.ERROR):
        frames = list(source)
    if _has_gstreamer():
        assert len(frames) == 3 and source.counters["frames"] == 3
    else:  # the opencv-python-headless wheel here is built without GStreamer
        assert frames == [] and source.counters["open_errors"] == 1
        assert "no GStreamer support" in caplog.text
