"""Trajectory accuracy in the paper's terms (evo underneath).

ATE: absolute errors of time-associated poses in the common (map) frame, RMSE over the mission:
T_xy (horizontal), T_z (vertical) [m] and R (rotation angle of T_ref^-1 T_est) [deg].
RPE: errors of consecutive-pose motions (1 frame apart) [m, deg].
"""

from __future__ import annotations

import numpy as np
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D

from companion.eval.trajectory import Trajectory

RMSE = metrics.StatisticsType.rmse


def to_evo(traj: Trajectory) -> PoseTrajectory3D:
    return PoseTrajectory3D(poses_se3=list(traj.T), timestamps=traj.t_s)


def associate(est: Trajectory, ref: Trajectory, max_diff_s: float = 0.01) -> tuple[PoseTrajectory3D, PoseTrajectory3D]:
    """(ref, est) evo trajectories of the pose pairs whose timestamps differ by <= max_diff_s."""
    try:
        return sync.associate_trajectories(to_evo(ref), to_evo(est), max_diff=max_diff_s)
    except sync.SyncException as exc:
        raise ValueError(f"no poses associated within {max_diff_s} s: {exc}") from exc


def _ape(ref: PoseTrajectory3D, est: PoseTrajectory3D, relation) -> metrics.APE:
    ape = metrics.APE(relation)
    ape.process_data((ref, est))
    return ape


def _rpe(ref: PoseTrajectory3D, est: PoseTrajectory3D, relation) -> float:
    if ref.num_poses < 2:
        return float("nan")
    rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
    rpe.process_data((ref, est))
    return float(rpe.get_statistic(RMSE))


def evaluate(est: Trajectory, ref: Trajectory, align: bool = False, max_diff_s: float = 0.01) -> dict:
    """ATE/RPE of est against ref; align=True first fits est to ref with SE(3) Umeyama.

    Returns plain floats: T_xy_m, T_z_m, T_xyz_m, R_deg (ATE RMSE), T_xy_max_m, T_xy_mean_m,
    rpe_trans_m, rpe_rot_deg, n (matched poses), duration_s, ref_length_m.
    """
    ref_e, est_e = associate(est, ref, max_diff_s)
    if align:
        est_e.align(ref_e, correct_scale=False)
    ape_t = _ape(ref_e, est_e, metrics.PoseRelation.translation_part)
    err = np.asarray(ape_t.E)  # (n, 3) est - ref positions in the reference frame
    err_xy = np.linalg.norm(err[:, :2], axis=1)
    return {
        "T_xy_m": float(np.sqrt(np.mean(err_xy**2))),
        "T_z_m": float(np.sqrt(np.mean(err[:, 2] ** 2))),
        "T_xyz_m": float(ape_t.get_statistic(RMSE)),
        "R_deg": float(_ape(ref_e, est_e, metrics.PoseRelation.rotation_angle_deg).get_statistic(RMSE)),
        "T_xy_max_m": float(err_xy.max()),
        "T_xy_mean_m": float(err_xy.mean()),
        "rpe_trans_m": _rpe(ref_e, est_e, metrics.PoseRelation.translation_part),
        "rpe_rot_deg": _rpe(ref_e, est_e, metrics.PoseRelation.rotation_angle_deg),
        "n": int(ref_e.num_poses),
        "duration_s": float(ref_e.timestamps[-1] - ref_e.timestamps[0]),
        "ref_length_m": float(ref_e.path_length),
        "aligned": bool(align),
    }


def error_over_time(est: Trajectory, ref: Trajectory, max_diff_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, err_xy_m) horizontal position error at each associated pose (est timestamps)."""
    ref_e, est_e = associate(est, ref, max_diff_s)
    err_xy = np.linalg.norm(est_e.positions_xyz[:, :2] - ref_e.positions_xyz[:, :2], axis=1)
    return np.asarray(est_e.timestamps), err_xy
