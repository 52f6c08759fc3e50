"""Trajectory I/O and ATE/RPE metrics against known offsets; the `companion eval` CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from companion.cli import main
from companion.coastline_map import CoastlineMap
from companion.eval.metrics import error_over_time, evaluate
from companion.eval.trajectory import Trajectory, read_tum, write_tum
from companion.frames import GeodeticOrigin, T_from_xyz_rpy, make_T, rot_from_rpy


def mission(t_s: np.ndarray) -> Trajectory:
    """A boat running along a wavy shoreline at 2 m/s, yawing with the shore, rolling in waves."""
    poses = [
        T_from_xyz_rpy(
            2.0 * t,
            30.0 * np.sin(t / 10.0),
            0.2 * np.sin(t),
            0.05 * np.sin(1.3 * t),
            0.03 * np.cos(0.7 * t),
            np.arctan(3.0 * np.cos(t / 10.0)),
        )
        for t in t_s
    ]
    return Trajectory(t_s, poses)


@pytest.fixture(scope="module")
def ref() -> Trajectory:
    return mission(np.arange(0.0, 60.0, 0.1))


def shifted(traj: Trajectory, dx_world=(0.0, 0.0, 0.0), R_body=None) -> Trajectory:
    """Translate every pose in the world frame and rotate it in its body frame."""
    R_body = np.eye(3) if R_body is None else R_body
    T = traj.T.copy()
    T[:, :3, 3] += dx_world
    T = T @ make_T(R_body, np.zeros(3))
    return Trajectory(traj.t_s.copy(), T)


def test_horizontal_shift_of_1m(ref):
    r = evaluate(shifted(ref, (0.6, -0.8, 0.0)), ref)
    assert r["T_xy_m"] == pytest.approx(1.0, abs=1e-9)
    assert r["T_z_m"] == pytest.approx(0.0, abs=1e-9) and r["R_deg"] == pytest.approx(0.0, abs=1e-6)
    assert r["n"] == len(ref) and r["duration_s"] == pytest.approx(59.9)
    assert r["rpe_trans_m"] == pytest.approx(0.0, abs=1e-9)  # a constant offset has no relative error


def test_vertical_shift_of_1m(ref):
    r = evaluate(shifted(ref, (0.0, 0.0, 1.0)), ref)
    assert r["T_z_m"] == pytest.approx(1.0, abs=1e-9)
    assert r["T_xy_m"] == pytest.approx(0.0, abs=1e-9)
    assert r["T_xyz_m"] == pytest.approx(1.0, abs=1e-9)


def test_yaw_offset_of_2deg(ref):
    r = evaluate(shifted(ref, R_body=rot_from_rpy(0.0, 0.0, np.radians(2.0))), ref)
    assert r["R_deg"] == pytest.approx(2.0, abs=1e-6)
    assert r["T_xy_m"] == pytest.approx(0.0, abs=1e-9)
    # rotating the body by 2 deg turns each 1-frame motion by 2 deg: |d| * 2 sin(1 deg)
    steps = np.linalg.norm(np.diff(ref.positions_m, axis=0), axis=1)
    assert r["rpe_trans_m"] == pytest.approx(np.sqrt(np.mean((steps * 2 * np.sin(np.radians(1.0))) ** 2)), rel=0.05)


def test_combined_offsets_and_align(ref):
    est = shifted(ref, (3.0, 4.0, -0.5), rot_from_rpy(0.0, 0.0, np.radians(1.0)))
    r = evaluate(est, ref)
    assert (r["T_xy_m"], r["T_z_m"], r["R_deg"]) == pytest.approx((5.0, 0.5, 1.0), abs=1e-6)
    # SE(3) alignment removes a rigid world offset (not a body-frame rotation)
    aligned = evaluate(shifted(ref, (3.0, 4.0, -0.5)), ref, align=True)
    assert aligned["T_xy_m"] < 1e-6 and aligned["T_z_m"] < 1e-6 and aligned["aligned"]


def test_random_errors_rmse(ref):
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, [1.0, 1.0, 0.1], (len(ref), 3))
    est = Trajectory(ref.t_s, ref.T.copy())
    est.T[:, :3, 3] += noise
    r = evaluate(est, ref)
    assert r["T_xy_m"] == pytest.approx(np.sqrt(np.mean(np.sum(noise[:, :2] ** 2, axis=1))), rel=1e-9)
    assert r["T_z_m"] == pytest.approx(np.sqrt(np.mean(noise[:, 2] ** 2)), rel=1e-9)


def test_association_with_differing_rates(ref):
    # the estimate at 10 Hz from a LiDAR, 3 ms late, against truth at 100 Hz
    truth = mission(np.arange(0.0, 60.0, 0.01))
    t_est = np.arange(0.0, 59.0, 0.1) + 0.003
    est = shifted(mission(t_est), (1.0, 0.0, 0.0))
    r = evaluate(est, truth, max_diff_s=0.01)
    assert r["n"] == len(t_est)
    # the 3 ms mismatch at 2 m/s adds < 1 cm
    assert r["T_xy_m"] == pytest.approx(1.0, abs=0.01)
    t, err = error_over_time(est, truth)
    assert len(t) == len(t_est) and np.abs(err - 1.0).max() < 0.02
    with pytest.raises(ValueError, match="no poses associated"):
        evaluate(Trajectory(t_est + 0.05, est.T), truth, max_diff_s=0.001)


def test_error_over_time_grows_with_drift(ref):
    est = Trajectory(ref.t_s, ref.T.copy())
    est.T[:, 0, 3] += 0.1 * ref.t_s  # 0.1 m/s east drift
    t, err = error_over_time(est, ref)
    np.testing.assert_allclose(t, ref.t_s)
    np.testing.assert_allclose(err, 0.1 * ref.t_s, atol=1e-9)


def test_tum_round_trip(tmp_path, ref):
    path = tmp_path / "traj.tum"
    write_tum(path, ref)
    back = read_tum(path)
    np.testing.assert_allclose(back.t_s, ref.t_s, atol=1e-9)
    np.testing.assert_allclose(back.T, ref.T, atol=1e-6)
    first = path.read_text().splitlines()[1].split()
    assert len(first) == 8
    qx, qy, qz, qw = map(float, first[4:])  # scalar last
    assert np.hypot(np.hypot(qx, qy), np.hypot(qz, qw)) == pytest.approx(1.0)


def test_tum_reader_tolerates_bad_lines(tmp_path, caplog):
    path = tmp_path / "bad.tum"
    path.write_text(
        "# comment\n"
        "0.0 1 2 3 0 0 0 1\n"
        "0.1 1 2 nan 0 0 0 1\n"  # non-finite
        "0.2 1 2 3 0 0 0\n"  # truncated
        "0.3 1 2 3 0 0 0 0\n"  # zero quaternion
        "garbage\n"
        "0.4 4 5 6 0 0 0.7071068 0.7071068\n"
        "0.35 1 2 3 0 0 0 1\n"  # backwards in time: sorted in
        "0.4 7 8 9 0 0 0 1\n"
    )  # a repeated timestamp: the first pose is kept
    traj = read_tum(path)
    np.testing.assert_allclose(traj.t_s, [0.0, 0.35, 0.4])
    np.testing.assert_allclose(traj.T[2, :3, :3], rot_from_rpy(0.0, 0.0, np.pi / 2), atol=1e-6)
    assert "dropped 4 malformed lines, kept 4 poses" in caplog.text
    assert "sorted 3 poses by time, dropped 1 with a repeated timestamp" in caplog.text


def test_cli_writes_results_and_plots(tmp_path, ref, capsys):
    from companion.cli import main

    write_tum(tmp_path / "ref.tum", ref)
    write_tum(tmp_path / "est.tum", shifted(ref, (0.6, 0.8, 0.1)))
    cmap = CoastlineMap.from_polygons(
        shapely.box(-50, 40, 200, 300), (-100, -100, 200, 100), 1.0, GeodeticOrigin(21.5975, -158.104)
    )
    cmap.to_geotiff(tmp_path / "map.tif")
    out = tmp_path / "eval"
    rc = main(
        [
            "eval",
            str(tmp_path / "est.tum"),
            "--ref",
            str(tmp_path / "ref.tum"),
            "--map",
            str(tmp_path / "map.tif"),
            "--out",
            str(out),
            "--label",
            "shifted",
        ]
    )
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    assert results["label"] == "shifted" and results["T_xy_m"] == pytest.approx(1.0, abs=1e-5)
    assert results["T_z_m"] == pytest.approx(0.1, abs=1e-5)
    *_, row, wrote = capsys.readouterr().out.splitlines()
    assert row.split() == ["shifted", "1.0", "0.10", "0.0"]
    assert wrote == f"wrote {out / 'results.json'}, {out / 'trajectories.png'}, {out / 'error_over_time.png'}"
    for png in ("trajectories.png", "error_over_time.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_reports_unreadable_input(tmp_path):
    from companion.cli import main

    assert (
        main(
            [
                "eval",
                str(tmp_path / "missing.tum"),
                "--ref",
                str(tmp_path / "missing.tum"),
                "--out",
                str(tmp_path / "eval"),
            ]
        )
        == 2
    )


# ----- `companion eval` refuses what it cannot evaluate, sorts what it can (issue 19, findings 4, 5) ---


def _eval(tmp_path, capsys, est: Trajectory | str, ref: Trajectory) -> tuple[int, str, dict | None]:
    """`companion eval` of est (a trajectory, or a TUM file's text) against ref: (code, stderr, results)."""
    est_path, out = tmp_path / "est.tum", tmp_path / "eval"
    write_tum(tmp_path / "ref.tum", ref)
    if isinstance(est, str):
        est_path.write_text(est)
    else:
        write_tum(est_path, est)
    capsys.readouterr()
    code = main(["eval", str(est_path), "--ref", str(tmp_path / "ref.tum"), "--out", str(out)])
    err = capsys.readouterr().err
    results = out / "results.json"
    return code, err, json.loads(results.read_text(), parse_constant=_no_constant) if results.exists() else None


def _no_constant(name: str):
    raise AssertionError(f"results.json holds a bare {name}: not strict JSON")


def _reordered(traj: Trajectory, order: np.ndarray) -> Trajectory:
    return Trajectory(traj.t_s[order], traj.T[order])


@pytest.mark.parametrize("text", ["", "# t x y z qx qy qz qw\n", "garbage\n\x00\x01 not a pose\n1 2 3\n"])
def test_cli_refuses_an_empty_header_only_or_garbage_tum_file(tmp_path, capsys, ref, text):
    code, err, results = _eval(tmp_path, capsys, text, ref)
    assert code == 2 and results is None and "Traceback" not in err
    assert f"companion: error: {tmp_path / 'est.tum'}: no poses (empty, header-only" in err


def test_cli_refuses_a_binary_tum_file(tmp_path, capsys, ref):
    (tmp_path / "binary.tum").write_bytes(bytes(range(256)))
    code = main(["eval", str(tmp_path / "binary.tum"), "--ref", str(tmp_path / "binary.tum")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert f"companion: error: {tmp_path / 'binary.tum'}: 'utf-8' codec can't decode" in err


@pytest.mark.parametrize("order", ["shuffled", "reversed"])
def test_cli_sorts_shuffled_or_reversed_timestamps(tmp_path, capsys, caplog, ref, order):
    est = shifted(ref, (0.6, 0.8, 0.1), rot_from_rpy(0.0, 0.0, np.radians(2.0)))
    for name in ("sorted", order):
        (tmp_path / name).mkdir()
    _, _, expected = _eval(tmp_path / "sorted", capsys, est, ref)
    assert "out of order" not in caplog.text
    index = np.random.default_rng(3).permutation(len(est)) if order == "shuffled" else np.arange(len(est))[::-1]
    code, err, results = _eval(tmp_path / order, capsys, _reordered(est, index), ref)
    assert code == 0 and err == ""
    assert results["n"] == expected["n"] == 600
    for key in ("T_xy_m", "T_z_m", "R_deg", "rpe_trans_m", "rpe_rot_deg"):
        assert results[key] == pytest.approx(expected[key], abs=1e-9), key
    assert results["T_xy_m"] == pytest.approx(1.0, abs=1e-5) and results["R_deg"] == pytest.approx(2.0, abs=1e-6)
    assert f"{tmp_path / order / 'est.tum'}: timestamps out of order: sorted 600 poses by time\n" in caplog.text


@pytest.mark.parametrize("n_poses, step_s", [(1, 0.1), (9, 0.2), (30, 0.02)])  # too few poses; 0.58 s
def test_cli_refuses_a_trajectory_too_short_to_mean_anything(tmp_path, capsys, ref, n_poses, step_s):
    est = mission(np.arange(n_poses) * step_s)
    code, err, results = _eval(tmp_path, capsys, est, mission(np.arange(0.0, 10.0, 0.02)))
    assert code == 2 and results is None and "Traceback" not in err
    duration_s = (n_poses - 1) * step_s
    assert f"est.tum: only {n_poses} poses over {duration_s:.2f} s associate with" in err
    assert "an ATE needs at least 10 poses over 1.0 s" in err


def test_cli_writes_strict_json(tmp_path, capsys, ref):
    code, _, results = _eval(tmp_path, capsys, mission(np.arange(0.0, 1.0, 0.1)), ref)  # 10 poses, 0.9 s
    assert code == 2 and results is None
    code, _, results = _eval(tmp_path, capsys, mission(np.arange(0.0, 1.05, 0.1)), ref)  # 11 poses, 1.0 s
    assert code == 0 and results["n"] == 11 and results["T_xy_m"] == pytest.approx(0.0, abs=1e-6)
    assert np.isfinite(results["rpe_trans_m"]) and np.isfinite(results["rpe_rot_deg"])
