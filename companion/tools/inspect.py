"""`companion inspect PATH [--metadata JSON] [--json]`: what a recording, pcap/OSF or sbgECom file holds.

Per stream: message counts by type, rate, time span, gaps (intervals over 1.5 median periods, i.e.
at least one lost sample), partial scans, CRC and framing errors, and its clock: which clock the
timestamps are on (companion.clocks) and the time span on it (in a recording: in host seconds, each
stream's clock map applied). Printed as a table, or as JSON with --json; WARNING lines (and the
summary's "warnings") say when the LiDAR's timestamps are not host time, or when the IMU or truth
does not overlap the LiDAR in time. Exit status 0 when every stream reads cleanly (warnings or not),
1 when a stream has errors, 2 when PATH is unusable.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml

from companion.clocks import Span, classify_lidar_clock, describe_time_s, lidar_clock_warning, span_warning

LIDAR_SUFFIXES = {".pcap", ".osf"}
SBG_SUFFIXES = {".sbg", ".bin"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov"}
_SBG_TIME_WRAP_US = 1 << 32
_LIDAR_ERRORS = (
    "partial_scans",
    "dropped_packets",
    "dropped_frames",
    "frame_gaps",
    "bad_packets",
    "crc_errors",
    "metadata_mismatch",
    "open_errors",
    "read_errors",
    "empty_frames",
)
_SBG_ERRORS = ("bad_crc", "bad_etx", "bad_length", "skipped_bytes", "short_payload", "unknown_logs", "truncated_bytes")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="recording directory, .pcap/.osf (+ JSON), .sbg file or video")
    parser.add_argument("--metadata", help="Ouster metadata JSON for a pcap (default: PATH.json)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if not path.exists():
        print(f"companion inspect: {path}: no such file or directory", file=sys.stderr)
        return 2
    summary = inspect_path(path, args.metadata)
    print(json.dumps(summary, indent=2) if args.json else format_table(summary))
    if args.json:
        for warning in summary["warnings"]:
            print(f"companion inspect: WARNING: {warning}", file=sys.stderr)
    return 1 if any(stream["errors"] for stream in summary["streams"].values()) else 0


def inspect_path(path: str | Path, metadata: str | Path | None = None) -> dict:
    """{"path", "streams": {name: stream summary}, "warnings": [line]} for a recording directory or a
    single file."""
    path = Path(path)
    if path.is_dir():
        streams = inspect_recording(path)
    else:
        streams = {path.stem: inspect_file(path, metadata)}
    warnings = [w for stream in streams.values() for w in stream.get("warnings", [])]
    return {"path": str(path), "streams": streams, "warnings": warnings + overlap_warnings(streams)}


def inspect_file(path: Path, metadata: str | Path | None = None) -> dict:
    suffix = path.suffix.lower()
    if suffix in LIDAR_SUFFIXES:
        return inspect_lidar(path, metadata)
    if suffix in SBG_SUFFIXES:
        return inspect_sbg(path)
    if suffix in VIDEO_SUFFIXES:
        return inspect_video(path)
    return _stream("unknown", path, {}, errors={"unknown_file_type": 1})


def inspect_recording(directory: Path) -> dict:
    """Every stream that recording.yaml names (or, without it, every file of a known type)."""
    meta_path = directory / "recording.yaml"
    if not meta_path.is_file():
        return {
            p.name: inspect_file(p)
            for p in sorted(directory.iterdir())
            if p.suffix.lower() in LIDAR_SUFFIXES | SBG_SUFFIXES | VIDEO_SUFFIXES
        }
    meta = yaml.safe_load(meta_path.read_text()) or {}
    streams_meta = meta.get("streams") or {}
    streams = {}
    if "lidar" in streams_meta:
        lidar = streams_meta["lidar"]
        metadata = directory / lidar["metadata"] if lidar.get("metadata") else None
        streams["lidar"] = inspect_lidar(directory / lidar["file"], metadata, _declared(lidar, "host", 0.0))
    if "imu" in streams_meta:
        imu = streams_meta["imu"]
        streams["imu"] = inspect_sbg(directory / imu["file"], _declared(imu, "clock map", None))
    for camera in streams_meta.get("cameras") or []:
        streams[camera.get("name", camera["file"])] = inspect_video(directory / camera["file"])
    truth = directory / (meta.get("truth") or "truth.tum")
    if truth.is_file():
        streams["truth"] = inspect_tum(truth)
    return streams


def _declared(stream_meta: dict, kind: str, offset_s: float | None) -> dict:
    """A stream's clock as recording.yaml gives it, read leniently (inspect reads what replay refuses)."""
    clock = stream_meta.get("clock")
    clock = clock if isinstance(clock, dict) else {}
    out = {
        "kind": clock.get("kind", kind),
        "offset_s": clock.get("offset_s", offset_s),
        "scale": clock.get("scale", 1.0),
    }
    for key in ("offset_s", "scale"):
        if not isinstance(out[key], (int, float)):
            out[key] = None if key == "offset_s" else 1.0
    return out


def overlap_warnings(streams: dict) -> list[str]:
    """The IMU's and the truth's spans against the LiDAR's, each in its clock's host seconds."""
    spans = {name: _span(stream) for name, stream in streams.items()}
    lidar = spans.get("lidar")
    out = [span_warning("IMU (after its clock map)", spans.get("imu"), lidar)]
    out.append(span_warning("truth", spans.get("truth"), lidar))
    return [w for w in out if w]


def _span(stream: dict) -> Span | None:
    clock = stream.get("clock") or {}
    return Span(clock["first_s"], clock["last_s"]) if clock.get("host_time") else None


# ----- per stream ---------------------------------------------------------------------------------


def timing(t_s: np.ndarray) -> dict:
    """count, first/last time, span, mean rate, median period, max gap and gaps (> 1.5 median periods)."""
    t_s = np.asarray(t_s, dtype=float)
    out = {"count": int(t_s.size)}
    if t_s.size == 0:
        return out
    out.update(t_first_s=float(t_s[0]), t_last_s=float(t_s[-1]), span_s=float(t_s[-1] - t_s[0]))
    if t_s.size >= 2:
        dt = np.diff(t_s)
        median = float(np.median(dt))
        out.update(
            rate_hz=float((t_s.size - 1) / out["span_s"]) if out["span_s"] > 0 else None,
            median_period_s=median,
            max_gap_s=float(dt.max()),
            gaps=int(np.sum(dt > 1.5 * median)) if median > 0 else 0,
            backwards=int(np.sum(dt < 0)),
        )
    return out


def _stream(kind: str, path: Path, messages: dict, errors: dict, **extra) -> dict:
    return {
        "kind": kind,
        "file": str(path),
        "messages": messages,
        "errors": {k: int(v) for k, v in errors.items() if v},
        **extra,
    }


def inspect_lidar(path: Path, metadata: str | Path | None = None, declared: dict | None = None) -> dict:
    """A pcap/OSF stream's summary; `declared`: its clock from recording.yaml (None: a bare file)."""
    from drivers.ouster import ScanReader

    reader = ScanReader(path, metadata, offset_s=(declared or {}).get("offset_s") or 0.0)
    t_s, partial, first_column_s = [], 0, None
    for scan in reader:
        t_s.append(scan.t_s)
        partial += not scan.complete
        first_column_s = scan.t_source_ns * 1e-9 if first_column_s is None else first_column_s
    c = reader.counters
    sensor = None
    if reader.info is not None:
        info = reader.info
        sensor = (
            f"{info.prod_line or 'Ouster'} {info.format.udp_profile_lidar} {info.h}x{info.w} "
            f"{info.format.fps} Hz fw {info.fw_rev or '?'}"
        )
    messages = {
        "scan": timing(t_s),
        "complete_scans": len(t_s) - partial,
        "partial_scans": partial,
        "lidar_packets": c["lidar_packets"],
        "imu_packets": c["imu_packets"],
    }
    clock, warnings = _lidar_clock(reader, first_column_s, t_s, declared)
    return _stream(
        "ouster-" + path.suffix.lower().lstrip("."),
        path,
        messages,
        {k: c[k] for k in _LIDAR_ERRORS},
        sensor=sensor,
        clock=clock,
        warnings=warnings,
    )


def _lidar_clock(reader, first_column_s: float | None, t_s: list[float], declared: dict | None) -> tuple[dict, list]:
    """The LiDAR's clock facts (times in seconds) and the warning when they contradict the declared kind."""
    if first_column_s is None:
        return {}, []
    lag_s = reader.capture_lag_min_s if np.isfinite(reader.capture_lag_min_s) else None
    looks_like = classify_lidar_clock(first_column_s, lag_s)
    clock = {
        "kind": (declared or {}).get("kind", looks_like),
        "looks_like": looks_like,
        "offset_s": (declared or {}).get("offset_s") or 0.0,
        "first_column_s": first_column_s,
        "capture_lag_s": lag_s,
        "first_s": t_s[0],  # on the declared clock (a bare file: the column timestamps)
        "last_s": t_s[-1],
        "host_time": declared is not None or looks_like == "host",
    }
    kind = (declared or {}).get("kind")
    warning = lag_s is not None and lidar_clock_warning(kind, first_column_s, lag_s, reader.first_capture_s)
    return clock, [warning] if warning else []


def inspect_sbg(path: Path, declared: dict | None = None) -> dict:
    """An sbgECom stream's summary; `declared`: its clock map from recording.yaml (None: a bare file)."""
    try:
        from drivers.sbgecom import LogDecoder
    except ImportError:
        return _stream(
            "sbgecom", path, {}, {"decoder_unavailable": 1}, note="drivers.sbgecom is not installed in this checkout"
        )
    decoder = LogDecoder()
    stamps: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        while chunk := f.read(1 << 16):
            for entry in decoder.feed(chunk):
                stamps.setdefault(type(entry).__name__, []).append(entry.time_stamp_us)
    decoder.finish()
    messages = {name: timing(_unwrap_us(us) * 1e-6) for name, us in sorted(stamps.items())}
    c = decoder.counters
    return _stream(
        "sbgecom",
        path,
        messages,
        {k: c[k] for k in _SBG_ERRORS},
        frames=int(c["frames"]),
        bytes=path.stat().st_size,
        clock=_sbg_clock(messages, declared),
    )


def _sbg_clock(messages: dict, declared: dict | None) -> dict:
    """Device time [s] of the inertial samples and, with a clock map, their host span [s]."""
    timed = [messages[k] for k in ("ImuShort", "ImuData", "FastImuData") if messages.get(k, {}).get("count")]
    timed = timed or [t for t in messages.values() if t.get("count")]
    if not timed:
        return {}
    first_s, last_s = min(t["t_first_s"] for t in timed), max(t["t_last_s"] for t in timed)
    clock = {"kind": "device", "device_first_s": first_s, "first_s": first_s, "last_s": last_s, "host_time": False}
    if declared is not None and declared.get("offset_s") is not None:
        offset_s, scale = declared["offset_s"], declared["scale"]
        clock.update(kind="clock map", offset_s=offset_s, scale=scale, host_time=True)
        clock.update(first_s=offset_s + scale * first_s, last_s=offset_s + scale * last_s)
    return clock


def _unwrap_us(time_us: list[int]) -> np.ndarray:
    """Device microseconds (u32, wraps after 71.6 min) -> a monotonic int64 count."""
    t = np.asarray(time_us, dtype=np.int64)
    wraps = np.concatenate([[0], np.cumsum(np.diff(t) < -_SBG_TIME_WRAP_US // 2)])
    return t + wraps * _SBG_TIME_WRAP_US


def inspect_video(path: Path) -> dict:
    import cv2

    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        return _stream("video", path, {}, {"open_errors": 1})
    t_s = []
    while capture.grab():
        t_s.append(capture.get(cv2.CAP_PROP_POS_MSEC) * 1e-3)
    size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    declared = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    capture.release()
    errors = {"missing_frames": max(0, declared - len(t_s))}
    return _stream(
        "video",
        path,
        {"frame": timing(t_s)},
        errors,
        size=list(size),
        fps=float(len(t_s) and timing(t_s).get("rate_hz") or 0.0),
    )


def inspect_tum(path: Path) -> dict:
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as exc:
        return _stream("tum", path, {}, {"parse_errors": 1}, note=str(exc))
    bad = int(rows.shape[1] != 8) if rows.size else 0
    poses = timing(rows[:, 0] if rows.size else [])
    clock = {"kind": "host", "first_s": poses["t_first_s"], "last_s": poses["t_last_s"], "host_time": True}
    clock = clock if rows.size else {}
    return _stream("tum", path, {"pose": poses}, {"bad_columns": bad}, clock=clock)


# ----- table --------------------------------------------------------------------------------------


def format_table(summary: dict) -> str:
    """One row per stream and message type; a note line under each stream for its other facts."""
    header = ("stream", "type", "count", "rate Hz", "span s", "max gap s", "gaps", "problems")
    rows, notes = [header], {}
    for name, stream in summary["streams"].items():
        problems = ", ".join(f"{k}={v}" for k, v in stream["errors"].items()) or "-"
        typed = {k: v for k, v in stream["messages"].items() if isinstance(v, dict)} or {stream["kind"]: {}}
        for i, (kind, t) in enumerate(typed.items()):
            rows.append(
                (
                    name if i == 0 else "",
                    kind,
                    str(t.get("count", "-")),
                    _num(t.get("rate_hz"), 2),
                    _num(t.get("span_s"), 2),
                    _num(t.get("max_gap_s"), 3),
                    str(t.get("gaps", "-")),
                    problems if i == 0 else "",
                )
            )
        facts = [f"{k} {v}" for k, v in stream["messages"].items() if not isinstance(v, dict)]
        facts += [str(stream[k]) for k in ("sensor", "note") if stream.get(k)]
        facts += [_clock_fact(stream["clock"])] if stream.get("clock") else []
        if facts:
            notes[len(rows) - 1] = ", ".join(facts)
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = [summary["path"]]
    for i, row in enumerate(rows):
        lines.append("  ".join(f"{cell:<{w}}" for cell, w in zip(row, widths)).rstrip())
        if i in notes:
            lines.append(" " * (widths[0] + 2) + notes[i])
    lines += [f"WARNING: {warning}" for warning in summary.get("warnings", [])]
    return "\n".join(lines)


def _clock_fact(clock: dict) -> str:
    """`clock KIND, t FIRST..LAST s (since power-up | UTC date)` for the table's note line."""
    kind, looks_like = clock["kind"], clock.get("looks_like", clock["kind"])
    kind += f" (timestamps look {looks_like})" if looks_like != kind else ""
    where = "host " if clock.get("host_time") else ""
    return (
        f"clock {kind}, {where}t {clock['first_s']:.3f}..{clock['last_s']:.3f} s ({describe_time_s(clock['first_s'])})"
    )


def _num(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
