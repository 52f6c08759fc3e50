"""`companion replay RECORDING --estimator coastal-kiss|kiss-icp|water-plane|visual --out est.tum [--imu]`.

(`--estimator visual [--mode M] [--labels]`: the camera estimator, companion/replay_visual.py.)

Runs the Coastal-KISS estimator offline over a recording read through the real parsers
(drivers/recording.py, ouster-sdk for the pcap; with --imu also the sbgECom stream, whose samples up
to each scan's last column reach the estimator before the scan, as the daemon hands them over). The
estimator is initialised from the recording's first truth pose at the first scan (a real user gives
the initial pose from GPS at the start). Writes the trajectory as TUM, a per-scan timing log
`<out>.timing.csv` and a summary `<out>.summary.json`.

Before it runs, the streams' time spans are compared (companion.clocks, each stream's clock map
applied): an IMU replay whose IMU samples do not overlap the LiDAR's scans in time is refused (it would
feed no sample), and a truth that does not overlap the LiDAR is warned about (the initial pose would
be the truth's first pose, wherever that is).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from tqdm import tqdm

from companion.clocks import FIX_HINT, Span, imu_span, lidar_clock_warning, lidar_times, span_warning, truth_span
from companion.config import VISUAL_MODES, CoastalKissConfig, InputError, load_config, user_file
from companion.eval.trajectory import Trajectory, write_tum
from companion.lidar.coastal_kiss import get_estimator
from companion.types import PoseEstimate, feed_inertial

log = logging.getLogger(__name__)

MODES = ("coastal-kiss", "kiss-icp", "water-plane")
STAGES = ("total", "odometry", "water_plane", "satellite_view", "registration", "smoother")


@dataclass
class ReplayResult:
    estimates: list[PoseEstimate]
    timing_rows: list[dict]
    stats: dict
    truth: Trajectory
    wall_s: float  # the whole pass: reading the recording and every estimator run beside this one
    span_s: float  # recording time covered by the scans replayed
    meta: dict = field(default_factory=dict)

    @property
    def trajectory(self) -> Trajectory:
        return Trajectory(
            np.array([e.t_s for e in self.estimates]),
            np.array([e.T_map_vehicle for e in self.estimates]).reshape(-1, 4, 4),
        )


def interpolate_pose(truth: Trajectory, t_s: float) -> np.ndarray:
    """T at t_s from the truth samples: linear in translation, slerp in rotation (clamped to the ends)."""
    t = float(np.clip(t_s, truth.t_s[0], truth.t_s[-1]))
    i = int(np.clip(np.searchsorted(truth.t_s, t), 1, len(truth) - 1))
    t0, t1 = truth.t_s[i - 1], truth.t_s[i]
    a = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
    T = np.eye(4)
    T[:3, 3] = (1 - a) * truth.T[i - 1, :3, 3] + a * truth.T[i, :3, 3]
    T[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix(truth.T[i - 1 : i + 1, :3, :3]))(a).as_matrix()
    return T


def interpolate_velocity(truth: Trajectory, t_s: float, half_window_s: float = 0.5) -> np.ndarray:
    """Velocity [m/s, map frame] at t_s from the truth positions half_window_s either side (what a GPS
    at start gives); the window is cut to the truth's span, never averaged over a standstill that the
    clamped ends would add (at a recording's first scan that read 0.6 of the speed)."""
    t0_s = max(t_s - half_window_s, float(truth.t_s[0]))
    t1_s = min(t_s + half_window_s, float(truth.t_s[-1]))
    if t1_s <= t0_s:
        return np.zeros(3)
    p0 = interpolate_pose(truth, t0_s)[:3, 3]
    p1 = interpolate_pose(truth, t1_s)[:3, 3]
    return (p1 - p0) / (t1_s - t0_s)


def replay(
    recording_dir, config: CoastalKissConfig, duration_s: float | None = None, progress: bool = True, imu: bool = False
) -> ReplayResult:
    """Run one estimator mode over a recording (the first duration_s seconds of scans when given),
    with the recording's IMU stream when imu is set. A recording it cannot use raises InputError."""
    # imported here: `companion --help` works without it
    from drivers.recording import META_FILE, open_recording

    with user_file(Path(recording_dir) / META_FILE):
        rec = open_recording(recording_dir)
    check_clocks(rec, imu)
    cmap = None
    if config.mode == "coastal-kiss":
        from companion.recording_map import recording_coastline_map  # a builtin: map needs companion.sim

        with user_file(rec.dir / rec.meta.map.path, "the coastline map of the recording"):
            cmap = recording_coastline_map(rec)
    estimator = get_estimator(config, cmap, T_vehicle_lidar(rec), T_vehicle_imu(rec))
    return run_estimators(rec, {config.mode: estimator}, duration_s, progress, {config.mode} if imu else ())[
        config.mode
    ]


def check_imu(rec, lidar: Span | None = None) -> Span:
    """Refuse an IMU replay without IMU samples (no stream, an empty or undecodable file), or whose
    samples do not overlap the LiDAR span `lidar` [host s] in time, rather than run LiDAR only.
    Returns the IMU's span in host seconds."""
    stream = rec.meta.streams.imu
    if stream is None:
        raise InputError(f"{rec.dir}: the recording has no IMU stream; replay without --imu for LiDAR only")
    path = rec.dir / stream.file
    with user_file(path):
        span = imu_span(rec)
    if span is None:
        raise InputError(f"{path}: 0 usable IMU samples; replay without --imu for LiDAR only")
    if lidar is not None and span.overlap_s(lidar) <= 0:
        raise InputError(
            f"{rec.dir}: the LiDAR spans {lidar} and the IMU (after its clock map) {span}: their clocks do not "
            f"overlap, so --imu would feed 0 IMU samples; {FIX_HINT}"
        )
    return span


def check_clocks(rec, imu: bool) -> None:
    """Warn (log) about a LiDAR clock that contradicts its pcap's capture times and about a truth or
    IMU that covers too little of the LiDAR's span; with `imu`, refuse what check_imu refuses."""
    lidar = lidar_times(rec)
    p = lidar.packets
    problems = [p and lidar_clock_warning(lidar.kind, p.first_column_s, p.capture_lag_min_s, p.first_capture_s)]
    problems.append(span_warning("truth", truth_span(rec), lidar.span))
    for problem in filter(None, problems):
        log.warning("%s: %s", rec.dir, problem)
    if imu:
        partial = span_warning("IMU (after its clock map)", check_imu(rec, lidar.span), lidar.span)
        if partial:
            log.warning("%s: %s", rec.dir, partial)


def load_truth(rec) -> Trajectory:
    """The recording's truth poses; replay starts every estimator at the first one."""
    path = rec.dir / (rec.meta.truth or "truth.tum")
    purpose = "replay initialises the estimator from the first truth pose"
    if not rec.meta.truth or not path.is_file():
        raise InputError(f"{path}: no truth trajectory ({purpose})")
    with user_file(path, purpose):
        truth = Trajectory(*rec.truth())
    if not len(truth):
        raise InputError(f"{path}: no valid poses ({purpose})")
    return truth


def T_vehicle_lidar(rec) -> np.ndarray:
    return np.asarray(rec.meta.streams.lidar.T_vehicle_sensor, dtype=float)


def T_vehicle_imu(rec) -> np.ndarray | None:
    imu = rec.meta.streams.imu
    return None if imu is None else np.asarray(imu.T_vehicle_sensor, dtype=float)


def scans_with_imu(rec, imu: bool):
    """(scan, IMU samples up to its last column time) in order; no samples when imu is False."""
    samples = iter(rec.imu_samples() if imu else ())
    pending = next(samples, None)
    for scan in rec.lidar_scans():
        t_end_s, batch = float(scan.column_t_s[-1]), []
        while pending is not None and pending.t_s <= t_end_s:
            batch.append(pending)
            pending = next(samples, None)
        yield scan, batch


def run_estimators(
    rec, estimators: dict, duration_s: float | None = None, progress: bool = True, imu_for=()
) -> dict[str, ReplayResult]:
    """Feed every scan of an open recording to each estimator in turn (dict order), all initialised
    from the truth pose at the first scan, the estimators named in imu_for with the IMU stream too;
    per-estimator results with per-scan timing rows."""
    truth = load_truth(rec)
    estimates = {name: [] for name in estimators}
    rows = {name: [] for name in estimators}
    t_first = None
    total = rec.meta.duration_s if duration_s is None else min(duration_s, rec.meta.duration_s)
    bar = tqdm(
        total=total,
        unit="s",
        disable=not progress,
        desc="+".join(estimators),
        bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s of data [{elapsed}<{remaining}]",
    )
    wall0 = time.perf_counter()
    for scan, imu in scans_with_imu(rec, bool(imu_for)):
        if t_first is None:
            t_first, t_init = scan.t_s, float(scan.column_t_s[-1])
            for estimator in estimators.values():
                estimator.initialize(t_init, interpolate_pose(truth, t_init), interpolate_velocity(truth, t_init))
        if duration_s is not None and scan.t_s - t_first > duration_s:
            break
        for name, estimator in estimators.items():
            if name in imu_for:
                feed_inertial(estimator, imu)
            out = estimator.add_scan(scan)
            estimates[name].extend(out)
            wall, cpu = estimator.stats["timing_ms"], estimator.stats["cpu_ms"]
            rows[name].append(
                {
                    "t_s": scan.t_s,
                    "n_points": estimator.odometry.last_n_points,
                    "quality": out[-1].quality if out else 0,
                    "sigma_xy_m": round(out[-1].diagnostics.get("sigma_xy_m", np.inf), 4) if out else np.inf,
                    **{f"{s}_ms": round(wall.get(s, 0.0), 3) for s in STAGES},
                    **{f"{s}_cpu_ms": round(cpu.get(s, 0.0), 3) for s in STAGES},
                }
            )
        bar.update(min(scan.t_s - t_first, total) - bar.n)
    bar.close()
    wall_s = time.perf_counter() - wall0
    results = {}
    for name, estimator in estimators.items():
        r = rows[name]
        span_s = (r[-1]["t_s"] - r[0]["t_s"] + 0.1) if r else 0.0
        stats = {k: v for k, v in estimator.stats.items() if k not in ("timing_ms", "cpu_ms")}
        results[name] = ReplayResult(
            estimates[name], r, stats, truth, wall_s, span_s, {"preset": getattr(rec.meta, "preset", "")}
        )
    return results


def write_outputs(result: ReplayResult, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    write_tum(out, result.trajectory)
    timing_path = out.with_suffix(".timing.csv")
    with timing_path.open("w", newline="") as f:
        if result.timing_rows:
            writer = csv.DictWriter(f, fieldnames=list(result.timing_rows[0]))
            writer.writeheader()
            writer.writerows(result.timing_rows)
    summary = {
        "scans": len(result.timing_rows),
        "wall_s": result.wall_s,
        "span_s": result.span_s,
        "real_time_factor": result.span_s / result.wall_s if result.wall_s > 0 else None,
        "stats": result.stats,
    }
    for key in ("total_ms", "total_cpu_ms"):
        ms = np.array([r[key] for r in result.timing_rows]) if result.timing_rows else np.zeros(1)
        summary.update(
            {
                f"{key}_median": float(np.median(ms)),
                f"{key}_p95": float(np.percentile(ms, 95)),
                f"{key}_max": float(ms.max()),
            }
        )
    out.with_suffix(".summary.json").write_text(json.dumps(summary, indent=2, default=str))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="recording directory (recording.yaml inside)")
    parser.add_argument("--estimator", choices=(*MODES, "visual"), default="coastal-kiss")
    parser.add_argument(
        "--mode", choices=VISUAL_MODES, default=None, help="visual estimator mode (default: estimator.visual.mode)"
    )
    parser.add_argument(
        "--labels", action="store_true", help="visual: the recording's ground-truth label images, not the segmenter"
    )
    parser.add_argument("--out", type=Path, default=Path("est.tum"), help="TUM trajectory to write")
    parser.add_argument("--config", type=Path, default=None, help="config.yaml (estimator.coastal_kiss / visual)")
    parser.add_argument("--duration", type=float, default=None, help="replay only the first N seconds")
    parser.add_argument(
        "--imu",
        action="store_true",
        help="feed the recording's IMU too (gyro prediction, inertial velocity, vertical reference)",
    )
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    if args.estimator == "visual":
        from companion.replay_visual import replay_visual

        mode = args.mode or config.estimator.visual.mode
        result = replay_visual(args.recording, config, mode, args.labels, args.duration, not args.no_progress)
        missing = "IMU samples"
    else:
        kiss = config.estimator.coastal_kiss.model_copy(update={"mode": args.estimator})
        result = replay(args.recording, kiss, args.duration, progress=not args.no_progress, imu=args.imu)
        missing = "LiDAR scans"
    if not result.estimates:
        log.error("no pose estimates: the recording has no usable %s", missing)
        return 1
    write_outputs(result, args.out)
    offset = result.stats.get("shore_offset")
    if offset is not None and args.estimator == "coastal-kiss":
        log.info(
            "cross-shore offset (shoreline seen inland of the map's edge): %.2f m +- %.2f m after %d registrations",
            offset["offset_m"],
            offset["sigma_m"],
            offset["updates"],
        )
    log.info(
        "%d poses -> %s (timing: %s); initialised from the first truth pose and velocity",
        len(result.estimates),
        args.out,
        args.out.with_suffix(".timing.csv"),
    )
    return 0
