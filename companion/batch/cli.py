"""`companion batch SPEC.yaml --out DIR [--address ray://HOST:PORT | auto] [--force]`.

Expands the spec (companion.batch.spec) into cells, runs those not done yet (every one with --force)
as tasks on the engine (companion.batch.engine: Ray when installed, else serially here), writes each
cell's files under DIR/cells/<id>/ as it finishes, then the table of all cells (companion.batch.table).
A failed cell is logged with its error and the others go on; the exit status is 1 when any failed.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from companion.batch.cell import ERROR_FILE, is_done, run_cell, write_cell
from companion.batch.engine import add_engine_arguments, get_engine, run_tasks
from companion.batch.spec import load_spec, swept_keys
from companion.batch.table import gather
from companion.config import InputError, failure_reason

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", type=Path, help="batch spec YAML (recordings, estimators, grid or cases)")
    parser.add_argument("--out", type=Path, required=True, help="output folder: cells/<id>/, results.csv/.md, plots")
    parser.add_argument("--force", action="store_true", help="rerun cells whose outputs exist")
    add_engine_arguments(parser)
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    spec, cells = load_spec(args.spec)
    engine = get_engine(args)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write the outputs there: {failure_reason(exc, args.out)}") from None
    todo = [cell for cell in cells if args.force or not is_done(args.out, cell)]
    log.info(
        "%d cells: %d done already (skipped%s), %d to run (%s)",
        len(cells),
        len(cells) - len(todo),
        "" if args.force else "; --force reruns them",
        len(todo),
        engine.describe(),
    )
    failed = 0
    for outcome in run_tasks(run_cell, todo, engine, spec.cpus_per_cell, "cells", not args.no_progress):
        cell = todo[outcome.index]
        if outcome.ok:
            write_cell(args.out, cell, outcome.value)
            continue
        failed += 1
        write_cell(args.out, cell, {ERROR_FILE: f"{outcome.error}\n\n{outcome.detail}"})
        log.error("cell %s failed: %s", cell.id, outcome.error)
    rows = gather(args.out, cells, swept_keys(spec), spec.metric)
    ok = sum(row["status"] == "ok" for row in rows)
    log.info("%d/%d cells ok, %d failed in this run -> %s", ok, len(rows), failed, args.out / "results.md")
    return 1 if failed else 0
