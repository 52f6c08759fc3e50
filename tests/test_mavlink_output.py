"""The output layer: pose propagation, the MAVLink protocol against the emulated autopilot's rules,
and the real pymavlink stream over loopback UDP (rates, signing, resets, frames)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from companion.config import MavlinkConfig
from companion.frames import (
    GeodeticOrigin,
    LocalFrame,
    T_from_xyz_rpy,
    ardupilot_ned_m,
    make_T,
    rot_from_rpy,
    rpy_from_rot,
)
from companion.output.mavlink import (
    EKF3_READY_TEXT,
    LinkState,
    MavlinkLink,
    MavlinkOutput,
    exchange,
    load_signing_key,
    pose_covariance_urt,
)
from companion.output.propagate import PosePropagator
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules, Truth
from companion.types import ImuSample, PoseEstimate
from pymavlink.dialects.v20 import ardupilotmega as mavlink

HOME = GeodeticOrigin(21.5975, -158.104, 0.0)
G = 9.80665


def same_origin(a: GeodeticOrigin, b: GeodeticOrigin) -> bool:
    """Equal to MAVLink's 1e-7 deg / 1 mm resolution."""
    return max(abs(a.lat_deg - b.lat_deg), abs(a.lon_deg - b.lon_deg)) < 1.5e-7 and abs(a.alt_m - b.alt_m) < 2e-3


def estimate(t_s, p_enu, v_enu=(0.0, 0.0, 0.0), yaw_enu=0.0, reset=0, source="coastal-kiss", quality=80, cov=None):
    T = make_T(rot_from_rpy(0.0, 0.0, yaw_enu), np.asarray(p_enu, dtype=float))
    cov = np.diag([0.04, 0.09, 0.25, 1e-4, 2e-4, 3e-3]) if cov is None else cov
    return PoseEstimate(t_s, T, np.asarray(v_enu, dtype=float), cov, quality, reset, source)


def imu(t_s, gyro_frd=(0.0, 0.0, 0.0), accel_frd=(0.0, 0.0, -G)):
    return ImuSample(t_s, int(t_s * 1e6), np.asarray(accel_frd, float), np.asarray(gyro_frd, float))


# ----- propagation --------------------------------------------------------------------------------


def test_constant_velocity_without_imu():
    prop = PosePropagator()
    prop.add_estimate(estimate(10.0, (5.0, -3.0, 0.0), v_enu=(2.0, 1.0, 0.0)))
    pose = prop.sample(10.25)
    np.testing.assert_allclose(pose.position_map_m, [5.5, -2.75, 0.0], atol=1e-12)
    assert pose.cov_6x6[0, 0] > 0.04  # grows with the propagated time
    assert prop.sample(11.5) is None  # past max_age_s
    # an estimate stamped ahead of the output clock (end of a LiDAR sweep) is extrapolated back ...
    np.testing.assert_allclose(prop.sample(9.9).position_map_m, [4.8, -3.1, 0.0], atol=1e-12)
    assert prop.sample(9.7) is None  # ... but not by more than MAX_LEAD_S


def test_imu_propagation_turns_and_accelerates_in_frd():
    T_vehicle_imu = T_from_xyz_rpy(0, 0, 0.5, math.pi, 0, 0)  # config default: IMU FRD axes on a FLU vehicle
    prop = PosePropagator(T_vehicle_imu=T_vehicle_imu)
    # FRD yaw rate +0.5 rad/s is a right turn (clockwise seen from above) = -0.5 rad/s in FLU/ENU;
    # FRD x specific force +1 m/s^2 is a forward acceleration.
    t = np.arange(0.0, 0.6001, 0.005)
    prop.add_imu(imu(-0.005, gyro_frd=(0, 0, 0.5), accel_frd=(1.0, 0, -G)))
    prop.add_estimate(estimate(0.0, (0, 0, 0), v_enu=(0, 0, 0)))
    for ti in t[1:]:
        prop.add_imu(imu(ti, gyro_frd=(0, 0, 0.5), accel_frd=(1.0, 0, -G)))
    pose = prop.sample(0.6)
    yaw = rpy_from_rot(pose.T_map_vehicle[:3, :3])[2]
    assert yaw == pytest.approx(-0.3, abs=1e-6)
    speed = np.linalg.norm(pose.velocity_map_mps)
    assert speed == pytest.approx(2 * math.sin(0.15) / 0.5, abs=1e-3)  # |integral of a turning 1 m/s^2|
    assert abs(pose.velocity_map_mps[2]) < 1e-9  # gravity removed
    assert np.linalg.norm(pose.position_map_m) == pytest.approx(0.18, abs=0.01)
    assert pose.position_map_m[1] < 0  # curving right (south when heading east)


def test_late_estimate_is_repropagated_over_buffered_imu():
    prop = PosePropagator(T_vehicle_imu=T_from_xyz_rpy(0, 0, 0, math.pi, 0, 0))
    for ti in np.arange(0.0, 1.0, 0.005):
        prop.add_imu(imu(ti))
    prop.add_estimate(estimate(0.7, (1.0, 2.0, 0.0), v_enu=(1.0, 0.0, 0.0)))  # arrives 300 ms late
    pose = prop.sample(1.0)
    np.testing.assert_allclose(pose.position_map_m, [1.3, 2.0, 0.0], atol=1e-6)
    assert pose.newest_input_t_s == pytest.approx(0.995)


def test_reset_counter_on_each_discontinuity():
    prop = PosePropagator(reset_jump_m=2.0)
    assert not prop.add_estimate(estimate(0.0, (0, 0, 0), v_enu=(1, 0, 0)))
    assert not prop.add_estimate(estimate(0.1, (0.1 + 1.5, 0, 0), v_enu=(1, 0, 0)))  # 1.5 m correction
    assert prop.reset_counter == 0
    assert prop.add_estimate(estimate(0.2, (10.0, 0, 0), v_enu=(1, 0, 0)))  # 8 m jump
    assert prop.add_estimate(estimate(0.3, (10.1, 0, 0), v_enu=(1, 0, 0), reset=1))  # estimator re-init
    assert prop.add_estimate(estimate(0.4, (10.2, 0, 0), v_enu=(1, 0, 0), reset=1, source="visual"))
    assert prop.add_estimate(estimate(2.0, (11.8, 0, 0), v_enu=(1, 0, 0), reset=1, source="visual"))  # stale
    assert prop.reset_counter == 4
    assert dict(prop.resets) == {"jump": 1, "estimator_reset": 1, "estimator_change": 1, "resume_after_stale": 1}
    assert prop.sample(2.05).reset_counter == 4


def test_sampling_before_the_newest_imu_sample_integrates_only_up_to_then():
    prop = PosePropagator(T_vehicle_imu=T_from_xyz_rpy(0, 0, 0, math.pi, 0, 0))
    for ti in np.arange(0.0, 1.405, 0.01):
        prop.add_imu(imu(ti))
    prop.add_estimate(estimate(0.5, (0, 0, 0), v_enu=(4.0, 0, 0)))
    np.testing.assert_allclose(prop.sample(1.0).position_map_m, [2.0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(prop.sample(1.4).position_map_m, [3.6, 0, 0], atol=1e-6)


def test_a_late_correction_that_moves_the_present_output_resets():
    prop = PosePropagator(T_vehicle_imu=T_from_xyz_rpy(0, 0, 0, math.pi, 0, 0), reset_jump_m=2.0)
    for ti in np.arange(0.0, 1.405, 0.01):
        prop.add_imu(imu(ti))
    prop.add_estimate(estimate(0.5, (0, 0, 0), v_enu=(4.0, 0, 0)))
    # at 1.4 s an estimate captured at 0.6 s: 0.1 m off then, but 0 m/s instead of 4 m/s: 3.1 m now
    assert prop.add_estimate(estimate(0.6, (0.5, 0, 0), v_enu=(0.0, 0, 0)))
    assert dict(prop.resets) == {"jump": 1}
    assert not prop.add_estimate(estimate(0.7, (0.5, 0, 0), v_enu=(0.0, 0, 0)))


def test_bad_input_is_counted_not_raised():
    prop = PosePropagator()
    prop.add_imu(imu(0.0, gyro_frd=(math.nan, 0, 0)))
    bad = estimate(0.0, (0, 0, 0))
    bad.T_map_vehicle[0, 3] = math.nan
    assert not prop.add_estimate(bad)
    prop.add_estimate(estimate(1.0, (0, 0, 0)))
    assert not prop.add_estimate(estimate(0.5, (0, 0, 0)))
    assert prop.counters == {"imu_nonfinite": 1, "estimate_nonfinite": 1, "estimate_out_of_order": 1, "estimates": 1}


# ----- message contents ---------------------------------------------------------------------------


def test_covariance_goes_to_ned_frd_upper_triangle():
    cov = np.diag([1.0, 4.0, 9.0, 0.1, 0.2, 0.3])
    cov[0, 1] = cov[1, 0] = 0.5  # east-north
    cov[3, 5] = cov[5, 3] = 0.01  # roll-yaw (FLU): flips sign in FRD
    urt = pose_covariance_urt(cov)
    assert len(urt) == 21
    assert [urt[i] for i in (0, 6, 11, 15, 18, 20)] == [4.0, 1.0, 9.0, 0.1, 0.2, 0.3]
    assert urt[1] == 0.5  # north-east
    assert urt[17] == -0.01  # roll-yaw, row 3 col 5
    assert math.isnan(pose_covariance_urt(np.full((6, 6), np.nan))[0])


def test_signing_key_file_formats(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw.key").write_bytes(raw)
    (tmp_path / "hex.key").write_text(raw.hex() + "\n")
    (tmp_path / "bad.key").write_text("nope")
    assert load_signing_key(tmp_path / "raw.key") == raw == load_signing_key(tmp_path / "hex.key")
    with pytest.raises(ValueError, match="32 raw bytes"):
        load_signing_key(tmp_path / "bad.key")


# ----- the protocol against the emulator's rules, in simulated time (bytes through pymavlink) ------


class Bus:
    """Pack every message to bytes and parse it back, as a link would, between two pure endpoints."""

    def __init__(self):
        self.companion = mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
        self.autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx_companion = mavlink.MAVLink(None)
        self.rx_autopilot = mavlink.MAVLink(None)

    @staticmethod
    def carry(msgs, sender, receiver):
        out = []
        for m in msgs:
            out += receiver.parse_buffer(m.pack(sender)) or []
        return out


def simulate(
    output: MavlinkOutput,
    rules: AutopilotRules,
    until_s: float,
    t0_s: float = 0.0,
    on_step=None,
    dt_s: float = 0.005,
    down=lambda now_s: False,
):
    """The output and the autopilot's rules in lockstep every dt_s; while down(now), the link loses
    everything both ways (and the autopilot, powered off or cut off, sends nothing)."""
    bus = Bus()
    sent = []
    for now in np.arange(t0_s, until_s, dt_s):
        if on_step:
            on_step(now)
        if down(now):
            sent += [(now, m) for m in output.poll(now)]
            continue
        for m in Bus.carry(rules.tick(now), bus.autopilot, bus.rx_companion):
            output.handle(m, now)
        out = output.poll(now)
        sent += [(now, m) for m in out]
        for m in Bus.carry(out, bus.companion, bus.rx_autopilot):
            rules.handle(m, now)
    return sent


def ardupilot_ned(p_map_enu_m, origin=HOME) -> np.ndarray:
    """A map ENU position as NED metres in ArduPilot's own frame from `origin` (the EKF origin)."""
    lat, lon, _ = LocalFrame(HOME).enu_to_geodetic(np.asarray(p_map_enu_m, dtype=float))
    return ardupilot_ned_m(lat, lon, HOME.alt_m + p_map_enu_m[2], origin)


def moving_source(v_enu=(1.0, 0.5, 0.0), p0=(100.0, 200.0, 0.0), latency_s=0.08, period_s=0.1):
    """A propagator fed like a 10 Hz estimator with latency: estimates appear latency_s after capture."""
    prop = PosePropagator(reset_jump_m=2.0)
    state = {"next": 0.0, "jump": 0.0}

    def truth_enu(t):
        return np.asarray(p0) + np.asarray(v_enu) * t

    def on_step(now):
        if now - latency_s >= state["next"]:
            t = state["next"]
            prop.add_estimate(estimate(t, truth_enu(t) + [state["jump"], 0, 0], v_enu=v_enu, yaw_enu=0.4))
            state["next"] += period_s

    return prop, on_step, state, truth_enu


def test_origin_sent_only_after_ekf_ready_and_stream_consistent():
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=3.0, gps_enabled=False)
    prop, on_step, _, truth_enu = moving_source()
    out = MavlinkOutput(MavlinkConfig(), HOME, prop.sample)
    out.set_estimator_healthy(True)
    sent = simulate(out, rules, 8.0, on_step=on_step)
    assert rules.violations == {}
    assert same_origin(rules.origin, HOME) and rules.origin_set_s >= rules.ekf_ready_s == pytest.approx(3.0)
    origin_msgs = [t for t, m in sent if m.get_type() == "SET_GPS_GLOBAL_ORIGIN"]
    assert origin_msgs and min(origin_msgs) >= 3.0
    first_pose_s = min(t for t, m in sent if m.get_type() == "ODOMETRY")
    assert first_pose_s >= rules.origin_set_s
    assert out.state == LinkState.TRACKING and rules.source_set == 2  # no GPS: external nav
    # the stream: NED from the origin, body FRD velocity, q body->local (yaw 0.4 rad ENU)
    s = rules.samples[-1]
    t_s = s.usec * 1e-6
    np.testing.assert_allclose(s.p_ned_m, ardupilot_ned(truth_enu(t_s)), atol=1e-3)
    heading = math.pi / 2 - 0.4
    np.testing.assert_allclose(s.q_wxyz, [math.cos(heading / 2), 0, 0, math.sin(heading / 2)], atol=1e-6)
    v_flu = rot_from_rpy(0, 0, 0.4).T @ np.array([1.0, 0.5, 0.0])
    np.testing.assert_allclose(s.v_body_frd_mps, [v_flu[0], -v_flu[1], 0.0], atol=1e-6)
    assert s.pos_var_m2 == pytest.approx(0.09, abs=0.02)  # north variance = our y_n variance (+ growth)
    # steady 20 Hz, nothing under 20 ms, no gap over 300 ms once tracking
    usec = np.array([x.usec for x in rules.samples]) * 1e-6
    assert np.diff(usec).min() >= 0.02 and np.diff(usec).max() < 0.3
    assert len(usec) / (usec[-1] - usec[0]) == pytest.approx(20.0, rel=0.05)


def test_output_loop_waits_while_it_has_no_pose_to_send():
    """Due but with no estimate yet (or lost), the loop still sleeps: it once spun at 100 % CPU."""
    out = MavlinkOutput(MavlinkConfig(), HOME, lambda t_s: None)
    now = time.monotonic()
    assert out.limiter.due(now) and out.sleep_s(now) >= 0.005


def test_gps_origin_is_read_and_positions_are_relative_to_it():
    lf = LocalFrame(HOME)
    boat_enu = np.array([350.0, -120.0, 0.0])
    lat, lon, _ = lf.enu_to_geodetic(boat_enu)
    rules = AutopilotRules(home=HOME, truth=lambda now: Truth(lat, lon, 0.0, heading_deg=30.0), ekf_init_s=1.0)
    prop = PosePropagator()
    out = MavlinkOutput(MavlinkConfig(), HOME, prop.sample)
    out.set_estimator_healthy(True)
    state = {"next": 0.0}

    def on_step(now):
        if out.initial_T_map_vehicle() is not None and now >= state["next"]:
            T = out.initial_T_map_vehicle()  # initial pose from the autopilot's GPS and heading
            state.setdefault("first_s", now)
            prop.add_estimate(PoseEstimate(now, T, np.zeros(3), np.eye(6) * 0.01, 90, 0, "coastal-kiss"))
            state["next"] = now + 0.1

    simulate(out, rules, 12.0, on_step=on_step, dt_s=0.01)
    # offered only once the GPS has been good for gps_settle_s (the autopilot's heading settles)
    assert state["first_s"] >= out.gps_good_since_s + MavlinkConfig().initial_pose.gps_settle_s - 0.3
    T0 = out.initial_T_map_vehicle()
    np.testing.assert_allclose(T0[:2, 3], boat_enu[:2], atol=0.02)  # GPS_RAW_INT: 1e-7 deg
    assert math.degrees(rpy_from_rot(T0[:3, :3])[2]) == pytest.approx(60.0)  # heading 30 deg = ENU yaw 60
    assert same_origin(rules.origin, out.ekf_origin) and rules.events[0][2] == "gps"
    assert rules.counters["rx_SET_GPS_GLOBAL_ORIGIN"] == 0  # the GPS set it: we only read it
    np.testing.assert_allclose(rules.samples[-1].p_ned_m[:2], [0.0, 0.0], atol=0.01)  # boat is at the origin
    assert out.gps_error_m == pytest.approx(0.0, abs=0.05)
    assert rules.source_set == 1  # switch mode, GPS good: stay on GPS


@pytest.mark.parametrize("mode", ["switch", "always"])
def test_gps_denial_switches_source_set(mode):
    rules = AutopilotRules(home=HOME, truth=lambda now: Truth(HOME.lat_deg, HOME.lon_deg), ekf_init_s=0.5)
    prop, on_step, _, _ = moving_source(p0=(0, 0, 0), v_enu=(0, 0, 0))
    out = MavlinkOutput(MavlinkConfig(ekf_source=mode, gps_recover_s=2.0), HOME, prop.sample)
    out.set_estimator_healthy(True)

    def step(now):
        on_step(now)
        if abs(now - 4.0) < 1e-9:
            rules.set_gps(False, now)
        if abs(now - 8.0) < 1e-9:
            rules.set_gps(True, now)

    simulate(out, rules, 12.0, on_step=step, dt_s=0.01)
    switches = [(round(t, 1), s) for t, kind, s in rules.events if kind == "source_set"]
    if mode == "always":
        assert [s for _, s in switches] == [2]
    else:
        assert [s for _, s in switches] == [1, 2, 1]
        assert 4.0 <= switches[1][0] <= 4.5  # lost: switch within a GPS period or two
        assert 10.0 <= switches[2][0] <= 10.5  # recovered for gps_recover_s
    assert rules.violations == {}


@pytest.mark.parametrize("mode", ["switch", "always"])
def test_external_source_set_waits_for_a_tracked_pose(mode):
    """Without GPS the external-nav set is commanded only once poses flow, never before the first."""
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.5, gps_enabled=False)
    prop, on_step, _, _ = moving_source(p0=(0, 0, 0), v_enu=(0, 0, 0))
    out = MavlinkOutput(MavlinkConfig(ekf_source=mode), HOME, prop.sample)
    out.set_estimator_healthy(True)
    first = {}

    def step(now):
        if now >= 6.0:  # the estimator delivers from 6 s on
            on_step(now)
        first.setdefault("tracking", now) if out.state == LinkState.TRACKING else None

    simulate(out, rules, 9.0, on_step=step, dt_s=0.01)
    switches = [t for t, kind, s in rules.events if kind == "source_set" and s == 2]
    assert switches and min(switches) >= first["tracking"] >= 6.0
    assert rules.violations == {}


@pytest.mark.parametrize("lost_action", ["stop", "quality"])
def test_estimator_lost_stops_trusting(lost_action):
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.5, gps_enabled=False)
    prop, on_step, _, _ = moving_source()
    out = MavlinkOutput(MavlinkConfig(lost_action=lost_action), HOME, prop.sample)
    out.set_estimator_healthy(True)

    def step(now):
        on_step(now)
        out.set_estimator_healthy(not 3.0 <= now < 4.0)

    sent = simulate(out, rules, 5.0, on_step=step)
    during = [m for t, m in sent if 3.01 <= t < 4.0 and m.get_type() == "ODOMETRY"]
    if lost_action == "stop":
        assert during == []
    else:
        assert during and all(m.quality == -1 for m in during)
    texts = [m.text for t, m in sent if m.get_type() == "STATUSTEXT"]
    assert "CC estimator lost" in texts and texts.count("CC tracking") == 2
    assert all(m.quality == 80 for t, m in sent if m.get_type() == "ODOMETRY" and t >= 4.01)


def test_vision_position_estimate_mode():
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.5, gps_enabled=False)
    prop, on_step, _, truth_enu = moving_source()
    out = MavlinkOutput(MavlinkConfig(message="vision_position"), HOME, prop.sample)
    out.set_estimator_healthy(True)
    sent = simulate(out, rules, 3.0, on_step=on_step)
    speeds = [m for _, m in sent if m.get_type() == "VISION_SPEED_ESTIMATE"]
    positions = [m for _, m in sent if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert len(speeds) == len(positions) > 30
    np.testing.assert_allclose([speeds[-1].x, speeds[-1].y, speeds[-1].z], [0.5, 1.0, 0.0], atol=1e-6)
    p = positions[-1]
    np.testing.assert_allclose([p.x, p.y], ardupilot_ned(truth_enu(p.usec * 1e-6))[:2], atol=1e-3)
    assert p.yaw == pytest.approx(math.pi / 2 - 0.4)


@pytest.mark.parametrize("detect", [True, False])
def test_injected_jump_needs_a_new_reset_counter(detect):
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.5, gps_enabled=False, jump_m=2.0)
    prop, on_step, state, _ = moving_source()
    prop.reset_jump_m = 2.0 if detect else 1e9  # the negative control: a propagator that misses it

    def step(now):
        state["jump"] = 10.0 if now >= 3.0 else 0.0
        on_step(now)

    out = MavlinkOutput(MavlinkConfig(), HOME, prop.sample)
    out.set_estimator_healthy(True)
    simulate(out, rules, 4.0, on_step=step)
    if detect:
        assert rules.resets_accepted == 1 and rules.violations == {}
        assert rules.samples[-1].reset_counter == 1
    else:
        assert rules.violations["jump_without_reset"] >= 1


def test_emulator_drops_wrong_frames_and_early_origin():
    rules = AutopilotRules(home=HOME, ekf_init_s=1.0, gps_enabled=False)
    rules.tick(0.0)
    rules.handle(mavlink.MAVLink_set_gps_global_origin_message(1, 215975000, -1581040000, 0, 0), 0.5)
    q = [1.0, 0.0, 0.0, 0.0]
    wrong = mavlink.MAVLink_odometry_message(0, 1, 8, 0, 0, 0, q, 0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21)
    rules.handle(wrong, 0.6)
    assert rules.origin is None and rules.samples == []
    assert rules.violations == {"origin_before_ekf": 1, "odometry_bad_frame": 1}


# ----- the real thing over loopback UDP -----------------------------------------------------------


def run_loopback(emulator: AutopilotEmulator, config: MavlinkConfig, duration_s: float, with_estimates=True):
    """Drive MavlinkOutput + MavlinkLink against the emulator in real time from this thread."""
    prop = PosePropagator()
    out = MavlinkOutput(config, HOME, prop.sample)
    out.set_estimator_healthy(True)
    link = MavlinkLink(config)
    t0 = time.monotonic()
    next_est = t0
    try:
        while (now := time.monotonic()) - t0 < duration_s:
            if with_estimates and now >= next_est:
                t = now - 0.05
                prop.add_estimate(estimate(t, (t - t0, 0.0, 0.0), v_enu=(1.0, 0.0, 0.0)))
                next_est += 0.1
            exchange(out, link, now)
            time.sleep(min(out.sleep_s(time.monotonic()), 0.005))
    finally:
        link.close()
    return out, link


def test_udp_stream_rate_and_decoding():
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.5, gps_enabled=False)
    with AutopilotEmulator(rules) as emu:
        out, link = run_loopback(emu, MavlinkConfig(endpoint=emu.endpoint), 3.5)
    assert rules.violations == {} and same_origin(rules.origin, HOME)
    arrivals = np.array([s.arrival_s for s in rules.samples])
    usec = np.array([s.usec for s in rules.samples]) * 1e-6
    assert len(arrivals) > 40
    dt = np.diff(usec)
    assert dt.min() >= 0.02 and dt.max() < 0.3 and np.diff(arrivals).max() < 0.3
    assert np.median(dt) == pytest.approx(0.05, abs=0.005)
    assert out.counters["poses_sent"] == len(rules.samples)
    assert rules.statustexts and rules.counters["rx_HEARTBEAT"] >= 3


def test_signed_stream_verifies_and_unsigned_is_refused(tmp_path):
    key = bytes(range(1, 33))
    (tmp_path / "mav.key").write_text(key.hex())
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    with AutopilotEmulator(rules, signing_key=key, require_signed=True) as emu:
        signed = MavlinkConfig(endpoint=emu.endpoint)
        signed.signing.key_file = tmp_path / "mav.key"
        signed.signing.require_signed = True
        out, link = run_loopback(emu, signed, 2.5)
        accepted = len(rules.samples)
        assert accepted > 10 and emu.signing.goodsig_count >= accepted
        assert emu.rejected == {}
        assert out.state == LinkState.TRACKING  # the autopilot's signed replies were accepted too
        n_before = rules.counters["rx_HEARTBEAT"]
        run_loopback(emu, MavlinkConfig(endpoint=emu.endpoint), 1.0)  # an unsigned sender
        assert len(rules.samples) == accepted and rules.counters["rx_HEARTBEAT"] == n_before
        assert emu.rejected["Invalid signature"] >= 5


def test_endpoint_strings():
    from companion.output.mavlink import connection_url

    assert connection_url("serial:/dev/ttyAMA0:921600") == ("/dev/ttyAMA0", {"baud": 921600})
    assert connection_url("udpout:127.0.0.1:14550") == ("udpout:127.0.0.1:14550", {})
    assert connection_url("tcp:10.0.0.2:5760") == ("tcp:10.0.0.2:5760", {})
    for bad in ("serial:/dev/ttyAMA0", "http://x", "udp2:1:2"):
        with pytest.raises(ValueError):
            connection_url(bad)


def test_brief_gps_glitch_flags_do_not_flap_the_source_set():
    """EKF3 flags GPS glitching for 10 s after the first fix and after each switch to the GPS set
    (the emulator does too): those flags, and a brief one, change nothing; a lasting one does."""
    rules = AutopilotRules(home=HOME, truth=lambda now: Truth(HOME.lat_deg, HOME.lon_deg), ekf_init_s=0.5)
    prop, on_step, _, _ = moving_source(p0=(0, 0, 0), v_enu=(0, 0, 0))
    out = MavlinkOutput(MavlinkConfig(gps_recover_s=2.0), HOME, prop.sample)
    out.set_estimator_healthy(True)
    flagged = []

    def step(now):
        on_step(now)
        rules.gps_glitching = 14.0 <= now < 14.6 or 16.0 <= now < 20.0  # a blip, then a real glitch
        flagged.append(bool(rules._ekf_status(now).flags & mavlink.EKF_GPS_GLITCHING))

    simulate(out, rules, 26.0, on_step=step, dt_s=0.01)
    switches = [(round(t, 1), s) for t, kind, s in rules.events if kind == "source_set"]
    assert [s for _, s in switches] == [1, 2, 1]
    assert all(flagged[100:1000]) and flagged[-1]  # settling after the first fix and after the switch back
    assert 18.0 <= switches[1][0] <= 18.7  # after 2 s of glitching
    assert 22.0 <= switches[2][0] <= 22.7  # clear for gps_recover_s


def test_position_is_sent_in_ardupilots_own_frame_far_from_the_origin():
    """EKF3's NED is ArduPilot's flat earth (a 6378137 m sphere, cos(mean latitude) east), which its GPS
    and waypoints are in; the exact tangent frame is 0.54 % shorter north-south at 21.6 deg N, 27 m at
    5 km. The pose 5 km north-east of the origin must land where ArduPilot's GPS would put it."""
    out = MavlinkOutput(MavlinkConfig(), HOME, lambda t: None)
    p_enu = np.array([3000.0, 4000.0, 0.0])
    lat, lon, _ = LocalFrame(HOME).enu_to_geodetic(p_enu)
    p_ned = out.position_ned_m(p_enu)
    north_ap = (lat - HOME.lat_deg) * 1e7 * 0.011131884502145034  # AP_Common/Location.cpp
    east_ap = (lon - HOME.lon_deg) * 1e7 * 0.011131884502145034 * math.cos(math.radians((lat + HOME.lat_deg) / 2))
    np.testing.assert_allclose(p_ned, [north_ap, east_ap, 0.0], atol=1e-3)
    assert abs(p_ned[0] - 4000.0) > 20.0  # the exact frame's northing would be 21 m off
    out.ekf_origin = GeodeticOrigin(HOME.lat_deg + 0.01, HOME.lon_deg, 2.0)  # a GPS set it elsewhere
    np.testing.assert_allclose(out.position_ned_m(p_enu)[:2], ardupilot_ned_m(lat, lon, 0.0, out.ekf_origin)[:2])
    assert out.position_ned_m(p_enu)[2] == pytest.approx(2.0)  # 2 m below that origin


# ----- who is listened to: the pinned autopilot only; bad signatures said once ----------------------


def _from(system: int, component: int, *msgs):
    """Messages as they arrive from (system, component): packed by that sender, parsed back."""
    return Bus.carry(msgs, mavlink.MAVLink(None, srcSystem=system, srcComponent=component), mavlink.MAVLink(None))


def _heartbeat(autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA):
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SURFACE_BOAT, autopilot, 0, 0, 3, 3)


def _gps(lat_deg: float, lon_deg: float):
    return mavlink.MAVLink_gps_raw_int_message(0, 3, int(lat_deg * 1e7), int(lon_deg * 1e7), 0, 100, 100, 0, 0, 10)


def test_only_the_first_autopilot_is_listened_to_and_strangers_are_logged_once(caplog):
    out = MavlinkOutput(MavlinkConfig(), HOME, lambda t: None)
    for m in _from(255, 190, _heartbeat(mavlink.MAV_AUTOPILOT_INVALID)) + _from(77, 1, _gps(21.0, -157.0)):
        out.handle(m, 0.0)  # a GCS heartbeat, and a stranger's GPS before any autopilot: neither is used
    assert out.target_system is None and out.gps_lat_lon_deg is None
    assert out.counters["rx_before_autopilot"] == 2
    for m in _from(1, 1, _heartbeat(), _gps(21.6, -158.1)):
        out.handle(m, 1.0)
    assert out.target_system == 1 and out.gps_lat_lon_deg == pytest.approx((21.6, -158.1))
    with caplog.at_level("WARNING", logger="companion.output.mavlink"):
        for k in range(5):  # a third party's unsigned HEARTBEAT and GPS, again and again
            for m in _from(77, 1, _heartbeat(), _gps(21.0, -157.0)) + _from(1, 42, _gps(20.0, -156.0)):
                out.handle(m, 2.0 + k)
    assert out.target_system == 1 and out.gps_lat_lon_deg == pytest.approx((21.6, -158.1))
    assert out.counters["rx_foreign"] == 15 and out.counters["rx_HEARTBEAT"] == 1
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 2 and "system 77 component 1" in warnings[0] and "system 1 component 42" in warnings[1]


def test_a_configured_autopilot_system_is_the_only_one_pinned():
    out = MavlinkOutput(MavlinkConfig(autopilot_system=5), HOME, lambda t: None)
    for m in _from(1, 1, _heartbeat()):
        out.handle(m, 0.0)
    assert out.target_system is None
    for m in _from(5, 1, _heartbeat()):
        out.handle(m, 1.0)
    assert out.target_system == 5


def test_a_wrong_key_is_dropped_and_said_once_even_when_unsigned_is_allowed(tmp_path, caplog):
    (tmp_path / "ours.key").write_text(bytes(range(1, 33)).hex())
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    with AutopilotEmulator(rules, signing_key=bytes(range(2, 34))) as emu:  # the autopilot has another key
        config = MavlinkConfig(endpoint=emu.endpoint)
        config.signing.key_file = tmp_path / "ours.key"
        config.signing.require_signed = False
        with caplog.at_level("WARNING", logger="companion.output.mavlink"):
            out, link = run_loopback(emu, config, 2.0)
    assert out.target_system is None and out.counters["rx_HEARTBEAT"] == 0  # nothing badly signed is used
    assert link.counters["rx_bad_signature"] >= 5
    warnings = [r.getMessage() for r in caplog.records if "bad signature" in r.getMessage()]
    assert len(warnings) == 1 and "key_file" in warnings[0]


def test_silence_from_the_autopilot_is_said_once(caplog):
    out = MavlinkOutput(MavlinkConfig(endpoint="udpout:192.0.2.1:14550"), HOME, lambda t: None)
    with caplog.at_level("WARNING", logger="companion.output.mavlink"):
        for now in np.arange(100.0, 125.0, 0.05):
            out.poll(now)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "no autopilot HEARTBEAT on udpout:192.0.2.1:14550 after 10 s" in warnings[0]


def test_the_autopilot_velocity_is_offered_with_the_initial_pose_while_its_gps_is_good():
    """GLOBAL_POSITION_INT's vx, vy, vz [cm/s, NED] seed an estimator's velocity (map ENU) at start."""
    out = MavlinkOutput(MavlinkConfig(), HOME, lambda t: None)
    position = mavlink.MAVLink_global_position_int_message(0, int(21.6e7), int(-158.1e7), 0, 0, 100, 200, -10, 9000)
    for m in _from(1, 1, _heartbeat(), position):
        out.handle(m, 0.0)
    assert out.initial_velocity_map_mps() is None  # no good GPS fix yet
    for m in _from(1, 1, _gps(21.6, -158.1)):
        out.handle(m, 0.1)
    np.testing.assert_allclose(out.initial_velocity_map_mps(), [2.0, 1.0, 0.1])  # east, north, up
    assert out.gps_heading_deg == pytest.approx(90.0)


# ----- a rebooted autopilot, and one whose EKF merely loses its attitude ---------------------------


def _tracked(rules: AutopilotRules, until_s: float, down=lambda now_s: False, on_step=None):
    """The output on a 10 Hz moving source against rules until until_s; returns (output, restarts)."""
    prop, feed, _, _ = moving_source()
    restarts = []
    out = MavlinkOutput(MavlinkConfig(), HOME, prop.sample, on_autopilot_restart=lambda: restarts.append(1))
    out.set_estimator_healthy(True)

    def step(now):
        feed(now)
        if on_step:
            on_step(now)

    simulate(out, rules, until_s, on_step=step, down=down)
    return out, restarts


def test_a_rebooted_autopilot_gets_no_pose_before_its_new_origin():
    """Power-cycled for 1.5 s at 6 s: its HEARTBEAT comes at once when it is back, its first
    EKF_STATUS_REPORT 0.5 s later. The silence holds the poses; its boot time (SYSTEM_TIME, asked
    for when it is heard again) says it is a new boot; poses go again only after the new origin."""
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)
    state = {"booted": False}

    def reboot_at_7_5(now):
        if now >= 7.5 and not state["booted"]:
            rules.reboot(now)
            state["booted"] = True

    out, restarts = _tracked(rules, 12.0, down=lambda now: 6.0 <= now < 7.5, on_step=reboot_at_7_5)
    origins = [t for t, kind, _ in rules.events if kind == "origin"]
    assert len(origins) == 2 and 7.8 <= origins[1] < 8.3 and len(restarts) == 1
    assert rules.counters["sample_without_origin"] == 0 and rules.violations == {}
    after = [x.arrival_s for x in rules.samples if x.arrival_s > 7.5]
    assert after[0] - origins[1] < 0.2 and len(after) > 60  # tracking again on the new origin
    assert out.counters["boot_checks"] == 1 and out.counters["poses_held_boot_unknown"] > 0


def test_an_ekf_that_loses_its_attitude_for_a_moment_is_the_same_boot(caplog):
    """EKF_STATUS_REPORT without the attitude flag for 1.5 s (not uninitialised, the same boot):
    said once and counted; nothing is forgotten, the origin is not sent again, poses go on."""
    rules = AutopilotRules(home=HOME, truth=None, ekf_init_s=0.3, gps_enabled=False)

    def lose_attitude(now):
        rules.attitude_lost = 5.0 <= now < 6.5

    with caplog.at_level("WARNING", logger="companion.output.mavlink"):
        out, restarts = _tracked(rules, 9.0, on_step=lose_attitude)
    assert not restarts and out.counters["autopilot_restarts"] == 0 and out.counters["ekf_attitude_lost"] == 1
    assert [kind for _, kind, _ in rules.events if kind == "origin"] == ["origin"]
    usec = np.array([x.usec for x in rules.samples]) * 1e-6
    assert usec[-1] > 8.9 and np.diff(usec).max() < 0.3 and rules.violations == {}
    assert sum("no attitude" in r.getMessage() for r in caplog.records) == 1


def test_a_boot_time_that_goes_back_is_a_new_boot_without_any_silence():
    out = MavlinkOutput(MavlinkConfig(), HOME, lambda t: None)
    for k, boot_ms in enumerate([60_000, 60_100, 59_800, 60_300, 150]):  # jitter of 0.3 s, then a boot
        for m in _from(1, 1, _heartbeat(), mavlink.MAVLink_system_time_message(0, boot_ms)):
            out.handle(m, 10.0 + 0.1 * k)
    assert out.counters["autopilot_restarts"] == 1 and out.counters["boot_checks"] == 0


def test_an_autopilot_without_a_boot_time_is_taken_at_its_word_after_a_silence(caplog):
    """An autopilot that sends HEARTBEAT only (1 Hz; no streams, no SYSTEM_TIME): poses go on
    between its heartbeats; silent from 4 s to 7 s, the poses are held 1.5 s after its last one, and
    when it is back, held for BOOT_CHECK_S more (no boot time comes), then go again, said once."""
    prop, feed, _, _ = moving_source()
    out = MavlinkOutput(MavlinkConfig(), HOME, prop.sample)
    out.set_estimator_healthy(True)
    ready = [
        mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, EKF3_READY_TEXT.encode()),
        mavlink.MAVLink_gps_global_origin_message(round(HOME.lat_deg * 1e7), round(HOME.lon_deg * 1e7), 0, 0),
    ]
    times = []
    with caplog.at_level("WARNING", logger="companion.output.mavlink"):
        for k, now in enumerate(np.arange(0.0, 10.0, 0.005)):
            feed(now)
            if k % 200 == 0 and not 4.5 < now < 6.5:
                for m in _from(1, 1, _heartbeat(), *(ready if k == 0 else [])):
                    out.handle(m, now)
            if any(m.get_type() == "ODOMETRY" for m in out.poll(now)):
                times.append(now)
    times = np.array(times)
    before, after = times[times < 6.0], times[times > 6.0]
    assert np.diff(before).max() < 0.06 and 5.45 < before[-1] < 5.55  # held 1.5 s after the 4 s heartbeat
    assert 8.0 <= after[0] < 8.06 and np.diff(after).max() < 0.06
    assert out.counters["boot_check_unanswered"] == 1 and out.counters["autopilot_restarts"] == 0
    assert sum("no boot time" in r.getMessage() for r in caplog.records) == 1
