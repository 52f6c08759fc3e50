"""write_recording's camera process: same bytes as an in-process render, progress and errors come back."""

from __future__ import annotations

import pytest

from companion.sim.config import SimConfig, load_sim_config
from companion.sim.mission import build_mission
from companion.sim.recording import _write_cameras, write_recording


def _cameras_only(duration_s: float) -> SimConfig:
    config = load_sim_config("makalii-short", duration_s=duration_s, seed=3)
    return config.model_copy(update={"lidar": config.lidar.model_copy(update={"enabled": False})})


def test_cameras_from_the_child_process_match_an_in_process_render(tmp_path):
    config = _cameras_only(0.3)
    counts: dict[str, int] = {}
    timings: dict[str, float] = {}
    meta = write_recording(
        config, tmp_path / "child", progress=lambda n, s: counts.update({s: counts.get(s, 0) + n}), timings=timings
    )
    entries = _write_cameras(build_mission(config), tmp_path / "ref", None)
    assert meta.streams.cameras and len(meta.streams.cameras) == len(entries) >= 1
    assert [c.name for c in meta.streams.cameras] == [e["name"] for e in entries]
    files = ["camchain.yaml"] + [e[k] for e in entries for k in ("file", "times")]
    files += [f"{e['labels_dir']}/{p.name}" for e in entries for p in (tmp_path / "ref" / e["labels_dir"]).iterdir()]
    for name in files:
        assert (tmp_path / "child" / name).read_bytes() == (tmp_path / "ref" / name).read_bytes(), name
    n_frames = sum(len((tmp_path / "ref" / e["times"]).read_text().split()) for e in entries)
    assert counts == {"camera": n_frames} and n_frames >= len(entries) * 4
    assert timings["cameras"] > 0 and "cameras_wait" in timings


def test_an_error_in_the_camera_process_is_raised_with_its_traceback(tmp_path):
    (tmp_path / "cam0_labels").write_text("a file where the label directory goes")
    with pytest.raises(RuntimeError, match="(?s)camera process failed.*FileExistsError"):
        write_recording(_cameras_only(0.2), tmp_path)
