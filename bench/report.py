"""Render the results pages from the benchmarks' JSON, so no figure is ever typed by hand.

    python bench/report.py            # rewrite docs/results.md and the README's marked tables
    python bench/report.py --check    # exit 1 if either differs from what would be rendered (CI)

Inputs: `bench/results/*.json`, as the `bench/bench_*.py` scripts write them. Outputs:
`docs/results.md` (every table), and in `README.md`, `docs/sitl.md` and `docs/batch.md` the blocks
between `<!-- results:NAME -->` and `<!-- /results:NAME -->` (one compact table each; NAME is a key
of BLOCKS). A JSON file that
is missing leaves its section out; a figure that is missing reads "n/a". Where a JSON records the
commit, date or machine a bench ran at, the table says so; where it does not, it says "not recorded".
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import re
import sys
import textwrap
from pathlib import Path
from typing import Any
from collections.abc import Callable

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "bench" / "results"
DOCS_PATH = ROOT / "docs" / "results.md"
README_PATH = ROOT / "README.md"
NA = "n/a"

COMMIT_KEYS = ("commit", "git_commit", "git_sha", "revision")
DATE_KEYS = ("date", "date_utc", "timestamp", "run_at")
MACHINE_KEYS = (
    "machine",
    "host",
    "cpus",
    "python",
    "machine_load_1min",
    "load_average_1min_at_start",
    "loadavg_before",
)  # in MACHINE_LABELS' wording below
PRESETS = ("kaneohe", "makalii", "anahulu")
# The vision sets: which bench_vision.py run wrote which file (the JSON does not say).
VISION_SETS = {
    "vision": "tuning instants (the default: 4 instants x 3 cameras per short preset)",
    "vision_heldout": "held-out instants (`--sim-frames 7 --sim-start-s 12.5 --sim-span-s 70`)",
    "vision_fresh": "fresh instants (`--sim-frames 7 --sim-start-s 17.5 --sim-span-s 70`)",
    "vision_full_missions": "full missions (`--sim-presets anahulu kaneohe makalii --sim-start-s 100 "
    "--sim-span-s 700`)",
    "vision_river_supersampled": "river held-out, 5 rays per pixel row (`--sim-supersample-rows 5`)",
}


# ----- helpers ------------------------------------------------------------------------------------


def get(data: Any, *path: str | int, default: Any = None) -> Any:
    """data[path[0]][path[1]]..., or default where any step is missing."""
    for key in path:
        try:
            data = data[key]
        except (KeyError, IndexError, TypeError):
            return default
    return data


def num(value: Any, digits: int = 2) -> str:
    """A number with `digits` decimals (thousands separated), or n/a."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return NA
    text = f"{value:,.{digits}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.,") else text  # no "-0.00"


def pair(a: Any, b: Any, digits: int = 2, sep: str = " / ") -> str:
    return f"{num(a, digits)}{sep}{num(b, digits)}"


def wrap(text: str) -> str:
    """Prose for the README, whose lines stay within 100 characters."""
    return textwrap.fill(text, width=100, break_on_hyphens=False, break_long_words=False)


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def recorded(data: dict, keys: tuple[str, ...]) -> str | None:
    """The first of `keys` the JSON records at its top level or under "conditions"."""
    places = [data, data.get("conditions") or {}]
    return next((str(p[k]) for p in places for k in keys if k in p), None)


def provenance(data: dict, name: str) -> str:
    """Where the figures come from: the file, the commit and date, the machine, any note."""
    commit = recorded(data, COMMIT_KEYS) or "not recorded"
    date = recorded(data, DATE_KEYS) or "not recorded"
    lines = [f"Source `bench/results/{name}.json`; commit: {commit}; date: {date}; machine: {machine(data)}."]
    note = recorded(data, ("note",))
    if note:
        lines.append(f'The bench\'s note: "{note}"')
    return "\n".join(lines)


def commit_and_date(data: dict) -> str:
    commit, date = recorded(data, COMMIT_KEYS), recorded(data, DATE_KEYS)
    if not (commit or date):
        return "not recorded"
    return f"{commit or 'commit not recorded'}, {date or 'date not recorded'}"


def stat(d: Any, digits: int = 1) -> str:
    """ "median / p95" of a {median_ms, p95_ms} entry."""
    return pair(get(d, "median_ms"), get(d, "p95_ms"), digits)


def scaled(value: Any, factor: float) -> Any:
    return value * factor if isinstance(value, (int, float)) and not isinstance(value, bool) else None


MACHINE_LABELS = {
    "machine": "{}",
    "host": "host {}",
    "cpus": "{} CPUs",
    "python": "Python {}",
    "machine_load_1min": "1-min load {}",
    "load_average_1min_at_start": "1-min load {} at start",
    "loadavg_before": "load {} at start",
}


def machine(data: dict) -> str:
    """The machine a bench ran on, as far as its JSON records it."""
    places = [data, data.get("conditions") or {}]
    parts = [MACHINE_LABELS[k].format(_short(p[k])) for p in places for k in MACHINE_KEYS if k in p]
    return ", ".join(parts) or "not recorded"


def _short(value: Any) -> str:
    if isinstance(value, float):
        return num(value, 1)
    if isinstance(value, list):
        return "/".join(_short(v) for v in value)
    return str(value)


# ----- LiDAR --------------------------------------------------------------------------------------

ATE_MODES = (
    ("coastal-kiss", "Coastal-KISS"),
    ("water-plane", "water plane only"),
    ("odometry", "odometry (averaged prediction)"),
    ("kiss-icp", "KISS-ICP (stock)"),
)


def _presets(data: dict) -> list[tuple[str, dict]]:
    results = data.get("results") or {}
    order = [p for p in PRESETS if p in results] + sorted(p for p in results if p not in PRESETS)
    return [(p, results[p]) for p in order]


def _ate(run: dict, mode: str) -> str:
    ate = get(run, mode, "ate") or {}
    return f"{num(ate.get('T_xy_m'))} / {num(ate.get('T_z_m'))} / {num(ate.get('R_deg'))}"


def _trend(trend: dict) -> str:
    return f"{pair(trend.get('first_third_rms_m'), trend.get('last_third_rms_m'))} ({num(trend.get('max_m'))})"


def _mean_std(d: dict, quantity: str, digits: int) -> str:
    return f"{num(d.get(quantity + '_mean'), digits)} ± {num(d.get(quantity + '_std'), digits)}"


def _preset_label(preset: str, run: dict) -> str:
    return f"{preset} ({num(run.get('replayed_s'), 0)} s, {num(run.get('scans'), 0)} scans)"


def _ratio(a: Any, b: Any) -> str:
    ok = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (a, b)) and b
    return num(a / b, 2) if ok else NA


def render_lidar(data: dict, name: str, title: str) -> str:
    presets = _presets(data)
    ate_rows = [
        [_preset_label(p, r)]
        + [_ate(r, mode) for mode, _ in ATE_MODES]
        + [_ratio(get(r, "coastal-kiss", "ate", "T_xy_m"), get(r, "kiss-icp", "ate", "T_xy_m"))]
        for p, r in presets
    ]
    trend_rows = [[p] + [_trend(get(r, m, "error_trend") or {}) for m, _ in ATE_MODES] for p, r in presets]
    stages = ("odometry", "water_plane", "satellite_view", "registration", "smoother")
    cpu_rows = [
        [
            p,
            stat(get(r, "cpu", "total")),
            stat(get(r, "cpu", "kiss_icp_odometry")),
            num(get(r, "cpu", "ratio_to_kiss_icp_median")),
            num(get(r, "cpu", "real_time_factor"), 1),
        ]
        + [num(get(r, "cpu", s, "median_ms"), 1) for s in stages]
        for p, r in presets
    ]
    plane_rows = [
        [p, f"{num(get(r, 'water_plane', 'n'), 0)} / {num(get(r, 'water_plane', 'scans'), 0)}"]
        + [_mean_std(r.get("water_plane") or {}, q, d) for q, d in (("roll_deg", 2), ("pitch_deg", 2), ("heave_m", 3))]
        for p, r in presets
    ]
    honesty_rows = [
        [
            p,
            num(get(r, "honesty", "window_rms_max_m")),
            num(get(r, "honesty", "sigma_xy_median_m")),
            num(scaled(get(r, "honesty", "trusted_fraction"), 100), 0),
            num(get(r, "honesty", "trusted_over_3_sigma"), 0),
        ]
        for p, r in presets
        if r.get("honesty")
    ]
    count_rows = [
        [p]
        + [
            num(get(r, "stats", "coastal-kiss", k), 0)
            for k in (
                "registrations",
                "registrations_accepted",
                "registrations_gated",
                "registrations_degenerate",
                "odometry_degenerate",
                "water_fits",
                "water_missing",
                "odometry_thinned",
                "gyro_predictions",
                "velocity_imu",
            )
        ]
        for p, r in presets
    ]
    return "\n\n".join(
        [
            f"## {title}",
            provenance(data, name),
            "Trajectory error, ATE RMSE without alignment, T_xy / T_z [m] / R [deg], every estimator "
            "initialised from the first truth pose; last column: Coastal-KISS T_xy over KISS-ICP's.",
            table(["preset (replayed)"] + [label for _, label in ATE_MODES] + ["CK / KISS T_xy"], ate_rows),
            "Horizontal error RMS in the first / last third of the mission (max) [m]:",
            table(["preset"] + [label for _, label in ATE_MODES], trend_rows),
            "Cost per scan, process CPU time [ms]: the whole Coastal-KISS pipeline and stock KISS-ICP in "
            "the same pass (median / p95), their ratio (medians), the real-time factor by CPU, and each "
            "stage's median (the satellite view and the registration run on every 10th scan).",
            table(["preset", "pipeline", "KISS-ICP", "ratio", "real-time x"] + list(stages), cpu_rows),
            "Water plane per scan (water-plane mode), error against the truth at the sweep's end, "
            "mean ± std; accepted / scans:",
            table(["preset", "accepted", "roll [deg]", "pitch [deg]", "heave [m]"], plane_rows),
            *(
                [
                    "Can its covariance be trusted (Coastal-KISS): the worst 60 s window's RMS horizontal "
                    "error, the median reported sigma_xy, the share of positions sent as trusted "
                    "(quality > 0) and how many of those were more than 3 sigma_xy off:",
                    table(
                        ["preset", "worst 60 s RMS [m]", "median sigma_xy [m]", "trusted [%]", "trusted > 3 sigma"],
                        honesty_rows,
                    ),
                ]
                if honesty_rows
                else []
            ),
            "Coastal-KISS counters:",
            table(
                [
                    "preset",
                    "registrations",
                    "accepted",
                    "gated",
                    "degenerate",
                    "odometry degenerate",
                    "water fits",
                    "no water fit",
                    "scans thinned",
                    "gyro predictions",
                    "IMU velocity",
                ],
                count_rows,
            ),
        ]
    )


def readme_lidar(results: dict[str, dict]) -> str:
    lidar, imu = results.get("lidar", {}), results.get("lidar_imu", {})
    rows = []
    for preset, run in _presets(lidar):
        imu_run = get(imu, "results", preset) or {}
        rows.append(
            [
                f"{preset} ({num(scaled(run.get('replayed_s'), 1 / 60), 0)} min)",
                _ate(run, "coastal-kiss"),
                _ate(imu_run, "coastal-kiss"),
                num(get(run, "kiss-icp", "ate", "T_xy_m")),
                stat(get(run, "cpu", "total")),
            ]
        )
    return "\n".join(
        [
            table(
                ["mission", "Coastal-KISS, LiDAR only", "Coastal-KISS + IMU", "KISS-ICP T_xy", "CPU/scan [ms]"], rows
            ),
            "",
            wrap(
                "ATE RMSE T_xy / T_z [m] / R [deg] on the simulated full missions; CPU time per scan "
                f"(median / p95) of the LiDAR-only pipeline. Measured on: {machine(lidar)}; commit and date: "
                f"{commit_and_date(lidar)} (`bench/results/lidar.json`, `lidar_imu.json`)."
            ),
        ]
    )


# ----- vision -------------------------------------------------------------------------------------


def _segmentation_cells(s: dict) -> list[str]:
    """Images, mIoU and the water / sky / land IoUs of a segmentation summary."""
    return [
        num(s.get("images"), 0),
        num(s.get("miou"), 3),
        " / ".join(num(s.get(k), 3) for k in ("water_iou", "sky_iou", "land_iou")),
    ]


def _vision_rows(data: dict) -> list[list[str]]:
    rows = []
    for preset, entry in (data.get("sim_rendered") or {}).items():
        s = entry.get("summary") or {}
        horizon = (
            f"{num(entry.get('horizon_rejected'), 0)} / {num(entry.get('horizon_frames'), 0)}"
            if entry.get("horizon_frames")
            else "no sea horizon"
        )
        rows.append(
            [
                preset,
                *_segmentation_cells(s),
                pair(s.get("shoreline_p95_px"), s.get("shoreline_median_px"), 0),
                num(s.get("failure_rate"), 2),
                horizon,
                pair(entry.get("roll_err_std_deg"), entry.get("pitch_err_std_deg"), 3)
                if entry.get("horizon_frames")
                else NA,
            ]
        )
    return rows


VISION_HEADER = [
    "preset",
    "frames",
    "mIoU",
    "water / sky / land IoU",
    "shoreline p95 / median [px]",
    "failure rate",
    "horizons rejected",
    "horizon roll / pitch err std [deg]",
]


def render_vision(results: dict[str, dict]) -> str:
    parts = [
        "## Vision front-end, CPU segmenter",
        "Frames rendered by the camera simulator (960 x 600, 3 cameras); shoreline error in pixels "
        "against the rendered labels; horizon attitude against the true camera attitude.",
    ]
    for name, label in VISION_SETS.items():
        if name in results:
            parts += [
                f"### {label[0].upper() + label[1:]}",
                provenance(results[name], name),
                table(VISION_HEADER, _vision_rows(results[name])),
            ]
    base = results.get("vision")
    if base:
        photos = [
            [
                image,
                "failure" if get(row, "failure") else "ok",
                str(row["horizon"])
                if "horizon" in row
                else f"row p95 {num(row.get('horizon_row_p95_px'), 1)} px, roll error "
                f"{num(row.get('horizon_roll_err_deg'), 2)} deg",
            ]
            for image, row in (get(base, "maritime", "images") or {}).items()
        ]
        fps, att = base.get("fps_960x600_one_core") or {}, base.get("horizon_attitude") or {}
        bins = {
            preset: {str(b.get("range_m")): b.get("median_err_m") for b in e.get("shoreline_range") or []}
            for preset, e in (base.get("sim_rendered") or {}).items()
        }
        labels = list(dict.fromkeys(label for per in bins.values() for label in per))
        ranges = [[preset] + [num(per.get(label), 1) for label in labels] for preset, per in bins.items()]
        parts += [
            "### Real photographs (`../shared/data/maritime`, tuning run)",
            "Horizon against the boat's IMU horizon; a photo without a visible sea horizon should be rejected.",
            table(["image", "segmentation", "horizon"], photos),
            "### Frame rate and geometry (tuning run)",
            f"CPU backend at 960 x 600 on one core, frames/s by CPU time: cold "
            f"{num(fps.get('cold_fps_cpu_time'), 1)}, warm {num(fps.get('warm_fps_cpu_time'), 1)} "
            f"(by wall clock: {num(fps.get('cold_fps_wall'), 1)} / {num(fps.get('warm_fps_wall'), 1)}).",
            f"Horizon attitude on {num(att.get('frames'), 0)} rendered scenes of known attitude: roll / "
            f"pitch error std {pair(att.get('roll_err_std_deg'), att.get('pitch_err_std_deg'), 3)} deg, "
            f"{num(att.get('rejected'), 0)} rejected.",
            "Shoreline range error, median [m], by range from the camera (true attitude):",
            table(["preset"] + [f"{label} m" for label in labels], ranges),
        ]
    return "\n\n".join(parts)


# ----- segmentation on real photographs -----------------------------------------------------------

SEG_REAL_HEADER = [
    "set",
    "images",
    "mIoU",
    "water / sky / land IoU",
    "shoreline p95 / median [px at 512 w]",
    "failure rate",
    "horizon row p95 [px] / roll p95 [deg]",
    "horizons rejected",
]


def _seg_real_row(name: str, s: dict) -> list[str]:
    horizon = s.get("horizon_images")
    return [
        name,
        *_segmentation_cells(s),
        pair(s.get("shoreline_p95_512w_px"), s.get("shoreline_median_512w_px"), 1),
        num(s.get("failure_rate"), 3),
        pair(s.get("horizon_row_p95_px"), s.get("horizon_roll_err_p95_deg"), 1) if horizon else NA,
        f"{num(s.get('horizon_rejected'), 0)} / {num(horizon, 0)}" if horizon else NA,
    ]


def _seg_real_fps(entry: dict) -> str:
    fps = entry.get("fps_960x600_one_core") or {}
    return (
        f"cold {num(fps.get('cold_fps_cpu_time'), 1)}, warm {num(fps.get('warm_fps_cpu_time'), 1)} frames/s "
        f"(first frame with the model load {num(fps.get('first_frame_with_load_ms'), 0)} ms)"
    )


def _seg_real_rejections(summaries: dict[str, dict]) -> str:
    """'Horizons rejected, why: SET: KIND N, ...' over the sets that rejected any ('' if none)."""
    cells = [
        f"{name}: " + ", ".join(f"{kind} {n}" for kind, n in s["horizon_reject_reasons"].items())
        for name, s in summaries.items()
        if s.get("horizon_reject_reasons")
    ]
    return f"Horizons rejected, why: {'; '.join(cells)}." if cells else ""


def render_seg_real(data: dict) -> str:
    parts = [
        "## Segmentation on real photographs (test split)",
        "The test split of `../shared/data/maritime-real` (`companion/vision/segtrain/splits/maritime_real.json`, "
        "by source sequence; never trained or tuned on), infml-hdd-ir (infrared, horizon masks only, never "
        "trained on) whole, and the three WaSR photographs of `../shared/data/maritime` (horizon). Shoreline "
        "error scaled to a 512 px wide image. Frame rate: the full pipeline (segmentation, boundary, horizon) "
        "at 960 x 600 on one core, by CPU time. `python bench/bench_seg_real.py`.",
        provenance(data, "seg_real"),
    ]
    for backend, entry in (data.get("backends") or {}).items():
        rows = [_seg_real_row(name, s) for name, s in (entry.get("test") or {}).items()]
        if entry.get("maritime"):
            rows.append(_seg_real_row("maritime (WaSR)", entry["maritime"]))
        sim = [_seg_real_row(preset, s) for preset, s in (entry.get("sim") or {}).items()]
        model = entry.get("model") or {}
        parts += [f"### Backend `{backend}`", table(SEG_REAL_HEADER, rows), f"Frame rate: {_seg_real_fps(entry)}."]
        rejections = _seg_real_rejections({**(entry.get("test") or {}), "maritime (WaSR)": entry.get("maritime") or {}})
        if rejections:
            parts.append(rejections)
        if model:
            parts.append(
                f"Model: {model.get('file')}, {num(model.get('size_mb'), 2)} MB, {num(model.get('parameters'), 0)} "
                f"parameters, trained {num(model.get('steps'), 0)} steps in {num(model.get('train_minutes'), 1)} min "
                f"(seed {model.get('seed')}, torch threads: {model.get('threads')}, on this 2-core machine)."
            )
        if sim:
            parts += ["Simulator frames, held-out instants:", table(SEG_REAL_HEADER, sim)]
    return "\n\n".join(parts)


def readme_seg_real(results: dict[str, dict]) -> str:
    data = results.get("seg_real", {})
    entry = get(data, "backends", "cnn") or {}
    groups = entry.get("test") or {}
    shown = {
        n: s for n, s in groups.items() if s.get("miou") is not None and not any(n.startswith(g + " ") for g in groups)
    }
    rows = [[r[0], r[2], r[3], r[4], r[5]] for r in (_seg_real_row(n, s) for n, s in shown.items())]
    return "\n".join(
        [
            table(
                ["set", "mIoU", "water / sky / land IoU", "shoreline p95 / median [px at 512 w]", "failure rate"], rows
            ),
            "",
            wrap(
                "Default `cnn` segmenter on the real test split (per source and per subset of all sources; "
                "'all' pools the pixels of every image, so the 1920 x 1080 intcatch photographs weigh most). "
                f"960 x 600 on one core: {_seg_real_fps(entry)}. "
                f"Measured on: {machine(data)}; commit and date: {commit_and_date(data)} "
                "(`bench/results/seg_real.json`)."
            ),
        ]
    )


# ----- daemon, drivers, simulator -----------------------------------------------------------------


def render_daemon_visual(data: dict) -> str:
    """bench_daemon_visual.py: both estimators in the daemon, LiDAR rate kept, camera frames used."""
    d = data.get("daemon") or {}
    rates = d.get("frames_per_s_per_camera") or {}
    cpu, rss = d.get("cpu_s") or {}, d.get("rss_mb_start_end") or {}
    compute = d.get("estimator_compute_ms") or {}
    px = data.get("camera_px") or [None, None]
    rows = [
        [
            "mission",
            f"{data.get('preset')}, {num(data.get('duration_s'), 0)} s at real time; {num(data.get('cameras'), 0)} "
            f"cameras {num(px[0], 0)} x {num(px[1], 0)} px at 3.75 Hz; "
            f"estimators {' + '.join(d.get('estimators') or [])}",
        ],
        [
            "LiDAR scans dropped (Coastal-KISS busy)",
            f"{num(d.get('scans_dropped_busy'), 0)} of {num(d.get('scans'), 0)} "
            f"({num(d.get('scans_dropped_percent'), 1)} %)",
        ],
        [
            "frames/s to the visual estimator, per camera",
            ", ".join(f"{cam} {num(rate, 2)}" for cam, rate in sorted(rates.items())) or "n/a",
        ],
        ["frames dropped (visual estimator busy)", num(d.get("frames_dropped_busy"), 0)],
        [
            "poses sent to the autopilot",
            f"{num(d.get('poses_sent'), 0)} over {num(d.get('output_span_s'), 0)} s; gaps over 300 ms: "
            f"{num(get(d, 'autopilot', 'gaps_over_300ms'), 0)}; rule violations: "
            f"{get(d, 'autopilot', 'violations') or 'none'}",
        ],
        [
            "compute per call, median / p99",
            "; ".join(
                f"{name} {num(c.get('median_ms'), 0)} / {num(c.get('p99_ms'), 0)} ms" for name, c in compute.items()
            ),
        ],
        [
            "CPU",
            ", ".join(f"{name} {num(cpu_s, 0)} s" for name, cpu_s in cpu.items())
            + f" over {num(d.get('wall_s'), 0)} s; "
            + f"1-min load {num((data.get('loadavg_before') or [None])[0], 1)} before",
        ],
        [
            "RSS start -> end",
            "; ".join(f"{name} {num(v[0], 0)} -> {num(v[1], 0)} MB" for name, v in rss.items() if isinstance(v, list)),
        ],
        [
            "T_xy of each estimator's own estimates",
            "; ".join(f"{name} {num(row.get('T_xy_m'), 2)} m" for name, row in (d.get("errors_m") or {}).items()),
        ],
    ]
    title = "## Daemon with both estimators (`bench/bench_daemon_visual.py`)"
    return "\n\n".join([title, provenance(data, "daemon_visual"), table(["what", "measured"], rows)])


def render_daemon(data: dict) -> str:
    d, emu = data.get("daemon") or {}, data.get("autopilot_emulator") or {}
    lat, iv = d.get("latency_newest_input_to_write_ms") or {}, d.get("write_interval_ms") or {}
    rows = [
        [
            "mission",
            f"{num(data.get('duration_s'), 0)} s, stand-in estimator of "
            f"{num(data.get('stand_in_compute_ms'), 0)} ms, {num(data.get('rate_hz'), 0)} Hz output",
        ],
        [
            "newest input -> MAVLink write",
            f"median {num(lat.get('median'), 1)} ms, p99 {num(lat.get('p99'), 1)} ms, max {num(lat.get('max'), 1)} ms",
        ],
        [
            "write interval",
            f"median {num(iv.get('median'), 1)} ms, std {num(iv.get('std'), 1)} ms, p99 {num(iv.get('p99'), 1)} ms",
        ],
        ["CPU", f"{num(d.get('cpu_percent_of_one_core'), 1)} % of one core"],
        [
            "RSS",
            f"{num(d.get('rss_mb_start'), 0)} -> {num(d.get('rss_mb_end'), 0)} MB "
            f"({num(d.get('rss_growth_mb_per_h'), 2)} MB/h)",
        ],
        [
            "autopilot emulator",
            f"{num(emu.get('samples'), 0)} samples, rule violations: "
            f"{emu.get('violations') or 'none'}, "
            f"gaps over 300 ms: {num(emu.get('gaps_over_300ms'), 0)}",
        ],
        ["scans dropped while busy", num(get(d, "counters", "scan_dropped_busy"), 0)],
    ]
    return "\n\n".join(["## Daemon and MAVLink output", provenance(data, "daemon"), table(["what", "measured"], rows)])


def render_drivers(results: dict[str, dict]) -> str:
    parts = ["## Drivers"]
    drivers = results.get("drivers")
    if drivers:
        rows = [
            [case, num(c.get("cpu_percent_of_one_core"), 1), num(c.get("rate_per_s"), 1)]
            for case, c in (drivers.get("cases") or {}).items()
        ]
        parts += [
            "### Live sources and the recorder",
            provenance(drivers, "drivers"),
            table(["case", "CPU [% of one core]", "rate [/s]"], rows),
        ]
    sbg = results.get("sbg_decoder")
    if sbg:
        rows = [
            [k, num(t.get("per_s"), 0), num(t.get("x_real_rate"), 0)] for k, t in (get(sbg, "throughput") or {}).items()
        ]
        parts += [
            "### sbgECom decoder",
            provenance(sbg, "sbg_decoder"),
            table(["stage", "items/s on one core", "x the Ellipse's real rate"], rows),
            f"Fuzzing: {num(get(sbg, 'fuzz', 'inputs'), 0)} inputs, "
            f"{num(get(sbg, 'fuzz', 'exceptions'), 0)} exceptions. Live serial source: "
            f"{num(get(sbg, 'live_serial', 'cpu_share_pct'), 1)} % of a core.",
        ]
    ouster = results.get("ouster_io")
    if ouster:
        rows = [
            [
                fmt,
                num(scaled(f.get("bytes_per_scan"), 1e-6), 2),
                num(f.get("write_scans_per_s"), 0),
                num(f.get("read_scans_per_s"), 0),
            ]
            for fmt, f in (ouster.get("formats") or {}).items()
        ]
        replay = [
            [k, pair(get(ouster, k, "latency_ms_median"), get(ouster, k, "latency_ms_p95"), 1)]
            for k in ("replay_sim_pcap", "replay_real_os1_128")
            if k in ouster
        ]
        parts += [
            "### Ouster files",
            provenance(ouster, "ouster_io"),
            table(["format", "MB per scan", "write scans/s", "read scans/s"], rows),
            table(["replay", "packet-to-scan latency median / p95 [ms]"], replay),
        ]
    return "\n\n".join(parts)


def render_sim(data: dict) -> str:
    rows, extrapolated = [], []
    for run in data.get("runs") or []:
        sizes = run.get("bytes") or {}
        total = sizes.get("total") or (sum(v for v in sizes.values() if isinstance(v, (int, float))) or None)
        rows.append(
            [
                str(run.get("preset")),
                str(run.get("format", NA)),
                "yes" if run.get("camera_frames") or run.get("cameras") else "no",
                num(run.get("duration_s"), 0),
                num(scaled(run.get("wall_s"), 1 / 60), 1),
                num(scaled(run.get("cpu_s"), 1 / 60), 1),
                num(scaled(total, 1e-6), 0),
                str(run.get("date_utc", "not recorded")),
            ]
        )
        full = run.get("full_mission")
        if full:
            extrapolated.append(
                [
                    str(run.get("preset")),
                    num(full.get("duration_s"), 0),
                    num(full.get("wall_min"), 1),
                    num(full.get("cpu_min"), 1),
                    num(full.get("lidar_gb"), 2),
                ]
            )
    parts = [
        "## Simulator",
        provenance(data, "sim"),
        table(
            [
                "preset",
                "LiDAR format",
                "cameras",
                "simulated [s]",
                "wall [min]",
                "CPU [min]",
                "written [MB]",
                "date (UTC)",
            ],
            rows,
        ),
    ]
    if extrapolated:
        parts += [
            "LiDAR-only full missions extrapolated from their first seconds (no cameras):",
            table(["preset", "mission [s]", "wall [min]", "CPU [min]", "LiDAR [GB]"], extrapolated),
        ]
    return "\n\n".join(parts)


def render_camsim(data: dict) -> str:
    """bench_camsim.py: the camera renderer's stages per frame, and recordings timed end to end."""
    parts = ["## Camera simulator speed", provenance(data, "camsim")]
    prof = data.get("profile")
    if prof:
        stages = prof.get("cpu_ms_per_frame") or {}
        parts += [
            wrap(
                f"Where a frame's time goes: {num(prof.get('seconds'), 0)} s of {prof.get('preset')}, "
                f"{num(prof.get('frames'), 0)} frames of 3 cameras (commit {commit_and_date(prof)}); "
                "cProfile, CPU ms per frame, cumulative (a stage's callees are in it):"
            ),
            table(["stage", "CPU ms / frame"], [[f"`{name}`", num(ms, 1)] for name, ms in stages.items()]),
        ]
    rows = [
        [
            str(name),
            num(r.get("duration_s"), 0),
            f"{num(r.get('cameras'), 0)} x {' x '.join(map(str, r.get('camera_px') or [NA]))} px, "
            f"{num(r.get('fps'), 2)} Hz",
            num(r.get("frames"), 0),
            num(scaled(r.get("wall_s"), 1 / 60), 1),
            num(scaled(r.get("cpu_s"), 1 / 60), 1),
            num(r.get("cpu_ms_per_frame"), 0),
            pair(*(r.get("load_average_1min") or [None, None]), 1),
            commit_and_date(r),
        ]
        for name, r in (data.get("recordings") or {}).items()
    ]
    if rows:
        header = ["preset", "mission [s]", "cameras", "frames", "wall [min]", "CPU [min]", "CPU ms / frame"]
        parts += [
            "Camera recordings as `bench_visual.py` makes them (world, truth, IMU, cameras; no LiDAR):",
            table(header + ["1-min load start / end", "commit, date"], rows),
        ]
    return "\n\n".join(parts)


# ----- pages --------------------------------------------------------------------------------------

# ----- ArduPilot SITL -----------------------------------------------------------------------------


def _sitl_row(name: str, m: dict) -> list[str]:
    if "error" in m:
        return [f"`{name}`", m["error"], *[NA] * 6]
    return [
        f"`{name}`",
        f"{m.get('waypoints_reached')} / {m.get('waypoints')}",
        num(m.get("gps_off_total_s"), 0),
        pair(m.get("ekf_error_after_gps_off_rms_m"), m.get("ekf_error_after_gps_off_max_m")),
        pair(
            m.get("fed_error_autopilot_time_after_gps_off_rms_m"), m.get("fed_error_autopilot_time_after_gps_off_max_m")
        ),
        num(m.get("fed_best_shift_s"), 3),
        pair(m.get("estimator_error_after_gps_off_rms_m"), m.get("estimator_error_after_gps_off_max_m")),
        str(m.get("failsafes", NA)),
    ]


def render_sitl(results: dict[str, dict]) -> str:
    """The closed-loop missions (bench/bench_sitl.py): one row each."""
    data = results.get("sitl")
    if not data:
        return "No SITL results yet: run `python bench/bench_sitl.py`."
    header = [
        "mission",
        "waypoints",
        "GPS off [s]",
        "EKF RMS / max [m]",
        "fed, autopilot time, RMS / max [m]",
        "fed time shift [s]",
        "estimator RMS / max [m]",
        "failsafes",
    ]
    missions = data.get("missions", {})
    rows = [_sitl_row(name, m) for name, m in missions.items()]
    titles = "\n".join(f"- `{name}`: {m.get('title', '')}" for name, m in missions.items())
    return "\n\n".join(
        [
            table(header, rows),
            titles,
            wrap(
                "Errors are horizontal, over the time the GPS was off (from 2 s after each loss). "
                "'fed' is the position we sent, against SITL's truth at the time EKF3 fused it (the "
                "autopilot's dataflash log); its time shift is how much later the truth fits it best "
                "(positive: the stream leads). " + provenance(data, "sitl")
            ),
        ]
    )


def render_soak(data: dict) -> str:
    """The fault-injection soak (bench/bench_soak.py): one row per injected fault, then the run."""
    rows = [
        [
            f"`{r['fault']}`",
            num(r["start_s"], 0),
            str(r["gaps_over_300ms"]),
            num(r["longest_gap_s"], 2),
            str(r.get("reset_counter_steps", NA)),
            num(r["recovered_after_end_s"], 2),
            str(r["untrusted_positions_sent"]),
        ]
        for r in data.get("faults", [])
    ]
    header = [
        "fault",
        "at [s]",
        "output gaps > 300 ms",
        "longest gap [s]",
        "reset_counter steps",
        "trusted again after end [s]",
        "untrusted sent",
    ]
    rate = data.get("output_rate_per_minute_hz") or {}
    counts = [
        f"{what} {pair_list(data.get(key))}"
        for what, key in (("open fds", "fds_start_end"), ("threads", "threads_start_end"))
        if data.get(key)
    ]
    summary = (
        f"{num(data.get('duration_s'), 0)} s ({num((data.get('duration_s') or 0) / 60, 0)} min), "
        f"{data.get('positions_sent')} positions sent, {data.get('untrusted_positions_sent')} untrusted, "
        f"{data.get('positions_without_origin', NA)} to an autopilot without origin, rule violations: "
        f"{data.get('rule_violations') or 'none'}; RSS {num(data.get('rss_mb_start'), 0)} -> "
        f"{num(data.get('rss_mb_end'), 0)} MB ({num(data.get('rss_growth_mb_per_h'), 1)} MB/h after the first "
        f"quarter), CPU {num(data.get('cpu_percent_of_one_core'), 0)} % of one core"
        + (f"; {', '.join(counts)} (after 1 min -> end)" if counts else "")
        + (
            f"; output rate per minute {num(rate.get('min'), 1)} / {num(rate.get('median'), 1)} / "
            f"{num(rate.get('max'), 1)} Hz (min / median / max of {rate.get('minutes')} minutes)"
            if rate
            else ""
        )
        + "."
    )
    return "\n\n".join(
        [
            "## Faults injected into the daemon (soak)",
            table(header, rows),
            wrap(summary + " " + provenance(data, "soak")),
            wrap(
                "Faults below the daemon are tested rather than soaked (the soak's sensors are the synthetic "
                "arc's measurement stream, not the drivers): the Ouster rebooting, its source reopened, real "
                "UDP loss and +-1 h wall-clock steps in `tests/test_faults.py`; the IMU's serial port unplugged "
                "and replugged and sbgECom bytes corrupted in `tests/test_sbg_serial.py` and "
                "`tests/test_sbgecom.py`; a full disk and SIGTERM while recording in `tests/test_record.py`; "
                "the estimator process killed and SIGTERM during start-up in `tests/test_faults.py`; the "
                "figures of those on the real drivers are in the next section (`bench/bench_faults.py`)."
            ),
        ]
    )


def render_faults(data: dict) -> str:
    """Driver-level faults (bench/bench_faults.py): what the autopilot saw, and what a recording kept."""
    live = [
        [
            f"`{r['fault']}`",
            str(r["gaps_over_300ms"]),
            num(r["longest_gap_s"], 2),
            str(r["reset_counter_steps"]),
            num(r["recovered_after_end_s"], 2),
            num(r.get("sensor_back_after_end_s"), 2),
            str(r["untrusted_positions_sent"]),
        ]
        for r in data.get("live", [])
    ]
    live_header = [
        "fault",
        "output gaps > 300 ms",
        "longest gap [s]",
        "reset_counter steps",
        "trusted again after end [s]",
        "sensor data again after end [s]",
        "untrusted sent",
    ]
    recording = [
        [
            f"`{r['fault']}`",
            f"{r['stop_reason']}, after {num(r['stopped_after_fault_s'], 2)} s",
            f"{r['imu_samples_taken']} / {r['imu_samples_read_back']} / {r['imu_lost']}",
            f"{r['lidar_scans_taken']} / {r['lidar_scans_read_back']} ({r['lidar_complete_read_back']} whole) / "
            f"{r['lidar_lost']}",
        ]
        for r in data.get("recording", [])
    ]
    recording_header = [
        "fault",
        "the recorder stopped",
        "IMU samples taken / read back / lost",
        "scans taken / read back / lost",
    ]
    violations = sorted({k for r in data.get("live", []) for k in (r.get("violations") or {})})
    killed = next((r for r in data.get("live", []) if r["fault"] == "estimator_killed"), {})
    restart = f"{num(killed.get('restart_after_kill_s'), 1)} s after the kill here"
    between = get(data, "live_mission", "between_faults", default={})
    load_alone = (
        f"Between the faults (no fault injected) the autopilot saw {between.get('gaps_over_300ms', NA)} gaps "
        f"over 300 ms, {num(between.get('total_s'), 1)} s in all (longest {num(between.get('longest_s'), 1)} s) "
        f"of a {num(get(data, 'live_mission', 'duration_s'), 0)} s mission: the machine's load alone."
    )
    return "\n\n".join(
        [
            "## Driver-level faults",
            wrap(
                "`bench/bench_faults.py`: the daemon on its real drivers (the SBG on a pseudo-terminal, "
                "SYNTHETIC sbgECom bytes at 200 Hz; the Ouster over loopback UDP, the simulator's sweeps "
                "at 10 Hz) against the emulated autopilot, one fault after the other; its estimator is the "
                "truth stand-in (every scan answered), so the figures are the driver -> daemon -> autopilot "
                "path's. `none_10s` is no fault: what the machine's load alone does to the same figures. "
                "`estimator_killed`: SIGKILL to the real estimator process; the fault lasts until the daemon "
                "has started a new one (" + restart + "). Times on a shared, loaded machine are the load's "
                "as much as the fault's; n/a: not seen again before the end of its run."
            ),
            table(live_header, live),
            wrap(load_alone),
            wrap(
                "`companion record` (which sends nothing to an autopilot) of both live streams: `disk_full` "
                "is imu.sbg hitting ENOSPC after 40 kB, `sigterm_mid_write` SIGTERM while both streams flow; "
                "taken = what the recorder had read when the fault came, read back = what the recording "
                "gives, lost = taken and not read back."
            ),
            table(recording_header, recording),
            wrap(
                f"Autopilot rule violations: {', '.join(violations) or 'none'}; 1-min load at the end "
                f"{num(data.get('load_average_1min_at_end'), 1)}. " + provenance(data, "faults")
            ),
        ]
    )


def render_batch(results: dict[str, dict]) -> str:
    """The batch engine (bench/bench_batch.py): the same cells serially and on a local Ray."""
    data = results.get("batch")
    if data is None:
        return "No `bench/results/batch.json` yet: run `python bench/bench_batch.py`."
    rows = [
        [name, num(run["wall_s"], 1), num(run["cpu_s"], 1), num(run["cells_cpu_s"], 1), f"{run['cells_ok']}"]
        for name, run in data["runs"].items()
    ]
    walls = [run["wall_s"] for run in data["runs"].values()]
    summary = (
        f"{data['cells']} cells: {len(data['presets'])} presets ({', '.join(data['presets'])}), the first "
        f"{num(data['duration_s'], 0)} s of each, x {len(data['estimators'])} estimators "
        f"({', '.join(data['estimators'])}), one replay + eval a cell. Speed-up (wall of the first run / "
        f"wall of the last): {num(walls[0] / walls[-1], 2)}. CPU: this process and, for Ray, every process it "
        f"started (GCS, raylet, workers); in the cells: the CPU time inside the cells' replay + eval. The "
        f"per-cell metrics are {'the same' if data['same_results'] else 'NOT the same'} in both runs. "
        + provenance(data, "batch")
    )
    header = ["run", "wall [s]", "CPU [s]", "of it in the cells [s]", "cells ok"]
    return "\n\n".join([table(header, rows), wrap(summary)])


# ----- visual estimator ---------------------------------------------------------------------------

VISUAL_MODES = ("odom-only", "fixed-lag", "hierarchy", "full-history")


def _visual_rows(data: dict) -> list[list[str]]:
    rows = []
    for preset, entry in (data.get("presets") or {}).items():
        for labels, runs in (entry.get("runs") or {}).items():
            for mode in VISUAL_MODES:
                r = runs.get(mode)
                if r is None:
                    continue
                thirds = " / ".join(num(v, 1) for v in r.get("thirds_rms_xy_m") or [])
                z = r.get("registration_z") or {}
                rows.append(
                    [
                        preset,
                        labels,
                        mode,
                        num(r.get("T_xy_m")),
                        num(r.get("R_deg")),
                        thirds or NA,
                        num(r.get("back_end_cpu_s"), 1),
                        num(r.get("back_end_real_time_factor"), 1),
                        f"{num(z.get('rms_across_m'), 1)} / {num(z.get('median_claimed_sigma_m'), 1)}" if z else NA,
                        num(z.get("rms_z")),
                    ]
                )
    return rows


VISUAL_HEADER = [
    "preset",
    "labels",
    "mode",
    "T_xy [m]",
    "R [deg]",
    "RMS xy by thirds [m]",
    "back end CPU [s]",
    "x real time",
    "registrations: across-shore error RMS / claimed sigma [m]",
    "their z RMS",
]


def _visual_setup(data: dict) -> str:
    setup = data.get("setup") or {}
    return (
        f"{num(setup.get('duration_s'), 0)} s of each short preset (not the full missions), "
        f"{setup.get('cameras', NA)} cameras at {num(setup.get('camera_scale'), 2)} x 960 x 600 and "
        f"{num(setup.get('fps'), 2)} frames/s, from the truth pose and velocity at the start, no alignment"
    )


def render_visual(data: dict) -> str:
    seg = [f"{p}: {num(e.get('segment_cpu_ms_per_frame'), 0)} ms" for p, e in (data.get("presets") or {}).items()]
    return "\n\n".join(
        [
            "## Visual estimator (cameras + IMU, no LiDAR)",
            table(VISUAL_HEADER, _visual_rows(data)),
            wrap(
                f"{_visual_setup(data)}. `labels`: the simulator's ground-truth label images or the CPU "
                "segmenter's; the back end is everything after segmentation (front-end, local smoother, "
                f"submaps, matching, global graph). Registrations: each accepted one's error across the shore "
                "(its covariance's minor axis) against the truth, and in its own claimed sigmas (z; honest: "
                f"about 1). Segmenter CPU time per frame: {', '.join(seg) or NA}. "
                f"{provenance(data, 'visual')}"
            ),
        ]
    )


def readme_visual(results: dict[str, dict]) -> str:
    data = results.get("visual", {})
    rows = [
        [preset] + [num(get(entry, "runs", "truth", mode, "T_xy_m")) for mode in VISUAL_MODES]
        for preset, entry in (data.get("presets") or {}).items()
    ]
    return "\n".join(
        [
            table(["preset", *(f"{mode} T_xy [m]" for mode in VISUAL_MODES)], rows),
            "",
            wrap(
                f"Ground-truth labels; {num(get(data, 'setup', 'duration_s'), 0)} s of each short preset. "
                f"{commit_and_date(data)}; the segmenter's runs, R and cost in docs/results.md."
            ),
        ]
    )


def pair_list(values: list | None) -> str:
    """[a, b] as 'a -> b'."""
    return " -> ".join(str(v) for v in values) if values else NA


BLOCKS: dict[str, Callable[[dict[str, dict]], str]] = {
    "visual": readme_visual,
    "lidar": readme_lidar,
    "seg_real": readme_seg_real,
    "sitl": render_sitl,
    "batch": render_batch,
}
SITL_DOC_PATH = ROOT / "docs" / "sitl.md"
BATCH_DOC_PATH = ROOT / "docs" / "batch.md"


def load_results(results_dir: Path) -> dict[str, dict]:
    return {path.stem: json.loads(path.read_text()) for path in sorted(Path(results_dir).glob("*.json"))}


def render_docs(results: dict[str, dict]) -> str:
    parts = [
        "# Results",
        "<!-- generated by bench/report.py from bench/results/*.json: do not edit, run `python bench/report.py` -->",
        "Every figure on this page is rendered from the JSON the benchmarks in `bench/` wrote, by "
        "`python bench/report.py`; `python bench/report.py --check` fails where this page or the "
        "README's tables differ from the JSON. All of them are measured on simulated missions "
        "(`companion sim`): no real boat data is available yet. Elapsed times on a shared machine are "
        "inflated; CPU times are the fairer cost figure.",
    ]
    if "lidar" in results:
        parts.append(render_lidar(results["lidar"], "lidar", "LiDAR: Coastal-KISS against KISS-ICP (LiDAR only)"))
    if "lidar_imu" in results:
        parts.append(
            render_lidar(
                results["lidar_imu"],
                "lidar_imu",
                "LiDAR with the IMU, as on the boat (`bench_lidar.py --imu`; stock KISS-ICP still without)",
            )
        )
    if "lidar_hard" in results:
        parts.append(
            render_lidar(
                results["lidar_hard"],
                "lidar_hard",
                "LiDAR on the hard variants: a smooth vegetated shore, beam seas, a seawall, a high tide "
                "(`bench_lidar.py --presets smooth-shore kaneohe-beam-short seawall-short makalii-tide-short "
                "--out bench/results/lidar_hard.json`)",
            )
        )
    if any(name in results for name in VISION_SETS):
        parts.append(render_vision(results))
    if "seg_real" in results:
        parts.append(render_seg_real(results["seg_real"]))
    if "visual" in results:
        parts.append(render_visual(results["visual"]))
    if "daemon" in results:
        parts.append(render_daemon(results["daemon"]))
    if "daemon_visual" in results:
        parts.append(render_daemon_visual(results["daemon_visual"]))
    if any(name in results for name in ("drivers", "sbg_decoder", "ouster_io")):
        parts.append(render_drivers(results))
    if "sim" in results:
        parts.append(render_sim(results["sim"]))
    if "camsim" in results:
        parts.append(render_camsim(results["camsim"]))
    if "sitl" in results:
        parts.append("## ArduPilot SITL, closed loop\n\n" + render_sitl(results))
    if "soak" in results:
        parts.append(render_soak(results["soak"]))
    if "faults" in results:
        parts.append(render_faults(results["faults"]))
    if "batch" in results:
        parts.append("## Batch evaluation: serial and on Ray\n\n" + render_batch(results))
    return "\n\n".join(parts) + "\n"


def block_pattern(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- results:{name} -->\n)(.*?)(<!-- /results:{name} -->)", re.S)


def render_blocks(readme: str, results: dict[str, dict]) -> str:
    """A page with every marked block that it holds re-rendered (other text unchanged)."""
    for name, render in BLOCKS.items():
        pattern = block_pattern(name)
        if pattern.search(readme):
            body = render(results).rstrip("\n") + "\n"
            readme = pattern.sub(lambda m, body=body: m.group(1) + body + m.group(3), readme)
    return readme


def outputs(results_dir: Path, docs_path: Path, pages: list[Path]) -> dict[Path, str]:
    """{path: the text it should hold}: docs_path, and the marked blocks of the pages."""
    results = load_results(results_dir)
    out = {docs_path: render_docs(results)}
    for page in pages:
        if page.is_file():
            out[page] = render_blocks(page.read_text(), results)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 where a file differs from its rendering")
    parser.add_argument("--results", type=Path, default=RESULTS_DIR, help="folder of the bench JSON files")
    parser.add_argument("--docs", type=Path, default=DOCS_PATH, help="results page to write")
    parser.add_argument("--readme", type=Path, default=README_PATH, help="README with marked blocks")
    parser.add_argument("--sitl-doc", type=Path, default=SITL_DOC_PATH, help="SITL page with marked blocks")
    parser.add_argument("--batch-doc", type=Path, default=BATCH_DOC_PATH, help="batch page with marked blocks")
    args = parser.parse_args(argv)
    stale = []
    for path, text in outputs(args.results, args.docs, [args.readme, args.sitl_doc, args.batch_doc]).items():
        current = path.read_text() if path.is_file() else ""
        if current == text:
            continue
        if args.check:
            stale.append(path)
            sys.stdout.writelines(
                difflib.unified_diff(
                    current.splitlines(True), text.splitlines(True), str(path), f"{path} (rendered)", n=1
                )
            )
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print(f"\nout of date: {', '.join(map(str, stale))}; run `python bench/report.py`", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
