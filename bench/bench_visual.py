"""Visual estimator benchmark (#21): the paper's visual table on simulated recordings.

  PYTHONPATH=. python bench/bench_visual.py [--presets P ...] [--duration S] [--fps HZ] [--scale K]
      [--modes M ...] [--work DIR]

Per preset: a recording (IMU, truth, map, three cameras at K x 960 x 600 and HZ frames per second with
ground-truth labels, no LiDAR) is rendered into --work (reused when already there); the CPU segmenter
labels every frame once (its cost per frame is the segmentation stage); then every mode replays the
same recording twice, with the ground-truth labels and with the segmenter's. Prints a table per preset
and writes bench/results/visual.json: ATE T_xy [m] and R [deg] against the truth, the RMS error of
each third of the run, the back end's cost (everything after segmentation) and its real-time factor.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import yaml
from provenance import stamped  # bench/provenance.py

from companion.config import VISUAL_MODES, Config
from companion.eval.metrics import evaluate
from companion.eval.trajectory import Trajectory
from companion.replay import interpolate_pose
from companion.replay_visual import replay_visual
from companion.sim.camera_model import default_cameras
from companion.sim.config import load_sim_config
from companion.sim.recording import add_cameras, write_recording
from companion.vision.segment.factory import get_segmenter
from drivers.recording import META_FILE, open_recording

RESULTS = Path(__file__).with_name("results") / "visual.json"
PRESETS = ("makalii-short", "kaneohe-short", "anahulu-short")
FPS, SCALE = 1.0, 0.5  # the cameras rendered: frames per second, and of the 960 x 600 lens


def make_recording(preset: str, duration_s: float, fps: float, scale: float, out: Path) -> Path:
    if (out / META_FILE).is_file() and open_recording(out).meta.streams.cameras:
        return out
    config = load_sim_config(preset, duration_s=duration_s, cameras=False)
    config = config.model_copy(update={"lidar": config.lidar.model_copy(update={"enabled": False})})
    write_recording(config, out)
    add_cameras(config, out, default_cameras(3, scale=scale, fps=fps))
    return out


def segmented_copy(rec_dir: Path, config: Config) -> tuple[Path, float]:
    """A view of the recording (links to its files) whose label images are the CPU segmenter's on
    every video frame; returns it and the segmenter's mean CPU ms per frame."""
    out = rec_dir.with_name(rec_dir.name + "_segmented")
    done = out / "segment_cpu_ms.txt"  # written last: a finished copy is reused
    if done.is_file():
        return out, float(done.read_text())
    out.mkdir(exist_ok=True)
    rec = open_recording(rec_dir)
    for path in rec_dir.iterdir():
        if path.name != META_FILE and not (out / path.name).exists():
            (out / path.name).symlink_to(path.resolve())
    meta = yaml.safe_load((rec_dir / META_FILE).read_text())
    segmenter, cpu_s, frames = get_segmenter(config.vision.segmenter), 0.0, 0
    for cam in meta["streams"]["cameras"]:
        labels_dir = out / f"{cam['name']}_segmented"
        labels_dir.mkdir(exist_ok=True)
        segmenter.reset()
        for frame in rec.camera_frames(cam["name"]):
            c0 = time.process_time()
            labels = segmenter.segment(frame.image_bgr)
            cpu_s, frames = cpu_s + time.process_time() - c0, frames + 1
            cv2.imwrite(str(labels_dir / f"{frame.frame_index:06d}.png"), labels)
        cam["labels_dir"] = labels_dir.name
    (out / META_FILE).write_text(yaml.safe_dump(meta, sort_keys=False))
    done.write_text(f"{1e3 * cpu_s / max(frames, 1)}")
    return out, float(done.read_text())


def run_mode(rec_dir: Path, config: Config, mode: str) -> dict:
    result = replay_visual(rec_dir, config, mode, labels=True, progress=False)
    est = result.trajectory
    truth = Trajectory(est.t_s, np.array([interpolate_pose(result.truth, t) for t in est.t_s]))
    m = evaluate(est, truth)
    err = np.linalg.norm(est.T[:, :2, 3] - truth.T[:, :2, 3], axis=1)
    thirds = [float(np.sqrt(np.mean(e**2))) for e in np.array_split(err, 3)]
    rows = result.timing_rows
    back_cpu_s = sum(r["front_end_cpu_ms"] + r["back_end_cpu_ms"] for r in rows) / 1e3
    return {
        "T_xy_m": m["T_xy_m"],
        "R_deg": m["R_deg"],
        "final_xy_m": float(err[-1]),
        "thirds_rms_xy_m": thirds,
        "last_over_first_third": thirds[2] / max(thirds[0], 1e-9),
        "span_s": result.span_s,
        "back_end_cpu_s": back_cpu_s,
        "back_end_real_time_factor": result.span_s / max(back_cpu_s, 1e-9),
        "front_end_cpu_ms_per_frame": float(np.mean([r["front_end_cpu_ms"] for r in rows])),
        "back_end_cpu_ms_per_keyframe": sum(r["back_end_cpu_ms"] for r in rows) / len(est),
        "registrations": result.stats.get("registrations", 0),
        "registration_z": registration_z(result),
        "wall_s": result.wall_s,
    }


def registration_z(result) -> dict | None:
    """Each accepted registration's error across the shore (its covariance's minor axis) against the
    truth, in metres and in its claimed sigmas."""
    errors_m, z = [], []
    for t_s, xy, cov in result.stats["registrations_log"]:
        eigval, eigvec = np.linalg.eigh(np.asarray(cov))
        across_m = (np.asarray(xy) - interpolate_pose(result.truth, t_s)[:2, 3]) @ eigvec[:, 0]
        errors_m.append(float(across_m))
        z.append(float(across_m / np.sqrt(eigval[0])))
    if not z:
        return None
    return {
        "n": len(z),
        "rms_z": float(np.sqrt(np.mean(np.square(z)))),
        "within_2_sigma": float(np.mean(np.abs(z) < 2.0)),
        "rms_across_m": float(np.sqrt(np.mean(np.square(errors_m)))),
        "median_claimed_sigma_m": float(np.median(np.abs(np.array(errors_m) / np.array(z)))),
    }


def table(preset: str, runs: dict) -> str:
    lines = [
        f"{preset}",
        f"{'labels':10} {'mode':13} {'T_xy m':>7} {'R deg':>6} {'final m':>8} {'thirds m':>18} {'cpu s':>7} "
        f"{'x RT':>6} {'z rms':>6}",
    ]
    for labels, by_mode in runs.items():
        for mode, r in by_mode.items():
            thirds = "/".join(f"{v:.1f}" for v in r["thirds_rms_xy_m"])
            lines.append(
                f"{labels:10} {mode:13} {r['T_xy_m']:7.2f} {r['R_deg']:6.2f} {r['final_xy_m']:8.2f} {thirds:>18} "
                f"{r['back_end_cpu_s']:7.1f} {r['back_end_real_time_factor']:6.1f} "
                f"{(r.get('registration_z') or {}).get('rms_z', float('nan')):6.2f}"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of each preset")
    parser.add_argument("--fps", type=float, default=FPS, help="camera frames per second rendered")
    parser.add_argument("--scale", type=float, default=SCALE, help="of the 960 x 600 camera")
    parser.add_argument("--modes", nargs="+", default=list(VISUAL_MODES), choices=VISUAL_MODES)
    parser.add_argument("--labels", nargs="+", default=["truth", "segmenter"], choices=("truth", "segmenter"))
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_visual"))
    args = parser.parse_args()
    config = Config()
    presets = {}  # a run adds its modes to an earlier JSON of the same setup
    setup = {"duration_s": args.duration, "fps": args.fps, "camera_scale": args.scale, "cameras": 3}
    if RESULTS.is_file() and json.loads(RESULTS.read_text()).get("setup") == setup:
        presets = json.loads(RESULTS.read_text())["presets"]
    for preset in args.presets:
        t0 = time.perf_counter()
        rec = make_recording(preset, args.duration, args.fps, args.scale, args.work / f"{preset}_{args.duration:g}s")
        render_s = time.perf_counter() - t0
        entry = presets.setdefault(preset, {"render_s": render_s, "runs": {}})
        sources = {"truth": rec}
        if "segmenter" in args.labels:
            sources["segmenter"], entry["segment_cpu_ms_per_frame"] = segmented_copy(rec, config)
        for labels in args.labels:
            entry["runs"].setdefault(labels, {}).update({m: run_mode(sources[labels], config, m) for m in args.modes})
        print(table(preset, entry["runs"]), flush=True)
        RESULTS.write_text(json.dumps(stamped({"setup": setup, "presets": presets}), indent=1))
    print(f"-> {RESULTS}")


if __name__ == "__main__":
    main()
