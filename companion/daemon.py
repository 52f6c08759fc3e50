"""`companion run`: the asyncio navigation daemon.

One event loop moves data between the sensors and the autopilot:
- the source task (companion/inputs.py): live drivers, each retried while it fails, a recording
  replayed at real time (--replay DIR), or a simulated mission (--sim PRESET);
- the estimators, each in its own process or a thread (companion/workers.py): a slow scan or frame
  never blocks MAVLink I/O, one arriving while its estimator is busy is dropped and counted, a dead
  estimator process is restarted with backoff and re-initialised. A primary and a fallback from
  config.estimator (auto: Coastal-KISS on the LiDAR's scans, the visual estimator on the camera
  frames behind it) run side by side on their own sensors and the IMU; the output follows the
  active one, hands over to the other (one reset_counter step) when the active one has had no
  trusted estimate for estimator.handover_s, and goes back once the primary is trusted again;
- the MAVLink task: PosePropagator -> MavlinkOutput -> MavlinkLink at the configured steady rate;
- a status line every daemon.status_interval_s, and the supervision loop: crashed tasks are logged
  and restarted (up to daemon.max_restarts, then the daemon degrades); sd_notify (companion/health.py)
  READY=1 once the primary estimator's sensor and the autopilot are up, WATCHDOG=1 only while the
  loop runs and a trusted position has gone out within daemon.watchdog_no_position_s (so systemd
  restarts a daemon that cannot navigate); SIGTERM/SIGINT shut down within 2 s; SIGHUP is ignored
  with a warning (the config is read at start only).

Clocks: every measurement's t_s is the data clock; companion monotonic = t_s + clock_offset_s
(0 for live sensors; for replay and simulation the offset is fixed by the first measurement).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import numpy as np

from companion.config import Config, ConfigError, load_config
from companion.frames import GeodeticOrigin
from companion.health import SdNotify
from companion.inputs import Inputs, get_inputs
from companion.output.mavlink import MavlinkLink, MavlinkOutput, exchange
from companion.output.propagate import PosePropagator
from companion.types import AttitudeSample, CameraFrame, ImuSample
from companion.workers import (
    EstimatorDied,
    EstimatorWorker,
    FALLBACK_NICENESS,
    ProcessEstimatorWorker,
    choose_estimators,
    estimator_roles,
    get_estimator,
)

log = logging.getLogger("companion.daemon")
STATUS_RATE_WINDOW_S = 5.0  # the status line's output rate is over this many seconds
JOB_OF = {"LidarScan": "scan", "CameraFrame": "frame"}  # the worker job of each sensor's measurement
INERTIAL_BATCH_S = 0.05  # a camera-driven estimator gets the IMU at least this often (its estimates)
WORKER_RESTART_S = (1.0, 30.0)  # a dead estimator process is made again after 1 s, doubling to 30 s
RECORD_LEN = 12_000  # latency / interval records kept for stats(): the newest 10 min at 20 Hz (bounded memory)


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
        estimator_factory: Callable[[str], object | None] | None = None,
        notifier: SdNotify | None = None,
        record_output: bool = False,
    ):
        self.config = config
        self.inputs = inputs
        self.primary, self.fallback = choose_estimators(config.estimator, inputs.lidar, bool(inputs.cameras))
        # name -> estimator (run in a thread), or None: get_estimator(config) in a process or thread
        self.estimator_factory = estimator_factory
        self.notifier = notifier or SdNotify()
        o = inputs.origin or GeodeticOrigin(config.origin.lat_deg, config.origin.lon_deg, config.origin.alt_m)
        self.map_origin = o
        self.clock_offset_s = None if inputs.paced else 0.0
        self.t_first_s: float | None = None  # data time of the first measurement (paced inputs)
        self.propagator = PosePropagator(
            inputs.T_vehicle_imu, reset_jump_m=config.mavlink.reset_jump_m, max_age_s=config.mavlink.max_propagation_s
        )
        self.output = MavlinkOutput(
            config.mavlink,
            o,
            self.propagator.sample,
            clock_offset_s=0.0,
            on_autopilot_restart=lambda: self.propagator.force_reset("autopilot_restart"),
        )
        self.link: MavlinkLink | None = None
        self.counters: collections.Counter = collections.Counter()
        self.latency_s: collections.deque = collections.deque(maxlen=RECORD_LEN)  # newest input -> write
        self.estimate_age_s: collections.deque = collections.deque(maxlen=RECORD_LEN)  # estimate capture -> write
        self.intervals_s: collections.deque = collections.deque(maxlen=RECORD_LEN)  # between pose writes
        self._write_times_s: collections.deque = collections.deque(maxlen=200)  # the newest pose writes
        self.output_log: list | None = [] if record_output else None  # (t_s, T_map_vehicle, quality)
        self.estimate_log: list | None = [] if record_output else None  # (name, t_s, T_map_vehicle, quality)
        self.workers: dict[str, EstimatorWorker] = {}
        self.active: str | None = None
        self.restarts: collections.Counter = collections.Counter()
        self.given_up: set[str] = set()
        self.ready_sent = False
        self.finished = asyncio.Event()
        self._stop: asyncio.Event | None = None
        self._imu_pending: collections.defaultdict = collections.defaultdict(lambda: collections.deque(maxlen=2000))
        self._t_first_data_s: float | None = None
        self._last_frame_s: dict[str, float] = {}  # per camera: the last frame given to an estimator
        self._last_fed_s: dict[str, float] = {}  # per estimator: data time of the last job it was given
        self._waiting_frames: collections.defaultdict = collections.defaultdict(dict)  # estimator -> camera -> frame
        self._last_good_estimate_s: float | None = None  # of the active estimator
        self._good_since_s: dict[str, float | None] = {}  # per estimator: start of its run of good estimates
        self._last_good_s: dict[str, float] = {}  # per estimator
        self._last_data_mono_s = -np.inf
        self._last_link_tick_s = -np.inf
        self._unhealthy_since_s: float | None = None
        self._last_write_s: float | None = None
        self._last_trusted_write_s: float | None = None
        self._last_kind_mono_s: dict[str, float] = {}
        self._ready_s: float | None = None
        self._watchdog_fed = True
        self._restarting: set[str] = set()  # estimators whose dead process is being made again
        self._restart_tasks: set[asyncio.Future] = set()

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
        handlers = {signal.SIGTERM: self._stop.set, signal.SIGINT: self._stop.set, signal.SIGHUP: self._on_sighup}
        for sig, handler in handlers.items():
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, handler)
        self.link = MavlinkLink(self.config.mavlink)
        self.output.map_frame.geodetic_to_enu(self.map_origin.lat_deg, self.map_origin.lon_deg)  # PROJ set-up: ~0.4 s
        log.info("estimators: primary %s, fallback %s", self.primary, self.fallback)
        for name in sorted({self.primary, self.fallback} - {"none"}):  # seconds each: before the tasks
            await self._add_worker(name)
            if self._stop.is_set():  # SIGTERM during start-up
                self._close_workers()
                return 0
        self._start_estimator(self.primary)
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

    def _on_sighup(self) -> None:
        """SIGHUP (a closed terminal, `systemctl kill -s HUP`) is ignored: the config is read once, at
        start; a reload mid-mission would re-initialise the estimator. Restart the daemon to apply one."""
        self.counters["sighup_ignored"] += 1
        log.warning("SIGHUP ignored: the config is read only at start (restart the daemon to apply a change)")

    async def _main_loop(self) -> None:
        """Supervision tick: health, estimator fallback, sd_notify."""
        interval = min(self.notifier.watchdog_interval_s, 0.5)
        while not self._stop.is_set():
            if self.finished.is_set():
                break
            self._update_health()
            if not self.ready_sent and self._sensors_up() and self.output.target_system is not None:
                self.ready_sent = self.notifier.notify(ready=1, status="sensors and link up") or True
                self._ready_s = time.monotonic()
                log.info("ready: sensors and autopilot link up")
            if self.ready_sent and self._feed_watchdog():
                self.notifier.notify(watchdog=1)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stop.wait(), interval)

    async def _shutdown(self, tasks: dict) -> None:
        self.notifier.notify(stopping=1)
        everything = [*tasks.values(), *self._restart_tasks]
        for task in everything:
            task.cancel()
        await asyncio.wait(everything, timeout=1.0)
        self._close_workers()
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
        """The primary estimator's own sensor (any data for one without) delivered in the last 2 s."""
        worker = self.workers.get(self.primary)
        last = self._last_data_mono_s if worker is None else self._last_kind_mono_s.get(worker.sensor, -np.inf)
        return time.monotonic() - last < 2.0

    def healthy(self) -> bool:
        """The daemon is doing its job: data arriving, MAVLink loop running, no task given up."""
        link_alive = time.monotonic() - self._last_link_tick_s < 1.0
        return time.monotonic() - self._last_data_mono_s < 2.0 and link_alive and not self.given_up

    def navigating(self, now_s: float) -> bool:
        """A trusted position went out within daemon.watchdog_no_position_s (counted from READY=1
        until the first one)."""
        limit_s = self.config.daemon.watchdog_no_position_s
        since_s = max(self._last_trusted_write_s or -np.inf, self._ready_s or -np.inf)
        return limit_s is None or now_s - since_s < limit_s

    def _feed_watchdog(self) -> bool:
        """WATCHDOG=1 while healthy and navigating; says so, once, when it stops and when it resumes."""
        feed = self.healthy() and self.navigating(time.monotonic())
        if feed != self._watchdog_fed:
            self._watchdog_fed = feed
            if feed:
                log.warning("healthy and navigating again: feeding the systemd watchdog")
            else:
                self.counters["watchdog_starved"] += 1
                log.error(
                    "%s: no longer feeding the systemd watchdog (systemd restarts the daemon)",
                    f"no trusted position sent for {self.config.daemon.watchdog_no_position_s:.0f} s"
                    if self.healthy()
                    else "unhealthy (no data, MAVLink loop stalled or a task given up)",
                )
        return feed

    def estimator_healthy(self) -> bool:
        last = self._last_good_estimate_s
        return last is not None and self.data_now() - last < self.config.daemon.estimator_timeout_s

    def _update_health(self) -> None:
        self._take_back_primary()
        self._hand_over()
        healthy = self.estimator_healthy()
        self.output.set_estimator_healthy(healthy)
        now = time.monotonic()
        if healthy or self._last_good_estimate_s is None:
            self._unhealthy_since_s = None
            return
        self._unhealthy_since_s = self._unhealthy_since_s or now
        fallback = self.fallback
        if fallback not in ("none", self.active) and now - self._unhealthy_since_s > 1.0:
            log.warning("estimator %s unhealthy: falling back to %s", self.active, fallback)
            self._start_estimator(fallback)
            self._unhealthy_since_s = None

    def _take_back_primary(self) -> None:
        """Back to the primary once it has delivered good estimates for estimator.recover_s on end. It
        kept running on the scans meanwhile, so it is not re-initialised; the propagator counts the
        change of estimator as a reset."""
        primary, now = self.primary, self.data_now()
        since = self._good_since_s.get(primary)
        if self.active == primary or since is None or primary not in self.workers:
            return
        fresh = now - self._last_good_s[primary] < self.config.estimator.handover_s  # else it is handed over again
        if fresh and now - since >= self.config.estimator.recover_s:
            log.warning(
                "estimator %s healthy again for %.1f s: switching back from %s", primary, now - since, self.active
            )
            self.active = primary
            self.counters["estimator_taken_back"] += 1

    def _hand_over(self) -> None:
        """The primary without a trusted estimate for estimator.handover_s (the fallback for
        daemon.estimator_timeout_s: back to the primary is otherwise `_take_back_primary`'s, so
        two late estimators do not trade places) gives way to the other one if that has had one
        within handover_s. It has been running all along, so it is not re-initialised; the
        propagator counts the change as a reset. One never trusted yet is given
        daemon.estimator_timeout_s from the first measurement."""
        if self.active is None or self._t_first_data_s is None:
            return
        now, handover_s, timeout_s = (
            self.data_now(),
            self.config.estimator.handover_s,
            self.config.daemon.estimator_timeout_s,
        )
        untrusted_s = now - self._last_good_s.get(self.active, self._t_first_data_s + timeout_s)
        if untrusted_s < (handover_s if self.active == self.primary else timeout_s):
            return
        for name in (self.fallback, self.primary):
            last = self._last_good_s.get(name, -np.inf)
            if name != self.active and name in self.workers and now - last < handover_s:
                log.warning(
                    "estimator %s: no trusted estimate for %.1f s: handing over to %s", self.active, untrusted_s, name
                )
                self.active, self._last_good_estimate_s = name, last
                self.counters["estimator_handovers"] += 1
                return

    def _track_health(self, name: str, t_s: float, good: bool) -> None:
        if not good:
            self._good_since_s[name] = None
            return
        gap_s = t_s - self._last_good_s.get(name, -np.inf)
        if self._good_since_s.get(name) is None or gap_s > self.config.estimator.handover_s:
            self._good_since_s[name] = t_s
        self._last_good_s[name] = t_s

    def _make_worker(self, name: str) -> EstimatorWorker:
        """The factory's estimator in a thread, else (the factory gives None) the configured one."""
        estimator = None if self.estimator_factory is None else self.estimator_factory(name)
        if estimator is not None:
            return EstimatorWorker(name, estimator)
        if self.config.daemon.estimator_process:  # the primary first when both want the CPU
            niceness = 0 if name == self.primary else FALLBACK_NICENESS
            return ProcessEstimatorWorker(name, self.config, self.inputs, niceness)
        return EstimatorWorker(name, get_estimator(name, self.config, self.inputs))

    async def _add_worker(self, name: str) -> None:
        """Make the worker in a thread, so SIGTERM is heard while an estimator process starts up."""
        stop = self._stop or asyncio.Event()
        making = asyncio.get_running_loop().run_in_executor(None, self._make_worker, name)
        stopping = asyncio.ensure_future(stop.wait())
        await asyncio.wait([making, stopping], return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
        if not making.done():
            making.add_done_callback(_stop_unwanted_worker)
            return
        try:
            self.workers[name] = making.result()
        except Exception as exc:
            log.error("estimator %s unavailable: %r", name, exc)
            self.counters[f"estimator_unavailable_{name}"] += 1

    def _close_workers(self) -> None:
        for worker in self.workers.values():
            worker.stop()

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
        self._t_first_data_s = m.t_s if self._t_first_data_s is None else self._t_first_data_s
        kind = type(m).__name__
        self._last_kind_mono_s[kind] = self._last_data_mono_s
        self.counters[kind] += 1
        if isinstance(m, ImuSample):
            self.propagator.add_imu(m)
        if isinstance(m, (ImuSample, AttitudeSample)):  # the IMU's own attitude levels the satellite view
            for name in self.workers:
                self._imu_pending[name].append(m)
            if isinstance(m, ImuSample):
                self._on_imu(m)
        elif kind in JOB_OF and (not isinstance(m, CameraFrame) or self._frame_wanted(m)):
            self._on_measurement(m, kind)

    def _on_measurement(self, m, kind: str) -> None:
        """A scan or frame to every estimator that takes it (each keeps running, whether it is the
        active one or not, to be handed over to)."""
        workers = [w for w in self.workers.values() if w.sensor == kind]
        if not workers:
            self.counters[f"{JOB_OF[kind]}_no_estimator"] += 1
        for worker in workers:
            if kind == "CameraFrame" and worker.busy:
                self._wait(worker, m)
            else:
                self._feed(worker, JOB_OF[kind], m)

    def _wait(self, worker: EstimatorWorker, frame: CameraFrame) -> None:
        """A frame for a busy estimator waits, the newest of each camera, its turn at the next IMU
        sample the estimator is free (a synchronised rig's frames arrive together: without the wait
        only the first camera's would ever be taken); the one it replaces is counted dropped."""
        waiting = self._waiting_frames[worker.name]
        if frame.camera in waiting:
            self.counters["frame_dropped_busy"] += 1
        waiting[frame.camera], self._last_frame_s[frame.camera] = frame, frame.t_s

    def _frame_wanted(self, frame: CameraFrame) -> bool:
        """Each camera thinned to estimator.visual.frame_rate_hz."""
        period_s = 1.0 / self.config.estimator.visual.frame_rate_hz
        return frame.t_s - self._last_frame_s.get(frame.camera, -np.inf) >= period_s - 1e-6

    def _on_imu(self, sample: ImuSample) -> None:
        """A camera-driven estimator's estimates come with the IMU: when it is free it gets the
        longest-waiting frame, else the IMU every INERTIAL_BATCH_S."""
        for worker in self.workers.values():
            if worker.sensor != "CameraFrame" or worker.busy:
                continue
            waiting = self._waiting_frames[worker.name]
            if waiting and worker.initialized:
                self._feed(worker, "frame", waiting.pop(min(waiting, key=lambda cam: waiting[cam].t_s)))
            elif sample.t_s - self._imu_pending[worker.name][0].t_s >= INERTIAL_BATCH_S:
                self._feed(worker, "inertial", sample)

    def _feed(self, worker: EstimatorWorker, job: str, m) -> None:
        if worker.busy:
            self.counters[f"{job}_dropped_busy"] += 1
            return
        self._restart_after_silence(worker, m.t_s)
        if not worker.initialized:
            start = self._initial_pose(m.t_s)
            if start is None:
                self.counters[f"{job}_waiting_initial_pose"] += 1
                return
            T0, cov0 = start
            init = worker.submit("initialize", m.t_s, T0, self._initial_velocity(m.t_s), cov0)
            init.add_done_callback(lambda f, w=worker: self._log_failure(f, w))
            worker.initialized = True
            self._imu_pending[worker.name].clear()
            return
        imu = list(self._imu_pending.pop(worker.name, ()))
        if isinstance(m, CameraFrame):
            self._last_frame_s[m.camera] = m.t_s
            self.counters[f"frame_to_{worker.name}_{m.camera}"] += 1
        future = worker.submit(job, imu) if job == "inertial" else worker.submit(job, imu, m)
        future.add_done_callback(lambda f, w=worker: self._on_estimates(w, f))

    def _restart_after_silence(self, worker: EstimatorWorker, t_s: float) -> None:
        """An estimator that is not the active one and whose sensor was silent for more than
        daemon.estimator_timeout_s (a LiDAR unplugged) is re-initialised from the output pose, not
        left to resume across the gap (KISS-ICP loses its heading across 9 s)."""
        gap_s = t_s - self._last_fed_s.get(worker.name, t_s)
        self._last_fed_s[worker.name] = t_s
        if worker.initialized and worker.name != self.active and gap_s > self.config.daemon.estimator_timeout_s:
            log.warning("estimator %s: no data for %.1f s: re-initialised from the output", worker.name, gap_s)
            worker.initialized = False
            self.counters["reinit_after_silence"] += 1

    def _initial_pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray | None] | None:
        """At (re)initialisation: the pose and its covariance (contract order; None: the estimator's
        own start prior) from the last trusted output, else the autopilot's GPS or config, else (a
        restarted estimator without GPS) the last trusted estimate moved on at its velocity, if it is
        at most daemon.reinit_max_age_s old. An estimator taking over from another's output starts
        as uncertain as that output (a Coastal-KISS restarted from the cameras' pose 8 m off gated
        every registration at 10 sigma)."""
        pose = self.propagator.sample(t_s)
        if pose is not None and pose.quality > 0:
            return pose.T_map_vehicle, pose.cov_6x6
        T = self.output.initial_T_map_vehicle()
        anchor = self.propagator.anchor
        if T is not None:
            return T, None
        if anchor is None or anchor.quality <= 0:
            return None
        age_s = t_s - anchor.t_s
        if not 0.0 <= age_s <= self.config.daemon.reinit_max_age_s:
            return None
        T = np.array(anchor.T_map_vehicle, dtype=float, copy=True)
        T[:3, 3] += np.asarray(anchor.velocity_map_mps, dtype=float) * age_s
        cov = np.array(anchor.cov_6x6, dtype=float, copy=True)
        cov[:3, :3] += np.eye(3) * (self.propagator.velocity_noise_mps * age_s) ** 2
        self.counters["reinit_from_last_estimate"] += 1
        log.warning("re-initialising from the last trusted estimate, %.1f s old, moved on at its velocity", age_s)
        return T, cov

    def _initial_velocity(self, t_s: float) -> np.ndarray | None:
        """With the initial pose, from the same source (_initial_pose): the velocity [m/s, map ENU] of
        the trusted output, else the autopilot's while its GPS is good, else the last trusted
        estimate's; None if none (the estimator then starts from rest)."""
        pose = self.propagator.sample(t_s)
        if pose is not None and pose.quality > 0:
            return np.asarray(pose.velocity_map_mps, dtype=float)
        v = self.output.initial_velocity_map_mps()
        anchor = self.propagator.anchor
        if v is not None or anchor is None or anchor.quality <= 0:
            return v
        return np.asarray(anchor.velocity_map_mps, dtype=float)

    def _log_failure(self, future: asyncio.Future, worker: EstimatorWorker) -> None:
        if future.cancelled() or future.exception() is None:
            return
        if isinstance(future.exception(), EstimatorDied):
            self._on_worker_died(worker, future.exception())
            return
        log.error("estimator call failed: %r", future.exception())
        self.counters["estimator_errors"] += 1

    def _on_worker_died(self, worker: EstimatorWorker, why: Exception) -> None:
        """Drop the dead worker (its scans are counted as scan_no_estimator meanwhile) and make it
        again with backoff; it is re-initialised like a new one (see _initial_pose)."""
        if self.workers.get(worker.name) is not worker:
            return  # already handled
        if self._stop is not None and self._stop.is_set():  # stopped under a call in flight: not a death
            log.debug("estimator %s stopped during a call", worker.name)
            return
        del self.workers[worker.name]
        self._good_since_s[worker.name] = None
        self.restarts[f"estimator-{worker.name}"] += 1
        n = self.restarts[f"estimator-{worker.name}"]
        delay_s = min(WORKER_RESTART_S[0] * 2 ** (n - 1), WORKER_RESTART_S[1])
        log.error("%s; restarting it in %.0f s (restart %d)", why, delay_s, n)
        self._restarting.add(worker.name)
        self._restart_tasks.add(asyncio.ensure_future(self._restart_worker(worker.name, delay_s)))

    async def _restart_worker(self, name: str, delay_s: float) -> None:
        loop = asyncio.get_running_loop()
        while not self._stop.is_set():
            await asyncio.sleep(delay_s)
            try:  # seconds of start-up (imports, map): off the event loop
                worker = await loop.run_in_executor(None, self._make_worker, name)
            except Exception as exc:
                delay_s = min(2 * delay_s, WORKER_RESTART_S[1])
                log.error("estimator %s could not be restarted (%r); trying again in %.0f s", name, exc, delay_s)
                continue
            self.workers[name] = worker
            self._restarting.discard(name)
            log.warning("estimator %s restarted", name)
            return

    def _on_estimates(self, worker: EstimatorWorker, future: asyncio.Future) -> None:
        if future.cancelled():
            return
        if isinstance(future.exception(), EstimatorDied):
            self._on_worker_died(worker, future.exception())
            return
        if future.exception() is not None:
            self.counters["estimator_errors"] += 1
            log.error("estimator %s failed on a job: %r", worker.name, future.exception())
            self._good_since_s[worker.name] = None
            return
        estimates = future.result() or []
        for estimate in estimates:
            self._track_health(worker.name, estimate.t_s, estimate.quality > 0)
            if self.estimate_log is not None:
                self.estimate_log.append((worker.name, estimate.t_s, estimate.T_map_vehicle, estimate.quality))
        self._hand_over()
        if worker.name != self.active:
            return
        for estimate in estimates:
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
        sent = self.output.last_sent
        if sent is None:
            return
        pose, quality = sent["pose"], sent["quality"]
        offset = self.clock_offset_s or 0.0
        self.latency_s.append(write_s - (pose.newest_input_t_s + offset))
        self.estimate_age_s.append(write_s - (pose.anchor_t_s + offset))
        if self._last_write_s is not None:
            self.intervals_s.append(write_s - self._last_write_s)
        self._last_write_s = write_s
        self._write_times_s.append(write_s)
        if quality > 0:
            self._last_trusted_write_s = write_s
        if self.output_log is not None:
            self.output_log.append((pose.t_s, pose.T_map_vehicle, quality))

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
            "sources": dict(self.inputs.counters),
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


def _stop_unwanted_worker(making: asyncio.Future) -> None:
    """A worker finished starting after the daemon was told to stop: stop it too."""
    if not making.cancelled() and making.exception() is None:
        making.result().stop()


# ----- CLI ----------------------------------------------------------------------------------------


def add_arguments(parser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="config.yaml (defaults when omitted); the autopilot link is its mavlink.endpoint "
        "(default udpout:127.0.0.1:14550), e.g. serial:/dev/ttyAMA0:921600 on a boat",
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--replay", type=Path, metavar="DIR", help="replay a recording directory at real time")
    source.add_argument(
        "--sim", metavar="PRESET", help="simulate a preset mission (rendered first, then replayed at real time)"
    )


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
    if problems := sensor_problems(config, inputs):
        log.error("%s", "; ".join(problems))
        return 2
    exit_now(asyncio.run(Daemon(config, inputs).run()))


def sensor_problems(config: Config, inputs: Inputs) -> list[str]:
    """The chosen estimators' sensors missing from the inputs (a recording without them)."""
    needs = {"coastal-kiss": (inputs.lidar, "LiDAR stream"), "visual": (bool(inputs.cameras), "camera stream")}
    roles = estimator_roles(config.estimator, inputs.lidar, bool(inputs.cameras))
    return [
        f"estimator.{key} = {getattr(config.estimator, key)!r}: the inputs have no {needs[name][1]}"
        for key, name in roles.items()
        if name in needs and not needs[name][0]
    ]


def exit_now(code: int) -> None:
    """Leave without the interpreter's module teardown (over a second with gtsam/scipy/numba loaded):
    everything the daemon owns is closed by then, and SIGTERM must end the process within 2 s."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
