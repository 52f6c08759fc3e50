"""config.yaml validation: every error names the key path, the value and what is allowed."""
from pathlib import Path

import pytest
import yaml

from companion.cli import main
from companion.config import Config, ConfigError, config_from_dict, load_config

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_config_validates():
    config = load_config(ROOT / "config.yaml")
    assert config.mavlink.source_component == 197
    assert config.mavlink.rate_hz == 20.0
    assert config.sensors.lidar.lidar_mode == "1024x10"


def test_out_of_range_value_names_key_value_and_limit():
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"mavlink": {"rate_hz": 100}})
    message = str(exc.value)
    assert "mavlink.rate_hz = 100" in message
    assert "less than or equal to 30" in message


def test_unknown_key_is_an_error_not_ignored():
    with pytest.raises(ConfigError, match=r"sensors\.lidar\.hostnme: unknown key"):
        config_from_dict({"sensors": {"lidar": {"hostnme": "os1.local"}}})


def test_bad_choice_lists_the_allowed_values():
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"estimator": {"primary": "gps"}})
    assert "estimator.primary = 'gps'" in str(exc.value)
    assert "coastal-kiss" in str(exc.value) and "visual" in str(exc.value)


def test_every_problem_is_reported_at_once():
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"origin": {"lat_deg": 95}, "mavlink": {"source_component": 0}})
    lines = [line for line in str(exc.value).splitlines() if line.startswith("  ")]
    assert len(lines) == 2


def test_duplicate_camera_names_rejected():
    cams = [{"name": "cam0", "device": "/dev/video0"}, {"name": "cam0", "device": "/dev/video1"}]
    with pytest.raises(ConfigError, match="camera names must be unique"):
        config_from_dict({"sensors": {"cameras": cams}})


def test_non_mapping_file_is_rejected(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(path)


def test_extrinsics_matrix_is_a_rigid_transform():
    config = Config()
    T = config.sensors.imu.T_vehicle_sensor.matrix()
    assert T[:3, :3] @ T[:3, :3].T == pytest.approx(__import__("numpy").eye(3))
    assert T[2, 3] == pytest.approx(0.5)
    assert T[1, 1] == pytest.approx(-1.0)  # rolled 180 deg: FRD unit in a FLU vehicle


def test_cli_check_prints_defaulted_config_and_fails_on_bad_file(tmp_path, capsys):
    good = tmp_path / "good.yaml"
    good.write_text("mavlink: {rate_hz: 25}\n")
    assert main(["config", "check", str(good)]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["mavlink"]["rate_hz"] == 25.0
    assert printed["mavlink"]["source_component"] == 197  # default filled in
    bad = tmp_path / "bad.yaml"
    bad.write_text("mavlink: {rate_hz: fast}\n")
    assert main(["config", "check", str(bad)]) == 2
    assert "mavlink.rate_hz = 'fast'" in capsys.readouterr().err


def test_simulator_yaml_errors_name_the_key_too(tmp_path):
    from companion.sim.config import load_sim_config

    path = tmp_path / "mission.yaml"
    path.write_text("base: kaneohe-short\nwaves: {hs: 2}\nroute: {speed_mps: -1}\n")
    with pytest.raises(ConfigError) as exc:
        load_sim_config(path)
    assert "waves.hs: unknown key" in str(exc.value)
    assert "route.speed_mps = -1" in str(exc.value)


def test_estimator_parameters_are_range_checked():
    bad = {"estimator": {"coastal_kiss": {"odometry": {"voxel_size_m": 0}, "water_plane": {"ransac_iterations": -1}}}}
    with pytest.raises(ConfigError) as exc:
        config_from_dict(bad)
    assert "estimator.coastal_kiss.odometry.voxel_size_m = 0: Input should be greater than 0" in str(exc.value)
    assert "estimator.coastal_kiss.water_plane.ransac_iterations = -1" in str(exc.value)
