"""Timestamped pose trajectories and TUM files ("t x y z qx qy qz qw" per line)."""
from __future__ import annotations

import logging
import pathlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)


@dataclass
class Trajectory:
    """Poses T (N, 4, 4) of a body in a fixed frame (e.g. T_map_vehicle) at times t_s (N,) [s]."""

    t_s: np.ndarray
    T: np.ndarray

    def __post_init__(self) -> None:
        self.t_s = np.asarray(self.t_s, dtype=float).reshape(-1)
        self.T = np.asarray(self.T, dtype=float).reshape(-1, 4, 4)
        if len(self.t_s) != len(self.T):
            raise ValueError(f"{len(self.t_s)} timestamps for {len(self.T)} poses")

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def positions_m(self) -> np.ndarray:
        """(N, 3) translations."""
        return self.T[:, :3, 3]

    @classmethod
    def from_tum_array(cls, rows: np.ndarray) -> Trajectory:
        """From an (N, 8) array of t, x, y, z, qx, qy, qz, qw."""
        rows = np.asarray(rows, dtype=float).reshape(-1, 8)
        T = np.tile(np.eye(4), (len(rows), 1, 1))
        if len(rows):
            T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()  # scalar-last, normalises
        T[:, :3, 3] = rows[:, 1:4]
        return cls(rows[:, 0], T)

    def to_tum_array(self) -> np.ndarray:
        """(N, 8) t, x, y, z, qx, qy, qz, qw."""
        quat_xyzw = Rotation.from_matrix(self.T[:, :3, :3]).as_quat() if len(self) else np.zeros((0, 4))
        return np.column_stack([self.t_s, self.positions_m, quat_xyzw])


def read_tum(path) -> Trajectory:
    """Read a TUM file, skipping comments; malformed or non-finite lines and repeated or
    backward timestamps are dropped with a warning (the poses stay sorted by time)."""
    rows, bad = [], 0
    for line in pathlib.Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            values = []
        if len(values) != 8 or not np.isfinite(values).all() or np.linalg.norm(values[4:]) < 1e-9:
            bad += 1
            continue
        if rows and values[0] <= rows[-1][0]:
            bad += 1
            continue
        rows.append(values)
    if bad:
        log.warning("%s: dropped %d malformed or out-of-order lines, kept %d poses", path, bad, len(rows))
    return Trajectory.from_tum_array(np.array(rows).reshape(-1, 8))


def write_tum(path, traj: Trajectory) -> None:
    """Write t [s] with ns digits, positions [m] with um digits, unit quaternions."""
    np.savetxt(path, traj.to_tum_array(), fmt=["%.9f"] + ["%.6f"] * 3 + ["%.9f"] * 4,
               header="t x y z qx qy qz qw")
