"""`companion eval EST.tum --ref REF.tum`: ATE/RPE table row, results.json and plots."""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from companion.coastline_map import CoastlineMap
from companion.config import InputError, user_file
from companion.eval.metrics import error_over_time, evaluate
from companion.eval.trajectory import Trajectory, read_tum
from companion.tools.map import save_map_figure

MIN_POSES = 10  # associated pose pairs below which an ATE means nothing
MIN_DURATION_S = 1.0  # ... or the time they span
HEADER = f"{'Dataset':<24} {'T_xy':>7} {'T_z':>7} {'R':>6}   (ATE RMSE: T [m], R [deg])"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("est", help="estimated trajectory (TUM, map frame)")
    parser.add_argument("--ref", required=True, help="reference trajectory (TUM, map frame)")
    parser.add_argument("--map", help="coastline GeoTIFF to draw under the trajectories")
    parser.add_argument("--out", default="eval", help="output directory (default ./eval)")
    parser.add_argument("--label", help="row name (default: the estimate's file name)")
    parser.add_argument("--align", action="store_true", help="SE(3)-align the estimate to the reference first")
    parser.add_argument(
        "--max-diff",
        type=float,
        default=0.01,
        help="largest timestamp difference of an associated pose pair [s] (default 0.01)",
    )


def table_row(label: str, result: dict) -> str:
    """A row in the paper's style: T_xy 1 decimal, T_z 2 decimals, R 1 decimal."""
    return f"{label:<24} {result['T_xy_m']:>7.1f} {result['T_z_m']:>7.2f} {result['R_deg']:>6.1f}"


def run(args: argparse.Namespace) -> int:
    label = args.label or pathlib.Path(args.est).stem
    est, ref = read_trajectory(args.est), read_trajectory(args.ref)
    with user_file(args.est, f"against {args.ref}"):
        t_s, err_xy_m = error_over_time(est, ref, max_diff_s=args.max_diff)
        _check_long_enough(t_s, args)
        result = evaluate(est, ref, align=args.align, max_diff_s=args.max_diff)
    cmap = None
    if args.map:
        with user_file(args.map):
            cmap = CoastlineMap.from_geotiff(args.map)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_map_figure(
        out / "trajectories.png",
        cmap,
        {"reference": ref.positions_m, label: est.positions_m},
        title=f"{label}: T_xy {result['T_xy_m']:.1f} m, T_z {result['T_z_m']:.2f} m, "
        f"R {result['R_deg']:.1f} deg (ATE RMSE, n={result['n']})",
    )
    _save_error_plot(out / "error_over_time.png", t_s - ref.t_s[0], err_xy_m, label)
    (out / "results.json").write_text(
        json.dumps(
            {"label": label, "est": str(args.est), "ref": str(args.ref), "map": args.map, **result},
            indent=2,
            allow_nan=False,
        )
    )
    print(HEADER)
    print(table_row(label, result))
    print(f"wrote {out / 'results.json'}, {out / 'trajectories.png'}, {out / 'error_over_time.png'}")
    return 0


def read_trajectory(path) -> Trajectory:
    """A TUM file with at least one pose, else an InputError naming it."""
    with user_file(path):
        traj = read_tum(path)
    if not len(traj):
        raise InputError(f"{path}: no poses (empty, header-only or no valid 't x y z qx qy qz qw' line)")
    return traj


def _check_long_enough(t_s: np.ndarray, args: argparse.Namespace) -> None:
    """Refuse an ATE over too few associated poses (t_s: their times) to mean anything."""
    duration_s = float(t_s[-1] - t_s[0])
    if len(t_s) < MIN_POSES or duration_s < MIN_DURATION_S:
        raise InputError(
            f"{args.est}: only {len(t_s)} poses over {duration_s:.2f} s associate with {args.ref} "
            f"(--max-diff {args.max_diff} s); an ATE needs at least {MIN_POSES} poses over {MIN_DURATION_S} s"
        )


def _save_error_plot(path, t_s: np.ndarray, err_xy_m: np.ndarray, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.5), dpi=120)
    ax.plot(t_s, err_xy_m, lw=1.0, label=label)
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("horizontal error [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
