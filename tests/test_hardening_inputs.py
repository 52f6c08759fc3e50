"""Bad inputs to `companion replay` and `companion map show` give one clear error line and exit 2,
never a traceback or a run on less than was asked for (issue 19, findings 4 and 5). Every input is
made here: a 2 s simulated recording (real pcap, sbgECom stream, truth, map), then damaged."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import rasterio
import yaml
from rasterio.transform import Affine

from companion.cli import main

TIFF_NO_CRS = "no CRS"


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    out = tmp_path_factory.mktemp("sim") / "rec"
    write_recording(load_sim_config("kaneohe-short", duration_s=2.0, cameras=False), out)
    return out


@pytest.fixture
def recording(simulated, tmp_path):
    """A fresh copy of the simulated recording to damage."""
    return shutil.copytree(simulated, tmp_path / "rec")


def write_bad_map(path, kind: str) -> None:
    """A map file that is not a usable GeoTIFF: absent, not a raster at all, or without a CRS."""
    path.unlink(missing_ok=True)
    if kind == "garbage":
        path.write_bytes(b"II*\x00 this is not a tiff")
    elif kind == TIFF_NO_CRS:
        with rasterio.open(
            path,
            "w",
            driver="GTiff",
            height=8,
            width=8,
            count=1,
            dtype="uint8",
            transform=Affine(1.0, 0.0, 0.0, 0.0, -1.0, 8.0),
        ) as dst:
            dst.write(np.ones((1, 8, 8), np.uint8))


def replay(capsys, recording, *options: str) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["replay", str(recording), "--out", str(recording / "est.tum"), "--no-progress", *options])
    return code, capsys.readouterr().err


def assert_one_error_line(code: int, err: str, *fragments: str) -> None:
    assert code == 2 and "Traceback" not in err
    (line,) = [line for line in err.splitlines() if line.startswith("companion: error: ")]
    for fragment in fragments:
        assert fragment in line


def test_replay_without_truth_says_it_needs_the_first_truth_pose(recording, capsys):
    (recording / "truth.tum").unlink()
    code, err = replay(capsys, recording, "--estimator", "kiss-icp")
    assert_one_error_line(
        code,
        err,
        f"{recording / 'truth.tum'}: no truth trajectory",
        "replay initialises the estimator from the first truth pose",
    )
    assert not (recording / "est.tum").exists()


def test_replay_with_a_garbage_truth_file_names_it(recording, capsys):
    (recording / "truth.tum").write_text("# t x y z qx qy qz qw\nnot a pose\n")
    code, err = replay(capsys, recording, "--estimator", "kiss-icp")
    assert_one_error_line(code, err, f"{recording / 'truth.tum'}: no valid poses")


@pytest.mark.parametrize(
    "kind, reason",
    [
        ("missing", "no such map file"),
        ("garbage", "not a readable GeoTIFF"),
        (TIFF_NO_CRS, "the raster has no CRS (not georeferenced)"),
    ],
)
def test_replay_with_a_bad_map_names_the_map_and_why(recording, capsys, kind, reason):
    write_bad_map(recording / "map.tif", kind)
    code, err = replay(capsys, recording)
    assert_one_error_line(code, err, f"{recording / 'map.tif'}: {reason}", "the coastline map of the recording")


@pytest.mark.parametrize(
    "keys, value, fragment",
    [
        (("origin", "lat_deg"), 123.0, "origin.lat_deg: Input should be less than or equal to 90"),
        (("streams", "lidar", "format"), "mp3", "streams.lidar.format: Input should be 'pcap' or 'osf'"),
        (("map",), None, "map: Field required"),
    ],
)
def test_replay_with_an_invalid_recording_yaml_names_the_file_and_key(recording, capsys, keys, value, fragment):
    path = recording / "recording.yaml"
    meta = yaml.safe_load(path.read_text())
    *parents, last = keys
    parent = meta
    for key in parents:
        parent = parent[key]
    parent.pop(last) if value is None else parent.update({last: value})
    path.write_text(yaml.safe_dump(meta))
    code, err = replay(capsys, recording)
    assert_one_error_line(code, err, f"{path}: invalid recording metadata: {fragment}")


@pytest.mark.parametrize(
    "content, fragment",
    [
        (b"origin: {lat_deg: [", "expected the node content"),
        (b"- a\n- list\n", "<top level>: Input should be a valid dictionary"),
        (b"origin: \xff\n", "'utf-8' codec can't decode byte 0xff"),
    ],
)
def test_replay_with_an_unparsable_recording_yaml_names_the_file(recording, capsys, content, fragment):
    path = recording / "recording.yaml"
    path.write_bytes(content)
    code, err = replay(capsys, recording)
    assert_one_error_line(code, err, f"{path}: invalid recording metadata: ", fragment)


def test_replay_of_a_directory_without_recording_yaml(tmp_path, capsys):
    code, err = replay(capsys, tmp_path)
    assert_one_error_line(code, err, f"{tmp_path / 'recording.yaml'}: No such file or directory")


@pytest.mark.parametrize("content", [b"", bytes(np.random.default_rng(5).integers(0, 256, 20000, dtype=np.uint8))])
def test_replay_imu_refuses_an_empty_or_garbage_imu_stream(recording, capsys, content):
    (recording / "imu.sbg").write_bytes(content)
    code, err = replay(capsys, recording, "--imu")
    assert_one_error_line(
        code, err, f"{recording / 'imu.sbg'}: 0 usable IMU samples", "replay without --imu for LiDAR only"
    )
    assert not (recording / "est.tum").exists()


def test_replay_imu_without_an_imu_stream_is_refused(recording, capsys):
    path = recording / "recording.yaml"
    meta = yaml.safe_load(path.read_text())
    del meta["streams"]["imu"]
    path.write_text(yaml.safe_dump(meta))
    code, err = replay(capsys, recording, "--imu")
    assert_one_error_line(code, err, f"{recording}: the recording has no IMU stream")


def test_replay_runs_on_the_undamaged_recording(recording, capsys):
    """The control: the same recording replays with the IMU, about 20 scans in 2 s."""
    code, err = replay(capsys, recording, "--estimator", "kiss-icp", "--imu")
    assert code == 0 and "error" not in err
    poses = np.loadtxt(recording / "est.tum")
    assert 15 <= len(poses) <= 21


@pytest.mark.parametrize(
    "kind, reason",
    [
        ("missing", "no such map file"),
        ("garbage", "not a readable GeoTIFF"),
        (TIFF_NO_CRS, "the raster has no CRS (not georeferenced)"),
    ],
)
def test_map_show_on_a_bad_map_names_it(tmp_path, capsys, kind, reason):
    path = tmp_path / "map.tif"
    write_bad_map(path, kind)
    code = main(["map", "show", str(path), "--out", str(tmp_path / "map.png")])
    assert_one_error_line(code, capsys.readouterr().err, f"{path}: {reason}")
    assert not (tmp_path / "map.png").exists()


def test_map_show_on_a_bad_trajectory_names_it(simulated, tmp_path, capsys):
    track = tmp_path / "track.tum"
    track.write_text("# header only\n")
    code = main(
        ["map", "show", str(simulated / "map.tif"), "--out", str(tmp_path / "map.png"), "--trajectory", str(track)]
    )
    assert_one_error_line(code, capsys.readouterr().err, f"{track}: no poses")
    assert (
        main(
            [
                "map",
                "show",
                str(simulated / "map.tif"),
                "--out",
                str(tmp_path / "map.png"),
                "--trajectory",
                str(simulated / "truth.tum"),
            ]
        )
        == 0
    )
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_map_build_on_a_garbage_vector_file_names_it(tmp_path, capsys):
    vector = tmp_path / "land.geojson"
    vector.write_text("{not json")
    code = main(["map", "build", str(vector), "--out", str(tmp_path / "map.tif"), "--origin", "21.5975,-158.1040"])
    assert_one_error_line(code, capsys.readouterr().err, f"{vector}: ")
    assert not (tmp_path / "map.tif").exists()
