"""Closed loop against ArduPilot Rover SITL: ARDUPILOT_SITL names an `ardurover` binary built outside
this repository (../shared/docs/ardupilot-external-nav.md says how); ARDUPILOT_DEFAULTS optionally names
its default parameter files (comma-separated, e.g. rover.parm,motorboat.parm), loaded before
companion/sitl/external_nav.parm. Without ARDUPILOT_SITL, the prebuilt binary and ArduPilot's own
defaults beside the checkout (../shared/sitl/) are used when present, so CI runs the loop on every
change. Runs in a private network namespace on loopback only."""

from __future__ import annotations

import json

import pytest

from companion.sitl.launch import SitlUnavailable, find_sitl, run_harness

pytestmark = pytest.mark.sitl


def _run_harness(tmp_path, *options: str) -> dict:
    try:
        sitl = find_sitl()
    except SitlUnavailable as why:
        pytest.skip(str(why))
    out = tmp_path / "sitl.json"
    proc = run_harness(sitl, out, list(options), timeout_s=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    r = json.loads(out.read_text())
    print(
        {
            k: r.get(k)
            for k in (
                "estimator",
                "waypoints_reached",
                "mission_s",
                "switch_delay_s",
                "external_nav_after_gps_off_s",
                "ekf_error_after_gps_off_rms_m",
                "ekf_error_after_gps_off_max_m",
                "estimator_error_after_gps_off_rms_m",
                "estimator_error_after_gps_off_max_m",
                "output_error_after_gps_off_rms_m",
                "fed_error_autopilot_time_after_gps_off_rms_m",
                "failsafe_texts",
                "scans",
                "cpu",
            )
        }
    )
    return r


def _assert_gps_denied_mission_ok(r: dict) -> None:
    assert r["gps_off_s"] is not None, "the mission never reached the GPS-off point"
    assert r["waypoints_reached"] == r["waypoints"], r["statustexts"]
    assert r["ekf_abs_position_kept"], r["statustexts"]
    assert r["failsafe_texts"] == [] and not r["hold_after_gps_off"]
    fed_rms = r["fed_error_autopilot_time_after_gps_off_rms_m"]
    assert fed_rms is not None, r["autopilot_time"]
    # no time-base loss between our clock and the autopilot's, and the EKF follows what it is fed
    assert fed_rms <= 1.1 * r["estimator_error_after_gps_off_rms_m"], r["autopilot_time"]
    assert r["ekf_error_after_gps_off_rms_m"] <= 1.2 * fed_rms, r["autopilot_time"]


def test_gps_denied_mission_keeps_absolute_position(tmp_path):
    """The stand-in estimator (SITL truth + 0.5 m AR(1) noise) off the O'ahu north shore."""
    _assert_gps_denied_mission_ok(_run_harness(tmp_path, "--estimator", "noisy-truth"))


def test_gps_denied_mission_on_coastal_kiss(tmp_path):
    """Coastal-KISS in the loop, on LiDAR rendered live for the SITL boat in the kaneohe-short world."""
    r = _run_harness(
        tmp_path,
        "--estimator",
        "coastal-kiss",
        "--preset",
        "kaneohe-short",
        "--gps-off-delay",
        "8",
        "--render-every",
        "2",
        "--timeout",
        "300",
    )
    scans = r["scans"]
    assert scans["render_errors"] == 0 and scans["without_truth"] <= 5, scans
    assert scans["rendered"] >= 0.8 * (scans["rendered"] + scans["dropped_render_busy"]), scans
    assert r["initialisations"][0]["position_error_m"] < 1.0 and abs(r["initialisations"][0]["yaw_error_deg"]) < 2.0
    assert r["estimator_error_before_gps_off_rms_m"] < 1.5, r["estimator_error_trace_s_m"]
    _assert_gps_denied_mission_ok(r)


def test_gps_denied_mission_on_the_cameras_alone(tmp_path):
    """The visual estimator alone (hierarchy), on three cameras rendered live for the SITL boat in the
    kaneohe-short world with their label images (the segmenter is measured apart, on photographs)."""
    r = _run_harness(tmp_path, "--estimator", "visual", "--preset", "kaneohe-short", "--gps-off-delay", "8")
    frames = r["scans"]
    assert frames["render_errors"] == 0 and frames["to_estimator"] >= 0.9 * frames["rendered"] > 200, frames
    assert r["estimator_error_before_gps_off_rms_m"] < 5.0, r["estimator_error_trace_s_m"]
    _assert_gps_denied_mission_ok(r)
    assert r["ekf_error_after_gps_off_rms_m"] <= 1.5 * r["estimator_error_after_gps_off_rms_m"]
