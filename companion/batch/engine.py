"""Where batch tasks run: Ray tasks (a local Ray by default, a cluster with an address), or serially
in this process when Ray is not installed or not wanted. The same function runs either way, so a
deterministic task gives the same result in both.

A task's exception is its outcome (`Outcome.error`, one line; `Outcome.detail`, the traceback), never
the engine's: a failed task is reported and the others go on.
"""

from __future__ import annotations

import argparse
import logging
import os
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from tqdm import tqdm

from companion.config import InputError

log = logging.getLogger(__name__)
INSTALL_HINT = 'pip install -e ".[batch]"'


@dataclass
class Outcome:
    index: int  # the task's position in the list given to run_tasks
    value: Any = None
    error: str | None = None  # one line; None when the task succeeded
    detail: str = ""  # the traceback of a failure

    @property
    def ok(self) -> bool:
        return self.error is None


@dataclass(frozen=True)
class Engine:
    """How to run: serial in-process, or Ray at `address` (None: a local Ray of `workers` CPUs)."""

    serial: bool = False
    address: str | None = None
    workers: int | None = None

    def describe(self) -> str:
        if self.serial:
            return "serial, in this process"
        return f"Ray at {self.address}" if self.address else f"local Ray, {self.workers or os.cpu_count()} CPUs"


def add_engine_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--address", default=None, help="Ray cluster: ray://HOST:PORT or auto (default: a local Ray on this machine)"
    )
    parser.add_argument("--workers", type=int, default=None, help="CPUs of the local Ray (default: all cores)")
    parser.add_argument("--serial", action="store_true", help="run the tasks one by one in this process, no Ray")


def get_engine(args: argparse.Namespace) -> Engine:
    """The engine the arguments ask for; without Ray installed, serial (said in one log line), unless
    an address asks for a cluster, which is an error."""
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: give 1 or more")
    if args.address and (args.serial or args.workers is not None):
        raise InputError(f"--address {args.address}: a cluster's workers are its own; not with --serial or --workers")
    if args.serial:
        return Engine(serial=True)
    try:
        import ray  # noqa: F401
    except ImportError:
        if args.address:
            raise InputError(f"--address {args.address} needs Ray: {INSTALL_HINT}") from None
        log.info("Ray is not installed (%s): running serially in this process", INSTALL_HINT)
        return Engine(serial=True)
    return Engine(address=args.address, workers=args.workers)


def guarded(fn: Callable, item: Any) -> tuple[Any, str | None, str]:
    """fn(item) as (value, None, "") or, when it raises, (None, one-line error, traceback)."""
    try:
        return fn(item), None, ""
    except Exception as exc:  # a task's failure is its outcome, reported beside the others'
        error = str(exc) if isinstance(exc, InputError) else f"{type(exc).__name__}: {exc}"
        return None, " ".join(error.split()) or type(exc).__name__, traceback.format_exc()


def run_tasks(
    fn: Callable, items: Sequence, engine: Engine, cpus_per_task: float = 1.0, desc: str = "tasks", progress=True
) -> Iterator[Outcome]:
    """fn over items on the engine, outcomes yielded as tasks finish (Ray: in any order), a progress
    bar over the tasks. fn and items must pickle for Ray (a module-level function, plain data)."""
    bar = tqdm(total=len(items), desc=desc, unit="task", disable=not progress or not items)
    outcomes = _serial(fn, items) if engine.serial else _ray(fn, items, engine, cpus_per_task)
    for outcome in outcomes:
        bar.update(1)
        yield outcome
    bar.close()


def _serial(fn: Callable, items: Sequence) -> Iterator[Outcome]:
    for index, item in enumerate(items):
        yield Outcome(index, *guarded(fn, item))


def _ray(fn: Callable, items: Sequence, engine: Engine, cpus_per_task: float) -> Iterator[Outcome]:
    import ray

    if not items:
        return
    started = not ray.is_initialized()
    if started:
        _connect(ray, engine)
    try:
        task = ray.remote(num_cpus=cpus_per_task, max_retries=0)(guarded)
        pending = {task.remote(fn, item): index for index, item in enumerate(items)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(done[0])
            try:
                yield Outcome(index, *ray.get(done[0]))
            except ray.exceptions.RayError as exc:  # the worker died, or fn/item did not pickle
                yield Outcome(index, None, f"{type(exc).__name__}: {str(exc).splitlines()[0]}", str(exc))
    finally:
        if started:
            ray.shutdown()


def _connect(ray, engine: Engine) -> None:
    """ray.init for the engine: a cluster at its address, or a local Ray of its workers' CPUs."""
    where = {"address": engine.address} if engine.address else {"num_cpus": engine.workers, "include_dashboard": False}
    try:
        ray.init(**where, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise InputError(f"cannot start Ray ({engine.describe()}): {' '.join(str(exc).split())}") from None
