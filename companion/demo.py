"""`companion demo`: the daemon on a short built-in simulated mission against the emulated autopilot.

Nothing to download or prepare: the simulator renders the preset mission (companion.sim), the daemon
replays it at real time through the configured estimator (Coastal-KISS), and streams ODOMETRY over
loopback UDP to the autopilot emulator (companion.sitl.emulator), whose GPS reads the truth and is
switched off halfway so the EKF source set goes to external navigation. A status line shows the
estimate, its error against the truth and the message rate; at the end come the accuracy table
(companion.eval) and a PNG of the trajectory over the coastline.

`--lidar-dropout` also renders two small cameras (240 x 150 px, 3.75 Hz) and runs the visual
estimator beside Coastal-KISS (the default on a boat with both sensors); the LiDAR goes silent over
part of the mission, the output hands over to the cameras and back, and the table has each
estimator's own error besides the output's.

`--synthetic` runs a synthetic arc mission with a truth stand-in estimator instead: it exercises
everything but the estimator (in seconds, no rendering), and says so.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np

from companion.config import Config
from companion.daemon import Daemon
from companion.inputs import Inputs, replay_inputs, sim_inputs
from companion.frames import GeodeticOrigin, LocalFrame
from companion.sitl.emulator import AutopilotEmulator, AutopilotRules, Truth
from companion.types import LidarScan

log = logging.getLogger("companion.demo")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="kaneohe-short", help="simulator preset (default kaneohe-short)")
    parser.add_argument(
        "--duration",
        type=float,
        default=30.0,
        help="mission length [s] (default 30: about 50 s on 2 cores, the simulator rendering it first, "
        "then the mission at real time; the output holds about 5.5 MB of recording per second)",
    )
    parser.add_argument("--out", type=Path, default=Path("demo-output"), help="where the results go")
    parser.add_argument("--gps-off-at", type=float, default=0.5, help="fraction of the mission when GPS is lost")
    parser.add_argument("--synthetic", action="store_true", help="synthetic mission + truth stand-in estimator")
    parser.add_argument(
        "--lidar-dropout",
        nargs="?",
        const="0.4:0.7",
        type=_window,
        metavar="FROM:TO",
        help="cameras too (the visual estimator behind Coastal-KISS), and the LiDAR silent from FROM to TO, "
        "fractions of the mission (default 0.4:0.7: the primary is back for recover_s before the end)",
    )


def _window(text: str) -> tuple[float, float]:
    """FROM:TO, two fractions of the mission, FROM < TO."""
    try:
        start, end = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected FROM:TO, e.g. 0.6:0.85") from None
    if not 0.0 <= start < end <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0 <= FROM < TO <= 1")
    return start, end


def _inputs(args, config: Config) -> tuple[Inputs, object | None, str]:
    """(inputs, estimator override or None for the configured one, description)."""
    if not args.synthetic:
        out = args.out / "recording"
        inputs = sim_inputs(args.preset, config, out_dir=out, duration_s=args.duration, cameras=False)
        if args.lidar_dropout is None:
            return inputs, None, f"simulated '{args.preset}' with coastal-kiss"
        from companion.sim.camera_model import default_cameras
        from companion.sim.config import load_sim_config
        from companion.sim.recording import add_cameras

        log.info("demo: rendering two cameras (240 x 150 px, 3.75 Hz)")
        add_cameras(
            load_sim_config(args.preset, duration_s=args.duration, cameras=False), out, default_cameras(2, 0.25, 3.75)
        )
        start, end = (f * args.duration for f in args.lidar_dropout)
        inputs = silence_lidar(replay_inputs(out, config), start, end)
        return inputs, None, f"simulated '{args.preset}', coastal-kiss + visual, LiDAR silent {start:.0f}-{end:.0f} s"
    from companion.sitl.synthetic import T_VEHICLE_IMU, Arc, TruthEstimator

    arc = Arc()

    async def measurements():
        for m in arc.measurements(args.duration):
            yield m

    o = config.origin
    inputs = Inputs(
        measurements=measurements,
        paced=True,
        finite=True,
        T_vehicle_imu=T_VEHICLE_IMU,
        truth=arc.T_map_vehicle,
        origin=GeodeticOrigin(o.lat_deg, o.lon_deg, o.alt_m),
    )
    return inputs, TruthEstimator(arc.T_map_vehicle), "synthetic arc with a truth stand-in estimator"


def silence_lidar(inputs: Inputs, start_s: float, end_s: float) -> Inputs:
    """The inputs without LiDAR scans from start_s to end_s after the first measurement."""
    make = inputs.measurements

    async def measurements():
        t0 = None
        async for m in make():
            t0 = m.t_s if t0 is None else t0
            if not (isinstance(m, LidarScan) and start_s <= m.t_s - t0 < end_s):
                yield m

    return dataclasses.replace(inputs, measurements=measurements)


def _gps_truth(daemon_ref: dict, inputs: Inputs, origin: GeodeticOrigin):
    frame = LocalFrame(origin)

    def at(now_s: float) -> Truth | None:
        d = daemon_ref.get("d")
        if d is None or d.clock_offset_s is None:
            return None
        T = inputs.truth(now_s - d.clock_offset_s)
        if T is None:
            return None
        lat, lon, _ = frame.enu_to_geodetic(T[:3, 3])
        heading = math.degrees(math.pi / 2 - math.atan2(T[1, 0], T[0, 0])) % 360.0
        return Truth(float(lat), float(lon), 0.0, heading_deg=heading)

    return at


async def _gps_switch(emu: AutopilotEmulator, daemon: Daemon, at_s: float) -> None:
    while daemon.clock_offset_s is None:
        await asyncio.sleep(0.1)
    await asyncio.sleep(max(0.0, daemon.clock_offset_s + daemon.t_first_s + at_s - time.monotonic()))
    log.info("demo: GPS switched off")
    emu.set_gps(False)


async def run_mission(
    config: Config, inputs: Inputs, estimator, gps_off_s: float, observe=None
) -> tuple[Daemon, AutopilotRules]:
    """The daemon against the emulated autopilot until the data ends; observe(daemon), a coroutine
    function, runs beside it (a bench's sampler) and is cancelled at the end."""
    ref: dict = {}
    origin = inputs.origin
    rules = AutopilotRules(home=origin, truth=_gps_truth(ref, inputs, origin), ekf_init_s=2.0)
    with AutopilotEmulator(rules) as emu:
        config.mavlink.endpoint = emu.endpoint
        config.mavlink.initial_pose.gps_settle_s = 0.0  # the emulator's heading is right from the first fix
        factory = None if estimator is None else (lambda name: estimator)
        daemon = Daemon(config, inputs, estimator_factory=factory, record_output=True)
        ref["d"] = daemon
        side = [asyncio.create_task(_gps_switch(emu, daemon, gps_off_s))]
        side += [asyncio.create_task(observe(daemon))] if observe is not None else []
        await daemon.run()
        for task in side:
            task.cancel()
    return daemon, rules


def _save_figure(path: Path, cmap, ref, est, gps_off_t_s: float, title: str) -> None:
    """The tracks over the coastline (framed on them, GPS loss marked) beside the error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from companion.tools.map import plot_map

    fig, (ax_map, ax_err) = plt.subplots(1, 2, figsize=(14, 6), dpi=110, gridspec_kw={"width_ratios": [1, 1.3]})
    plot_map(ax_map, cmap, {"truth": ref.positions_m, "companion (sent to the autopilot)": est.positions_m})
    off = np.interp(gps_off_t_s, ref.t_s, ref.positions_m[:, 0]), np.interp(gps_off_t_s, ref.t_s, ref.positions_m[:, 1])
    ax_map.plot(*off, "kx", ms=9, mew=2)
    ax_map.annotate("GPS off", off, textcoords="offset points", xytext=(6, 6), fontsize=9)
    t0 = ref.t_s[0]
    err_m = np.linalg.norm(
        est.positions_m[:, :2] - np.column_stack([np.interp(est.t_s, ref.t_s, ref.positions_m[:, k]) for k in (0, 1)]),
        axis=1,
    )
    ax_err.plot(est.t_s - t0, err_m, lw=1.0)
    ax_err.axvline(gps_off_t_s - t0, color="k", ls="--", lw=1.0)
    ax_err.text(gps_off_t_s - t0, ax_err.get_ylim()[1] * 0.95, " GPS off", va="top", fontsize=9)
    ax_err.set_xlabel("mission time [s]")
    ax_err.set_ylabel("horizontal error of the output [m]")
    ax_err.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _report(daemon: Daemon, rules: AutopilotRules, inputs: Inputs, out: Path, label: str, gps_off_s: float) -> int:
    from companion.eval.metrics import evaluate
    from companion.eval.trajectory import Trajectory, write_tum
    from companion.tools.eval import HEADER, table_row

    rows = [(t, T) for t, T, q in daemon.output_log or [] if q > 0]
    if len(rows) < 10 or inputs.truth is None:
        log.error("demo: too few trusted poses were sent (%d); see the log above", len(rows))
        return 1
    est = Trajectory(np.array([t for t, _ in rows]), np.array([T for _, T in rows]))
    truth = [(t, inputs.truth(t)) for t in est.t_s]
    ref = Trajectory(np.array([t for t, T in truth if T is not None]), np.array([T for _, T in truth if T is not None]))
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "companion.tum", est)
    write_tum(out / "truth.tum", ref)
    result = evaluate(est, ref)
    stats = daemon.stats()
    _save_figure(
        out / "trajectory.png",
        inputs.coastline_map,
        ref,
        est,
        (daemon.t_first_s or ref.t_s[0]) + gps_off_s,
        f"{label}: T_xy {result['T_xy_m']:.2f} m ATE RMSE over {result['n']} poses",
    )
    print()
    print(HEADER)
    print(table_row("demo (MAVLink output)", result))
    for name, row in estimator_errors(daemon, inputs).items():
        print(table_row(f"estimator {name}", row))
    if daemon.counters["estimator_handovers"]:
        print(
            f"hand-overs: {daemon.counters['estimator_handovers']}, back to the primary "
            f"{daemon.counters['estimator_taken_back']}; resets {dict(daemon.propagator.resets)}"
        )
    lat, iv = stats["latency_input_to_write"], stats["interval"]
    print(
        f"MAVLink: {rules.counters['rx_ODOMETRY']} ODOMETRY at median interval {iv['median_ms']:.1f} ms "
        f"(p99 {iv['p99_ms']:.1f}), capture->write latency median {lat['median_ms']:.1f} ms / p99 "
        f"{lat['p99_ms']:.1f} ms; autopilot rule violations: {dict(rules.violations) or 'none'}; "
        f"source set now {rules.source_set}; resets accepted {rules.resets_accepted}"
    )
    dropped = {"coastal-kiss": ("scans", "scan_dropped_busy"), "visual": ("frames", "frame_dropped_busy")}
    for name, c in stats["estimator_compute"].items():
        what, counter = dropped.get(name, dropped["coastal-kiss"])
        if c["n"]:
            print(
                f"estimator {name}: {c['n']} calls, compute median {c['median_ms']:.0f} ms / p99 {c['p99_ms']:.0f} ms, "
                f"{daemon.counters[counter]} {what} dropped while it was busy"
            )
    print(f"wrote {out / 'trajectory.png'}, {out / 'companion.tum'}, {out / 'truth.tum'}")
    return 0


def estimator_errors(daemon: Daemon, inputs: Inputs) -> dict[str, dict]:
    """Each estimator's own trusted estimates (active or not) against the truth: evaluate()'s row."""
    from companion.eval.metrics import evaluate
    from companion.eval.trajectory import Trajectory

    rows: dict[str, dict] = {}
    records, truth = daemon.estimate_log or [], inputs.truth
    if truth is None:
        return rows
    for name in sorted({n for n, *_ in records}):
        poses = [(t, T, T_true) for n, t, T, q in records if n == name and q > 0 and (T_true := truth(t)) is not None]
        if len(poses) >= 10:
            t_s = np.array([t for t, _, _ in poses])
            est, ref = (Trajectory(t_s, np.array([p[k] for p in poses])) for k in (1, 2))
            rows[name] = evaluate(est, ref)
    return rows


def run(args: argparse.Namespace) -> int:
    config = Config()
    config.daemon.status_interval_s = 2.0
    inputs, estimator, label = _inputs(args, config)
    log.info("demo: %s, %.0f s, GPS off at %.0f s", label, args.duration, args.gps_off_at * args.duration)
    daemon, rules = asyncio.run(run_mission(config, inputs, estimator, args.gps_off_at * args.duration))
    return _report(daemon, rules, inputs, args.out, label, args.gps_off_at * args.duration)
