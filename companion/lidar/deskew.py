"""Motion compensation of a sweep to its last column, for the stages that use the raw points.

The simulated satellite view reads the scan's own xyz, each pixel in the sensor frame at its column's
capture time (KISS-ICP's own deskew, off by default, applies only to the points KISS-ICP registers).
At 2 m/s a 0.1 s sweep moves the sensor 0.2 m, and a 5 deg/s turn smears a shore 50 m away by 0.4 m,
so the shoreline is moved to the end-of-sweep frame (the time its pose factor refers to) under
constant velocity: the twist of the last odometry increment, open loop (nothing registered from the
deskewed points feeds back into that twist), first order in time (rotation vector scaled, translation
linear), which is exact to millimetres over one sweep.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def deskew_to_end(
    xyz_lidar_m: np.ndarray,
    column_t_s: np.ndarray,
    T_prev_curr_lidar: np.ndarray,
    dt_s: float,
    end_s: float | None = None,
) -> np.ndarray:
    """(H, W, 3) points of column c moved to the sensor frame at end_s (default column_t_s[-1]).

    T_prev_curr_lidar: the sensor's motion over dt_s seconds (previous sweep end -> this sweep end,
    e.g. from odometry), taken as constant velocity. Zero points (no return) stay zero."""
    xyz = np.asarray(xyz_lidar_m, dtype=float)
    if dt_s <= 0:
        return xyz.copy()
    rotvec_rad_s = Rotation.from_matrix(T_prev_curr_lidar[:3, :3]).as_rotvec() / dt_s
    v_mps = T_prev_curr_lidar[:3, 3] / dt_s
    # T_end_c = (T_c_end)^-1, with T_c_end the motion from column time to the end: tau = t_end - t_c
    tau_s = float(column_t_s[-1] if end_s is None else end_s) - np.asarray(column_t_s, dtype=float)
    R_c_end = Rotation.from_rotvec(np.outer(tau_s, rotvec_rad_s)).as_matrix()  # (W, 3, 3)
    t_c_end = np.outer(tau_s, v_mps)  # (W, 3)
    # p_end = R_c_end^T (p_c - t_c_end), as one (H,3) @ (3,3) product per column: a batched matmul
    # costs ~0.5 ms for 128 x 1024 points where the equivalent einsum takes ~6 ms
    out = np.matmul((xyz - t_c_end[None, :, :]).transpose(1, 0, 2), R_c_end).transpose(1, 0, 2)
    out[(xyz[..., 0] == 0.0) & (xyz[..., 1] == 0.0) & (xyz[..., 2] == 0.0)] = 0.0
    return out
