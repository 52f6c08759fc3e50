"""`companion map build VECTOR --out map.tif ...` and `companion map show MAP --out map.png ...`."""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from companion.coastline_map import MAP_EDGES, CoastlineMap
from companion.config import user_file
from companion.frames import GeodeticOrigin

MAX_SHOWN_PX = 2000  # per axis; larger maps are shown strided


def _floats(text: str, n: tuple[int, ...], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in n:
        raise argparse.ArgumentTypeError(
            f"{what}: expected {' or '.join(map(str, n))} comma-separated numbers, got {text!r}"
        )
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    build = sub.add_parser("build", help="rasterise GeoJSON or shapefile land polygons into a GeoTIFF land mask")
    build.add_argument("vector", help="GeoJSON or shapefile with land Polygon/MultiPolygon features")
    build.add_argument("--out", required=True, help="output GeoTIFF")
    build.add_argument(
        "--origin",
        required=True,
        type=lambda s: _floats(s, (2, 3), "--origin"),
        help="LAT,LON[,ALT] of the local ENU map frame [deg, deg, m]",
    )
    build.add_argument("--resolution", type=float, default=1.0, help="cell size [m] (default 1.0)")
    build.add_argument(
        "--bounds",
        type=lambda s: _floats(s, (4,), "--bounds"),
        help="XMIN,YMIN,XMAX,YMAX region in ENU metres (default: the polygons' extent)",
    )
    build.add_argument("--margin", type=float, default=200.0, help="grow the region by this [m] (default 200)")
    build.add_argument(
        "--edge",
        choices=MAP_EDGES,
        default="waterline",
        help="what the polygons' edge is: waterline (OpenStreetMap, NOAA and national shoreline vectors; "
        "the default) or overhead (polygons traced from aerial imagery, trees over the water as land)",
    )
    show = sub.add_parser("show", help="render a map (and trajectories) to PNG")
    show.add_argument("map", help="GeoTIFF land mask")
    show.add_argument("--out", required=True, help="output PNG")
    show.add_argument(
        "--trajectory",
        action="append",
        default=[],
        metavar="TUM",
        help="TUM trajectory in the map frame to overlay (repeatable)",
    )


def run(args: argparse.Namespace) -> int:
    return _build(args) if args.action == "build" else _show(args)


def _build(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    with user_file(args.vector):
        cmap = CoastlineMap.from_vector(
            args.vector, GeodeticOrigin(*args.origin), args.resolution, args.bounds, args.margin
        )
    cmap.edge = args.edge
    cmap.to_geotiff(args.out)
    rows, cols = cmap.shape
    print(
        f"{args.out}: {cols} x {rows} cells at {cmap.resolution_m} m, edge {cmap.edge}, ENU bounds "
        f"{tuple(round(b, 1) for b in cmap.bounds_enu)}, land {100 * cmap.land.mean():.1f} %, "
        f"{time.perf_counter() - start:.1f} s"
    )
    return 0


def _show(args: argparse.Namespace) -> int:
    from companion.tools.eval import read_trajectory

    with user_file(args.map):
        cmap = CoastlineMap.from_geotiff(args.map)
    trajectories = {pathlib.Path(p).stem: read_trajectory(p).positions_m for p in args.trajectory}
    save_map_figure(args.out, cmap, trajectories, title=pathlib.Path(args.map).name)
    print(args.out)
    return 0


def plot_map(ax, cmap: CoastlineMap | None, trajectories: dict[str, np.ndarray]) -> None:
    """Land (grey) and water (light blue) in ENU metres, with (N, >=2) xy tracks on top."""
    if cmap is not None:
        step = max(1, int(np.ceil(max(cmap.shape) / MAX_SHOWN_PX)))
        xmin, ymin, xmax, ymax = cmap.bounds_enu
        ax.imshow(
            cmap.land[::step, ::step],
            extent=(xmin, xmax, ymin, ymax),
            origin="upper",
            cmap=_land_cmap(),
            vmin=0,
            vmax=1,
            interpolation="nearest",
        )
    for name, xy in trajectories.items():
        ax.plot(xy[:, 0], xy[:, 1], lw=1.2, label=name)
        if len(xy):
            ax.plot(xy[0, 0], xy[0, 1], "o", ms=4, color=ax.lines[-1].get_color())
    if trajectories:
        ax.legend(loc="best", fontsize=8)
        xy = np.concatenate([v[:, :2] for v in trajectories.values() if len(v)] or [np.zeros((1, 2))])
        pad = max(50.0, 0.15 * float(np.ptp(xy, axis=0).max()))
        ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
        ax.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")


def _land_cmap():
    from matplotlib.colors import ListedColormap

    return ListedColormap(["#cfe8f7", "#b5a88f"])  # water, land


def save_map_figure(path, cmap: CoastlineMap | None, trajectories: dict[str, np.ndarray], title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
    plot_map(ax, cmap, trajectories)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
