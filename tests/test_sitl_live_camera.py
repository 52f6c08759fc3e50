"""Cameras rendered live for the SITL boat (companion/sitl/live_camera.py) and the harness's camera
stream (companion/sitl/harness.rendered_frames), without ArduPilot."""

from __future__ import annotations

import asyncio
import collections
import functools
import math
import time

import numpy as np
import pytest

from companion.sim.config import load_sim_config
from companion.sim.mission import build_mission
from companion.sitl.harness import CAMERAS, rendered_frames
from companion.sitl.live_camera import LiveCameras, camera_inputs
from companion.sitl.live_lidar import TruthSample
from companion.types import CameraFrame, ImuSample
from companion.sim.camera import LAND, SKY, WATER


@functools.cache
def _route():
    return build_mission(load_sim_config("kaneohe-short", duration_s=60.0)).route


def _route_truth(t_s: float) -> TruthSample:
    """On kaneohe-short's planned route, 30 m along it, heading along it at 2 m/s."""
    route = _route()
    p, d = route.xy(30.0), route.xy(30.0, 1)
    yaw = math.atan2(d[1], d[0])
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return TruthSample(t_s, np.array([p[0], p[1], 0.0]), R @ np.array([2.0, 0.0, 0.0]), R, np.zeros(3))


def test_live_cameras_see_sea_sky_and_the_shore_with_labels():
    cameras = LiveCameras(load_sim_config("kaneohe-short", duration_s=60.0), CAMERAS, t0_s=100.0)
    frames = cameras.render(_route_truth(112.5))
    assert [f.camera for f in frames] == ["cam0", "cam1", "cam2"]
    for f in frames:
        assert f.t_s == 112.5 and f.labels.shape == f.image_bgr.shape[:2] == (300, 480)
        assert np.mean(f.labels[-20:] == WATER) > 0.9 and np.mean(f.labels[:20] == SKY) > 0.5, f.camera
    land = [float(np.mean(f.labels == LAND)) for f in frames]
    assert max(land[1], land[2]) > 0.02 and min(land[1], land[2]) < 0.5 * max(land[1], land[2]), land  # one beam
    models = camera_inputs(CAMERAS)
    assert models["cam1"][0].size == (480, 300) and np.allclose(models["cam1"][1], CAMERAS[1].T_vehicle_cam())


class _SlowRenderer:
    """render(sample) takes 0.3 s (as three 480 x 300 frames do) and returns one frame per camera."""

    def __init__(self):
        self.samples: list[float] = []

    def render(self, sample):
        time.sleep(0.3)
        self.samples.append(sample.t_s)
        return [CameraFrame(sample.t_s, sample.t_s, f"cam{i}", np.zeros((2, 2, 3), np.uint8)) for i in range(3)]


class _Truth:
    """SharedTruth's queues, and a sample anywhere (the route built once: seconds on the event loop)."""

    def __init__(self):
        self.imu: collections.deque = collections.deque()
        self.attitude: collections.deque = collections.deque()

    def nearest(self, t_s: float):
        return _route_truth(t_s)


def test_the_camera_stream_renders_every_period_while_the_imu_flows_on():
    truth, renderer, counters = _Truth(), _SlowRenderer(), collections.Counter()

    async def main():
        async def imu():
            while True:
                t = time.monotonic()
                truth.imu.append(ImuSample(t, int(t * 1e6), np.array([0.0, 0.0, -9.8]), np.zeros(3)))
                await asyncio.sleep(0.01)

        producer = asyncio.create_task(imu())
        got = []
        stream = rendered_frames(renderer, truth, counters, 1.0)
        t0 = time.monotonic()
        async for m in stream:
            got.append((time.monotonic(), m))
            if sum(isinstance(m, CameraFrame) for _, m in got) == 9 or time.monotonic() - t0 > 4.0:
                break
        producer.cancel()
        await stream.aclose()
        return got

    got = asyncio.run(main())
    frames = [m for _, m in got if isinstance(m, CameraFrame)]
    imu_arrivals = np.array([t for t, m in got if isinstance(m, ImuSample)])
    assert len(renderer.samples) == 3 and len(frames) == 9  # at 0, 1 and 2 s, every camera
    assert np.diff(renderer.samples) == pytest.approx([1.0, 1.0], abs=0.1)
    assert np.diff(imu_arrivals).max() < 0.1  # not held back while a render runs (0.3 s each)
    assert counters["frames_rendered"] == 9 and counters["frames_dropped_render_busy"] == 0
