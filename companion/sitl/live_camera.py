"""Cameras rendered live for the SITL boat: the preset's world (companion.sim) seen by the simulator's
camera rig from where the SITL boat is (a SIM_STATE sample, heave and the wave field as for the LiDAR:
LiveVessel), each frame with its ground-truth label image. The daemon's visual estimator uses the label
images when a frame carries them, so the segmenter is bypassed in the loop (its cost and its errors
are measured apart, on real photographs: `companion eval-seg`). `CameraRenderProcess` renders in a
spawned child process (about 0.07 CPU s per 480 x 300 frame and camera)."""

from __future__ import annotations

import functools

from companion.sim.config import SimConfig
from companion.sitl.live_lidar import LiveVessel, RenderProcess, TruthSample
from companion.types import CameraFrame


def camera_inputs(cameras: list) -> dict:
    """Inputs.cameras for simulated cameras: name -> (drivers.camera.CameraModel, T_vehicle_optical),
    as `companion replay` reads them from the camchain a recording of this rig writes."""
    from drivers.camera import camera_model_from_kalibr

    out = {}
    for spec in cameras:
        m = spec.model
        entry = {
            "intrinsics": [float(v) for v in m.intrinsics],
            "distortion_model": "radtan",
            "distortion_coeffs": [float(v) for v in m.distortion_coeffs],
            "resolution": [m.width, m.height],
        }
        out[spec.name] = (camera_model_from_kalibr(spec.name, entry), spec.T_vehicle_cam())
    return out


class LiveCameras:
    """render(truth) -> one CameraFrame per camera at truth.t_s, with its label image."""

    def __init__(self, sim_config: SimConfig, cameras: list, t0_s: float):
        from companion.sim.camera import CameraRig
        from companion.sim.camera_model import get_render_style
        from companion.sim.mission import build_mission

        world = build_mission(sim_config).world
        self.vessel = LiveVessel(world.waves, sim_config.motion, t0_s)
        self.rig = CameraRig(world, cameras, get_render_style(sim_config.preset), seed=sim_config.seed)
        self.frame_index = 0

    def render(self, truth: TruthSample) -> list[CameraFrame]:
        self.vessel.truth = truth
        T_map_vehicle = self.vessel.state(truth.t_s).T_map_vehicle[0]  # riding the simulated sea
        frames = self.rig.render(truth.t_s, T_map_vehicle, self.frame_index)
        self.frame_index += 1
        return [CameraFrame(f.t_s, f.t_s, f.camera, f.image_bgr, f.frame_index, f.labels) for f in frames]


class CameraRenderProcess(RenderProcess):
    """LiveCameras in its own process: render(truth) -> its frames, or None on a render error."""

    def __init__(self, sim_config: SimConfig, cameras: list, t0_s: float, start_timeout_s: float = 120.0):
        self.cameras = camera_inputs(cameras)
        super().__init__(
            functools.partial(LiveCameras, sim_config, cameras, t0_s), "cameras", start_timeout_s=start_timeout_s
        )
