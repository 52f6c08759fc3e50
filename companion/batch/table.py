"""The gathered table of a batch: one row per cell (its recording, estimator, swept parameters, status
and eval metrics) as OUT/results.csv and OUT/results.md, and OUT/<metric>_vs_<parameter>.png for each
swept parameter: the metric against the parameter's values, one line per recording and estimator."""

from __future__ import annotations

import csv
from pathlib import Path

from companion.batch.cell import ERROR_FILE, cell_dir, is_done, read_eval
from companion.batch.spec import Cell

METRIC_COLUMNS = ("T_xy_m", "T_z_m", "R_deg", "T_xy_max_m", "rpe_trans_m", "rpe_rot_deg", "n")
COST_COLUMNS = ("cell_wall_s", "cell_cpu_s")


def cell_row(out: Path, cell: Cell, keys: list[str], metrics: list[str]) -> dict:
    """A cell's row: status ok (with its metrics), failed (with the first line of error.txt) or missing."""
    row: dict = {"cell": cell.id, "recording": Path(cell.recording).name, "estimator": cell.estimator}
    row.update({key: cell.params.get(key) for key in keys})
    if is_done(out, cell):
        found = read_eval(out, cell)
        return {**row, "status": "ok", **{k: found.get(k) for k in [*metrics, *COST_COLUMNS]}, "error": ""}
    error_file = cell_dir(out, cell) / ERROR_FILE
    if error_file.is_file():
        return {**row, "status": "failed", "error": error_file.read_text().splitlines()[0]}
    return {**row, "status": "missing", "error": ""}


def gather(out: Path, cells: list[Cell], swept: list[str], metric: str) -> list[dict]:
    """Every cell's row, written as results.csv, results.md and one plot per swept parameter."""
    metrics = list(dict.fromkeys([metric, *METRIC_COLUMNS]))
    rows = [cell_row(out, cell, swept, metrics) for cell in cells]
    columns = ["cell", "recording", "estimator", *swept, "status", *metrics, *COST_COLUMNS, "error"]
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    (out / "results.md").write_text(markdown(rows, columns[1:]))
    for key in swept:
        others = [k for k in swept if k != key]
        plot(rows, key, others, metric, out / f"{metric}_vs_{key.rsplit('.', 1)[-1]}.png")
    return rows


def _text(value) -> str:
    if value is None:
        return ""
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def markdown(rows: list[dict], columns: list[str]) -> str:
    header = [c.rsplit(".", 1)[-1] for c in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_text(row.get(c)).replace("|", "/") for c in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], key: str, others: list[str], metric: str, path: Path) -> None:
    """metric against the values of key (in spec order, as categories), a line per recording and
    estimator (and the other swept parameters' values); failed cells leave gaps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = list(dict.fromkeys(_text(row[key]) for row in rows))
    lines: dict[str, list] = {}
    for row in rows:
        fixed = [f"{k.rsplit('.', 1)[-1]}={_text(row[k])}" for k in others]
        label = " ".join([row["recording"], row["estimator"], *fixed])
        lines.setdefault(label, [None] * len(values))[values.index(_text(row[key]))] = row.get(metric)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, ys in lines.items():
        ax.plot(range(len(values)), [float("nan") if y is None else y for y in ys], "o-", label=label)
    ax.set_xticks(range(len(values)), values)
    ax.set_xlabel(key)
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
