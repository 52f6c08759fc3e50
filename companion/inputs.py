"""Where the daemon's measurements come from: live drivers, a recording replayed at real time, or
a simulated mission; and the asyncio plumbing that carries them (a blocking iterator in a thread,
several sources merged, a live source retried while it fails)."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import logging
import threading
import time
from collections.abc import AsyncIterable, AsyncIterator, Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.config import Config
from companion.frames import GeodeticOrigin

log = logging.getLogger("companion.daemon")
SOURCE_RETRY_S = (0.5, 5.0)  # a failed live source is made again after 0.5 s, doubling to 5 s


@dataclass
class Inputs:
    """Where the measurements come from and what the estimators need to know about the vehicle."""

    measurements: Callable[[], AsyncIterator]  # called again when the source task is restarted
    paced: bool  # True: t_s is a recording/simulation clock, replay at real time
    finite: bool  # True: the daemon stops when the data ends
    coastline_map: object | None = None
    T_vehicle_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_vehicle_imu: np.ndarray | None = None
    lidar: bool = True  # a LiDAR delivers scans
    cameras: dict = field(default_factory=dict)  # name -> (drivers.camera.CameraModel, T_vehicle_optical)
    truth: Callable[[float], np.ndarray | None] | None = None  # data time -> T_map_vehicle (sim/replay)
    origin: GeodeticOrigin | None = None  # map origin when the data brings its own
    counters: collections.Counter = field(default_factory=collections.Counter)  # source retries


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
    from companion.replay_visual import camera_models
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
        lidar=streams.lidar is not None,
        cameras=camera_models(rec),
        truth=truth,
        origin=GeodeticOrigin(float(o.lat_deg), float(o.lon_deg), float(o.alt_m)),
    )


def sim_inputs(preset: str, config: Config, out_dir: Path | None = None, **overrides) -> Inputs:
    """A simulated preset mission (companion.sim; `overrides` of its SimConfig, e.g. duration_s),
    rendered into out_dir (a temporary directory when None) ahead of the run, then replayed at real
    time like a recording."""
    import sys

    from companion.sim.config import load_sim_config
    from companion.sim.progress import SimProgress, warn_camera_cost
    from companion.sim.recording import write_recording

    sim_config = load_sim_config(preset, **overrides)
    if out_dir is None:
        import tempfile

        out_dir = Path(tempfile.mkdtemp(prefix=f"companion-sim-{preset}-"))
    log.info("simulating %s (%.0f s) into %s", preset, sim_config.duration_s, out_dir)
    warn_camera_cost(sim_config)
    with SimProgress(sim_config, enabled=sys.stderr.isatty()) as progress:
        write_recording(sim_config, out_dir, progress=progress)
    return replay_inputs(out_dir, config)


def live_inputs(config: Config) -> Inputs:
    """Live sensors: the SBG IMU (drivers.sbg), the Ouster over UDP (drivers.ouster) and the
    cameras (drivers.camera; those with a camchain are calibrated for the visual estimator)."""
    from companion.coastline_map import get_coastline_map
    from drivers.camera import get_camera_source, load_camchain

    sources: dict[str, Callable[[], AsyncIterable]] = {}
    if config.sensors.imu.enabled:
        from drivers.sbg import get_sbg_source

        sources["imu"] = lambda: get_sbg_source(config.sensors.imu)
    if config.sensors.lidar.enabled:
        from drivers.ouster import OusterUdpSource

        sources["lidar"] = lambda: OusterUdpSource(config.sensors.lidar)
    for cam in config.sensors.cameras:
        sources[cam.name] = functools.partial(get_camera_source, cam)
    counters: collections.Counter = collections.Counter()
    return Inputs(
        measurements=lambda: merge_async([retrying(name, make, counters) for name, make in sources.items()]),
        counters=counters,
        paced=False,
        finite=False,
        coastline_map=get_coastline_map(config),
        T_vehicle_lidar=config.sensors.lidar.T_vehicle_sensor.matrix(),
        T_vehicle_imu=config.sensors.imu.T_vehicle_sensor.matrix(),
        lidar=config.sensors.lidar.enabled,
        cameras={
            c.name: (load_camchain(c.camchain)[c.camchain_key], c.T_vehicle_sensor.matrix())
            for c in config.sensors.cameras
            if c.camchain is not None
        },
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


async def retrying(name: str, make: Callable[[], AsyncIterable], counters: collections.Counter) -> AsyncIterator:
    """A live source that does not end: when it fails (a LiDAR unreachable, a serial port unplugged)
    or ends, it is made again after SOURCE_RETRY_S (doubling), for as long as the daemon runs. One
    warning per outage, one line when it delivers again; every attempt is counted."""
    wait_s, down_since_s = SOURCE_RETRY_S[0], None
    while True:
        try:
            async with contextlib.aclosing(aiter_of(make())) as items:
                async for item in items:
                    if down_since_s is not None:
                        log.warning("%s: back after %.1f s", name, time.monotonic() - down_since_s)
                        down_since_s, wait_s = None, SOURCE_RETRY_S[0]
                    yield item
            why = "the source ended"
        except Exception as exc:  # anything a driver raises is an outage to ride out, not a crash
            why = f"{type(exc).__name__}: {exc}"
        counters[f"{name}_retries"] += 1
        if down_since_s is None:
            down_since_s = time.monotonic()
            log.warning("%s: %s; retrying every %.1f-%.0f s until it is back", name, why, *SOURCE_RETRY_S)
        else:
            log.debug("%s: still down (%s)", name, why)
        await asyncio.sleep(wait_s)
        wait_s = min(2 * wait_s, SOURCE_RETRY_S[1])


async def aiter_of(source: AsyncIterable) -> AsyncIterator:
    """An async generator over any async iterable (so it can be closed with aclosing)."""
    async for item in source:
        yield item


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


def get_inputs(config: Config, replay: Path | None = None, sim: str | None = None) -> Inputs:
    if replay is not None:
        return replay_inputs(replay, config)
    if sim is not None:
        return sim_inputs(sim, config)
    return live_inputs(config)
