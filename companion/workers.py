"""The estimator behind the daemon: one object per estimator, run in a worker thread or its own
process, so a slow scan never blocks the event loop; calls are serialised, results come back as
asyncio futures."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import os
import queue
import signal
import threading
import time

from companion.config import Config, EstimatorConfig
from companion.inputs import Inputs
from companion.types import feed_inertial


PROCESS_START_TIMEOUT_S = 120.0  # building the estimator (imports, map) in its process
FALLBACK_NICENESS = 10  # a fallback's process (CFS weight 110 against the primary's 1024)
SENSOR_OF = {"coastal-kiss": "LidarScan", "visual": "CameraFrame"}  # what an estimator cannot work without


def get_estimator(name: str, config: Config, inputs: Inputs):
    """The estimator called `name` (config.estimator.primary/fallback) for these inputs."""
    if name == "coastal-kiss":
        from companion.lidar.coastal_kiss import get_estimator as get_coastal_kiss

        return get_coastal_kiss(
            config.estimator.coastal_kiss, inputs.coastline_map, inputs.T_vehicle_lidar, inputs.T_vehicle_imu
        )
    if name == "visual":
        from companion.visual_pipeline import get_visual_pipeline

        return get_visual_pipeline(config, inputs.coastline_map, inputs.cameras, inputs.T_vehicle_imu)
    raise ValueError(f"unknown estimator {name!r}")


def choose_estimators(config: EstimatorConfig, lidar: bool, cameras: bool) -> tuple[str, str]:
    """(primary, fallback) of config.estimator for a vehicle with / without a LiDAR and cameras: auto
    is Coastal-KISS with the visual estimator as its fallback when there are both, the one there is
    sensors for otherwise."""
    primary = config.primary
    if primary == "auto":
        primary = "visual" if cameras and not lidar else "coastal-kiss"
    fallback = config.fallback
    if fallback == "auto":
        fallback = "visual" if cameras and primary == "coastal-kiss" else "none"
    return primary, "none" if fallback == primary else fallback


def estimator_roles(config: EstimatorConfig, lidar: bool, cameras: bool) -> dict[str, str]:
    """choose_estimators by config key: {"primary": name, "fallback": name}."""
    return dict(zip(("primary", "fallback"), choose_estimators(config, lidar, cameras), strict=True))


def run_job(estimator, job: str, args: tuple):
    """One estimator call -> estimates: ("initialize", (t_s, T, velocity or None)), ("scan",
    (imu_samples, scan)), ("frame", (imu_samples, camera_frame)) or ("inertial", (imu_samples,))."""
    if job == "initialize":
        return estimator.initialize(*args)
    estimates = feed_inertial(estimator, args[0])
    if job == "scan":
        estimates += estimator.add_scan(args[1]) or []
    elif job == "frame":
        estimates += estimator.add_frame(args[1]) or []
    return estimates


class EstimatorWorker:
    """One daemon thread that owns an estimator object; calls are serialised and never block the loop
    (as long as the estimator releases the GIL; ProcessEstimatorWorker when it may not)."""

    def __init__(self, name: str, estimator):
        self.name, self.estimator = name, estimator
        # the measurement it runs on (its `sensor` attribute, else by name): LidarScan or CameraFrame
        self.sensor: str = getattr(estimator, "sensor", None) or SENSOR_OF.get(name, "LidarScan")
        self.busy = False
        self.initialized = False
        self.compute_s: collections.deque = collections.deque(maxlen=2000)
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._work, name=f"estimator-{name}", daemon=True)
        self._thread.start()

    def submit(self, job: str, *args) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        self.busy = True
        self._jobs.put((loop, future, job, args))
        return future

    def stop(self) -> None:
        self._jobs.put(None)

    def _work(self) -> None:
        while (item := self._jobs.get()) is not None:
            loop, future, job, args = item
            t0 = time.perf_counter()
            try:
                result, error = self._call(job, args), None
            except Exception as exc:
                result, error = None, exc
            self.compute_s.append(time.perf_counter() - t0)
            with contextlib.suppress(RuntimeError):  # the loop closed while this job ran (shutdown)
                loop.call_soon_threadsafe(self._done, future, result, error)

    def _call(self, job: str, args: tuple):
        return run_job(self.estimator, job, args)

    def _done(self, future: asyncio.Future, result, error) -> None:
        self.busy = False
        if future.cancelled():
            return
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(result)


def _estimator_process(conn, name: str, config: Config, vehicle: dict, niceness: int) -> None:
    """Child process: build the estimator, then answer (job, args) requests until None; niceness is
    added to the process's own (a fallback yields the CPU to the primary)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    if niceness:
        os.nice(niceness)
    inputs = Inputs(measurements=lambda: None, paced=False, finite=False, **vehicle)
    estimator = get_estimator(name, config, inputs)
    conn.send(("ready", None))
    while (request := conn.recv()) is not None:
        try:
            conn.send(("ok", run_job(estimator, *request)))
        except Exception as exc:
            conn.send(("error", exc))


def vehicle_of(inputs: Inputs) -> dict:
    """What an estimator's process needs to know of the inputs (the map, the sensors' mounts)."""
    names = ("coastline_map", "T_vehicle_lidar", "T_vehicle_imu", "lidar", "cameras")
    return {name: getattr(inputs, name) for name in names}


class EstimatorDied(RuntimeError):
    """The estimator's process is gone (killed, crashed in C++): the worker must be made again."""


class ProcessEstimatorWorker(EstimatorWorker):
    """The estimator in its own process: the GIL it holds in C++ (gtsam, kiss-icp) or Python never
    delays the event loop. Scans go over a pipe (about 2 MB and 1 ms each for an OS1-128)."""

    def __init__(self, name: str, config: Config, inputs: Inputs, niceness: int = 0):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_estimator_process,
            name=f"estimator-{name}",
            daemon=True,
            args=(child, name, config, vehicle_of(inputs), niceness),
        )
        self._process.start()
        try:  # its start-up (imports, map) takes seconds: the daemon makes workers off its event loop
            if not self._conn.poll(PROCESS_START_TIMEOUT_S):
                raise RuntimeError(f"estimator process {name} did not start in {PROCESS_START_TIMEOUT_S:.0f} s")
            status, error = self._conn.recv()
        except (EOFError, OSError) as exc:
            status, error = "died", exc
        if status != "ready":
            self._process.kill()
            raise RuntimeError(f"estimator process {name} failed to start: {error!r}")
        super().__init__(name, None)

    def _call(self, job: str, args: tuple):
        try:
            self._conn.send((job, args))
            status, result = self._conn.recv()
        except (EOFError, OSError) as exc:  # BrokenPipe / ConnectionReset: the process is gone
            self._process.join(timeout=0.5)
            raise EstimatorDied(f"estimator process {self.name} died (exit code {self._process.exitcode})") from exc
        if status == "error":
            raise result
        return result

    def stop(self) -> None:
        super().stop()
        with contextlib.suppress(OSError):
            self._conn.send(None)
        self._process.join(timeout=0.3)
        if self._process.is_alive():
            self._process.kill()
