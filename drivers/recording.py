"""Recording directories (simulated or recorded missions): recording.yaml and its streams.

```
recording.yaml   RecordingMeta
lidar.pcap + lidar.json (or lidar.osf)   Ouster packets; host_s = column timestamp * 1e-9 + clock.offset_s
                 (clock.kind: host = already host time, offset 0; sensor = since the LiDAR's
                 power-up; ptp = an epoch clock other than the host's, e.g. PTP in TAI)
imu.sbg          sbgECom byte stream; host_s = offset_s + scale * unwrapped(device_us) * 1e-6
camN.mp4 + camN_times.txt, camchain.yaml, camN_labels/
truth.tum        reference T_map_vehicle, host seconds (simulations)
map.tif          the coastline map (overhead view) the mission uses
```
`open_recording(dir)` reads it through the real parsers (drivers.ouster, drivers.sbg).
"""

from __future__ import annotations

import heapq
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from companion.frames import GeodeticOrigin
from companion.types import CameraFrame

if TYPE_CHECKING:
    from companion.coastline_map import CoastlineMap

log = logging.getLogger(__name__)
RECORDING_VERSION = 1
META_FILE = "recording.yaml"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _check_4x4(value):
    T = np.asarray(value, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_vehicle_sensor must be a finite 4x4 matrix, got shape {T.shape}")
    return value


Matrix4 = Annotated[list[list[float]], AfterValidator(_check_4x4)]


class ClockMap(_Model):
    """host_s = offset_s + scale * device_us * 1e-6 (device time unwrapped, first sample = wrap 0)."""

    offset_s: float
    scale: float = Field(1.0, gt=0.5, lt=1.5)


class LidarClock(_Model):
    """host_s = column timestamp [ns] * 1e-9 + offset_s.

    kind: `host` = the column timestamps are already host seconds (the simulator and `companion
    record` write them so; offset_s must be 0); `sensor` = seconds since the LiDAR's power-up (its
    internal oscillator, what Ouster's own tools record by default); `ptp` = an epoch clock other than
    the host's (PTP, GPS sync pulse; PTP counts TAI, 37 s ahead of UTC)."""

    kind: Literal["host", "sensor", "ptp"] = "host"
    offset_s: float = 0.0

    @model_validator(mode="after")
    def _host_has_no_offset(self) -> LidarClock:
        if not np.isfinite(self.offset_s):
            raise ValueError(f"offset_s must be finite, got {self.offset_s}")
        if self.kind == "host" and self.offset_s != 0.0:
            raise ValueError(
                f"offset_s is {self.offset_s} but kind host means the timestamps are already host time: "
                "set kind sensor or ptp"
            )
        return self


class LidarStream(_Model):
    file: str
    metadata: str | None = None
    format: Literal["pcap", "osf"] = "pcap"
    T_vehicle_sensor: Matrix4
    clock: LidarClock = LidarClock()  # absent in older recordings: host clock


class ImuStream(_Model):
    file: str
    format: Literal["sbgecom"] = "sbgecom"
    T_vehicle_sensor: Matrix4
    clock: ClockMap


class CameraStream(_Model):
    model_config = ConfigDict(extra="allow")  # the renderer may add keys (times, label_every, ...)
    name: str
    file: str
    camchain: str
    labels_dir: str | None = None
    T_vehicle_sensor: Matrix4


class Streams(_Model):
    lidar: LidarStream | None = None
    imu: ImuStream | None = None
    cameras: list[CameraStream] = []


class OriginMeta(_Model):
    lat_deg: float = Field(ge=-90, le=90)
    lon_deg: float = Field(ge=-180, le=180)
    alt_m: float = 0.0


class MapMeta(_Model):
    path: str  # relative to the recording, or 'builtin:<preset>'
    resolution_m: float = Field(gt=0)
    edge: Literal["waterline", "overhead"] | None = None  # None: what the map file says


class RecordingMeta(_Model):
    version: int = RECORDING_VERSION
    seed: int | None = None
    preset: str | None = None
    origin: OriginMeta
    map: MapMeta
    duration_s: float = Field(ge=0)
    t0_s: float
    truth: str | None = "truth.tum"
    streams: Streams = Streams()
    stats: dict[str, float] = {}  # generator's summary (route, motion), informative only

    def save(self, directory: Path) -> None:
        text = yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False, default_flow_style=None)
        (Path(directory) / META_FILE).write_text(text)


class Recording:
    """A recording directory; every stream accessor returns an iterator over typed measurements."""

    def __init__(self, directory: str | Path, meta: RecordingMeta):
        self.dir, self.meta = Path(directory), meta

    def lidar_scans(self):
        """LidarScans in host time (the stream's clock applied), in file order."""
        from drivers.ouster import read_scans

        lidar = self.meta.streams.lidar
        if lidar is None:
            return iter(())
        metadata = self.dir / lidar.metadata if lidar.metadata else None
        return read_scans(self.dir / lidar.file, metadata, offset_s=lidar.clock.offset_s)

    def imu_samples(self):
        """ImuSample / MagSample / AttitudeSample in host time, in file order."""
        from drivers.sbg import DeviceClock, read_sbg_measurements

        imu = self.meta.streams.imu
        if imu is None:
            return iter(())
        return read_sbg_measurements(self.dir / imu.file, DeviceClock.fixed(imu.clock.offset_s, imu.clock.scale))

    def camera(self, name: str) -> CameraStream:
        cam = next((c for c in self.meta.streams.cameras if c.name == name), None)
        if cam is None:
            raise KeyError(f"no camera {name!r} in {self.dir}; cameras: {[c.name for c in self.meta.streams.cameras]}")
        return cam

    def camera_frames(self, name: str) -> Iterator[CameraFrame]:
        cam = self.camera(name)
        times = _camera_times(self.dir, cam)
        capture = cv2.VideoCapture(str(self.dir / cam.file))
        try:
            for index, t_s in enumerate(times):
                ok, image = capture.read()
                if not ok:
                    log.warning("%s: video ended after %d of %d frames", cam.file, index, len(times))
                    return
                yield CameraFrame(float(t_s), float(t_s), name, image, index)
        finally:
            capture.release()

    def camera_labels(self, name: str) -> Iterator[tuple[float, int, np.ndarray]]:
        """(t_s, frame index, label image (H, W) uint8) of the frames that have a ground-truth label
        image (the simulator writes one every label_every frames), in order."""
        cam = self.camera(name)
        if cam.labels_dir is None:
            raise KeyError(f"camera {name!r} in {self.dir} has no labels_dir (ground-truth labels)")
        for index, t_s in enumerate(_camera_times(self.dir, cam)):
            path = self.dir / cam.labels_dir / f"{index:06d}.png"
            labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
            if labels is not None:
                yield float(t_s), index, labels

    def truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_s (N,), T_map_vehicle (N, 4, 4)) of the reference trajectory."""
        from companion.eval.trajectory import read_tum

        if not self.meta.truth:
            raise FileNotFoundError(f"{self.dir} has no reference trajectory")
        traj = read_tum(self.dir / self.meta.truth)
        return traj.t_s, traj.T

    def coastline_map(
        self, resolve_builtin: Callable[[str, int | None, float], CoastlineMap] | None = None
    ) -> CoastlineMap:
        """The recording's coastline map from its GeoTIFF, its edge (waterline / overhead) as
        recording.yaml's map.edge says, else as the file says.

        A `builtin:<preset>` map (a simulator preset's world, not a file) is resolved above this
        driver: `resolve_builtin(preset, seed, duration_s)` builds it, and
        `companion.recording_map.recording_coastline_map(rec)` passes the simulator's."""
        from companion.coastline_map import CoastlineMap

        ref = self.meta.map.path
        if ref.startswith("builtin:"):
            if resolve_builtin is None:
                raise ValueError(
                    f"{self.dir}: map {ref!r} is a simulator preset's built-in map, not a file; "
                    "open it with companion.recording_map.recording_coastline_map"
                )
            cmap = resolve_builtin(ref.split(":", 1)[1], self.meta.seed, self.meta.duration_s)
        else:
            origin = GeodeticOrigin(self.meta.origin.lat_deg, self.meta.origin.lon_deg, self.meta.origin.alt_m)
            cmap = CoastlineMap.from_geotiff(self.dir / ref, origin)
        if self.meta.map.edge is not None:
            cmap.edge = self.meta.map.edge
        return cmap

    def measurements(self) -> Iterator:
        """All streams merged in host-time order (LidarScan by its first column time)."""
        streams = [self.lidar_scans(), self.imu_samples()]
        streams += [self.camera_frames(c.name) for c in self.meta.streams.cameras]
        return heapq.merge(*streams, key=lambda m: m.t_s)


def _camera_times(directory: Path, cam: CameraStream) -> np.ndarray:
    times_file = getattr(cam, "times", None) or f"{cam.name}_times.txt"
    return np.loadtxt(directory / times_file, ndmin=1)


def load_meta(directory: str | Path) -> RecordingMeta:
    """recording.yaml, validated; a ValueError of one line naming the file and its problems otherwise."""
    path = Path(directory) / META_FILE
    try:
        return RecordingMeta.model_validate(yaml.safe_load(path.read_text(encoding="utf-8")))
    except (yaml.YAMLError, ValueError) as exc:  # ValueError: pydantic's ValidationError, UnicodeDecodeError
        raise ValueError(f"{path}: invalid recording metadata: {_one_line(exc)}") from None


def _one_line(exc: Exception) -> str:
    if hasattr(exc, "errors"):  # pydantic's ValidationError: key path and message of each problem
        return "; ".join(f"{'.'.join(map(str, e['loc'])) or '<top level>'}: {e['msg']}" for e in exc.errors())
    return " ".join(str(exc).split())


def open_recording(directory: str | Path) -> Recording:
    """Open a recording directory; raises FileNotFoundError / ValueError on a bad one."""
    return Recording(directory, load_meta(directory))
