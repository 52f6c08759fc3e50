"""`companion inspect PATH [--metadata JSON] [--json]`: what a recording, pcap/OSF or sbgECom file holds.

Per stream: message counts by type, rate, time span, gaps (intervals over 1.5 median periods, i.e.
at least one lost sample), partial scans, CRC and framing errors; printed as a table, or as JSON with --json.
Exit status 0 when every stream reads cleanly, 1 when a stream has errors, 2 when PATH is unusable.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml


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
    return 1 if any(stream["errors"] for stream in summary["streams"].values()) else 0


def inspect_path(path: str | Path, metadata: str | Path | None = None) -> dict:
    """{"path", "streams": {name: stream summary}} for a recording directory or a single file."""
    path = Path(path)
    if path.is_dir():
        streams = inspect_recording(path)
    else:
        streams = {path.stem: inspect_file(path, metadata)}
    return {"path": str(path), "streams": streams}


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
        streams["lidar"] = inspect_lidar(directory / lidar["file"], metadata)
    if "imu" in streams_meta:
        streams["imu"] = inspect_sbg(directory / streams_meta["imu"]["file"])
    for camera in streams_meta.get("cameras") or []:
        streams[camera.get("name", camera["file"])] = inspect_video(directory / camera["file"])
    truth = directory / (meta.get("truth") or "truth.tum")
    if truth.is_file():
        streams["truth"] = inspect_tum(truth)
    return streams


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


def inspect_lidar(path: Path, metadata: str | Path | None = None) -> dict:
    from drivers.ouster import ScanReader

    reader = ScanReader(path, metadata)
    t_s, partial = [], 0
    for scan in reader:
        t_s.append(scan.t_s)
        partial += not scan.complete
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
    return _stream(
        "ouster-" + path.suffix.lower().lstrip("."), path, messages, {k: c[k] for k in _LIDAR_ERRORS}, sensor=sensor
    )


def inspect_sbg(path: Path) -> dict:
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
        "sbgecom", path, messages, {k: c[k] for k in _SBG_ERRORS}, frames=int(c["frames"]), bytes=path.stat().st_size
    )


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
    return _stream("tum", path, {"pose": timing(rows[:, 0] if rows.size else [])}, {"bad_columns": bad})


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
        if facts:
            notes[len(rows) - 1] = ", ".join(facts)
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = [summary["path"]]
    for i, row in enumerate(rows):
        lines.append("  ".join(f"{cell:<{w}}" for cell, w in zip(row, widths)).rstrip())
        if i in notes:
            lines.append(" " * (widths[0] + 2) + notes[i])
    return "\n".join(lines)


def _num(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
