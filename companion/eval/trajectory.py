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
    """Read a TUM file, skipping comments; malformed or non-finite lines are dropped with a warning,
    poses out of time order are sorted by time (one log line) and a repeated timestamp keeps its first pose."""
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
        rows.append(values)
    if bad:
        log.warning("%s: dropped %d malformed lines, kept %d poses", path, bad, len(rows))
    return Trajectory.from_tum_array(_sorted_by_time(np.array(rows).reshape(-1, 8), path))


def _sorted_by_time(rows: np.ndarray, path) -> np.ndarray:
    """(N, 8) TUM rows in increasing time, logging once when they were not."""
    if np.all(np.diff(rows[:, 0]) > 0):
        return rows
    _, first = np.unique(rows[:, 0], return_index=True)  # sorted times, each one's first row
    repeated = len(rows) - len(first)
    log.warning(
        "%s: timestamps out of order: sorted %d poses by time%s",
        path,
        len(first),
        f", dropped {repeated} with a repeated timestamp" if repeated else "",
    )
    return rows[first]


def write_tum(path, traj: Trajectory) -> None:
    """Write t [s] with ns digits, positions [m] with um digits, unit quaternions."""
    np.savetxt(path, traj.to_tum_array(), fmt=["%.9f"] + ["%.6f"] * 3 + ["%.9f"] * 4, header="t x y z qx qy qz qw")
