"""The sparse global pose graph (gtsam.ISAM2) of hierarchy mode: one map-frame pose per global keyframe.

Keyframes (1 Hz) are joined by relative pose factors taken from the local smoother's joint marginal
of the two keyframes; each has unary heading, roll/pitch and weak height factors, and correlative XY
factors are attached at the keyframe of their capture time, however late they arrive, so iSAM2
spreads a late correction back over the keyframes before it.
"""

from __future__ import annotations

import bisect

import gtsam
import numpy as np
from gtsam.symbol_shorthand import G

from companion.config import VisualGlobalConfig
from companion.lidar.smoother import cov_6x6_from_tangent, water_factor
from companion.lidar.smoother import isam2_params
from companion.visual.factors import heading_factor, position_factor


class GlobalGraph:
    def __init__(self, config: VisualGlobalConfig):
        self.config = config
        self.isam = gtsam.ISAM2(isam2_params(config.relinearize_threshold))
        self.t_s: list[float] = []  # of each keyframe, increasing
        self.estimate = gtsam.Values()
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()

    def __len__(self) -> int:
        return len(self.t_s)

    def add_keyframe(self, t_s: float, guess: gtsam.Pose3, relative: gtsam.Pose3 | None, cov_6x6: np.ndarray) -> int:
        """A keyframe at t_s: the first with a prior of cov_6x6 (gtsam tangent) at `guess`, the next
        ones joined to the previous by `relative` (T_prev_this) of covariance cov_6x6."""
        i = len(self.t_s)
        self.t_s.append(float(t_s))
        self._values.insert(G(i), guess)
        noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov_6x6, dtype=float))
        if relative is None:
            self._graph.add(gtsam.PriorFactorPose3(G(i), guess, noise))
        else:
            self._graph.add(gtsam.BetweenFactorPose3(G(i - 1), G(i), relative, noise))
        return i

    def add_attitude(
        self, i: int, yaw_rad: float, yaw_sigma_rad: float, rpz: np.ndarray, rpz_sigmas: np.ndarray
    ) -> None:
        """Unary factors on keyframe i: heading, and (roll, pitch, height) of the given sigmas."""
        c = self.config
        self._graph.add(heading_factor(G(i), yaw_rad, yaw_sigma_rad, c.huber_k))
        self._graph.add(water_factor(G(i), np.asarray(rpz, dtype=float), np.diag(np.square(rpz_sigmas)), c.huber_k))

    def keyframe_at(self, t_s: float) -> int | None:
        """The keyframe nearest to t_s (None before the first)."""
        if not self.t_s:
            return None
        j = bisect.bisect_left(self.t_s, t_s)
        near = [k for k in (j - 1, j) if 0 <= k < len(self.t_s)]
        return min(near, key=lambda k: abs(self.t_s[k] - t_s))

    def add_xy(self, i: int, xy_map_m: np.ndarray, cov_2x2: np.ndarray) -> None:
        self._graph.add(position_factor(G(i), (0, 1), xy_map_m, cov_2x2, self.config.huber_k))

    def update(self) -> None:
        self.isam.update(self._graph, self._values)
        self.estimate = self.isam.calculateEstimate()
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()

    def pose(self, i: int) -> gtsam.Pose3:
        return self.estimate.atPose3(G(i))

    def cov_6x6(self, i: int) -> np.ndarray:
        """Keyframe i's marginal in the PoseEstimate ordering (map-frame position, then rotation)."""
        return cov_6x6_from_tangent(self.pose(i), self.isam.marginalCovariance(G(i)))
