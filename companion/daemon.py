"""`companion run`: the asyncio navigation daemon.

One event loop moves data between the sensors and the autopilot:
- a source task: live drivers, a recording replayed at real time (--replay DIR), or the simulator
  generating the mission on the fly (--sim PRESET);
- the estimator in a worker thread (a slow scan never blocks MAVLink I/O; a scan arriving while it is
  busy is dropped and counted), with a primary and a fallback estimator from config.estimator;
- the MAVLink task: PosePropagator -> MavlinkOutput -> MavlinkLink at the configured steady rate;
- a status line every daemon.status_interval_s, and the supervision loop: crashed tasks are logged
  and restarted (up to daemon.max_restarts, then the daemon degrades), sd_notify READY=1 once
  sensors and link are up, WATCHDOG=1 only while healthy, SIGTERM/SIGINT shut down within 2 s.

Clocks: every measurement's t_s is the data clock; companion monotonic = t_s + clock_offset_s
(0 for live sensors; for replay and simulation the offset is fixed by the first measurement).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import AsyncIterator, Callable, Iterable

import numpy as np

from companion.config import Config, ConfigError, load_config
from companion.frames import GeodeticOrigin
from companion.output.mavlink import MavlinkLink, MavlinkOutput, exchange
from companion.output.propagate import PosePropagator
from companion.types import AttitudeSample, ImuSample, LidarScan, feed_inertial

log = logging.getLogger("companion.daemon")
STATUS_RATE_WINDOW_S = 5.0  # the status line's output rate is over this many seconds


# ----- systemd notification -------------------------------------------------------------------------


class SdNotify:
    """sd_notify(3) without libsystemd: one datagram to $NOTIFY_SOCKET (no-op when unset)."""

    def __init__(self, address: str | None = None):
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address = ("\0" + address[1:]) if address and address.startswith("@") else address
        watchdog_usec = os.environ.get("WATCHDOG_USEC")
        self.watchdog_interval_s = int(watchdog_usec) * 1e-6 / 2 if watchdog_usec else 1.0

    def notify(self, **fields) -> bool:
        if not self.address:
            return False
        text = "\n".join(f"{k.upper()}={v}" for k, v in fields.items())
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
                sock.sendto(text.encode(), socket.MSG_DONTWAIT, self.address)  # never block the loop
            return True
        except OSError as exc:
            log.debug("sd_notify failed: %s", exc)
            return False


# ----- inputs -------------------------------------------------------------------------------------


@dataclass
class Inputs:
    """Where the measurements come from and what the estimators need to know about the vehicle."""

    measurements: Callable[[], AsyncIterator]  # called again when the source task is restarted
    paced: bool  # True: t_s is a recording/simulation clock, replay at real time
    finite: bool  # True: the daemon stops when the data ends
    coastline_map: object | None = None
    T_vehicle_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_vehicle_imu: np.ndarray | None = None
    truth: Callable[[float], np.ndarray | None] | None = None  # data time -> T_map_vehicle (sim/replay)
    origin: GeodeticOrigin | None = None  # map origin when the data brings its own


async def iterate_in_thread(iterable: Iterable, maxsize: int = 64) -> AsyncIterator:
    """Run a blocking iterator (file decoding, simulation) in a thread, yield its items here.

    Closing this generator (cancellation, shutdown) stops the thread, which closes the iterator
    (and with it the recording's files) after the item it is decoding, waited for up to 0.5 s.
    """
    loop = asyncio.get_running_loop()
    items: asyncio.Queue = asyncio.Queue()
    room = threading.Semaphore(maxsize)  # backpressure without the producer waiting on the loop
    stop = threading.Event()
    end = object()

    def produce():
        iterator = iter(iterable)
        result = end
        try:
            for item in iterator:
                while not room.acquire(timeout=0.1):
                    if stop.is_set():
                        return
                if stop.is_set():
                    return
                loop.call_soon_threadsafe(items.put_nowait, item)
        except Exception as exc:  # handed to the consumer, which raises it in its task
            result = exc
        finally:
            with contextlib.suppress(Exception):
                getattr(iterator, "close", lambda: None)()  # closes the recording's files
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(items.put_nowait, result)

    thread = threading.Thread(target=produce, name="source-reader", daemon=True)
    thread.start()
    try:
        while (item := await items.get()) is not end:
            if isinstance(item, Exception):
                raise item
            room.release()
            yield item
    finally:
        stop.set()
        thread.join(timeout=0.5)


def replay_inputs(path: Path, config: Config) -> Inputs:
    """A recording directory (contract E) replayed at real time."""
    from companion.recording_map import recording_coastline_map
    from drivers.recording import open_recording

    rec = open_recording(path)
    truth = _truth_lookup(*rec.truth()) if (Path(path) / "truth.tum").exists() else None
    streams, o = rec.meta.streams, rec.meta.origin
    return Inputs(
        measurements=lambda: iterate_in_thread(rec.measurements()),
        paced=True,
        finite=True,
        coastline_map=recording_coastline_map(rec),
        T_vehicle_lidar=np.array(streams.lidar.T_vehicle_sensor) if streams.lidar else np.eye(4),
        T_vehicle_imu=np.array(streams.imu.T_vehicle_sensor) if streams.imu else None,
        truth=truth,
        origin=GeodeticOrigin(float(o.lat_deg), float(o.lon_deg), float(o.alt_m)),
    )


def sim_inputs(preset: str, config: Config, out_dir: Path | None = None, **overrides) -> Inputs:
    """A simulated preset mission (companion.sim; `overrides` of its SimConfig, e.g. duration_s),
    rendered into out_dir (a temporary directory when None) ahead of the run, then replayed at real
    time like a recording."""
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    sim_config = load_sim_config(preset, **overrides)
    if out_dir is None:
        import tempfile

        out_dir = Path(tempfile.mkdtemp(prefix=f"companion-sim-{preset}-"))
    log.info("simulating %s (%.0f s) into %s", preset, sim_config.duration_s, out_dir)
    write_recording(sim_config, out_dir)
    return replay_inputs(out_dir, config)


def live_inputs(config: Config) -> Inputs:
    """Live sensors: the SBG IMU (drivers.sbg) and the Ouster over UDP (drivers.ouster)."""
    from companion.coastline_map import get_coastline_map

    sources = []
    if config.sensors.imu.enabled:
        from drivers.sbg import get_sbg_source

        sources.append(lambda: get_sbg_source(config.sensors.imu))
    if config.sensors.lidar.enabled:
        from drivers.ouster import OusterUdpSource

        sources.append(lambda: OusterUdpSource(config.sensors.lidar))
    return Inputs(
        measurements=lambda: merge_async([make() for make in sources]),
        paced=False,
        finite=False,
        coastline_map=get_coastline_map(config),
        T_vehicle_lidar=config.sensors.lidar.T_vehicle_sensor.matrix(),
        T_vehicle_imu=config.sensors.imu.T_vehicle_sensor.matrix(),
    )


async def merge_async(sources: list) -> AsyncIterator:
    """Interleave several async iterables as their items arrive."""
    out: asyncio.Queue = asyncio.Queue(256)

    async def pump(src):
        async for item in src:
            await out.put(item)

    tasks = [asyncio.create_task(pump(s)) for s in sources]
    try:
        while tasks:
            getter = asyncio.create_task(out.get())
            done, _ = await asyncio.wait([getter, *tasks], return_when=asyncio.FIRST_COMPLETED)
            for t in done - {getter}:
                tasks.remove(t)
                t.result()  # a crashed driver crashes the source task, which is restarted
            if getter in done:
                yield getter.result()
            else:
                getter.cancel()
    finally:
        for t in tasks:
            t.cancel()


def _truth_lookup(t_s: np.ndarray, T: np.ndarray) -> Callable[[float], np.ndarray | None]:
    """Nearest-earlier truth pose, linearly interpolated in position."""

    def at(t: float):
        i = int(np.searchsorted(t_s, t))
        if i <= 0 or i >= len(t_s):
            return None
        a = (t - t_s[i - 1]) / (t_s[i] - t_s[i - 1])
        out = np.array(T[i - 1], dtype=float, copy=True)
        out[:3, 3] = (1 - a) * T[i - 1][:3, 3] + a * T[i][:3, 3]
        return out

    return at


# ----- estimators ---------------------------------------------------------------------------------


def get_estimator(name: str, config: Config, inputs: Inputs):
    """The estimator called `name` (config.estimator.primary/fallback) for these inputs."""
    if name == "coastal-kiss":
        from companion.lidar.coastal_kiss import get_estimator as get_coastal_kiss

        return get_coastal_kiss(
            config.estimator.coastal_kiss, inputs.coastline_map, inputs.T_vehicle_lidar, inputs.T_vehicle_imu
        )
    if name == "visual":
        from companion.vision import get_estimator as get_visual

        return get_visual(config, inputs.coastline_map)
    raise ValueError(f"unknown estimator {name!r}")


def run_job(estimator, job: str, args: tuple):
    """One estimator call: ("initialize", (t_s, T)) or ("scan", (imu_samples, scan)) -> estimates."""
    if job == "initialize":
        return estimator.initialize(*args)
    imu, scan = args
    feed_inertial(estimator, imu)
    return estimator.add_scan(scan)


class EstimatorWorker:
    """One daemon thread that owns an estimator object; calls are serialised and never block the loop
    (as long as the estimator releases the GIL; ProcessEstimatorWorker when it may not)."""

    def __init__(self, name: str, estimator):
        self.name, self.estimator = name, estimator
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


def _estimator_process(conn, name: str, config: Config, coastline_map, T_vehicle_lidar) -> None:
    """Child process: build the estimator, then answer (job, args) requests until None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    inputs = Inputs(
        measurements=lambda: None,
        paced=False,
        finite=False,
        coastline_map=coastline_map,
        T_vehicle_lidar=T_vehicle_lidar,
    )
    estimator = get_estimator(name, config, inputs)
    conn.send(("ready", None))
    while (request := conn.recv()) is not None:
        try:
            conn.send(("ok", run_job(estimator, *request)))
        except Exception as exc:
            conn.send(("error", exc))


class ProcessEstimatorWorker(EstimatorWorker):
    """The estimator in its own process: the GIL it holds in C++ (gtsam, kiss-icp) or Python never
    delays the event loop. Scans go over a pipe (about 2 MB and 1 ms each for an OS1-128)."""

    def __init__(self, name: str, config: Config, inputs: Inputs):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_estimator_process,
            name=f"estimator-{name}",
            daemon=True,
            args=(child, name, config, inputs.coastline_map, inputs.T_vehicle_lidar),
        )
        self._process.start()
        status, error = self._conn.recv()  # its start-up (imports, map) happens before the daemon runs
        if status != "ready":
            raise RuntimeError(f"estimator process {name} failed: {error!r}")
        super().__init__(name, None)

    def _call(self, job: str, args: tuple):
        self._conn.send((job, args))
        status, result = self._conn.recv()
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


# ----- the daemon ---------------------------------------------------------------------------------


def _percentiles_ms(values) -> dict:
    if not values:
        return {"median_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
    v = np.asarray(values) * 1e3
    return {
        "median_ms": float(np.median(v)),
        "p99_ms": float(np.percentile(v, 99)),
        "max_ms": float(v.max()),
        "n": int(v.size),
    }


class Daemon:
    """The asyncio shell: inputs -> estimator worker -> propagator -> MAVLink, supervised."""

    def __init__(
        self,
        config: Config,
        inputs: Inputs,
        estimator_factory: Callable[[str], object] | None = None,
        notifier: SdNotify | None = None,
        record_output: bool = False,
    ):
        self.config = config
        self.inputs = inputs
        self.estimator_factory = estimator_factory  # None: get_estimator(config) in a process or thread
        self.notifier = notifier or SdNotify()
        o = inputs.origin or GeodeticOrigin(config.origin.lat_deg, config.origin.lon_deg, config.origin.alt_m)
        self.map_origin = o
        self.clock_offset_s = None if inputs.paced else 0.0
        self.t_first_s: float | None = None  # data time of the first measurement (paced inputs)
        self.propagator = PosePropagator(
            inputs.T_vehicle_imu, reset_jump_m=config.mavlink.reset_jump_m, max_age_s=config.mavlink.max_propagation_s
        )
        self.output = MavlinkOutput(config.mavlink, o, self.propagator.sample, clock_offset_s=0.0)
        self.link: MavlinkLink | None = None
        self.counters: collections.Counter = collections.Counter()
        self.latency_s: collections.deque = collections.deque(maxlen=100_000)  # newest input -> write
        self.estimate_age_s: collections.deque = collections.deque(maxlen=100_000)  # estimate capture -> write
        self.intervals_s: collections.deque = collections.deque(maxlen=100_000)  # between pose writes
        self._write_times_s: collections.deque = collections.deque(maxlen=200)  # the newest pose writes
        self.output_log: list | None = [] if record_output else None  # (t_s, T_map_vehicle, quality)
        self.workers: dict[str, EstimatorWorker] = {}
        self.active: str | None = None
        self.restarts: collections.Counter = collections.Counter()
        self.given_up: set[str] = set()
        self.ready_sent = False
        self.finished = asyncio.Event()
        self._stop: asyncio.Event | None = None
        self._imu_pending: collections.defaultdict = collections.defaultdict(lambda: collections.deque(maxlen=2000))
        self._last_good_estimate_s: float | None = None  # of the active estimator
        self._good_since_s: dict[str, float | None] = {}  # per estimator: start of its run of good estimates
        self._last_good_s: dict[str, float] = {}  # per estimator
        self._last_data_mono_s = -np.inf
        self._last_link_tick_s = -np.inf
        self._unhealthy_since_s: float | None = None
        self._last_write_s: float | None = None

    # ----- clock ----------------------------------------------------------------------------------

    def data_now(self) -> float:
        return time.monotonic() - (self.clock_offset_s or 0.0)

    def _set_offset(self, t_s: float) -> None:
        if self.clock_offset_s is None:
            self.t_first_s = t_s
            self.clock_offset_s = time.monotonic() - t_s
            self.output.clock_offset_s = self.clock_offset_s

    # ----- lifecycle ------------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event | None = None) -> int:
        """Run until stop is set, SIGTERM/SIGINT, or the end of finite data; returns an exit status."""
        self._stop = stop or asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self._stop.set)
        self.link = MavlinkLink(self.config.mavlink)
        self.output.map_frame.geodetic_to_enu(self.map_origin.lat_deg, self.map_origin.lon_deg)  # PROJ set-up: ~0.4 s
        fallback = self.config.estimator.fallback
        for name in {self.config.estimator.primary, fallback} - {"none"}:  # start-up may take seconds: now
            self._add_worker(name)
        self._start_estimator(self.config.estimator.primary)
        tasks = {
            "source": asyncio.create_task(self._supervise("source", self._source_task)),
            "mavlink": asyncio.create_task(self._supervise("mavlink", self._mavlink_task)),
            "status": asyncio.create_task(self._supervise("status", self._status_task)),
        }
        try:
            await self._main_loop()
        finally:
            await self._shutdown(tasks)
        return 1 if self.given_up - {"status"} else 0

    async def _main_loop(self) -> None:
        """Supervision tick: health, estimator fallback, sd_notify."""
        interval = min(self.notifier.watchdog_interval_s, 0.5)
        while not self._stop.is_set():
            if self.finished.is_set():
                break
            self._update_health()
            if not self.ready_sent and self._sensors_up() and self.output.target_system is not None:
                self.ready_sent = self.notifier.notify(ready=1, status="sensors and link up") or True
                log.info("ready: sensors and autopilot link up")
            if self.ready_sent and self.healthy():
                self.notifier.notify(watchdog=1)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stop.wait(), interval)

    async def _shutdown(self, tasks: dict) -> None:
        self.notifier.notify(stopping=1)
        for task in tasks.values():
            task.cancel()
        await asyncio.wait(tasks.values(), timeout=1.0)
        for worker in self.workers.values():
            worker.stop()
        if self.link is not None:
            self.link.close()
        log.info("stopped: %s", self._status_line())

    async def _supervise(self, name: str, task: Callable) -> None:
        while True:
            try:
                await task()
                return
            except asyncio.CancelledError:
                raise
            except Exception:
                self.restarts[name] += 1
                log.exception("task %s crashed (%d)", name, self.restarts[name])
                if self.restarts[name] > self.config.daemon.max_restarts:
                    log.error("task %s crashed too often: degraded", name)
                    self.given_up.add(name)
                    return
                await asyncio.sleep(min(0.2 * 2 ** self.restarts[name], 5.0))

    # ----- health ---------------------------------------------------------------------------------

    def _sensors_up(self) -> bool:
        return time.monotonic() - self._last_data_mono_s < 2.0

    def healthy(self) -> bool:
        """The daemon is doing its job: data arriving, MAVLink loop running, no task given up."""
        link_alive = time.monotonic() - self._last_link_tick_s < 1.0
        return self._sensors_up() and link_alive and not self.given_up

    def estimator_healthy(self) -> bool:
        last = self._last_good_estimate_s
        return last is not None and self.data_now() - last < self.config.daemon.estimator_timeout_s

    def _update_health(self) -> None:
        self._take_back_primary()
        healthy = self.estimator_healthy()
        self.output.set_estimator_healthy(healthy)
        now = time.monotonic()
        if healthy or self._last_good_estimate_s is None:
            self._unhealthy_since_s = None
            return
        self._unhealthy_since_s = self._unhealthy_since_s or now
        fallback = self.config.estimator.fallback
        if fallback not in ("none", self.active) and now - self._unhealthy_since_s > 1.0:
            log.warning("estimator %s unhealthy: falling back to %s", self.active, fallback)
            self._start_estimator(fallback)
            self._unhealthy_since_s = None

    def _take_back_primary(self) -> None:
        """Back to the primary once it has delivered good estimates for estimator.recover_s on end. It
        kept running on the scans meanwhile, so it is not re-initialised; the propagator counts the
        change of estimator as a reset."""
        primary, now = self.config.estimator.primary, self.data_now()
        since = self._good_since_s.get(primary)
        if self.active == primary or since is None or primary not in self.workers:
            return
        fresh = now - self._last_good_s[primary] < self.config.daemon.estimator_timeout_s
        if fresh and now - since >= self.config.estimator.recover_s:
            log.warning(
                "estimator %s healthy again for %.1f s: switching back from %s", primary, now - since, self.active
            )
            self.active = primary
            self.counters["estimator_taken_back"] += 1

    def _track_health(self, name: str, t_s: float, good: bool) -> None:
        if not good:
            self._good_since_s[name] = None
            return
        gap_s = t_s - self._last_good_s.get(name, -np.inf)
        if self._good_since_s.get(name) is None or gap_s > self.config.daemon.estimator_timeout_s:
            self._good_since_s[name] = t_s
        self._last_good_s[name] = t_s

    def _make_worker(self, name: str) -> EstimatorWorker:
        if self.estimator_factory is not None:
            return EstimatorWorker(name, self.estimator_factory(name))
        if self.config.daemon.estimator_process:
            return ProcessEstimatorWorker(name, self.config, self.inputs)
        return EstimatorWorker(name, get_estimator(name, self.config, self.inputs))

    def _add_worker(self, name: str) -> None:
        try:
            self.workers[name] = self._make_worker(name)
        except Exception as exc:
            log.error("estimator %s unavailable: %r", name, exc)
            self.counters[f"estimator_unavailable_{name}"] += 1

    def _start_estimator(self, name: str) -> None:
        if name not in self.workers:
            return
        self.workers[name].initialized = False
        self.active = name

    # ----- tasks ----------------------------------------------------------------------------------

    async def _source_task(self) -> None:
        async with contextlib.aclosing(self.inputs.measurements()) as measurements:
            await self._consume(measurements)
        if self.inputs.finite:
            log.info("end of data")
            self.finished.set()

    async def _consume(self, measurements: AsyncIterator) -> None:
        async for m in measurements:
            if self.inputs.paced:
                self._set_offset(m.t_s)
                delay = m.t_s + self.clock_offset_s - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            self._dispatch(m)

    def _dispatch(self, m) -> None:
        self._last_data_mono_s = time.monotonic()
        kind = type(m).__name__
        self.counters[kind] += 1
        if isinstance(m, ImuSample):
            self.propagator.add_imu(m)
        if isinstance(m, (ImuSample, AttitudeSample)):  # the IMU's own attitude levels the satellite view
            for name in self.workers:
                self._imu_pending[name].append(m)
        elif isinstance(m, LidarScan):
            self._on_scan(m)
        # camera frames are counted; no estimator here consumes them yet

    def _on_scan(self, scan: LidarScan) -> None:
        worker = self.workers.get(self.active)
        if worker is None:
            self.counters["scan_no_estimator"] += 1
            return
        self._feed(worker, scan)
        primary = self.workers.get(self.config.estimator.primary)
        if primary is not None and primary is not worker and primary.initialized:
            self._feed(primary, scan)  # it keeps running behind the fallback, to be taken back when it recovers

    def _feed(self, worker: EstimatorWorker, scan: LidarScan) -> None:
        if worker.busy:
            self.counters["scan_dropped_busy"] += 1
            return
        if not worker.initialized:
            T0 = self._initial_pose(scan.t_s)
            if T0 is None:
                self.counters["scan_waiting_initial_pose"] += 1
                return
            worker.submit("initialize", scan.t_s, T0).add_done_callback(self._log_failure)
            worker.initialized = True
            self._imu_pending[worker.name].clear()
            return
        imu = list(self._imu_pending.pop(worker.name, ()))
        future = worker.submit("scan", imu, scan)
        future.add_done_callback(lambda f, w=worker: self._on_estimates(w, f))

    def _initial_pose(self, t_s: float) -> np.ndarray | None:
        """At (re)initialisation: the last trusted output pose, else the autopilot's GPS or config."""
        pose = self.propagator.sample(t_s)
        if pose is not None and pose.quality > 0:
            return pose.T_map_vehicle
        return self.output.initial_T_map_vehicle()

    def _log_failure(self, future: asyncio.Future) -> None:
        if not future.cancelled() and future.exception() is not None:
            log.error("estimator call failed: %r", future.exception())
            self.counters["estimator_errors"] += 1

    def _on_estimates(self, worker: EstimatorWorker, future: asyncio.Future) -> None:
        if future.cancelled():
            return
        if future.exception() is not None:
            self.counters["estimator_errors"] += 1
            log.error("estimator %s failed on a scan: %r", worker.name, future.exception())
            self._good_since_s[worker.name] = None
            return
        for estimate in future.result() or []:
            self._track_health(worker.name, estimate.t_s, estimate.quality > 0)
            if worker.name != self.active:
                continue
            if estimate.quality <= 0:
                self.counters["estimate_untrusted"] += 1
                continue
            if self.propagator.add_estimate(estimate):
                log.info("output reset_counter %d (%s)", self.propagator.reset_counter, dict(self.propagator.resets))
            self._last_good_estimate_s = estimate.t_s

    async def _mavlink_task(self) -> None:
        while not self.finished.is_set():  # after the end of finite data nothing new is worth sending
            now = time.monotonic()
            self._last_link_tick_s = now
            self.output.set_estimator_healthy(self.estimator_healthy())
            sent = exchange(self.output, self.link, now)
            if any(m.get_type() in ("ODOMETRY", "VISION_POSITION_ESTIMATE") for m in sent):
                self._record_write(time.monotonic())
            await asyncio.sleep(self.output.sleep_s(time.monotonic()))

    def _record_write(self, write_s: float) -> None:
        pose = self.output.last_sent["pose"]
        offset = self.clock_offset_s or 0.0
        self.latency_s.append(write_s - (pose.newest_input_t_s + offset))
        self.estimate_age_s.append(write_s - (pose.anchor_t_s + offset))
        if self._last_write_s is not None:
            self.intervals_s.append(write_s - self._last_write_s)
        self._last_write_s = write_s
        self._write_times_s.append(write_s)
        if self.output_log is not None:
            self.output_log.append((pose.t_s, pose.T_map_vehicle, self.output.last_sent["quality"]))

    async def _status_task(self) -> None:
        while True:
            await asyncio.sleep(self.config.daemon.status_interval_s)
            line = self._status_line()
            log.info("%s", line)
            self.notifier.notify(status=line)

    # ----- reporting ------------------------------------------------------------------------------

    def truth_error_m(self) -> float | None:
        """Horizontal error of the current output against the simulator's/recording's truth."""
        if self.inputs.truth is None:
            return None
        t = self.data_now()
        pose, T_true = self.propagator.sample(t), self.inputs.truth(t)
        if pose is None or T_true is None:
            return None
        return float(np.linalg.norm(pose.position_map_m[:2] - T_true[:2, 3]))

    def stats(self) -> dict:
        iv = np.asarray(self.intervals_s) if self.intervals_s else np.zeros(0)
        return {
            "state": self.output.state.value,
            "latency_input_to_write": _percentiles_ms(self.latency_s),
            "latency_estimate_capture_to_write": _percentiles_ms(self.estimate_age_s),
            "interval": {
                **_percentiles_ms(self.intervals_s),
                "std_ms": float(iv.std() * 1e3) if iv.size else None,
                "min_ms": float(iv.min() * 1e3) if iv.size else None,
            },
            "estimator_compute": {n: _percentiles_ms(w.compute_s) for n, w in self.workers.items()},
            "counters": dict(self.counters),
            "output": dict(self.output.counters),
            "link": dict(self.link.counters) if self.link else {},
            "resets": dict(self.propagator.resets),
            "restarts": dict(self.restarts),
        }

    def write_rate_hz(self, now_s: float, window_s: float = STATUS_RATE_WINDOW_S) -> float:
        """Pose messages written per second over the last window_s (0 while nothing is sent)."""
        return sum(1 for t in self._write_times_s if t > now_s - window_s) / window_s

    def _status_line(self) -> str:
        pose = self.propagator.sample(self.data_now())
        where = f"pos=({pose.position_map_m[0]:.1f},{pose.position_map_m[1]:.1f}) q={pose.quality}" if pose else "pos=-"
        rate = f"{self.write_rate_hz(time.monotonic()):.1f}Hz"
        lat = _percentiles_ms(list(self.latency_s)[-2000:])
        parts = [
            f"[{self.output.state.value}]",
            where,
            f"rate={rate}",
            f"lat50/99={lat['median_ms'] or 0:.1f}/{lat['p99_ms'] or 0:.1f}ms",
            f"reset={self.propagator.reset_counter}",
            f"est={self.active}",
        ]
        if self.output.gps_error_m is not None:
            parts.append(f"err_gps={self.output.gps_error_m:.2f}m")
        if (err := self.truth_error_m()) is not None:
            parts.append(f"err_truth={err:.2f}m")
        drops = self.counters["scan_dropped_busy"]
        if drops:
            parts.append(f"scans_dropped={drops}")
        return " ".join(parts)


# ----- CLI ----------------------------------------------------------------------------------------


def add_arguments(parser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="config.yaml (defaults when omitted)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--replay", type=Path, metavar="DIR", help="replay a recording directory at real time")
    source.add_argument(
        "--sim", metavar="PRESET", help="simulate a preset mission (rendered first, then replayed at real time)"
    )


def get_inputs(config: Config, replay: Path | None = None, sim: str | None = None) -> Inputs:
    if replay is not None:
        return replay_inputs(replay, config)
    if sim is not None:
        return sim_inputs(sim, config)
    return live_inputs(config)


def run(args) -> int:
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    logging.getLogger().setLevel(config.logging.level if not getattr(args, "verbose", False) else "DEBUG")
    try:
        inputs = get_inputs(config, args.replay, args.sim)
    except (ImportError, OSError, ValueError) as exc:
        log.error("cannot open the inputs: %s", exc)
        return 2
    exit_now(asyncio.run(Daemon(config, inputs).run()))


def exit_now(code: int) -> None:
    """Leave without the interpreter's module teardown (over a second with gtsam/scipy/numba loaded):
    everything the daemon owns is closed by then, and SIGTERM must end the process within 2 s."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
