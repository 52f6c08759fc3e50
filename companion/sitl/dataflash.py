"""What the autopilot made of the external-navigation stream, read from its own dataflash log.

ArduPilot logs every pose it takes (VISP: TimeUS = when handled, RTimeUS = our time_usec, CTimeMS =
that time moved into the autopilot's clock by its jitter correction) and, in SITL, the true state
(SIM: TimeUS, Lat, Lng). EKF3 fuses a sample at CTimeMS - VISO_DELAY_MS - half a filter step
(AP_NavEKF3_Measurements.cpp, writeExtNavData), so comparing VISP at that time with SIM at the same
time is the error the EKF was fed, in the autopilot's own time base. The harness's host-clock view
cannot see a time-base error; this can.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.frames import GeodeticOrigin, LocalFrame, ardupilot_ne_m

ROVER_HALF_STEP_S = 0.01  # EKF3 subtracts half its 20 ms filter step (Rover's 50 Hz loop)
SHIFT_SEARCH_S = np.arange(-0.5, 0.5001, 0.005)


@dataclass(frozen=True)
class AutopilotLog:
    """The external-nav samples and the SITL truth of one dataflash log (times in autopilot seconds)."""

    handled_s: np.ndarray  # VISP TimeUS
    remote_s: np.ndarray  # VISP RTimeUS: our time_usec
    corrected_s: np.ndarray  # VISP CTimeMS
    fed_ne_m: np.ndarray  # (n, 2) VISP PX, PY: NE metres from the EKF origin, as sent
    truth_t_s: np.ndarray  # SIM TimeUS
    truth_ne_m: np.ndarray  # (m, 2) SIM Lat/Lng as NE metres from the EKF origin (ArduPilot's own way)
    origin: GeodeticOrigin
    viso_delay_s: float  # VISO_DELAY_MS as the autopilot logged it

    def truth_at(self, t_s: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(t_s, self.truth_t_s, self.truth_ne_m[:, k]) for k in (0, 1)])


def read_dataflash(path: Path) -> AutopilotLog | None:
    """VISP, SIM and the first non-zero ORGN of a dataflash .BIN; None without all three."""
    from pymavlink import DFReader

    log = DFReader.DFReader_binary(str(path), zero_time_base=True)
    visp, sim, origin, delay_ms = [], [], None, 10.0
    while (m := log.recv_match(type=["VISP", "SIM", "ORGN", "PARM"])) is not None:
        kind = m.get_type()
        if kind == "PARM":
            delay_ms = m.Value if m.Name == "VISO_DELAY_MS" else delay_ms
        elif kind == "VISP":
            visp.append((m.TimeUS, m.RTimeUS, m.CTimeMS * 1e3, m.PX, m.PY))
        elif kind == "SIM":
            sim.append((m.TimeUS, m.Lat, m.Lng))
        elif origin is None and (m.Lat or m.Lng):
            origin = GeodeticOrigin(m.Lat, m.Lng, m.Alt)
    if not visp or len(sim) < 2 or origin is None:
        return None
    v, s = np.array(visp), np.array(sim)
    return AutopilotLog(
        v[:, 0] * 1e-6,
        v[:, 1] * 1e-6,
        v[:, 2] * 1e-6,
        v[:, 3:5],
        s[:, 0] * 1e-6,
        ardupilot_ne_m(s[:, 1], s[:, 2], origin),
        origin,
        delay_ms * 1e-3,
    )


def host_to_autopilot_offset_s(log: AutopilotLog) -> float:
    """Autopilot time - host time: the smallest (handled - time_usec) lag, i.e. the fastest sample taken
    as instantaneous. Our time_usec is the host monotonic time the pose was propagated to (send time)."""
    return float(np.min(log.handled_s - log.remote_s))


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.square(e), axis=1)))) if len(e) else math.nan


def in_windows(t_s: np.ndarray, windows_s: list[tuple[float, float]]) -> np.ndarray:
    """Which times lie in any (start, end] window."""
    t = np.asarray(t_s, dtype=float)
    return np.any([(t > a) & (t <= b) for a, b in windows_s], axis=0) if windows_s else np.zeros(t.shape, bool)


def fed_error_report(log: AutopilotLog, windows_s: list[tuple[float, float]]) -> dict:
    """The fed position against the truth at the time EKF3 fuses it (corrected - delay - half step), for
    samples handled in the (start, end] windows_s (autopilot time); the time shift of the truth that fits it best
    (positive: the fed position is ahead of the time it is fused at); along/across-track means
    (positive across = to port); and how early the autopilot puts samples against their arrival."""
    sel = in_windows(log.handled_s, windows_s)
    if sel.sum() < 10:
        return {"n": int(sel.sum())}
    t_fused = log.corrected_s[sel] - log.viso_delay_s - ROVER_HALF_STEP_S
    fed = log.fed_ne_m[sel]
    rms = [_rms(fed - log.truth_at(t_fused + s)) for s in SHIFT_SEARCH_S]
    err = fed - log.truth_at(t_fused)
    v = (log.truth_at(t_fused + 0.05) - log.truth_at(t_fused - 0.05)) / 0.1
    speed = np.linalg.norm(v, axis=1)
    moving = speed > 0.3
    u = v[moving] / speed[moving, None]
    along = np.sum(err[moving] * u, axis=1)
    port = err[moving, 0] * u[:, 1] - err[moving, 1] * u[:, 0]  # (N, E): left of the track is (uE, -uN)
    norms = np.linalg.norm(err, axis=1)
    return {
        "n": int(sel.sum()),
        "rms_m": _rms(err),
        "max_m": float(norms.max()),
        "best_shift_s": float(SHIFT_SEARCH_S[int(np.argmin(rms))]),
        "rms_at_best_shift_m": float(min(rms)),
        "along_track_mean_m": float(along.mean()) if moving.any() else None,
        "to_port_mean_m": float(port.mean()) if moving.any() else None,
        "median_speed_mps": float(np.median(speed)),
        "fused_before_handled_ms": _ms_stats(log.handled_s[sel] - t_fused),
    }


def truth_clock_report(log: AutopilotLog, host_t_s: np.ndarray, host_ne_m: np.ndarray) -> dict:
    """How the harness's truth (SIM_STATE stamped on arrival, host clock, NE from the EKF origin) lines
    up with the autopilot's own: the shift of the autopilot's truth that fits it best (negative: the
    harness's truth lags)."""
    t = host_t_s + host_to_autopilot_offset_s(log)
    inside = (t > log.truth_t_s[0] + 1.0) & (t < log.truth_t_s[-1] - 1.0)
    if inside.sum() < 10:
        return {"n": int(inside.sum())}
    rms = [_rms(host_ne_m[inside] - log.truth_at(t[inside] + s)) for s in SHIFT_SEARCH_S]
    return {
        "n": int(inside.sum()),
        "rms_m": _rms(host_ne_m[inside] - log.truth_at(t[inside])),
        "best_shift_s": float(SHIFT_SEARCH_S[int(np.argmin(rms))]),
        "rms_at_best_shift_m": float(min(rms)),
    }


def _ms_stats(values_s: np.ndarray) -> dict:
    v = np.asarray(values_s) * 1e3
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}


def map_to_autopilot_ne(p_map_m: np.ndarray, map_origin: GeodeticOrigin, log: AutopilotLog) -> np.ndarray:
    """(n, 2) map-frame ENU positions as NE metres from the autopilot's EKF origin (its own frame)."""
    p = np.asarray(p_map_m, dtype=float).reshape(-1, 3)
    lat, lon, _ = LocalFrame(map_origin).enu_to_geodetic(p).T
    return ardupilot_ne_m(lat, lon, log.origin)


def autopilot_view(
    log_dir: Path,
    map_origin: GeodeticOrigin,
    gps_off_host_s: list[tuple[float, float]],
    series: dict[str, tuple[np.ndarray, np.ndarray]],
) -> dict:
    """The run seen in autopilot time, from the newest .BIN in log_dir: the fed error while the GPS
    was off (host-clock (start, end) intervals, each from 2 s after its start; the whole run when
    there were none) and, for each named host-clock series (t_s, map positions) over the same
    windows, its fit to the autopilot's truth (the truth itself over the whole run)."""
    logs = sorted(Path(log_dir).glob("*.BIN"), key=lambda p: p.stat().st_mtime)
    log = read_dataflash(logs[-1]) if logs else None
    if log is None:
        return {"error": f"no dataflash log with VISP, SIM and ORGN in {log_dir}"}
    offset_s = host_to_autopilot_offset_s(log)
    windows_s = [(a + 2.0 + offset_s, b + offset_s) for a, b in gps_off_host_s] or [(-np.inf, np.inf)]
    view = {
        "log": str(logs[-1]),
        "host_to_autopilot_s": offset_s,
        "viso_delay_s": log.viso_delay_s,
        "fed_after_gps_off": fed_error_report(log, windows_s),
    }
    for name, (t_s, p_map_m) in series.items():
        t_s = np.asarray(t_s, dtype=float)
        keep = in_windows(t_s + offset_s, windows_s if name != "truth" else [(-np.inf, np.inf)])
        if keep.sum() >= 10:
            view[f"{name}_vs_autopilot_truth"] = truth_clock_report(
                log, t_s[keep], map_to_autopilot_ne(np.asarray(p_map_m)[keep], map_origin, log)
            )
    return view
