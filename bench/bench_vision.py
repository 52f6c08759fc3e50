"""Vision front-end benchmark: the paper's segmentation table and the geometry accuracy.

  PYTHONPATH=. python bench/bench_vision.py [--sim DIR ...] [--backend cpu|grounded-sam2] [--config C]
      [--sim-frames N --sim-start-s T --sim-span-s S --sim-presets P ... --sim-supersample-rows K]

The default simulator instants (4 per preset, 5 s + k * 15 s) are the tuning set; a held-out set of
other instants: --sim-frames 7 --sim-start-s 12.5 --sim-span-s 70 (12.5 s + k * 10 s, none of them
a tuning instant).

Sections (printed as tables, all written to bench/results/vision.json):
- maritime: the real ViCoS photographs (../shared/data/maritime): horizon row / roll error
  against the boat's IMU horizon, failures, FPS at their 512x384;
- sim: frames rendered here by the simulator (companion.sim, when installed) for the three presets,
  and every folder given with --sim (images/ + labels/): mIoU, water/sky/land IoU, shoreline p95,
  failure rate, FPS; on the rendered frames also the horizon roll/pitch error against the true camera
  attitude and the shoreline range error against the true waterline range, binned by range;
- fps_960x600: the CPU backend at 960x600 on ONE core (OpenCV and BLAS limited to one thread),
  cold (state reset every frame) and warm (a frame sequence), by wall clock and by the process's
  CPU time (the fair one-core number on a shared machine);
- horizon_attitude: roll/pitch error of segmentation -> boundary -> RANSAC horizon on rendered
  scenes of known attitude (synthetic.render_scene, radtan camera);
- shoreline_range: range error of the reconstructed coastline against a wall at known distance,
  with the predicted 1-sigma, as a function of range.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import time
from provenance import write_stamped  # bench/provenance.py
from pathlib import Path

import cv2
import numpy as np

from companion.config import load_config
from companion.frames import T_from_xyz_rpy
from companion.vision.boundary import COASTLINE, extract_boundary
from companion.vision.camera_model import T_vehicle_optical_from_body, pinhole_camera
from companion.vision.eval_seg import evaluate_dir, format_table
from companion.vision.horizon import HorizonEstimator
from companion.vision.segment import get_segmenter
from companion.vision.shoreline import ShorelineProjector
from companion.vision.synthetic import render_scene

ROOT = Path(__file__).resolve().parents[1]
MARITIME = ROOT.parent / "shared" / "data" / "maritime"
CAMERA = pinhole_camera(960, 600, 620.0, dist=(-0.12, 0.03, 0.0005, -0.0003))


def bench_fps(vision, frames: int = 30) -> dict:
    """CPU segmenter frame rate at 960x600 on one core, cold and warm."""
    cv2.setNumThreads(1)
    images = [cv2.resize(cv2.imread(str(p)), (960, 600)) for p in sorted((MARITIME / "images").glob("*.jpg"))]
    images += [render_scene(CAMERA, 0.02, 0.01, 2.0, wall_x_m=150.0)[0]]
    seg = get_segmenter(vision.segmenter.model_copy(update={"backend": "cpu"}))
    out = {}
    for mode in ("cold", "warm"):
        seg.reset()
        seg.segment(images[0])
        start, start_cpu = time.perf_counter(), time.process_time()
        for i in range(frames):
            if mode == "cold":
                seg.reset()
            seg.segment(images[i % len(images)])
        out[f"{mode}_fps_wall"] = frames / (time.perf_counter() - start)
        out[f"{mode}_fps_cpu_time"] = frames / (time.process_time() - start_cpu)  # immune to other load
    return out


def bench_horizon(vision, n: int = 16, seed: int = 7) -> dict:
    rng = np.random.default_rng(seed)
    seg = get_segmenter(vision.segmenter)
    errors, rejected = [], 0
    for i in range(n):
        roll, pitch, height = np.radians(rng.uniform(-10, 10)), np.radians(rng.uniform(-5, 5)), rng.uniform(1.0, 4.0)
        image, _ = render_scene(CAMERA, roll, pitch, height, seed=i)
        seg.reset()
        est = HorizonEstimator(vision.horizon, CAMERA, height).estimate(extract_boundary(seg.segment(image)))
        if not est.valid:
            rejected += 1
            continue
        errors.append([est.roll_rad - roll, est.pitch_rad - pitch, *np.sqrt(np.diag(est.cov_rp_rad2))])
    e = np.degrees(np.array(errors))
    return {
        "frames": n,
        "rejected": rejected,
        "roll_err_std_deg": float(e[:, 0].std()),
        "pitch_err_std_deg": float(e[:, 1].std()),
        "roll_err_max_deg": float(np.abs(e[:, 0]).max()),
        "pitch_err_max_deg": float(np.abs(e[:, 1]).max()),
        "roll_sigma_mean_deg": float(e[:, 2].mean()),
        "pitch_sigma_mean_deg": float(e[:, 3].mean()),
    }


def bench_shoreline(vision, ranges_m=(15.0, 30.0, 60.0, 120.0, 240.0), height_m: float = 2.0) -> list[dict]:
    seg = get_segmenter(vision.segmenter)
    projector = ShorelineProjector(
        vision.shoreline, CAMERA, T_vehicle_optical_from_body(T_from_xyz_rpy(0, 0, height_m, 0, 0, 0))
    )
    rows = []
    for i, wall_x in enumerate(ranges_m):
        image, _ = render_scene(CAMERA, 0.0, np.radians(1.0), height_m, wall_x_m=wall_x, seed=i)
        seg.reset()
        coast = extract_boundary(seg.segment(image)).select(COASTLINE)
        pts = projector.project(coast.uv, 0.0, np.radians(1.0))
        err = pts.p_level_m[:, 0] - wall_x
        rows.append(
            {
                "range_m": wall_x,
                "points": len(pts),
                "median_err_m": float(np.median(err)) if len(err) else None,
                "p95_abs_err_m": float(np.percentile(np.abs(err), 95)) if len(err) else None,
                "predicted_sigma_m": float(np.median(pts.range_sigma_m)) if len(err) else None,
            }
        )
    return rows


SIM_PRESETS = ("makalii-short", "kaneohe-short", "anahulu-short")
RANGE_BINS_M = (0.0, 25.0, 50.0, 100.0, 200.0, 400.0, np.inf)


def render_sim(
    out: Path, preset: str, frames: int, start_s: float = 5.0, span_s: float = 60.0, supersample_rows: int = 1
) -> list[dict]:
    """Render `frames` instants (all cameras) of a preset, start_s + k * span_s / frames after the
    mission start (span clipped to end 5 s before the mission does), into out/images|labels; returns
    per image the truth needed for attitude and range: camera model, T_map_optical, hit range image."""
    from companion.sim.camera import CameraRig
    from companion.sim.camera_model import default_cameras, get_render_style
    from companion.sim.config import load_sim_config
    from companion.sim.mission import build_mission
    from drivers.camera import CameraModel

    config = load_sim_config(preset)
    mission = build_mission(config)
    style = get_render_style(config.preset, supersample_rows=supersample_rows)
    rig = CameraRig(mission.world, default_cameras(3), style, seed=config.seed)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(exist_ok=True)
    truth = []
    span_s = min(span_s, config.duration_s - 5.0 - start_s)
    for k in range(frames):
        t_s = config.t0_s + start_s + k * span_s / frames
        T_map_vehicle = mission.vessel.pose_at(t_s)
        for i, frame in enumerate(rig.render(t_s, T_map_vehicle)):
            name = f"{k:03d}_cam{i}"
            cv2.imwrite(str(out / "images" / f"{name}.png"), frame.image_bgr)
            cv2.imwrite(str(out / "labels" / f"{name}.png"), frame.labels)
            lens = rig.cameras[i].spec.model
            camera = CameraModel(
                name=name, K=lens.K(), dist=np.asarray(lens.distortion_coeffs, float), size=(lens.width, lens.height)
            )
            truth.append(
                {
                    "name": name,
                    "camera": camera,
                    "T_map_optical": T_map_vehicle @ rig.cameras[i].T_vehicle_cam,
                    "range_m": frame.range_m,
                    "labels": frame.labels,
                }
            )
    return truth


def sim_geometry(vision, folder: Path, truth: list[dict]) -> dict:
    """Horizon attitude error (frames with a water-sky horizon) and shoreline range error by range,
    both with the true camera attitude and height (the range error isolates segmentation+geometry)."""
    from companion.frames import rpy_from_rot
    from companion.vision.camera_model import R_FLU_OPTICAL

    seg = get_segmenter(vision.segmenter)
    attitude_err, rejected, range_rows = [], 0, []
    for item in truth:
        image = cv2.imread(str(folder / "images" / f"{item['name']}.png"))
        seg.reset()
        boundary = extract_boundary(seg.segment(image))
        T = item["T_map_optical"]
        height_m = float(T[2, 3])
        roll, pitch, _ = rpy_from_rot(T[:3, :3] @ R_FLU_OPTICAL.T)
        est = HorizonEstimator(vision.horizon, item["camera"], height_m).estimate(boundary)
        if (extract_boundary(item["labels"]).kind == 1).sum() > 0.4 * image.shape[1]:
            if est.valid:
                attitude_err.append([est.roll_rad - roll, est.pitch_rad - pitch])
            else:
                rejected += 1
        coast = boundary.select(COASTLINE)
        projector = ShorelineProjector(
            vision.shoreline, item["camera"], T_vehicle_optical_from_body(np.eye(4)), height_m
        )
        pts = projector.project(coast.uv, roll, pitch)
        gt = extract_boundary(item["labels"]).select(COASTLINE)
        gt_rows = gt.rows_by_column()
        for (u, _), d in zip(pts.uv.astype(int), pts.range_m):
            if np.isfinite(gt_rows[u]):
                r_true = item["range_m"][int(gt_rows[u] + 0.5), u]
                if np.isfinite(r_true) and r_true > height_m:
                    range_rows.append((np.sqrt(r_true**2 - height_m**2), d))
    out = {"horizon_frames": len(attitude_err) + rejected, "horizon_rejected": rejected}
    if attitude_err:
        e = np.degrees(np.array(attitude_err))
        out.update(
            {
                "roll_err_std_deg": float(e[:, 0].std()),
                "pitch_err_std_deg": float(e[:, 1].std()),
                "roll_err_mean_deg": float(e[:, 0].mean()),
                "pitch_err_mean_deg": float(e[:, 1].mean()),
            }
        )
    rows = np.array(range_rows).reshape(-1, 2)
    out["shoreline_range"] = []
    for lo, hi in zip(RANGE_BINS_M[:-1], RANGE_BINS_M[1:]):
        sel = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        if sel.any():
            err = rows[sel, 1] - rows[sel, 0]
            out["shoreline_range"].append(
                {
                    "range_m": f"{lo:.0f}-{hi:.0f}",
                    "points": int(sel.sum()),
                    "median_err_m": float(np.median(err)),
                    "p90_abs_err_m": float(np.percentile(np.abs(err), 90)),
                }
            )
    return out


def bench_sim(
    vision, seg, frames: int, presets=SIM_PRESETS, start_s: float = 5.0, span_s: float = 60.0, supersample_rows: int = 1
) -> dict:
    import tempfile

    try:
        import companion.sim.camera
        import companion.sim.mission  # noqa: F401
    except ImportError as exc:
        print(f"simulator frames: skipped, the simulator is not available ({exc})")
        return {"skipped": str(exc)}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for preset in presets:
            folder = Path(tmp) / preset
            truth = render_sim(folder, preset, frames, start_s, span_s, supersample_rows)
            summary, _ = evaluate_dir(folder, seg, vision.horizon)
            results[preset] = {"summary": summary, **sim_geometry(vision, folder, truth)}
            print(format_table(f"simulator {preset} ({frames} instants x 3 cameras from {start_s:g} s)", summary))
            geo = {k: v for k, v in results[preset].items() if k not in ("summary", "shoreline_range")}
            print("  horizon attitude:", {k: round(v, 3) if isinstance(v, float) else v for k, v in geo.items()})
            for row in results[preset]["shoreline_range"]:
                print("  shoreline range", row)
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim", type=Path, nargs="*", default=[], help="labelled frame folders (images/, labels/)")
    parser.add_argument("--backend", choices=["cpu", "grounded-sam2"], default=None)
    parser.add_argument("--config", type=Path)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "vision.json")
    parser.add_argument("--sim-frames", type=int, default=4, help="rendered instants per preset (0: none)")
    parser.add_argument("--sim-start-s", type=float, default=5.0, help="first rendered instant after the mission start")
    parser.add_argument("--sim-span-s", type=float, default=60.0, help="rendered instants spread over this span")
    parser.add_argument("--sim-presets", nargs="+", default=list(SIM_PRESETS), help="simulator presets to render")
    parser.add_argument(
        "--sim-supersample-rows",
        type=int,
        default=1,
        choices=(1, 3, 5, 7, 9),
        help="rays per pixel of the rendered frames (RenderStyle.supersample_rows)",
    )
    args = parser.parse_args()
    vision = load_config(args.config).vision
    if args.backend:
        vision.segmenter.backend = args.backend
    results: dict = {"backend": vision.segmenter.backend, "machine_load_1min": os.getloadavg()[0]}
    seg = get_segmenter(vision.segmenter)
    if MARITIME.is_dir():
        summary, per_image = evaluate_dir(MARITIME, seg, vision.horizon)
        results["maritime"] = {"summary": summary, "images": per_image}
        print(format_table("real photographs (ViCoS, IMU horizon)", summary))
        for name, row in per_image.items():
            print(f"  {name}: {row}")
    if args.sim_frames > 0:
        results["sim_rendered"] = bench_sim(
            vision, seg, args.sim_frames, args.sim_presets, args.sim_start_s, args.sim_span_s, args.sim_supersample_rows
        )
    for folder in args.sim:
        summary, _ = evaluate_dir(folder, seg, vision.horizon, sequence=True)
        results.setdefault("sim", {})[folder.name] = summary
        print(format_table(f"simulator frames {folder}", summary))
    results["fps_960x600_one_core"] = bench_fps(vision)
    print("CPU 960x600 one core:", {k: round(v, 1) for k, v in results["fps_960x600_one_core"].items()})
    results["horizon_attitude"] = bench_horizon(vision)
    print("horizon attitude (rendered):", {k: round(v, 3) for k, v in results["horizon_attitude"].items()})
    results["shoreline_range"] = bench_shoreline(vision)
    print("shoreline range vs distance (rendered wall, h = 2 m):")
    for row in results["shoreline_range"]:
        print("  " + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    write_stamped(args.out, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
