"""config.yaml validation: every error names the key path, the value and what is allowed."""

import subprocess
import sys
from pathlib import Path

import pytest
import shapely
import yaml

from companion.cli import main
from companion.coastline_map import CoastlineMap
from companion.config import Config, ConfigError, EstimatorConfig, config_from_dict, load_config
from companion.frames import GeodeticOrigin
from companion.workers import choose_estimators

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
    assert main(["config", "check", "--offline", str(good)]) == 0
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


# ----- what `companion run` would reject, `config check` rejects first (issue 19, findings 1 and 4) --

KEY_HEX = "00112233445566778899aabbccddeeff" * 2  # 32 bytes as 64 hex digits


def _check(tmp_path, capsys, text: str | bytes, *options: str) -> tuple[int, str]:
    """`companion config check` on a config file holding text: (exit code, stderr)."""
    path = tmp_path / "config.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    capsys.readouterr()
    code = main(["config", "check", *options, str(path)])
    return code, capsys.readouterr().err


def _map_file(tmp_path) -> Path:
    path = tmp_path / "map.tif"
    CoastlineMap.from_polygons(
        shapely.box(-50, 40, 200, 300), (-100, -100, 200, 100), 1.0, GeodeticOrigin(21.5975, -158.104)
    ).to_geotiff(path)
    return path


def test_coastal_kiss_without_a_map_is_refused_on_live_sensors(tmp_path, capsys):
    code, err = _check(tmp_path, capsys, "estimator: {primary: coastal-kiss}\nmap: {path: null}\n")
    assert code == 2 and "Traceback" not in err
    assert "map.path = None: estimator 'coastal-kiss'" in err and "GeoTIFF" in err
    assert len(err.strip().splitlines()) == 1
    assert _check(tmp_path, capsys, "map: {path: null}\n", "--offline")[0] == 0  # a recording brings its map
    no_map_mode = "estimator: {coastal_kiss: {mode: kiss-icp}}\nsensors: {imu: {enabled: false}}\n"
    assert _check(tmp_path, capsys, no_map_mode)[0] == 0
    assert (
        _check(tmp_path, capsys, f"map: {{path: {_map_file(tmp_path)}}}\nsensors: {{imu: {{enabled: false}}}}\n")[0]
        == 0
    )


CAMCHAIN = "cam0: {camera_model: pinhole, intrinsics: [380, 380, 480, 300], distortion_model: none, \
distortion_coeffs: [], resolution: [960, 600]}\n"


def test_auto_estimators_follow_the_sensors():
    both, lidar_only = Config().estimator, (True, False)
    assert choose_estimators(both, True, True) == ("coastal-kiss", "visual")
    assert choose_estimators(both, *lidar_only) == ("coastal-kiss", "none")
    assert choose_estimators(both, False, True) == ("visual", "none")  # cameras only: visual alone
    explicit = EstimatorConfig(primary="visual", fallback="coastal-kiss")
    assert choose_estimators(explicit, True, True) == ("visual", "coastal-kiss")


@pytest.mark.parametrize("key", ["primary", "fallback"])
def test_the_visual_estimator_needs_calibrated_cameras_and_a_map(tmp_path, capsys, key):
    code, err = _check(tmp_path, capsys, f"estimator: {{{key}: visual}}\n")
    assert code == 2 and "Traceback" not in err
    assert f"estimator.{key} = 'visual': needs cameras, and sensors.cameras is empty" in err
    assert "map.path = None: estimator " in err and "'visual'" in err
    uncalibrated = "sensors: {cameras: [{name: cam0, device: /dev/video0}]}\n"
    code, err = _check(tmp_path, capsys, uncalibrated)  # auto: the cameras make visual the fallback
    assert code == 2 and "sensors.cameras[0].camchain = None: estimator.fallback = 'auto' (here 'visual')" in err
    (tmp_path / "camchain.yaml").write_text(CAMCHAIN)
    ok = f"map: {{path: {_map_file(tmp_path)}}}\nsensors: {{imu: {{enabled: false}}, cameras: [{{name: cam0, "
    ok += f"device: /dev/video0, camchain: {tmp_path / 'camchain.yaml'}, camchain_key: KEY}}]}}\n"
    code, err = _check(tmp_path, capsys, ok.replace("KEY", "cam0"))
    assert code == 2 and err.count("\n") == 1 and "sensors.imu.enabled = False: estimator.fallback" in err
    code, err = _check(tmp_path, capsys, ok.replace("KEY", "cam7").replace("enabled: false", "enabled: true"))
    assert code == 2 and "sensors.cameras[0].camchain = " in err and "no 'cam7' (camchain_key of camera 'cam0')" in err
    assert _check(tmp_path, capsys, ok.replace("KEY", "cam0").replace("enabled: false", "enabled: true"))[0] == 0
    assert _check(tmp_path, capsys, f"estimator: {{{key}: visual}}\n", "--offline")[0] == 0  # the recording's


def test_coastal_kiss_without_the_lidar_is_refused(tmp_path, capsys):
    code, err = _check(
        tmp_path, capsys, "sensors: {lidar: {enabled: false}}\nestimator: {coastal_kiss: {mode: kiss-icp}}\n"
    )
    assert code == 2 and "estimator.primary = 'auto' (here 'coastal-kiss'): needs the LiDAR" in err


@pytest.mark.parametrize(
    "config_text, message",
    [
        ("map: {path: null}\n", "map.path = None: estimator 'coastal-kiss'"),
        ("estimator: {primary: visual}\n", "estimator.primary = 'visual': needs cameras"),
        ("mavlink: {signing: {key_file: KEY}}\n", "mavlink.signing.key_file = 'KEY': a signing key is 32 raw bytes"),
        ("mavlink: {endpoint: 'udp2:127.0.0.1:14550'}\n", "mavlink.endpoint = 'udp2:127.0.0.1:14550'"),
    ],
)
def test_run_refuses_a_config_it_cannot_run_before_starting(tmp_path, config_text, message):
    key = tmp_path / "short.key"
    key.write_text("0011223344")
    path = tmp_path / "config.yaml"
    path.write_text(config_text.replace("KEY", str(key)))
    done = subprocess.run(
        [sys.executable, "-m", "companion", "run", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"companion: error: {path}: " in done.stderr and message.replace("KEY", str(key)) in done.stderr


def test_non_utf8_config_is_one_clear_error(tmp_path, capsys):
    code, err = _check(tmp_path, capsys, b"mavlink: {endpoint: '\xff\xfe'}\n")
    assert code == 2 and "Traceback" not in err
    assert f"{tmp_path / 'config.yaml'}: cannot read configuration: 'utf-8' codec can't decode byte 0xff" in err


@pytest.mark.parametrize(
    "endpoint",
    [
        "udp2:127.0.0.1:14550",
        "udpout:127.0.0.1",
        "udpout:127.0.0.1:70000",
        "tcp::5760",
        "serial:/dev/ttyAMA0",
        "serial:/dev/ttyAMA0:fast",
        "14550",
    ],
)
def test_bad_mavlink_endpoint_is_refused(tmp_path, capsys, endpoint):
    code, err = _check(tmp_path, capsys, f"mavlink: {{endpoint: '{endpoint}'}}\n", "--offline")
    assert code == 2 and "Traceback" not in err
    assert f"mavlink.endpoint = '{endpoint}': not a MAVLink endpoint; allowed: serial:DEVICE:BAUD, " in err


@pytest.mark.parametrize("endpoint", ["udpout:127.0.0.1:14550", "udpin:0.0.0.0:14550", "tcp:127.0.0.1:5760"])
def test_good_mavlink_endpoints_pass(tmp_path, capsys, endpoint):
    assert _check(tmp_path, capsys, f"mavlink: {{endpoint: '{endpoint}'}}\n", "--offline") == (0, "")


def test_missing_serial_device_is_a_warning_not_an_error(tmp_path, capsys, caplog):
    code, err = _check(tmp_path, capsys, "mavlink: {endpoint: 'serial:/dev/no-such-tty:921600'}\n", "--offline")
    assert code == 0 and err == ""
    assert "mavlink.endpoint: serial device /dev/no-such-tty does not exist now" in caplog.text


@pytest.mark.parametrize(
    "content, reason",
    [
        (None, "No such file or directory"),
        (b"0011223344", "a signing key is 32 raw bytes or 64 hex digits"),
        (bytes(16), "a signing key is 32 raw bytes or 64 hex digits"),
    ],
)
def test_missing_or_short_signing_key_is_refused(tmp_path, capsys, content, reason):
    key = tmp_path / "signing.key"
    if content is not None:
        key.write_bytes(content)
    code, err = _check(tmp_path, capsys, f"mavlink: {{signing: {{key_file: {key}}}}}\n", "--offline")
    assert code == 2 and "Traceback" not in err
    assert f"mavlink.signing.key_file = '{key}': {reason}" in err


def test_valid_signing_key_passes(tmp_path, capsys):
    key = tmp_path / "signing.key"
    key.write_text(KEY_HEX + "\n")
    assert _check(tmp_path, capsys, f"mavlink: {{signing: {{key_file: {key}}}}}\n", "--offline") == (0, "")


@pytest.mark.parametrize("content, reason", [(None, "no such map file"), (b"not a tiff", "not a readable GeoTIFF")])
def test_unreadable_map_file_is_refused(tmp_path, capsys, content, reason):
    path = tmp_path / "land.tif"
    if content is not None:
        path.write_bytes(content)
    code, err = _check(tmp_path, capsys, f"map: {{path: {path}}}\n")
    assert code == 2 and "Traceback" not in err
    assert f"map.path = '{path}': {reason}" in err


@pytest.mark.parametrize("text", ["", "# only a comment\n"])
def test_empty_config_is_accepted_with_a_warning(tmp_path, capsys, caplog, text):
    code, err = _check(tmp_path, capsys, text, "--offline")
    assert code == 0 and err == ""
    assert f"{tmp_path / 'config.yaml'} is empty: all defaults are used" in caplog.text
