"""2-D ICP (x, y, yaw) of simulated-satellite-view shoreline points against the coastline map.

Point-to-line ICP against the map's coastline cells (normals from the local principal axes of the map
points), correspondences by scipy cKDTree within a shrinking gate, Cauchy-weighted Gauss-Newton. The
result carries a covariance sigma^2 (J^T W J)^-1 from the final residuals, so a straight shore (no
information along it) comes out with a large along-shore variance; the eigenvalues of the 3x3
information matrix give the degeneracy verdict. The shoreline's errors are correlated along the shore
(levelling, surf, the beach's height), so the covariance counts at most `independent_points`
points, not every ray's: it is scaled by n / independent_points.

The shore normals point landward (away from the vehicle), and a cross-shore offset b [m] (the
shoreline seen that far inland of the map's edge: tide on a beach, a map drawn seaward) is taken as
known: the residual is n . (q - m) - b. The result carries offset_gain, the solution's derivative with
respect to b (x, y [m/m], yaw [rad/m]): along a straight shore it is the landward normal, in a bay
whose shores surround the boat nearly 0 (companion/lidar/shore_offset.py estimates b from it).

ICP reaches only as far as its first correspondence gate. Where the prior is wider than that along its
major axis (a long spell along a smooth shore), one solution from the prior says nothing about the
rest of the prior's range: a smooth or repeating shore lets ICP converge where it starts. So with a
prior covariance, ICP also starts from points spaced by the gate along that axis out to 2 sigma; the
spread of the solutions that explain the scan as well as the best one is added to the variance along
the axis, and a clearly better solution elsewhere is taken (a re-localisation).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from companion.config import ShoreRegistrationConfig
from companion.frames import T2_from_se2, transform_points, wrap_angle_rad


@dataclass(frozen=True)
class Registration:
    """Pose of the level frame in the map: (x, y, yaw) with 3x3 covariance in that order."""

    xy_yaw: np.ndarray
    cov_3x3: np.ndarray
    fitness: float
    rmse_m: float
    n_points: int
    information_eigenvalues: np.ndarray
    degenerate: bool
    accepted: bool
    reason: str = ""
    ambiguity_m: float = 0.0  # spread along the prior's major axis of equally good solutions
    relocalised: bool = False  # taken from a start other than the prior
    offset_gain: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))  # d xy_yaw / d offset


class CoastlineMatcher:
    """Holds the map's coastline points, their normals and a KD-tree; registers scans against them."""

    def __init__(self, params: ShoreRegistrationConfig, coastline_points_m: np.ndarray):
        self.params = params
        self.map_xy = np.asarray(coastline_points_m, dtype=float).reshape(-1, 2)
        self.tree = cKDTree(self.map_xy)
        self.normals = self._normals()

    def _normals(self) -> np.ndarray:
        k = min(self.params.normal_neighbours, len(self.map_xy))
        _, idx = self.tree.query(self.map_xy, k=k)
        nb = self.map_xy[idx] - self.map_xy[idx].mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", nb, nb)
        _, vecs = np.linalg.eigh(cov)
        return vecs[:, :, 0]  # direction of least spread: the shore normal

    def register(
        self,
        shore_level_m: np.ndarray,
        prior_xy_yaw: np.ndarray,
        prior_cov_xy_m2: np.ndarray | None = None,
        offset_m: float = 0.0,
    ) -> Registration:
        """Align level-frame shoreline points (N,2) to the map starting from prior (x, y, yaw), taking
        them offset_m inland of the map's edge; with the prior's (x, y) covariance [m^2], also from
        the starts that cover it (module docstring)."""
        pts = np.asarray(shore_level_m, dtype=float)
        prior = np.asarray(prior_xy_yaw, dtype=float)
        reg = self._solve(pts, prior, prior, offset_m)
        if prior_cov_xy_m2 is None or len(pts) < self.params.min_points:
            return reg
        vals, vecs = np.linalg.eigh(np.asarray(prior_cov_xy_m2, dtype=float))
        return self._disambiguated(pts, prior, reg, float(np.sqrt(max(vals[-1], 0.0))), vecs[:, -1], offset_m)

    def _disambiguated(
        self, pts: np.ndarray, prior: np.ndarray, reg: Registration, sigma_m: float, axis: np.ndarray, offset_m: float
    ) -> Registration:
        """reg, or a clearly better solution from another start, with the spread of the equally good
        solutions along axis (unit, map frame) added to its variance there."""
        p = self.params
        reach_m = p.max_correspondence_m[0]
        n = min(p.ambiguity_max_starts, int(np.ceil(2.0 * sigma_m / reach_m)))
        if sigma_m <= reach_m / 3.0 or n == 0:
            return reg
        starts = [prior + np.append(k * reach_m * axis, 0.0) for k in range(-n, n + 1) if k]
        solutions = [reg] + [self._solve(pts, start, prior, offset_m) for start in starts]
        good = [r for r in solutions if r.fitness >= p.min_fitness]
        if not good:
            return reg
        best = max(good, key=lambda r: (round(r.fitness / p.ambiguity_fitness_margin), -r.rmse_m))
        peers = [r for r in good if _as_good(r, best, p.ambiguity_fitness_margin)]
        chosen = reg if any(r is reg for r in peers) or not best.accepted else best
        spread_m = max(abs(float((r.xy_yaw[:2] - chosen.xy_yaw[:2]) @ axis)) for r in peers)
        if spread_m <= 0.0 and chosen is reg:
            return reg
        d = np.append(axis, 0.0)
        return dataclasses.replace(
            chosen,
            cov_3x3=chosen.cov_3x3 + spread_m**2 * np.outer(d, d),
            ambiguity_m=spread_m,
            relocalised=chosen is not reg,
        )

    def _solve(
        self, pts: np.ndarray, start_xy_yaw: np.ndarray, prior_xy_yaw: np.ndarray, offset_m: float = 0.0
    ) -> Registration:
        """ICP from start, the points offset_m inland of the map's edge; the correction limit counts
        from the prior."""
        p = self.params
        x = np.asarray(start_xy_yaw, dtype=float).copy()
        if len(pts) < p.min_points or len(self.map_xy) < p.normal_neighbours:
            return self._rejected(x, len(pts), "too few shoreline points")
        for gate in p.max_correspondence_m:
            r, J, w, matched = self._linearise(pts, x, gate, offset_m)
            if matched.sum() < p.min_points:
                return self._rejected(x, len(pts), "too few correspondences")
            H = J.T @ (w[:, None] * J)
            dx = np.linalg.lstsq(H, -J.T @ (w * r), rcond=1e-9)[0]
            x = x + dx
            x[2] = wrap_angle_rad(x[2])
        return self._result(pts, x, np.asarray(prior_xy_yaw, dtype=float), offset_m)

    def _linearise(self, pts, x, gate_m, offset_m=0.0):
        """Point-to-line residuals (landward normals, less offset_m), Jacobians wrt (x, y, yaw), Cauchy
        weights, matched mask."""
        c, s = np.cos(x[2]), np.sin(x[2])
        q = transform_points(T2_from_se2(*x), pts)
        dist, idx = self.tree.query(_seaward(q, x, offset_m), distance_upper_bound=gate_m)
        matched = np.isfinite(dist)
        q, pl, idx = q[matched], pts[matched], idx[matched]
        m = self.map_xy[idx]
        n = self.normals[idx]
        n = n * np.where(np.einsum("ij,ij->i", m - x[:2], n) < 0.0, -1.0, 1.0)[:, None]  # landward
        r = np.einsum("ij,ij->i", q - m, n) - offset_m
        dq_dyaw = np.stack([-s * pl[:, 0] - c * pl[:, 1], c * pl[:, 0] - s * pl[:, 1]], axis=1)
        J = np.column_stack([n[:, 0], n[:, 1], np.einsum("ij,ij->i", n, dq_dyaw)])
        w = 1.0 / (1.0 + (r / self.params.cauchy_scale_m) ** 2)
        return r, J, w, matched

    def _result(self, pts, x, prior, offset_m=0.0) -> Registration:
        p = self.params
        q = _seaward(transform_points(T2_from_se2(*x), pts), x, offset_m)
        fitness = float(np.mean(self.tree.query(q)[0] < p.fitness_gate_m))
        r, J, w, matched = self._linearise(pts, x, p.max_correspondence_m[-1], offset_m)
        rmse = float(np.sqrt(np.mean(r**2))) if len(r) else np.inf
        H = J.T @ (w[:, None] * J)
        sigma2 = max(float(np.sum(w * r**2) / max(w.sum() - 3, 1.0)), p.sigma_floor_m**2)
        # yaw in metres at the points' rms radius so that the eigenvalue ratio compares like with like
        lever_m = float(np.sqrt(np.mean(np.sum(pts**2, axis=1))))
        S = np.diag([1.0, 1.0, 1.0 / max(lever_m, 1.0)])
        eig_scaled = np.linalg.eigvalsh(S @ H @ S)
        degenerate = bool(eig_scaled[0] < p.degenerate_ratio * eig_scaled[-1])
        correlated = max(float(w.sum()) / p.independent_points, 1.0)
        H_inv = _safe_inverse(H, eig_floor=1e-9 * max(eig_scaled[-1], 1e-12))
        cov = correlated * sigma2 * H_inv
        step = float(np.hypot(*(x[:2] - prior[:2])))
        reason = ""
        if fitness < p.min_fitness:
            reason = f"fitness {fitness:.2f} < {p.min_fitness}"
        elif step > p.max_step_m:
            reason = f"correction {step:.1f} m > {p.max_step_m} m"
        return Registration(
            x,
            cov,
            fitness,
            rmse,
            int(matched.sum()),
            np.linalg.eigvalsh(H),
            degenerate,
            accepted=not reason,
            reason=reason,
            offset_gain=S @ _offset_gain(S @ H @ S, S @ J.T @ w) if len(r) else np.zeros(3),
        )

    def _rejected(self, x, n, reason) -> Registration:
        return Registration(x, np.diag([1e6, 1e6, 1e2]), 0.0, np.inf, n, np.zeros(3), True, False, reason)


def _as_good(r: Registration, best: Registration, fitness_margin: float) -> bool:
    """r explains the scan about as well as best: its fitness within the margin, its rmse within 25 %."""
    return r.fitness >= best.fitness - fitness_margin and r.rmse_m <= 1.25 * best.rmse_m + 0.05


def _seaward(q_map_m: np.ndarray, x: np.ndarray, offset_m: float) -> np.ndarray:
    """Map-frame shoreline points (N,2) moved offset_m towards the vehicle at x (x, y, yaw): where
    their map correspondences are sought (the residual itself is taken along the map's normal)."""
    d = q_map_m - x[:2]
    return q_map_m - offset_m * d / np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]


def _offset_gain(H_scaled: np.ndarray, g_scaled: np.ndarray) -> np.ndarray:
    """d x / d offset = H^-1 J^T W 1 in scaled coordinates, the unobserved directions (information
    below 1e-3 of the largest) left out: an offset cannot move the solution where ICP has no say."""
    vals, vecs = np.linalg.eigh(H_scaled)
    keep = vals > 1e-3 * max(vals[-1], 1e-12)
    return vecs[:, keep] @ ((vecs[:, keep].T @ g_scaled) / vals[keep])


def _safe_inverse(H: np.ndarray, eig_floor: float) -> np.ndarray:
    """Inverse of a symmetric PSD matrix with its eigenvalues floored: unobserved directions get a
    huge (finite) variance instead of an exception."""
    vals, vecs = np.linalg.eigh(H)
    return (vecs / np.maximum(vals, eig_floor)) @ vecs.T
