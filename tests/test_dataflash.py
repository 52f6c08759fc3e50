"""The autopilot-time view of the external-nav stream (companion/sitl/dataflash.py) on synthetic logs:
a known time-base error and a known lateral offset must come out as what they are."""

from __future__ import annotations

import numpy as np
import pytest

from companion.frames import GeodeticOrigin
from companion.sitl.dataflash import ROVER_HALF_STEP_S, AutopilotLog, fed_error_report, host_to_autopilot_offset_s

SPEED_MPS = 2.0  # north


def _log(lead_s: float, port_m: float, delay_s: float = 0.0) -> AutopilotLog:
    """The boat runs north at SPEED_MPS; each sample is handled 20-40 ms after it was sent (host clock
    = autopilot clock - 100 s), placed by the jitter correction at the send time, and carries the true
    position lead_s later, shifted port_m to the left (west)."""
    rng = np.random.default_rng(0)
    remote = np.arange(0.0, 30.0, 0.05)
    handled = remote + 100.0 + rng.uniform(0.02, 0.04, remote.size)
    corrected = remote + 100.0 + 0.02
    t_fused = corrected - delay_s - ROVER_HALF_STEP_S
    fed = np.column_stack([SPEED_MPS * (t_fused - 100.0 + lead_s), np.full(remote.size, -port_m)])
    truth_t = np.arange(99.0, 131.0, 0.01)
    truth = np.column_stack([SPEED_MPS * (truth_t - 100.0), np.zeros(truth_t.size)])
    return AutopilotLog(handled, remote, corrected, fed, truth_t, truth, GeodeticOrigin(21.6, -158.1, 0.0), delay_s)


@pytest.mark.parametrize(("lead_s", "port_m"), [(0.0, 0.0), (0.13, 0.0), (-0.08, 0.25), (0.0, -0.3)])
def test_fed_error_finds_a_time_shift_and_a_lateral_offset(lead_s, port_m):
    r = fed_error_report(_log(lead_s, port_m), windows_s=[(105.0, np.inf)])
    assert r["best_shift_s"] == pytest.approx(lead_s, abs=0.006)
    assert r["along_track_mean_m"] == pytest.approx(SPEED_MPS * lead_s, abs=0.01)
    assert r["to_port_mean_m"] == pytest.approx(port_m, abs=0.01)
    assert r["rms_m"] == pytest.approx(np.hypot(SPEED_MPS * lead_s, port_m), abs=0.01)
    # handled 20-40 ms after sending, fused at the send time + 20 ms - half a step
    assert 9.9 <= r["fused_before_handled_ms"]["min"] <= r["fused_before_handled_ms"]["max"] <= 30.1


def test_viso_delay_moves_the_fusion_time():
    r = fed_error_report(_log(0.0, 0.0, delay_s=0.05), windows_s=[(105.0, np.inf)])
    assert r["best_shift_s"] == pytest.approx(0.0, abs=0.006)
    assert r["fused_before_handled_ms"]["median"] == pytest.approx(20.0 + 50.0, abs=6.0)


def test_host_to_autopilot_offset_is_the_fastest_sample():
    assert host_to_autopilot_offset_s(_log(0.0, 0.0)) == pytest.approx(100.02, abs=1e-3)


def test_too_few_samples_after_gps_off_give_a_count_not_a_figure():
    r = fed_error_report(_log(0.0, 0.0), windows_s=[(129.8, np.inf)])
    assert set(r) == {"n"} and 0 < r["n"] < 10


def test_only_the_windows_count():
    """A time-base error outside the GPS-off windows does not reach the report."""
    log = _log(0.0, 0.0)
    bad = log.handled_s - 100.0 > 20.0  # the last 10 s: fed 0.5 m to the side
    fed = log.fed_ne_m.copy()
    fed[bad, 1] -= 0.5
    log = AutopilotLog(
        log.handled_s, log.remote_s, log.corrected_s, fed, log.truth_t_s, log.truth_ne_m, log.origin, 0.0
    )
    assert fed_error_report(log, windows_s=[(105.0, 119.0)])["rms_m"] == pytest.approx(0.0, abs=1e-6)
    assert fed_error_report(log, windows_s=[(105.0, 119.0), (121.0, 130.0)])["rms_m"] > 0.3
