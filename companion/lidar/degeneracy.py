"""How well a scan constrains horizontal motion: the point-to-plane information of its surfaces.

A surface point constrains motion along its normal only, so the horizontal information of a scan is
H = sum n_h n_h^T over its planar points' horizontal normals (vehicle frame), the normals from the
local principal axes of the registration's own (voxelised) points. Along a smooth wall, a seawall or
a canopy face every normal points across the shore and H is nearly rank one: ICP has nothing to hold
on to along the shore, and KISS-ICP's result there is its own prediction pulled by the scan pattern
(smooth-shore: lambda_min / lambda_max 0.02-0.05; kaneohe's curved bay 0.06-0.15).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

NEIGHBOURS = 8  # points per local plane fit
PLANARITY = 3.0  # a point is planar when its middle eigenvalue is this many times its smallest
MAX_NORMALS = 256  # normals at every n-th point, at most this many (the ratio is what is used)


@dataclass(frozen=True)
class Degeneracy:
    """The scan's weakest horizontal direction (unit (x, y), vehicle frame) and the eigenvalues of H
    [points' worth of unit normals]: ratio = lambda_min / lambda_max."""

    weak_dir_vehicle: np.ndarray
    lambda_min: float
    lambda_max: float

    @property
    def ratio(self) -> float:
        return self.lambda_min / self.lambda_max if self.lambda_max > 0 else 0.0

    def icp_weight(self, ratio_band: tuple[float, float]) -> float:
        """How much of ICP's motion along the weak direction to keep: 0 at or below ratio_band[0]
        (the prediction's), 1 at or above ratio_band[1] (ICP's), linear between."""
        lo, hi = ratio_band
        return float(np.clip((self.ratio - lo) / (hi - lo), 0.0, 1.0))


def horizontal_information(points_sensor_m: np.ndarray, R_vehicle_sensor: np.ndarray) -> Degeneracy:
    """H of a scan's points (N, 3) in the sensor frame; a scan too small to fit planes is fully
    degenerate (zero eigenvalues, weak direction x)."""
    pts = np.asarray(points_sensor_m, dtype=float)
    if len(pts) <= NEIGHBOURS:
        return Degeneracy(np.array([1.0, 0.0]), 0.0, 0.0)
    at = pts[:: int(np.ceil(len(pts) / MAX_NORMALS))]
    _, idx = cKDTree(pts).query(at, k=NEIGHBOURS)
    nb = pts[idx] - pts[idx].mean(axis=1, keepdims=True)
    vals, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    planar = vals[:, 1] > PLANARITY * vals[:, 0]
    n_h = (vecs[planar, :, 0] @ np.asarray(R_vehicle_sensor, dtype=float).T)[:, :2]
    lam, vec = np.linalg.eigh(n_h.T @ n_h)
    return Degeneracy(vec[:, 0], float(lam[0]), float(lam[1]))
