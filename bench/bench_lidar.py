"""The paper's LiDAR tables on the simulator presets: trajectory ATE, water-plane accuracy, latency.

    PYTHONPATH=. python bench/bench_lidar.py --presets makalii kaneohe anahulu [--duration 300]
        [--recordings DIR] [--out bench/results/lidar.json] [--trajectories DIR] [--imu]
        [--serial | --workers N | --address ray://HOST:PORT]

For each preset the recording is generated once with `companion sim` (kept under --recordings), then
replayed once through companion.replay.run_estimators: Coastal-KISS, the water-plane mode beside it on
the same odometry, that odometry alone (KISS-ICP with our averaged velocity prediction), and stock
KISS-ICP (its own constant-velocity prediction: prediction_window 1, no degeneracy prediction; same
voxel, range, point budget and speed cap; no IMU) as its own estimator, so all four and their latencies
come from one pass on the same machine load. The paper's KISS-ICP column and the latency ratio are
stock KISS-ICP's. Prints the tables, writes JSON. LiDAR only, as in the paper; with --imu, Coastal-KISS
and the water-plane mode also get the recording's SBG stream (gyro prediction, inertial velocity, the
EKF's roll/pitch levelling the satellite view) as the daemon hands it over, stock KISS-ICP still none.

Each preset is one task of the batch engine (companion.batch.engine): on a local Ray the presets run
side by side (one CPU each), so their latencies include each other's load; --serial (or --workers 1)
runs them one at a time. A preset that fails is reported and the others are still written.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from provenance import stamped  # bench/provenance.py
from pathlib import Path

import numpy as np

from companion.batch.engine import add_engine_arguments, get_engine, run_tasks
from companion.config import CoastalKissConfig, LidarOdometryConfig
from companion.eval.metrics import evaluate
from companion.frames import rpy_from_rot
from companion.eval.trajectory import Trajectory, write_tum
from companion.lidar.coastal_kiss import get_estimator
from companion.lidar.odometry import SharedOdometry
from companion.recording_map import recording_coastline_map
from companion.replay import STAGES, ReplayResult, T_vehicle_imu, T_vehicle_lidar, interpolate_pose, run_estimators

ROOT = Path(__file__).resolve().parents[1]
MODES = ("coastal-kiss", "water-plane", "odometry", "kiss-icp")
PRESETS = ["makalii", "kaneohe", "anahulu"]  # benchmarked by default: companion sim presets
PAPER = {  # Coastal-KISS w/ satellite T_xy, water plane T_xy, KISS-ICP T_xy [m]; roll std [deg]; heave std [m]
    "makalii": {"T_xy_sat": 7.2, "T_xy_wp": 24.8, "T_xy_kiss": 40.3, "roll_std_deg": 0.86, "heave_std_m": 0.09},
    "kaneohe": {"T_xy_sat": 8.1, "T_xy_wp": 20.4, "T_xy_kiss": 22.4, "roll_std_deg": 0.56, "heave_std_m": 0.06},
    "anahulu": {"T_xy_sat": 4.5, "T_xy_wp": 16.5, "T_xy_kiss": 4.8, "roll_std_deg": 1.86, "heave_std_m": 0.39},
}


def ensure_recording(preset: str, recordings: Path, duration_s: float | None) -> Path:
    tag = preset if duration_s is None else f"{preset}-{int(duration_s)}s"
    out = recordings / tag
    if not (out / "recording.yaml").is_file():
        cmd = [sys.executable, "-m", "companion", "sim", preset, "--out", str(out), "--no-cameras"]
        if duration_s is not None:
            cmd += ["--duration", str(duration_s)]
        print("generating:", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, cwd=ROOT)
    return out


def water_plane_errors(result: ReplayResult) -> dict:
    """Per-scan roll, pitch [deg] and heave [m] errors of the accepted water planes against truth."""
    err = []
    for e in result.estimates:
        wp = e.diagnostics.get("water_plane")
        if wp is None:
            continue
        T = interpolate_pose(result.truth, wp["t_s"])
        roll, pitch, _ = rpy_from_rot(T[:3, :3])
        err.append([np.degrees(wp["roll_rad"] - roll), np.degrees(wp["pitch_rad"] - pitch), wp["height_m"] - T[2, 3]])
    err = np.array(err).reshape(-1, 3)
    out = {"n": len(err), "scans": len(result.estimates)}
    for i, name in enumerate(("roll_deg", "pitch_deg", "heave_m")):
        out[f"{name}_mean"] = float(err[:, i].mean()) if len(err) else None
        out[f"{name}_std"] = float(err[:, i].std()) if len(err) else None
    return out


def latency(result: ReplayResult, kiss: ReplayResult, suffix: str) -> dict:
    """median / p95 / max per stage over the scans where the stage ran, the pipeline's cost relative to
    stock KISS-ICP alone (kiss: its estimator on the same scans), real-time factor; suffix "_ms"
    elapsed, "_cpu_ms" CPU."""
    out = {}
    for stage in STAGES:
        ms = np.array([r[f"{stage}{suffix}"] for r in result.timing_rows])
        ran = ms[ms > 0]
        out[stage] = {
            "median_ms": float(np.median(ran)) if len(ran) else 0.0,
            "p95_ms": float(np.percentile(ran, 95)) if len(ran) else 0.0,
            "max_ms": float(ran.max()) if len(ran) else 0.0,
            "runs": int(len(ran)),
        }
    total = np.array([r[f"total{suffix}"] for r in result.timing_rows])
    odom = np.array([r[f"odometry{suffix}"] for r in kiss.timing_rows])
    out["ratio_to_kiss_icp_median"] = float(np.median(total) / np.median(odom))
    out["ratio_to_kiss_icp_sum"] = float(total.sum() / odom.sum())
    out["real_time_factor"] = float(result.span_s / (1e-3 * total.sum()))
    out["kiss_icp_odometry"] = {"median_ms": float(np.median(odom)), "p95_ms": float(np.percentile(odom, 95))}
    return out


def horizontal_errors_m(t_s, T_map_vehicle, truth: Trajectory) -> np.ndarray:
    """Horizontal distance [m] of each pose from the truth at its time."""
    return np.array([np.linalg.norm(T[:2, 3] - interpolate_pose(truth, t)[:2, 3]) for t, T in zip(t_s, T_map_vehicle)])


def error_trend(est: Trajectory, truth: Trajectory) -> dict:
    """Horizontal error in the first and last thirds of the run: bounded error shows no growth."""
    err = horizontal_errors_m(est.t_s, est.T, truth)
    n = max(len(err) // 3, 1)
    return {
        "first_third_rms_m": float(np.sqrt(np.mean(err[:n] ** 2))),
        "last_third_rms_m": float(np.sqrt(np.mean(err[-n:] ** 2))),
        "max_m": float(err.max()),
    }


def honesty(result: ReplayResult, window_s: float = 60.0) -> dict:
    """Is the reported covariance to be trusted: the worst window's RMS horizontal error, and the
    positions sent as trusted (quality > 0) that are more than 3 of their own sigma_xy off."""
    est = result.estimates
    err = horizontal_errors_m([e.t_s for e in est], [e.T_map_vehicle for e in est], result.truth)
    sigma = np.array([e.diagnostics["sigma_xy_m"] for e in est])
    trusted = np.array([e.quality > 0 for e in est])
    t = np.array([e.t_s for e in est]) - est[0].t_s
    windows = [err[(t >= a) & (t < a + window_s)] for a in np.arange(0.0, t[-1] + 1e-9, window_s)]
    return {
        "window_s": window_s,
        "window_rms_max_m": float(max(np.sqrt(np.mean(w**2)) for w in windows if len(w))),
        "trusted_fraction": float(trusted.mean()),
        "trusted_over_3_sigma": int(np.sum(trusted & (err > 3.0 * sigma))),
        "sigma_xy_median_m": float(np.median(sigma)),
    }


def bench_preset(
    preset: str,
    recordings: Path,
    duration_s: float | None,
    trajectories_dir: Path | None = None,
    imu: bool = False,
    progress: bool = False,
) -> dict:
    """One pass over the recording: Coastal-KISS, beside it the water-plane mode on the same odometry
    (SharedOdometry) and that odometry composed onto the initial pose, and stock KISS-ICP; with imu the
    first two get the IMU stream."""
    from drivers.recording import open_recording

    rec = open_recording(ensure_recording(preset, recordings, duration_s))
    T_vl, T_vi = T_vehicle_lidar(rec), T_vehicle_imu(rec)
    full = get_estimator(CoastalKissConfig(mode="coastal-kiss"), recording_coastline_map(rec), T_vl, T_vi)
    water = get_estimator(CoastalKissConfig(mode="water-plane"), None, T_vl, T_vi)
    water.odometry = SharedOdometry(full.odometry)
    stock = get_estimator(
        CoastalKissConfig(
            mode="kiss-icp", odometry=LidarOdometryConfig(prediction_window=1, degeneracy_prediction=False)
        ),
        None,
        T_vl,
    )
    results = run_estimators(
        rec,
        {"coastal-kiss": full, "water-plane": water, "kiss-icp": stock},
        duration_s,
        progress,
        {"coastal-kiss", "water-plane"} if imu else (),
    )
    ck = results["coastal-kiss"]
    trajectories = {
        "coastal-kiss": ck.trajectory,
        "water-plane": results["water-plane"].trajectory,
        "odometry": Trajectory(
            ck.trajectory.t_s, np.array([e.diagnostics["T_map_vehicle_odometry"] for e in ck.estimates])
        ),
        "kiss-icp": results["kiss-icp"].trajectory,
    }
    row = {
        "recording": str(ensure_recording(preset, recordings, duration_s)),
        "replayed_s": ck.span_s,
        "scans": len(ck.estimates),
        "wall_s": ck.wall_s,
        "imu": imu,
    }
    for mode, traj in trajectories.items():
        if trajectories_dir is not None:
            trajectories_dir.mkdir(parents=True, exist_ok=True)
            write_tum(trajectories_dir / f"{preset}_{mode}.tum", traj)
        metrics = evaluate(traj, ck.truth, align=False)
        row[mode] = {"ate": metrics, "error_trend": error_trend(traj, ck.truth)}
        print(
            f"  {preset} {mode}: T_xy {metrics['T_xy_m']:.2f} m, T_z {metrics['T_z_m']:.2f} m, "
            f"R {metrics['R_deg']:.2f} deg",
            flush=True,
        )
    row["honesty"] = honesty(ck)
    row["latency"] = latency(ck, results["kiss-icp"], "_ms")
    row["cpu"] = latency(ck, results["kiss-icp"], "_cpu_ms")
    row["stats"] = {"coastal-kiss": ck.stats, "water-plane": results["water-plane"].stats}
    row["water_plane"] = water_plane_errors(results["water-plane"])
    return row


def print_tables(results: dict) -> None:
    print("\nTrajectory ATE RMSE (no alignment; initialised from the first truth pose)")
    titles = ("Coastal-KISS w/ sat", "water plane", "odometry (averaged)", "KISS-ICP (stock)")
    print(f"{'preset':10s} | " + " | ".join(f"{t:>20s}" for t in titles) + " | paper T_xy sat/wp/kiss | sat/kiss")
    print(f"{'':10s} | " + " | ".join(f"{'T_xy   T_z    R':>20s}" for _ in titles) + " |")
    for preset, row in results.items():
        cells = [" ".join(f"{row[m]['ate'][k]:6.2f}" for k in ("T_xy_m", "T_z_m", "R_deg")) for m in MODES]
        p = PAPER.get(preset.split("-")[0], {})
        ratio = row["coastal-kiss"]["ate"]["T_xy_m"] / row["kiss-icp"]["ate"]["T_xy_m"]
        print(
            f"{preset:10s} | "
            + " | ".join(f"{c:>20s}" for c in cells)
            + f" | {p.get('T_xy_sat')}/{p.get('T_xy_wp')}/{p.get('T_xy_kiss')} | {ratio:.2f}"
        )
    print("\nCoastal-KISS: worst 60 s window RMS [m]; trusted positions > 3 sigma off / trusted share; median sigma_xy")
    for preset, row in results.items():
        h = row.get("honesty")
        if h:
            print(
                f"{preset:10s} {h['window_rms_max_m']:6.2f} m; {h['trusted_over_3_sigma']} / "
                f"{100 * h['trusted_fraction']:.0f} %; sigma {h['sigma_xy_median_m']:.2f} m"
            )
    print("\nWater plane per scan (error mean +- std; accepted planes / scans)")
    for preset, row in results.items():
        w = row["water_plane"]
        if not w["n"]:
            print(f"{preset:10s} no accepted planes")
            continue
        print(
            f"{preset:10s} roll {w['roll_deg_mean']:+.2f} +- {w['roll_deg_std']:.2f} deg, pitch "
            f"{w['pitch_deg_mean']:+.2f} +- {w['pitch_deg_std']:.2f} deg, heave {w['heave_m_mean']:+.3f} +- "
            f"{w['heave_m_std']:.3f} m  ({w['n']}/{w['scans']}; paper roll std "
            f"{PAPER.get(preset.split('-')[0], {}).get('roll_std_deg')} deg)"
        )
    for key, title in (("latency", "Elapsed time"), ("cpu", "Process CPU time")):
        print(f"\n{title} per scan [ms] median / p95 / max (KISS-ICP alone = stock KISS-ICP in the same run)")
        for preset, row in results.items():
            lat = row[key]
            print(
                f"{preset:10s} "
                + ", ".join(
                    f"{s} {lat[s]['median_ms']:.1f}/{lat[s]['p95_ms']:.1f}/{lat[s]['max_ms']:.1f}" for s in STAGES
                )
            )
            print(
                f"{'':10s} total / KISS-ICP: {lat['ratio_to_kiss_icp_median']:.2f} (medians), "
                f"{lat['ratio_to_kiss_icp_sum']:.2f} (sums; KISS-ICP {lat['kiss_icp_odometry']['median_ms']:.1f}/"
                f"{lat['kiss_icp_odometry']['p95_ms']:.1f}); real-time factor {lat['real_time_factor']:.2f}; "
                f"{row['scans']} scans, {row['replayed_s']:.0f} s replayed"
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=PRESETS)
    parser.add_argument("--duration", type=float, default=None, help="seconds per preset (default: full length)")
    parser.add_argument(
        "--recordings",
        type=Path,
        default=Path(os.environ.get("TMPDIR", "/tmp")) / "coastal-recordings",
        help="where generated recordings are kept (outside the repository)",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "lidar.json")
    parser.add_argument(
        "--trajectories",
        type=Path,
        default=None,
        help="also write each mode's trajectory as DIR/<preset>_<mode>.tum (for companion eval)",
    )
    parser.add_argument(
        "--imu", action="store_true", help="Coastal-KISS and the water-plane mode get the IMU stream too"
    )
    add_engine_arguments(parser)
    args = parser.parse_args(argv)
    engine = get_engine(args)
    progress = engine.serial and sys.stderr.isatty()
    tasks = [(p, args.recordings, args.duration, args.trajectories, args.imu, progress) for p in args.presets]
    rows, failed = {}, []
    for outcome in run_tasks(_bench_task, tasks, engine, desc="presets", progress=not progress):
        preset = args.presets[outcome.index]
        if outcome.ok:
            rows[preset] = outcome.value
        else:
            failed.append(preset)
            print(f"{preset} failed: {outcome.error}\n{outcome.detail}", file=sys.stderr, flush=True)
    results = {preset: rows[preset] for preset in args.presets if preset in rows}  # in the order asked
    print_tables(results)
    conditions = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "note": "shared 2-core machine, other jobs running; timings are indicative",
        "engine": engine.describe(),
        "config": CoastalKissConfig().model_dump(mode="json"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.is_file():  # presets benchmarked by earlier (or parallel) invocations are kept
        results = {**json.loads(args.out.read_text()).get("results", {}), **results}
    args.out.write_text(json.dumps(stamped({"conditions": conditions, "results": results}), indent=2, default=str))
    print(f"\nwrote {args.out}" + (f"; failed: {' '.join(failed)}" if failed else ""))
    return 1 if failed else 0


def _bench_task(task: tuple) -> dict:
    """bench_preset(*task): one engine task (a module-level function, so Ray can ship it)."""
    return bench_preset(*task)


if __name__ == "__main__":
    sys.exit(main())
