"""`companion batch`: a spec's cells give the same results through local Ray as serially, a failed
cell is reported while the others finish, and a rerun skips the cells already done."""

from __future__ import annotations

import csv
import json
import logging
import shutil
from pathlib import Path

import pytest
import yaml

from companion.batch.spec import load_spec
from companion.cli import main
from companion.config import ConfigError, InputError

COST_KEYS = ("cell_wall_s", "cell_cpu_s", "replay_wall_s")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Path:
    """Two 1 s simulated recordings (two presets, 10 scans each) in recs/a and recs/b."""
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    root = tmp_path_factory.mktemp("batch")
    for name, preset in (("a", "kaneohe-short"), ("b", "makalii-short")):
        write_recording(load_sim_config(preset, duration_s=1.0, cameras=False, seed=5), root / "recs" / name)
    return root


def write_spec(folder: Path, **fields) -> Path:
    spec = {
        "recordings": ["recs/*"],
        "estimators": [
            "coastal-kiss",
            {"name": "kiss-stock", "mode": "kiss-icp", "set": {"estimator.coastal_kiss.odometry.prediction_window": 1}},
        ],
        "grid": {"estimator.coastal_kiss.odometry.voxel_size_m": [1.0, 2.0]},
        **fields,
    }
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def batch(spec: Path, out: Path, *options: str) -> int:
    return main(["batch", str(spec), "--out", str(out), "--no-progress", *options])


def cell_results(out: Path) -> dict[str, tuple[str, dict]]:
    """cell id -> (its TUM text, its eval metrics without the wall/CPU costs)."""
    results = {}
    for folder in sorted((out / "cells").iterdir()):
        metrics = json.loads((folder / "eval.json").read_text())
        results[folder.name] = (
            (folder / "est.tum").read_text(),
            {k: v for k, v in metrics.items() if k not in COST_KEYS},
        )
    return results


def test_local_ray_gives_the_serial_results_cell_for_cell(recordings, tmp_path):
    spec = write_spec(recordings, duration_s=0.6)
    assert batch(spec, tmp_path / "serial", "--serial") == 0
    serial = cell_results(tmp_path / "serial")
    assert len(serial) == 8  # 2 recordings x 2 estimators x 2 voxel sizes
    metrics = [m for _, m in serial.values()]
    assert all(m["n"] >= 6 and 0 < m["T_xy_m"] < 2.0 for m in metrics)
    assert len({m["T_xy_m"] for m in metrics}) >= 4  # the cells differ: recordings, estimators, voxels
    rows = list(csv.DictReader((tmp_path / "serial" / "results.csv").open()))
    assert [r["status"] for r in rows] == ["ok"] * 8 and (tmp_path / "serial" / "results.md").is_file()
    assert (tmp_path / "serial" / "T_xy_m_vs_voxel_size_m.png").stat().st_size > 1000

    pytest.importorskip("ray", reason='Ray is not installed (pip install -e ".[batch]")')
    assert batch(spec, tmp_path / "ray", "--workers", "2") == 0
    assert cell_results(tmp_path / "ray") == serial  # bit-identical trajectories, identical metrics


def test_a_failed_cell_is_reported_the_others_finish_and_a_rerun_skips_done_cells(recordings, tmp_path, caplog):
    caplog.set_level(logging.INFO)
    root = tmp_path / "spec"
    shutil.copytree(recordings / "recs", root / "recs")
    truth = (root / "recs" / "b" / "truth.tum").read_bytes()
    (root / "recs" / "b" / "truth.tum").unlink()  # b's cells cannot start: no initial pose
    spec = write_spec(root, duration_s=0.5, grid={}, estimators=["kiss-icp", "water-plane"], metric="T_xyz_m")
    out = tmp_path / "out"

    assert batch(spec, out, "--serial") == 1
    rows = {(r["recording"], r["estimator"]): r for r in csv.DictReader((out / "results.csv").open())}
    assert {k: r["status"] for k, r in rows.items()} == {
        ("a", "kiss-icp"): "ok",
        ("a", "water-plane"): "ok",
        ("b", "kiss-icp"): "failed",
        ("b", "water-plane"): "failed",
    }
    assert "truth.tum: no truth trajectory" in rows["b", "kiss-icp"]["error"]
    assert 0 < float(rows["a", "kiss-icp"]["T_xyz_m"]) < 1.0 and rows["b", "kiss-icp"]["T_xyz_m"] == ""
    assert "cell b_kiss-icp" in caplog.text and "no truth trajectory" in caplog.text
    done = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("a_*/eval.json")}
    assert len(done) == 2

    (root / "recs" / "b" / "truth.tum").write_bytes(truth)
    caplog.clear()
    assert batch(spec, out, "--serial") == 0  # only b's two cells run again
    assert "4 cells: 2 done already" in caplog.text
    assert {p: p.stat().st_mtime_ns for p in done} == done
    assert not list((out / "cells").glob("*/error.txt"))
    assert batch(spec, out, "--serial", "--force") == 0
    assert all(p.stat().st_mtime_ns != t for p, t in done.items())


def test_a_bad_spec_names_the_key_before_anything_runs(recordings):
    def load(**fields) -> None:
        load_spec(write_spec(recordings, **fields))

    with pytest.raises(ConfigError, match="voxel_size_mm"):
        load(grid={"estimator.coastal_kiss.odometry.voxel_size_mm": [1.0]})
    with pytest.raises(ConfigError, match="max_iterations"):
        load(grid={"estimator.coastal_kiss.odometry.max_iterations": [0]})
    with pytest.raises(InputError, match="only estimator.coastal_kiss"):
        load(grid={"mavlink.rate_hz": [5]})
    with pytest.raises(InputError, match="matches nothing"):
        load(recordings=["missing/*"])
    with pytest.raises(ConfigError, match="grid or cases"):
        load(cases=[{"estimator.coastal_kiss.pose_factor_every": 5}])
    spec, cells = load_spec(write_spec(recordings, grid={}, cases=[{"estimator.coastal_kiss.pose_factor_every": 5}]))
    assert [c.config.pose_factor_every for c in cells] == [5] * 4
    assert all(Path(c.recording).is_absolute() for c in cells)  # as a cluster node must open it
    assert {c.config.mode for c in cells} == {"coastal-kiss", "kiss-icp"}
    assert {c.config.odometry.prediction_window for c in cells if c.estimator == "kiss-stock"} == {1}
