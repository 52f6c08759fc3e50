"""bench/report.py: the results pages are what the bench JSON says, and cannot drift from it."""

import importlib.util
import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report():
    spec = importlib.util.spec_from_file_location("bench_report", ROOT / "bench" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_docs_and_readme_match_the_bench_json(report, capsys):
    """`python bench/report.py --check` on the repository: run `python bench/report.py` if it fails."""
    assert report.main(["--check"]) == 0, capsys.readouterr().out


def _fake_lidar(t_xy_m: float, **conditions) -> dict:
    run = {
        "replayed_s": 900.0,
        "scans": 9000,
        "coastal-kiss": {"ate": {"T_xy_m": t_xy_m, "T_z_m": 0.05, "R_deg": 0.7}},
        "kiss-icp": {"ate": {"T_xy_m": 50.0, "T_z_m": 4.0, "R_deg": 5.0}},
        "cpu": {"total": {"median_ms": 25.0, "p95_ms": 45.0}},
    }
    return {"conditions": {"machine": "test-box", "cpus": 2, **conditions}, "results": {"kaneohe": run}}


def test_renders_a_fake_bench_json(report, tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    (results / "lidar.json").write_text(json.dumps(_fake_lidar(12.3456)))
    docs, readme = tmp_path / "docs" / "results.md", tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- results:lidar -->\nstale\n<!-- /results:lidar -->\n\ntail\n")
    sitl = tmp_path / "docs" / "sitl.md"
    sitl.parent.mkdir()
    sitl.write_text("# SITL\n<!-- results:sitl -->\nold\n<!-- /results:sitl -->\n")
    batch = tmp_path / "docs" / "batch.md"
    batch.write_text("# Batch\n<!-- results:batch -->\n<!-- /results:batch -->\n")
    args = ["--results", str(results), "--docs", str(docs), "--readme", str(readme), "--sitl-doc", str(sitl)]
    args += ["--batch-doc", str(batch)]

    assert report.main(args + ["--check"]) == 1  # nothing rendered yet
    assert report.main(args) == 0
    page, front = docs.read_text(), readme.read_text()
    assert "| kaneohe (900 s, 9,000 scans) | 12.35 / 0.05 / 0.70 |" in page
    assert "0.25" in page  # Coastal-KISS T_xy over KISS-ICP's: 12.35 / 50
    assert "commit: not recorded; date: not recorded; machine: test-box, 2 CPUs" in page
    assert "12.35 / 0.05 / 0.70" in front and "stale" not in front and front.endswith("tail\n")
    assert "vision" not in page.lower()  # a section without its JSON is left out
    assert "No SITL results yet" in sitl.read_text()
    assert "No `bench/results/batch.json` yet" in batch.read_text()
    assert report.main(args + ["--check"]) == 0

    runs = {
        name: {"wall_s": wall, "cpu_s": 60.0, "cells_cpu_s": 55.0, "cells_ok": 4}
        for name, wall in (("serial", 100.0), ("Ray", 40.0))
    }
    fake = {"presets": ["kaneohe"], "duration_s": 30.0, "estimators": ["a", "b"], "cells": 4, "same_results": True}
    (results / "batch.json").write_text(json.dumps({**fake, "runs": runs}))
    assert report.main(args) == 0
    assert "| Ray | 40.0 | 60.0 | 55.0 | 4 |" in batch.read_text() and "Speed-up" in batch.read_text()
    assert "2.50. CPU" in docs.read_text().replace("\n", " ")  # 100 s / 40 s, in results.md too

    readme.write_text(front.replace("12.35", "12.34"))  # a figure typed by hand
    assert report.main(args + ["--check"]) == 1


def test_a_recorded_commit_and_date_are_shown(report, tmp_path):
    (tmp_path / "lidar.json").write_text(json.dumps(_fake_lidar(1.0, commit="abc1234", date="2026-01-02")))
    page = report.render_docs(report.load_results(tmp_path))
    assert "commit: abc1234; date: 2026-01-02" in page


def test_missing_figures_read_na(report):
    assert report.num(None) == report.NA and report.num(float("nan")) == report.NA
    assert report.num(-0.001) == "0.00" and report.num(1234.5, 0) == "1,234"


def test_the_driver_fault_tables_are_the_json(report):
    live = {
        "fault": "imu_unplug_2s",
        "gaps_over_300ms": 1,
        "longest_gap_s": None,  # still open at the end
        "reset_counter_steps": 2,
        "recovered_after_end_s": 0.1234,
        "sensor_back_after_end_s": None,
        "untrusted_positions_sent": 0,
        "violations": {"jump_without_reset": 1},
    }
    recording = {
        "fault": "disk_full",
        "stop_reason": "write error",
        "stopped_after_fault_s": 0.456,
        "imu_samples_taken": 900,
        "imu_samples_read_back": 901,
        "imu_lost": 0,
        "lidar_scans_taken": 40,
        "lidar_scans_read_back": 41,
        "lidar_complete_read_back": 40,
        "lidar_lost": 0,
    }
    text = report.render_faults({"live": [live], "recording": [recording], "load_average_1min_at_end": 3.25})
    assert "| `imu_unplug_2s` | 1 | n/a | 2 | 0.12 | n/a | 0 |" in text
    assert "| `disk_full` | write error, after 0.46 s | 900 / 901 / 0 | 40 / 41 (40 whole) / 0 |" in text
    assert "violations: jump_without_reset; 1-min load at the end 3.2" in text.replace("\n", " ")


def test_the_camera_simulator_table_is_the_json(report):
    rec = {"duration_s": 900.0, "cameras": 3, "camera_px": [480, 300], "fps": 1.0, "frames": 2700}
    rec |= {"wall_s": 1500.0, "cpu_s": 270.0, "cpu_ms_per_frame": 100.0, "load_average_1min": [12.04, 9.96]}
    prof = {"preset": "kaneohe-short", "seconds": 25.0, "frames": 75, "cpu_ms_per_frame": {"_water": 31.74}}
    page = report.render_camsim({"profile": prof, "recordings": {"kaneohe": {**rec, "commit": "abc1234"}}})
    assert "| kaneohe | 900 | 3 x 480 x 300 px, 1.00 Hz | 2,700 | 25.0 | 4.5 | 100 | 12.0 / 10.0 | abc1234," in page
    assert "| `_water` | 31.7 |" in page and "25 s of kaneohe-short, 75 frames" in page
