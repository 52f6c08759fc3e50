"""`companion eval EST.tum --ref REF.tum`: ATE/RPE table row, results.json and plots."""
from __future__ import annotations

import argparse
import json
import logging
import pathlib

import numpy as np

from companion.coastline_map import CoastlineMap
from companion.eval.metrics import error_over_time, evaluate
from companion.eval.trajectory import read_tum
from companion.tools.map import save_map_figure

log = logging.getLogger(__name__)
HEADER = f"{'Dataset':<24} {'T_xy':>7} {'T_z':>7} {'R':>6}   (ATE RMSE: T [m], R [deg])"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("est", help="estimated trajectory (TUM, map frame)")
    parser.add_argument("--ref", required=True, help="reference trajectory (TUM, map frame)")
    parser.add_argument("--map", help="coastline GeoTIFF to draw under the trajectories")
    parser.add_argument("--out", default="eval", help="output directory (default ./eval)")
    parser.add_argument("--label", help="row name (default: the estimate's file name)")
    parser.add_argument("--align", action="store_true", help="SE(3)-align the estimate to the reference first")
    parser.add_argument("--max-diff", type=float, default=0.01,
                        help="largest timestamp difference of an associated pose pair [s] (default 0.01)")


def table_row(label: str, result: dict) -> str:
    """A row in the paper's style: T_xy 1 decimal, T_z 2 decimals, R 1 decimal."""
    return f"{label:<24} {result['T_xy_m']:>7.1f} {result['T_z_m']:>7.2f} {result['R_deg']:>6.1f}"


def run(args: argparse.Namespace) -> int:
    label = args.label or pathlib.Path(args.est).stem
    try:
        est, ref = read_tum(args.est), read_tum(args.ref)
        result = evaluate(est, ref, align=args.align, max_diff_s=args.max_diff)
        t_s, err_xy_m = error_over_time(est, ref, max_diff_s=args.max_diff)
        cmap = CoastlineMap.from_geotiff(args.map) if args.map else None
    except (OSError, ValueError) as exc:
        log.error("eval failed: %s", exc)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_map_figure(out / "trajectories.png", cmap,
                    {"reference": ref.positions_m, label: est.positions_m},
                    title=f"{label}: T_xy {result['T_xy_m']:.1f} m, T_z {result['T_z_m']:.2f} m, "
                          f"R {result['R_deg']:.1f} deg (ATE RMSE, n={result['n']})")
    _save_error_plot(out / "error_over_time.png", t_s - ref.t_s[0], err_xy_m, label)
    (out / "results.json").write_text(json.dumps(
        {"label": label, "est": str(args.est), "ref": str(args.ref), "map": args.map, **result}, indent=2))
    print(HEADER)
    print(table_row(label, result))
    return 0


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
