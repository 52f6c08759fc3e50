"""Fixtures for test inputs: the simulator's recording (made here, every clone has it) and the real
captures in ../shared/data (present beside some checkouts only; tests of them skip elsewhere).

COMPANION_TEST_SHARED names another folder to use as ../shared, e.g. a missing one to see which
tests skip on a fresh clone: `COMPANION_TEST_SHARED=/nonexistent .venv/bin/python -m pytest -rs ...`.
"""

import os
import pathlib

import pytest
from pcap_files import SHARED_OUSTER, SIM_DURATION_S

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("COMPANION_TEST_SHARED", ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """../shared/data beside the checkout; tests that need it skip where a clone has none."""
    path = SHARED / "data"
    if not path.is_dir():
        pytest.skip(f"shared data not found at {path} (a user's clone has no ../shared)")
    return path


@pytest.fixture(scope="session")
def sim_recording(tmp_path_factory) -> pathlib.Path:
    """SIM_DURATION_S of the kaneohe-short preset written by the simulator, without cameras: lidar.pcap
    (real Ouster packets, OS-1-128-like, RNG15_RFL8_NIR8, no IMU packets), lidar.json, imu.sbg,
    truth.tum, recording.yaml, map.tif. Shared by the session: copy a file before damaging it."""
    from companion.sim.config import load_sim_config
    from companion.sim.recording import write_recording

    out = tmp_path_factory.mktemp("sim") / "rec"
    write_recording(load_sim_config("kaneohe-short", duration_s=SIM_DURATION_S, cameras=False), out)
    return out


@pytest.fixture
def ouster_capture(request):
    """ouster_capture(name) -> (pcap, metadata JSON) paths: "sim" is sim_recording's capture, "os128",
    "os64" and "os32" the real ones of SHARED_OUSTER (asking for one skips the test where there is no
    shared data), so a test parametrized over names runs its "sim" case on every clone."""

    def get(name: str) -> tuple[pathlib.Path, pathlib.Path]:
        if name == "sim":
            recording = request.getfixturevalue("sim_recording")
            return recording / "lidar.pcap", recording / "lidar.json"
        folder = request.getfixturevalue("shared_data") / "ouster"
        pcap_name, meta_name = SHARED_OUSTER[name]
        return folder / pcap_name, folder / meta_name

    return get
