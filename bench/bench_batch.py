"""The batch engine on a LiDAR matrix: the same cells serially in this process and on a local Ray.

    PYTHONPATH=. python bench/bench_batch.py [--presets makalii kaneohe anahulu] [--duration 300]
        [--workers 2] [--recordings DIR] [--out bench/results/batch.json]

The cells are a batch spec's (companion.batch.spec): each preset's recording (made as bench_lidar.py
makes it) x ESTIMATORS, each one replay + eval (companion.batch.cell.run_cell) as a task of
companion.batch.engine.run_tasks: first serially, then on a local Ray of --workers CPUs, one CPU a
cell. Per run: wall seconds; CPU seconds of this process and, for Ray, of every process it started
(GCS, raylet, workers, measured before Ray shuts down); the CPU inside the cells; and whether every
cell's metrics are the same in both runs. Prints a table, writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import psutil  # comes with ouster-sdk
from bench_lidar import PRESETS, ensure_recording  # bench/bench_lidar.py
from provenance import stamped  # bench/provenance.py

from companion.batch.cell import EVAL_FILE, run_cell
from companion.batch.engine import Engine, run_tasks
from companion.batch.spec import PREFIX, Cell, expand, parse_spec

ROOT = Path(__file__).resolve().parents[1]
# bench_lidar.py's estimators, each its own cell: stock KISS-ICP has its own constant-velocity prediction
ESTIMATORS = [
    "coastal-kiss",
    "water-plane",
    {"name": "kiss-icp", "mode": "kiss-icp", "set": {PREFIX + "odometry.prediction_window": 1}},
]
COST_KEYS = ("cell_wall_s", "cell_cpu_s", "replay_wall_s")


def cpu_s(process: psutil.Process) -> float:
    times = process.cpu_times()
    return times.user + times.system


def cell_metrics(cell: Cell) -> dict:
    """run_cell's eval.json, as one engine task."""
    return json.loads(run_cell(cell)[EVAL_FILE])


def run_matrix(cells: list[Cell], engine: Engine) -> dict:
    """Wall and CPU seconds of all cells on the engine, and each cell's metrics."""
    import ray

    me = psutil.Process()
    wall0, cpu0 = time.perf_counter(), cpu_s(me)
    if not engine.serial:  # started here, so its processes can be measured before it shuts down
        ray.init(num_cpus=engine.workers, include_dashboard=False, logging_level="WARNING")
    metrics = {}
    for outcome in run_tasks(cell_metrics, cells, engine, desc=engine.describe()):
        if outcome.ok:
            metrics[cells[outcome.index].id] = outcome.value
        else:
            print(f"{cells[outcome.index].id} failed: {outcome.error}", file=sys.stderr, flush=True)
    started = sum(cpu_s(p) for p in me.children(recursive=True))  # Ray's processes; none when serial
    if not engine.serial:
        ray.shutdown()
    wall_s, driver_cpu_s = time.perf_counter() - wall0, cpu_s(me) - cpu0
    inside = sum(m["cell_cpu_s"] for m in metrics.values())
    return {
        "engine": engine.describe(),
        "cells_ok": len(metrics),
        "wall_s": wall_s,
        "cpu_s": driver_cpu_s + started,
        "driver_cpu_s": driver_cpu_s,
        "cells_cpu_s": inside,
        "metrics": metrics,
    }


def print_table(runs: dict, cells: int) -> None:
    print(f"\n{cells} cells      | wall [s] | CPU [s] | of it in the cells [s] | cells ok")
    for name, run in runs.items():
        print(
            f"{name:16s} | {run['wall_s']:8.1f} | {run['cpu_s']:7.1f} | {run['cells_cpu_s']:22.1f} | {run['cells_ok']}"
        )


def results(metrics: dict) -> dict:
    """Each cell's metrics without its costs: what must be the same on every engine."""
    return {cell: {k: v for k, v in m.items() if k not in COST_KEYS} for cell, m in metrics.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=PRESETS)
    parser.add_argument("--duration", type=float, default=300.0, help="seconds replayed per recording")
    parser.add_argument("--workers", type=int, default=2, help="CPUs of the local Ray")
    parser.add_argument(
        "--recordings", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "coastal-recordings"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "batch.json")
    args = parser.parse_args(argv)
    load = round(os.getloadavg()[0], 2)
    recordings = [str(ensure_recording(p, args.recordings, args.duration)) for p in args.presets]
    spec = parse_spec({"recordings": recordings, "estimators": ESTIMATORS, "duration_s": args.duration}, "bench")
    cells = expand(spec, ROOT, "bench")
    runs = {"serial": run_matrix(cells, Engine(serial=True))}
    runs[f"Ray, {args.workers} workers"] = run_matrix(cells, Engine(workers=args.workers))
    print_table(runs, len(cells))
    serial, ray_run = runs.values()
    same = results(serial["metrics"]) == results(ray_run["metrics"])
    print(f"same per-cell results: {same}; speed-up {serial['wall_s'] / ray_run['wall_s']:.2f}")
    result = {
        "conditions": {
            "machine": platform.platform(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_1min_at_start": load,
            "note": "a shared 2-core machine (see the 1-min load at start); timings are indicative",
        },
        "presets": args.presets,
        "duration_s": args.duration,
        "estimators": [e if isinstance(e, str) else e["name"] for e in ESTIMATORS],
        "cells": len(cells),
        "same_results": same,
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stamped(result), indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
