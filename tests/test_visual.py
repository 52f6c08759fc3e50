"""The visual hierarchy estimator (companion/visual): correlative matching, submaps, smoothers, replay."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest
import shapely

from companion.cli import main
from companion.coastline_map import CoastlineMap
from companion.config import (
    Config,
    VisionConfig,
    VisualConfig,
    VisualCorrelativeConfig,
    VisualLocalConfig,
    VisualSubmapConfig,
)
from companion.eval.metrics import evaluate
from companion.eval.trajectory import Trajectory, read_tum
from companion.frames import GeodeticOrigin, T_from_xyz_rpy, rpy_from_rot
from companion.replay import interpolate_pose
from companion.replay_visual import _run, replay_visual
from companion.sim.camera_model import default_cameras
from companion.sim.config import load_sim_config
from companion.sim.recording import add_cameras, write_recording
from companion.types import AttitudeSample, ImuSample, PoseEstimate
from companion.visual.correlative import CorrelativeMatcher
from companion.visual.estimator import get_estimator
from companion.visual.front_end import FrameObservation
from companion.visual.local_smoother import start_forward_speed_mps
from companion.visual.submap import SubmapBuilder

ORIGIN = GeodeticOrigin(21.5975, -158.1040, 3.0)


def coast_map(land, edge: str = "waterline") -> CoastlineMap:
    cmap = CoastlineMap.from_polygons(land, (-300, -300, 300, 300), 1.0, ORIGIN)
    cmap.edge = edge
    return cmap


def boundary_points(land, spacing_m: float, within) -> np.ndarray:
    """Points every spacing_m along the land's boundary, those inside the `within` geometry."""
    ring = shapely.intersection(land.boundary, within)
    s = np.arange(0.0, ring.length, spacing_m)
    return np.array([[p.x, p.y] for p in shapely.line_interpolate_point(ring, s)])


def test_correlative_recovers_a_known_offset_on_a_curved_shore():
    island = shapely.Point(0.0, 60.0).buffer(50.0, quad_segs=64)  # the boat south of a round island
    seen = boundary_points(island, 1.0, shapely.box(-60, -10, 60, 45))  # its southern half, a 100 m arc
    true_offset = np.array([7.3, -4.6])
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(island))
    match = matcher.match(seen - true_offset, center_xy_m=np.array([0.0, -20.0]))
    assert match is not None
    np.testing.assert_allclose(match.offset_xy_m, true_offset, atol=0.8)
    assert np.sqrt(np.linalg.eigvalsh(match.cov_xy_m2)).max() < 3.0  # a curve constrains both axes
    assert match.fitness > 0.9
    assert match.blocks_scored < match.blocks_total / 4  # the coarse level pruned most of the search


def test_correlative_covariance_is_elongated_along_a_straight_shore():
    land = shapely.box(-1e3, 20.0, 1e3, 1e3)  # a straight shore along x, 20 m north
    seen = boundary_points(land, 1.0, shapely.box(-40, 0, 40, 40))
    true_offset = np.array([5.0, 3.0])
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land))
    match = matcher.match(seen - true_offset, center_xy_m=np.zeros(2))
    assert match is not None
    assert abs(match.offset_xy_m[1] - true_offset[1]) < 0.8  # across the shore: recovered
    eigval, eigvec = np.linalg.eigh(match.cov_xy_m2)
    assert abs(eigvec[0, 1]) > 0.99  # the loose axis lies along the shore (x)
    assert np.sqrt(eigval[1]) >= 100.0  # never a tight along-shore constraint
    assert np.sqrt(eigval[0]) < 2.0  # tight across it (at the floor of a shared error)
    assert np.sqrt(match.cov_xy_m2[1, 1]) < 2.0


def test_far_noisy_points_no_longer_pull_a_match():
    """Near points (sigma 1 m) on a straight shore, far ones (sigma 15 m) all 8 m too far: with their
    own sigmas the far points barely move the across-shore offset; scored alike they drag it."""
    land = shapely.box(-1e3, 20.0, 1e3, 1e3)
    near = boundary_points(land, 1.0, shapely.box(-30, 0, 30, 40))
    far = boundary_points(land, 0.5, shapely.box(-150, 0, 150, 40)) + [0.0, 8.0]
    points, sigma = np.vstack([near, far]), np.r_[np.full(len(near), 1.0), np.full(len(far), 15.0)]
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land))
    own = matcher.match(points, np.zeros(2), sigma)
    alike = matcher.match(points, np.zeros(2))
    assert own is not None and alike is not None
    assert abs(own.offset_xy_m[1]) < 0.7, own.offset_xy_m
    assert alike.offset_xy_m[1] < -3.0, alike.offset_xy_m  # the far points outnumber the near ones


def test_the_claimed_across_shore_sigma_covers_the_real_error():
    """Submaps of a straight shore whose cells each carry a range error of their own sigma (1-6 m)
    and one error shared by the whole submap (as a frame's attitude or the waves give): the across-
    shore error stays within 2 claimed sigmas in 95 % of the trials, and the claim is not vacuous."""
    land = shapely.box(-1e3, 20.0, 1e3, 1e3)
    shore = boundary_points(land, 1.0, shapely.box(-40, 0, 40, 40))
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land))
    rng = np.random.default_rng(1)
    z = []
    for _ in range(40):
        sigma = rng.uniform(1.0, 6.0, len(shore))
        noisy = shore + np.column_stack([np.zeros(len(shore)), rng.normal(0.0, sigma) + rng.normal(0.0, 1.0)])
        match = matcher.match(noisy, np.zeros(2), sigma)
        assert match is not None
        z.append(match.offset_xy_m[1] / np.sqrt(match.cov_xy_m2[1, 1]))  # the truth: no offset
    z = np.abs(z)
    assert np.mean(z < 2.0) >= 0.95, np.sort(z)
    assert np.sqrt(np.mean(z**2)) > 0.3, np.sort(z)  # not so loose that any error passes


def test_an_overhead_map_lets_the_waterline_lie_under_its_canopy_edge():
    """Points 2 m inland of the map's edge (the waterline under trees): an overhead map takes them as
    on the coast (no offset), a waterline map pulls them onto its edge."""
    land = shapely.Point(0.0, 60.0).buffer(50.0, quad_segs=64)
    seen = boundary_points(shapely.Point(0.0, 60.0).buffer(48.0, quad_segs=64), 1.0, shapely.box(-60, -10, 60, 45))
    overhead = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land, "overhead")).match(seen, np.zeros(2))
    waterline = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land)).match(seen, np.zeros(2))
    assert overhead is not None and waterline is not None
    assert np.linalg.norm(overhead.offset_xy_m) < 0.8, overhead.offset_xy_m
    assert waterline.offset_xy_m[1] < -1.2, waterline.offset_xy_m  # pulled south onto the edge


def test_correlative_refuses_points_off_the_map_and_an_empty_scan():
    land = shapely.box(-1e3, 20.0, 1e3, 1e3)
    matcher = CorrelativeMatcher(VisualCorrelativeConfig(), coast_map(land))
    assert matcher.match(np.zeros((0, 2)), np.zeros(2)) is None
    assert matcher.match(np.array([[0.0, 20.0]]), np.array([5000.0, 0.0])) is None


def test_submap_keeps_the_dense_shore_and_fits_its_line():
    builder = SubmapBuilder(VisualSubmapConfig())
    rng = np.random.default_rng(0)
    for t in np.arange(0.0, 12.0, 0.5):  # the boat at (2 t, 0) heading east, a shore 30 m north of it
        along = rng.uniform(-20.0, 20.0, 60)
        shore = np.column_stack([along, np.full(60, 30.0) + rng.normal(0.0, 0.3, 60)])
        clutter = rng.uniform(-40.0, 40.0, (6, 2))  # sparse false points
        builder.add(t, np.vstack([shore, clutter]), np.full(66, 1.0))
    submap = builder.build(11.5, lambda t: np.array([2.0 * t, 0.0, 0.0]))
    assert submap is not None
    assert abs(submap.direction_xy[1]) < 0.05  # the line runs east
    assert abs(submap.centroid_xy_m[1] - 30.0) < 1.0
    assert submap.width_m < 1.5
    assert np.abs(submap.cells_xy_m[:, 1] - 30.0).max() < 1.5  # the clutter's cells were dropped
    assert submap.length_m > 20.0  # the densest tenth of a 60 m shore, seen over the 10 s window
    assert builder.oldest_s >= 1.5  # the observations older than the 10 s window were dropped


def straight_run(mode: str, duration_s: float = 20.0, yaw_rad: float = 0.3, speed_mps: float = 2.0, **local):
    """The estimator (local: VisualLocalConfig settings) over a noiseless IMU and heading stream of a
    boat at speed_mps on a straight line, started with its true velocity."""
    config = VisualConfig(mode=mode, local=VisualLocalConfig(**local))
    est = get_estimator(config, VisionConfig(), None, {}, None)
    v = speed_mps * np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    est.initialize(0.0, T_from_xyz_rpy(0, 0, 0, 0, 0, yaw_rad), v)
    out = []
    for j in range(1, int(duration_s * 200) + 1):
        t = j / 200
        if j % 4 == 0:
            est.add_attitude(AttitudeSample(t, 0, 0.0, 0.0, np.pi / 2 - yaw_rad, np.full(3, 0.01)))
        out += est.add_imu(ImuSample(t, 0, np.array([0.0, 0.0, -9.80665]), np.zeros(3)))
    return est, out, v


def test_odometry_follows_a_straight_run_with_a_growing_covariance():
    est, out, v = straight_run("odom-only")
    assert len(out) == 200  # 10 Hz keyframes
    np.testing.assert_allclose(out[-1].T_map_vehicle[:3, 3], 20.0 * v, atol=0.05)
    sigma = [np.sqrt(e.cov_6x6[0, 0]) for e in out]
    assert sigma[-1] > 2.0 * sigma[10]


def test_the_forward_velocity_prior_is_centred_on_the_start_speed():
    """A boat at 1.2 m/s: the prior at the start's forward speed keeps the odometry on it; at the
    configured 2 m/s (the old behaviour, or a start at rest) the prior drags it ahead."""
    _, out, v = straight_run("odom-only", speed_mps=1.2)
    np.testing.assert_allclose(out[-1].T_map_vehicle[:3, 3], 20.0 * v, atol=0.3)
    _, dragged, _ = straight_run("odom-only", speed_mps=1.2, forward_speed_source="config")
    assert np.linalg.norm(dragged[-1].T_map_vehicle[:3, 3] - 20.0 * v) > 5.0
    at_rest = start_forward_speed_mps(VisualLocalConfig(), np.eye(3), np.zeros(3))
    assert at_rest == VisualLocalConfig().forward_speed_mps == 2.0
    backwards = start_forward_speed_mps(VisualLocalConfig(), np.eye(3), np.array([-1.0, 0.0, 0.0]))
    assert backwards == 2.0


def test_a_registration_counts_its_points_once_over_the_overlapping_submaps():
    """Registrations every 2 s of 10 s submaps: each frame's points are in 5 of them, so each
    registration's covariance is 5 x the matcher's (as if the submaps did not overlap)."""
    est, _, _ = straight_run("fixed-lag", duration_s=12.0)
    cov = np.diag([4.0, 1e6])
    match = SimpleNamespace(offset_xy_m=np.array([0.0, 1.0]), cov_xy_m2=cov, fitness=1.0)
    est.matcher = SimpleNamespace(match=lambda *args: match)
    est.submaps = SimpleNamespace(
        build=lambda *args: SimpleNamespace(points_xy_m=np.zeros((3, 2)), points_sigma_m=None)
    )
    est._register(est.matcher, est.local.k)
    np.testing.assert_allclose(est.registrations[-1][2], 5.0 * cov)
    once_a_window = VisualConfig(global_graph={"register_every": 10})  # one per 10 s: no overlap
    assert get_estimator(once_a_window, VisionConfig(), None, {}, None)._overlap == 1.0


def test_an_indeterminate_joint_marginal_reuses_the_last_relative_covariance(monkeypatch):
    """Where gtsam.Marginals fails, the relative factor takes the last joint-marginal covariance
    per second (not the two absolute marginals, as loose as the whole drift of the odometry frame)."""
    est, _, _ = straight_run("odom-only", duration_s=6.0)
    local, k = est.local, est.local.k
    _, good = local.relative(k - 10, k, (0.001, 0.02))  # 1 s apart
    absolute_m = np.sqrt(local.smoother.marginalCovariance(gtsam.symbol_shorthand.X(k))[3, 3])

    def indeterminate(*args):
        raise RuntimeError("Indeterminate linear system detected")

    monkeypatch.setattr(gtsam, "Marginals", indeterminate)
    _, fallback = local.relative(k - 20, k, (0.001, 0.02))  # 2 s apart
    np.testing.assert_allclose(fallback, 2.0 * good, rtol=1e-6)
    assert local.relative_fallbacks == 1
    assert np.sqrt(fallback[3, 3]) < 0.5 * absolute_m


def test_a_delayed_correction_moves_earlier_keyframes_in_hierarchy_mode_only():
    """A registration of t = 12 s arrives at t = 20 s: past the local smoother's 3 s lag."""
    for mode, moves in (("hierarchy", True), ("fixed-lag", False)):
        est, _, _ = straight_run(mode)
        t, before = est.keyframe_poses()
        earlier = (t >= 9.0) & (t <= 12.0)
        k12 = int(np.argmin(np.abs(t - 12.0)))
        assert est.correct(12.0, before[k12, :2, 3] + [0.0, 3.0], np.eye(2)) is moves
        _, after = est.keyframe_poses()
        shift_m = after[: len(before)][earlier, 1, 3] - before[earlier, 1, 3]
        if moves:
            assert shift_m.min() > 0.5, shift_m  # spread back over the keyframes before it
        else:
            np.testing.assert_array_equal(shift_m, 0.0)


class RecordingFrontEnd:
    """A camera front-end stand-in: records the attitude it is given, reports a horizon if set."""

    def __init__(self, horizon_rad: tuple[float, float] | None = None):
        self.horizon_rad, self.given = horizon_rad, []

    def observe(self, labels, roll_rad, pitch_rad, sigma_rad):
        self.given.append((roll_rad, pitch_rad, sigma_rad))
        return FrameObservation(np.zeros((0, 2)), np.zeros(0), self.horizon_rad, 1e-3)


def test_a_frame_sees_the_attitude_of_its_own_instant():
    """Rolling at 0.2 rad/s, a frame 80 ms after the latest keyframe is projected with the roll of
    its own time (not the keyframe's); a camera without a horizon takes one measured at the same
    instant by another camera, with that horizon's sigma."""
    est = get_estimator(VisualConfig(mode="odom-only"), VisionConfig(), None, {}, None)
    est.front_ends = {"a": RecordingFrontEnd(), "b": RecordingFrontEnd((0.3, -0.1)), "c": RecordingFrontEnd()}
    est.initialize(0.0, np.eye(4), np.array([2.0, 0.0, 0.0]))
    for j in range(1, 117):  # 200 Hz up to 0.58 s; keyframes every 0.1 s
        est.add_imu(ImuSample(j / 200, 0, np.array([0.0, 0.0, -9.80665]), np.array([0.2, 0.0, 0.0])))
    roll_keyframe = rpy_from_rot(est.local.pose(est.local.k).rotation().matrix())[0]
    for camera in ("a", "b", "c"):
        est.add_labels(0.58, camera, np.zeros((4, 4), np.uint8))
    roll_a, _, sigma_a = est.front_ends["a"].given[0]
    assert roll_a - roll_keyframe == pytest.approx(0.2 * 0.08, abs=0.002)
    assert sigma_a == VisualConfig().local.attitude_sigma_rad
    roll_c, pitch_c, sigma_c = est.front_ends["c"].given[0]
    assert (roll_c, pitch_c) == pytest.approx((0.3, -0.1), abs=1e-6) and sigma_c == 1e-3


def test_a_frame_that_arrives_late_is_seen_at_its_capture_time():
    """Rolling at 0.2 rad/s, a frame captured at 0.40 s that reaches the estimator after the IMU of
    0.58 s (a camera's latency) is projected with the roll of 0.40 s, not of its arrival; its horizon
    corrects the latest keyframe through the gyro's rotation in between (measured in the daemon on
    the SITL boat: frames 0.05-0.3 s late made the hierarchy 19 m off after 40 s instead of 8 m)."""
    est = get_estimator(VisualConfig(mode="odom-only"), VisionConfig(), None, {}, None)
    est.front_ends = {"a": RecordingFrontEnd(), "b": RecordingFrontEnd((0.3, -0.1)), "c": RecordingFrontEnd()}
    est.initialize(0.0, np.eye(4), np.array([2.0, 0.0, 0.0]))
    for j in range(1, 117):  # 200 Hz up to 0.58 s; keyframes every 0.1 s (the latest at 0.5 s)
        est.add_imu(ImuSample(j / 200, 0, np.array([0.0, 0.0, -9.80665]), np.array([0.2, 0.0, 0.0])))
    roll_keyframe = rpy_from_rot(est.local.pose(est.local.k).rotation().matrix())[0]
    est.add_labels(0.40, "a", np.zeros((4, 4), np.uint8))
    assert est.front_ends["a"].given[0][0] - roll_keyframe == pytest.approx(0.2 * (0.40 - 0.50), abs=0.002)
    est.add_labels(0.40, "b", np.zeros((4, 4), np.uint8))  # a horizon at 0.40 s: roll 0.3 then
    assert rpy_from_rot(est._horizon_attitude[0])[0] == pytest.approx(0.3 + 0.2 * (0.50 - 0.40), abs=0.002)
    est.add_labels(0.40, "c", np.zeros((4, 4), np.uint8))  # another camera of the same instant
    assert est.front_ends["c"].given[0][:2] == pytest.approx((0.3, -0.1), abs=1e-3)


@pytest.fixture(scope="module")
def camera_recording(tmp_path_factory) -> Path:
    """60 s of the kaneohe-short preset: IMU, truth, map and two cameras (forward, port; 240 x 150 at
    1 Hz with ground-truth labels), no LiDAR. Rendering takes about 20 s."""
    config = load_sim_config("kaneohe-short", duration_s=60.0, cameras=False)
    config = config.model_copy(update={"lidar": config.lidar.model_copy(update={"enabled": False})})
    out = tmp_path_factory.mktemp("visual") / "rec"
    write_recording(config, out)
    add_cameras(config, out, default_cameras(2, scale=0.25, fps=1.0))
    return out


@pytest.mark.xfail(
    strict=True,
    reason="#21 open: with the speed prior at the start's speed the odometry no longer drifts 5 m here "
    "(2.9 m T_xy), and the registrations, 2-5 m off across the shore at 30-55 m, do not beat it (hierarchy 3.3 m)",
)
def test_a_hierarchy_replay_beats_odometry_against_ground_truth(camera_recording, tmp_path):
    out = tmp_path / "est.tum"
    args = ["replay", str(camera_recording), "--estimator", "visual", "--mode", "hierarchy", "--labels"]
    assert main([*args, "--out", str(out), "--no-progress"]) == 0
    hierarchy = read_tum(out)
    timing = out.with_suffix(".timing.csv").read_text().splitlines()
    assert len(timing) == 1 + 2 * 60  # a row per frame of both cameras
    odometry = replay_visual(camera_recording, Config(), "odom-only", labels=True, progress=False)
    assert len(hierarchy) == len(odometry.estimates) > 500  # 10 Hz keyframes
    truth = Trajectory(hierarchy.t_s, np.array([interpolate_pose(odometry.truth, t) for t in hierarchy.t_s]))
    hierarchy_m = evaluate(hierarchy, truth)["T_xy_m"]
    odometry_m = evaluate(odometry.trajectory, truth)["T_xy_m"]
    assert odometry_m > 5.0  # the IMU alone drifts ...
    assert hierarchy_m < 0.8 * odometry_m, (hierarchy_m, odometry_m)  # ... the shore registrations hold it


class FailingOnce:
    """An estimator stand-in whose solver fails at its third keyframe (each 10th IMU sample)."""

    made = 0

    def __init__(self):
        FailingOnce.made += 1
        self.stats, self.n, self.registrations = {}, 0, []

    def initialize(self, t_s, T_map_vehicle, v_map_mps):
        self.T = np.array(T_map_vehicle)

    def add_imu(self, sample):
        self.n += 1
        if self.n % 10:
            return []
        if self.n == 30 and FailingOnce.made == 1:
            raise RuntimeError("\nIndeterminate linear system detected while working near variable x3")
        return [PoseEstimate(sample.t_s, self.T, np.zeros(3), np.eye(6), 50)]


def test_a_failing_solver_is_restarted_from_the_last_estimate(caplog):
    imu = [ImuSample(0.01 * i, 0, np.array([0.0, 0.0, -9.8]), np.zeros(3)) for i in range(100)]
    truth = Trajectory(np.array([0.0, 1.0]), np.stack([np.eye(4)] * 2))
    rec = SimpleNamespace(meta=SimpleNamespace(duration_s=1.0, preset="test"))
    result = _run(FailingOnce, None, iter(imu), truth, rec, None, False, "test")
    assert result.stats["restarts"] == 1 and FailingOnce.made == 2
    assert len(result.estimates) == 2 + 7  # two before the failure, then seven from the new estimator
    assert "visual estimator failed at t = 0.29 s (Indeterminate linear system" in caplog.text


class StartRecorder:
    """An estimator stand-in that keeps the velocity it is started with."""

    stats: dict = {}
    registrations: list = []

    def initialize(self, t_s, T_map_vehicle, v_map_mps):
        self.v_map_mps = np.asarray(v_map_mps)

    def add_imu(self, sample):
        return []


def test_a_replay_starts_at_the_truth_speed_of_its_first_sample():
    """At the truth's first sample the velocity is taken over the truth that exists (at the clamped
    start a symmetric difference read half the speed, and the speed prior kept that half)."""
    t = np.linspace(0.0, 2.0, 101)
    T = np.stack([T_from_xyz_rpy(1.5 * ti, 0, 0, 0, 0, 0) for ti in t])
    recorder = StartRecorder()
    imu = [ImuSample(0.01 * i, 0, np.array([0.0, 0.0, -9.8]), np.zeros(3)) for i in range(10)]
    rec = SimpleNamespace(meta=SimpleNamespace(duration_s=1.0, preset="test"))
    _run(lambda: recorder, None, iter(imu), Trajectory(t, T), rec, None, False, "test")
    np.testing.assert_allclose(recorder.v_map_mps, [1.5, 0.0, 0.0], atol=1e-6)
