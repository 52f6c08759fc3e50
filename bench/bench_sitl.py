"""Closed-loop missions against ArduPilot Rover SITL: the CI missions and the long, hard ones.

Each mission runs companion/sitl/harness.py (real time, in a private network namespace) and is
reported by what the autopilot made of it: the EKF's error while the GPS was off, the position we fed
it measured in the autopilot's own time (its dataflash log), the estimator's own error on the host
clock, failsafes, and whether every waypoint was reached.

    python bench/bench_sitl.py                      # every mission, about 45 min, bench/results/sitl.json
    python bench/bench_sitl.py --missions ci-stand-in ci-coastal-kiss

The long missions go out along kaneohe's route and back (turns both ways, the shore on both sides),
with the GPS lost after the second waypoint, back for 60 s after 240 s, then lost to the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from companion.sitl.launch import SitlUnavailable, find_sitl, run_harness
from provenance import stamped  # bench/provenance.py

ROOT = Path(__file__).resolve().parents[1]
LONG = ["--estimator", "coastal-kiss", "--preset", "kaneohe", "--out-and-back"]
LONG_GPS = ["--gps-off-after", "2", "--gps-off-delay", "8", "--gps-cycle", "240,60", "--timeout", "900"]
MISSIONS: dict[str, tuple[str, list[str]]] = {
    "ci-stand-in": ("noisy-truth stand-in (0.5 m), the CI mission", ["--estimator", "noisy-truth"]),
    "ci-coastal-kiss": (
        "Coastal-KISS, kaneohe-short, 5 legs at 1.8 m/s, the CI mission",
        ["--estimator", "coastal-kiss", "--preset", "kaneohe-short", "--gps-off-delay", "8", "--render-every", "2"],
    ),
    "camera-only": (
        "visual alone (hierarchy; 3 cameras 480 x 300 at 1 Hz, label images), kaneohe-short, 5 legs, 1.8 m/s",
        ["--estimator", "visual", "--preset", "kaneohe-short", "--gps-off-delay", "8", "--timeout", "300"],
    ),
    "long-1.8": (
        "Coastal-KISS, kaneohe, 10 min out and back at 1.8 m/s, GPS lost / back / lost, LiDAR at 5 Hz",
        [*LONG, "--render-every", "2", "--legs", "26", "--speed", "1.8", *LONG_GPS],
    ),
    "long-4.0-5hz": (
        "as long-1.8 at 4 m/s, LiDAR at 5 Hz (every 2nd sweep rendered)",
        [*LONG, "--render-every", "2", "--legs", "58", "--speed", "4.0", *LONG_GPS],
    ),
    "long-4.0": (
        "as long-1.8 at 4 m/s, LiDAR at its real 10 Hz",
        [*LONG, "--render-every", "1", "--legs", "58", "--speed", "4.0", *LONG_GPS],
    ),
}
SUMMARY_KEYS = (
    "waypoints",
    "waypoints_reached",
    "mission_s",
    "gps_off_total_s",
    "gps_switches_s",
    "source_sets_s",
    "switch_delay_s",
    "failsafe_texts",
    "hold_after_gps_off",
    "ekf_abs_position_kept",
    "ekf_error_after_gps_off_rms_m",
    "ekf_error_after_gps_off_max_m",
    "fed_error_autopilot_time_after_gps_off_rms_m",
    "fed_error_autopilot_time_after_gps_off_max_m",
    "estimator_error_after_gps_off_rms_m",
    "estimator_error_after_gps_off_max_m",
    "output_error_after_gps_off_rms_m",
    "estimator_after_gps_off",
    "scans",
    "cpu",
)


def summarise(report: dict) -> dict:
    """The figures the table and docs/sitl.md need, plus the fed stream's time shift and side bias."""
    out = {k: report.get(k) for k in SUMMARY_KEYS}
    fed = report.get("autopilot_time", {}).get("fed_after_gps_off", {})
    out["fed_best_shift_s"] = fed.get("best_shift_s")
    out["fed_along_track_mean_m"] = fed.get("along_track_mean_m")
    out["fed_to_port_mean_m"] = fed.get("to_port_mean_m")
    out["completed"] = bool(report.get("waypoints_reached") == report.get("waypoints"))
    out["failsafes"] = len(report.get("failsafe_texts") or [])
    return out


def run_mission(name: str, options: list[str], timeout_s: float, reports: Path) -> dict:
    """One mission; the harness's full report (traces, logs' paths) is kept as reports/NAME.json."""
    sitl = find_sitl()
    out = reports / f"{name}.json"
    t0 = time.monotonic()
    proc = run_harness(sitl, out, options, timeout_s)
    (reports / f"{name}.log").write_text(proc.stderr)
    if proc.returncode != 0 or not out.is_file():
        return {"error": f"harness exit {proc.returncode}", "stderr_tail": proc.stderr[-2000:]}
    row = summarise(json.loads(out.read_text()))
    row["wall_s"] = time.monotonic() - t0
    return row


def fmt(value, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def print_row(name: str, row: dict) -> None:
    if "error" in row:
        print(f"{name:16s} ERROR {row['error']}")
        return
    print(
        f"{name:16s} {row['waypoints_reached']:>2}/{row['waypoints']:<2} "
        f"GPS off {fmt(row['gps_off_total_s'], 0):>4} s  "
        f"EKF {fmt(row['ekf_error_after_gps_off_rms_m'])} / {fmt(row['ekf_error_after_gps_off_max_m'])} m  "
        f"fed {fmt(row['fed_error_autopilot_time_after_gps_off_rms_m'])} / "
        f"{fmt(row['fed_error_autopilot_time_after_gps_off_max_m'])} m (shift {fmt(row['fed_best_shift_s'], 3)} s)  "
        f"estimator {fmt(row['estimator_error_after_gps_off_rms_m'])} m  failsafes {row['failsafes']}",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--missions", nargs="+", choices=list(MISSIONS), default=list(MISSIONS))
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "sitl.json")
    parser.add_argument("--timeout", type=float, default=1500.0, help="per mission [s]")
    parser.add_argument(
        "--reports", type=Path, default=None, help="where the harness's full reports and logs go (default: a temp dir)"
    )
    args = parser.parse_args(argv)
    try:
        find_sitl()
    except SitlUnavailable as why:
        print(f"bench_sitl: {why}", file=sys.stderr)
        return 2
    reports = args.reports or Path(tempfile.mkdtemp(prefix="bench-sitl-"))
    reports.mkdir(parents=True, exist_ok=True)
    print(f"full reports and logs in {reports}", flush=True)
    previous = json.loads(args.out.read_text()).get("missions", {}) if args.out.is_file() else {}
    missions = dict(previous)
    for name in args.missions:
        title, options = MISSIONS[name]
        print(f"{name}: {title} ...", flush=True)
        missions[name] = {"title": title, "options": options, **run_mission(name, options, args.timeout, reports)}
        print_row(name, missions[name])
    result = stamped({"missions": {name: missions[name] for name in MISSIONS if name in missions}})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
