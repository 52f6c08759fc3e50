"""The cross-shore offset between the map's edge and the shoreline seen, as a filtered state.

b [m] is how far inland of the map's edge the shoreline is seen: a tide against a chart drawn at mean
level on a beach, a map drawn seaward or landward of the water's edge. ICP takes the points b inland
(companion/lidar/registration.py) and its solution moves by offset_gain g per metre of b, so along a
straight shore b and the cross-shore position are one unknown: against the smoother's own pose, which
the registrations themselves pull, b is not observed at all (makalii-tide-short: it stayed at -0.4 m
while the registrations' cross-shore bias grew from -0.3 to +1.8 m). So b is estimated against
KISS-ICP's odometry, which no registration moves: a Kalman filter over (d_e, d_n, b), d the odometry's
drift since the (trusted) start, a random walk in the distance travelled, b a Gauss-Markov process
that relaxes to 0 within prior_sigma_m (it stays near 0 unless the registrations insist). A
registration made with the offset b_hat measures y = reg - odometry = d + g (b_hat - b). A shore
whose direction changes, and the drift's slow growth against b's faster change, separate the two.
"""

from __future__ import annotations

import numpy as np

from companion.config import ShoreOffsetConfig


class ShoreOffset:
    def __init__(self, params: ShoreOffsetConfig):
        self.params = params
        self.state = np.zeros(3)  # d_e, d_n [m], b [m]
        self.cov = np.diag([0.0, 0.0, params.prior_sigma_m**2])
        self.updates = 0
        self._t_s: float | None = None
        self._odometry_xy: np.ndarray | None = None

    @property
    def offset_m(self) -> float:
        return float(self.state[2])

    @property
    def var_m2(self) -> float:
        return float(self.cov[2, 2])

    @property
    def sigma_m(self) -> float:
        return float(np.sqrt(self.var_m2))

    def restart(self) -> None:
        """A new trusted pose: the odometry's drift starts again from 0 (b is the map's, and stays)."""
        self.state[:2] = 0.0
        self.cov[:2, :] = self.cov[:, :2] = 0.0
        self._odometry_xy = None

    def innovation_cov(self, gain: np.ndarray, cov_3x3: np.ndarray) -> np.ndarray:
        """cov_3x3 (x, y, yaw) plus what the offset's variance adds through gain (d xy_yaw / d b)."""
        g = np.asarray(gain, dtype=float)
        return np.asarray(cov_3x3, dtype=float) + self.var_m2 * np.outer(g, g)

    def update(self, t_s: float, odometry_xy_m: np.ndarray, reg_xy_m: np.ndarray, cov_xy_m2: np.ndarray, gain) -> float:
        """One registration's (x, y) [m] made with the current offset, its covariance [m^2] and gain
        (d xy_yaw / d b), against the odometry's (x, y) [m] at t_s [s]: the offset's correction [m]."""
        if self.params.prior_sigma_m <= 0.0:
            return 0.0
        self._predict(t_s, np.asarray(odometry_xy_m, dtype=float))
        g = np.asarray(gain, dtype=float)[:2]
        H = np.hstack([np.eye(2), -g[:, None]])
        nu = np.asarray(reg_xy_m, dtype=float) - np.asarray(odometry_xy_m, dtype=float) - self.state[:2]
        S = H @ self.cov @ H.T + np.asarray(cov_xy_m2, dtype=float)
        K = self.cov @ H.T @ np.linalg.inv(S)
        b_before = self.offset_m
        self.state = self.state + K @ nu
        self.state[2] = float(np.clip(self.state[2], -self.params.max_m, self.params.max_m))
        self.cov = (np.eye(3) - K @ H) @ self.cov
        self.cov = 0.5 * (self.cov + self.cov.T)
        self.updates += 1
        return self.offset_m - b_before

    def _predict(self, t_s: float, odometry_xy_m: np.ndarray) -> None:
        """The drift's variance grows with the distance the odometry moved, b relaxes towards 0."""
        p = self.params
        if self._odometry_xy is not None:
            moved_m = float(np.linalg.norm(odometry_xy_m - self._odometry_xy))
            self.cov[:2, :2] += (p.odometry_drift_sigma_m**2 / 100.0) * moved_m * np.eye(2)
        if self._t_s is not None and t_s > self._t_s:
            a = float(np.exp(-(t_s - self._t_s) / p.time_constant_s))
            self.state[2] *= a
            self.cov[2, :2] *= a
            self.cov[:2, 2] *= a
            self.cov[2, 2] = a * a * self.cov[2, 2] + (1.0 - a * a) * p.prior_sigma_m**2
        self._odometry_xy = odometry_xy_m
        self._t_s = t_s if self._t_s is None else max(self._t_s, t_s)


def get_shore_offset(params: ShoreOffsetConfig) -> ShoreOffset:
    return ShoreOffset(params)
