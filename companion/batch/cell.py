"""One batch cell: replay a recording with one estimator config, score it against the recording's truth.

`run_cell` runs where the engine puts it (this process, a local Ray worker, a cluster node) and reads
only the recording; it returns the cell's files as text, and the driver writes them under
OUT/cells/<id>/ (`write_cell`), so only the recordings need to be shared with a cluster, not OUT.
Files: est.tum, est.timing.csv, est.summary.json (companion replay's), cell.json (what ran) and
eval.json (ATE/RPE, wall and CPU seconds), written last: a cell with eval.json is done. A cell that
fails writes error.txt instead (the error, then the traceback) and no eval.json.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

from companion.batch.spec import Cell
from companion.config import InputError

EVAL_FILE, ERROR_FILE, CELL_FILE = "eval.json", "error.txt", "cell.json"
REPLAY_FILES = ("est.tum", "est.timing.csv", "est.summary.json")


def run_cell(cell: Cell) -> dict[str, str]:
    """Replay + eval of one cell: its files (name -> text), eval.json with the cell's wall and CPU
    seconds. A recording it cannot use raises InputError (the engine makes it the cell's error)."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    files, metrics = _replay_and_eval(cell)
    metrics.update(cell_wall_s=time.perf_counter() - wall0, cell_cpu_s=time.process_time() - cpu0)
    finite = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in metrics.items()}
    files[EVAL_FILE] = json.dumps(finite, indent=2, allow_nan=False)
    return files


def _replay_and_eval(cell: Cell) -> tuple[dict[str, str], dict]:
    from companion.eval.metrics import evaluate
    from companion.replay import replay, write_outputs

    result = replay(cell.recording, cell.config, cell.duration_s, progress=False, imu=cell.imu)
    if not result.estimates:
        raise InputError(f"{cell.recording}: no pose estimates (no usable LiDAR scans)")
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(result, Path(tmp) / REPLAY_FILES[0])
        files = {name: (Path(tmp) / name).read_text() for name in REPLAY_FILES}
    metrics = evaluate(result.trajectory, result.truth, align=False)
    metrics.update(scans=len(result.timing_rows), replay_wall_s=result.wall_s, span_s=result.span_s)
    return files, metrics


def cell_dir(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.id


def is_done(out: Path, cell: Cell) -> bool:
    return (cell_dir(out, cell) / EVAL_FILE).is_file()


def write_cell(out: Path, cell: Cell, files: dict[str, str]) -> None:
    """The cell's files under OUT/cells/<id>/, stale ones of an earlier run removed, eval.json last."""
    folder = cell_dir(out, cell)
    folder.mkdir(parents=True, exist_ok=True)
    for name in (*REPLAY_FILES, ERROR_FILE, EVAL_FILE):
        (folder / name).unlink(missing_ok=True)
    (folder / CELL_FILE).write_text(json.dumps(cell.describe(), indent=2))
    for name, text in sorted(files.items(), key=lambda item: item[0] == EVAL_FILE):
        (folder / name).write_text(text)


def read_eval(out: Path, cell: Cell) -> dict:
    return json.loads((cell_dir(out, cell) / EVAL_FILE).read_text())
