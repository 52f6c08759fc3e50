"""The LiDAR-to-IMU clock offset from rotation: the angle KISS-ICP turns between scans against the gyro's.

delta_s = LiDAR timestamp - IMU device time of the same instant [s]. For each pair of consecutive
scans, the LiDAR odometry (companion.lidar.odometry, the estimator's own KISS-ICP) gives the angle
[rad] the sensor turned between the scans' effective times: the mean column time of the returns it
registers, one a voxel as KISS-ICP's source cloud (with a one-sided shore that is not the middle of
the sweep: 27 ms off in simulation). For a candidate delta the gyro gives the angle |integral of
omega dt| over the same interval shifted by delta. Angles are frame-free (no extrinsic is needed) and
a boat's roll and pitch in waves count as much as its turns.

1. coarse: both rates on a GRID_S grid, the Pearson correlation at every lag where they overlap by
   at least half the shorter (masked normalised cross-correlation by FFT), so the search covers the
   whole IMU log at the cost of a few FFTs;
2. fine: in FINE_STEP_S steps within FINE_HALF_S of the coarse peak, the offset where the gyro's
   rotation vectors over the exact scan intervals, rotated into the LiDAR's frame by the best rotation
   (Kabsch: the extrinsic rotation need not be known), leave the least residual. Signed vectors
   carry more than the angles: 4-9 ms from the truth over 6 s of three simulated presets (4 runs),
   where the angles gave 4-14 ms.

The peak is distinct when its correlation is at least MIN_PEAK and the best one further than
EXCLUSION_S from it is at least MIN_MARGIN lower: rotation in waves is quasi-periodic, the next wave
gives a lesser peak; a boat at rest gives noise and no distinct peak.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy import signal
from scipy.spatial.transform import Rotation

from companion.config import InputError, LidarOdometryConfig
from companion.types import ImuSample, LidarScan

GRID_S = 0.01
FINE_HALF_S = 0.05
FINE_STEP_S = 0.0005
EXCLUSION_S = 0.5
MIN_PEAK = 0.5
MIN_MARGIN = 0.15
MIN_PAIRS = 20
MIN_GYRO_SPAN_S = 2.0
_FRAME_ID_MODULO = 1 << 16
_SOURCE_VOXEL = 1.5  # KISS-ICP registers the scan downsampled to 1.5 voxel sizes


@dataclass(frozen=True)
class ScanRotations:
    """Consecutive scan pairs k: the rotation vector [rad] (N, 3), in the LiDAR frame at t0_s[k], the
    LiDAR turned by from t0_s[k] to t1_s[k] (its clock, s)."""

    t0_s: np.ndarray
    t1_s: np.ndarray
    rotvec_rad: np.ndarray

    @property
    def angle_rad(self) -> np.ndarray:
        return np.linalg.norm(self.rotvec_rad, axis=1)

    def __len__(self) -> int:
        return len(self.t0_s)


@dataclass(frozen=True)
class GyroAngles:
    """The gyro's rotation integrated over device time t_s [s]: angle_rad (N, 3) = integral of omega dt."""

    t_s: np.ndarray
    angle_rad: np.ndarray

    def interval_rotvec_rad(self, t0_s: np.ndarray, t1_s: np.ndarray) -> np.ndarray:
        """(N, 3) integral of omega dt over [t0_s, t1_s] (device s): the rotation vector, to first order."""
        return self._at(t1_s) - self._at(t0_s)

    def interval_angle_rad(self, t0_s: np.ndarray, t1_s: np.ndarray) -> np.ndarray:
        """|integral of omega dt| over [t0_s, t1_s] (device s): the angle turned, to first order."""
        return np.linalg.norm(self.interval_rotvec_rad(t0_s, t1_s), axis=1)

    def _at(self, t_s: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t_s, self.t_s, self.angle_rad[:, i]) for i in range(3)], axis=1)


@dataclass(frozen=True)
class OffsetEstimate:
    """delta_s = LiDAR timestamp - IMU device time [s]; correlations are Pearson's, in [-1, 1]."""

    delta_s: float
    fit: float  # at delta_s: the fraction of the LiDAR's rotation vectors the rotated gyro's explain
    coarse_peak: float  # the rates' correlation at the coarse peak, on the grid
    second_peak: float  # the best coarse correlation further than EXCLUSION_S from the peak
    second_delta_s: float
    pairs: int  # scan pairs that overlap the IMU at delta_s

    @property
    def distinct(self) -> bool:
        return self.coarse_peak >= MIN_PEAK and self.coarse_peak - self.second_peak >= MIN_MARGIN

    def describe(self) -> str:
        return (
            f"rotation-rate correlation peak {self.coarse_peak:.3f}, next best {self.second_peak:.3f} at "
            f"{self.second_delta_s - self.delta_s:+.2f} s (distinct: a peak of at least {MIN_PEAK}, {MIN_MARGIN} "
            f"above the next); the gyro explains {100 * self.fit:.1f} % of the LiDAR's rotation over {self.pairs} "
            "scan pairs there"
        )


# ----- inputs -------------------------------------------------------------------------------------


def effective_time_s(scan: LidarScan, params: LidarOdometryConfig) -> float:
    """When the scan's registered pose holds [s]: the mean column time of the points KISS-ICP registers
    (returns within the odometry's range, one a voxel of 1.5 voxel_size_m as its source cloud keeps)."""
    r = scan.range_m
    keep = (r > params.min_range_m) & (r < params.max_range_m)
    t_s = np.broadcast_to(np.asarray(scan.column_t_s, dtype=float), r.shape)[keep]
    if not t_s.size:
        return float(np.mean(scan.column_t_s))
    voxels = np.floor(scan.xyz_lidar_m[keep] / (_SOURCE_VOXEL * params.voxel_size_m)).astype(np.int64)
    _, first = np.unique(voxels, axis=0, return_index=True)
    return float(t_s[first].mean())


def scan_rotations(
    scans: Iterable[LidarScan], params: LidarOdometryConfig, windows_s: list[tuple[float, float]] | None = None
) -> ScanRotations:
    """KISS-ICP over the complete scans inside `windows_s` ((start, end) on the scans' clock [s]; None:
    all), a fresh odometry per window; the angle between each two consecutive frames."""
    from companion.lidar.odometry import LidarOdometry

    t0, t1, rotvec = [], [], []
    odometry, window = LidarOdometry(params, np.eye(4)), None
    last: tuple[int, float, np.ndarray] | None = None  # (frame_id, t_s, R_odom_lidar) of the previous scan
    for scan in scans:
        w = _window_of(scan.t_s, windows_s)
        if w is None or not scan.complete:
            last = None
            continue
        if w != window:
            odometry, window, last = (LidarOdometry(params, np.eye(4)) if window is not None else odometry), w, None
        R = odometry.register(scan)[:3, :3]
        t_s = effective_time_s(scan, params)
        if last is not None and (scan.frame_id - last[0]) % _FRAME_ID_MODULO == 1:
            t0.append(last[1])
            t1.append(t_s)
            rotvec.append(Rotation.from_matrix(last[2].T @ R).as_rotvec())
        last = (scan.frame_id, t_s, R)
    return ScanRotations(np.array(t0), np.array(t1), np.array(rotvec).reshape(-1, 3))


def _window_of(t_s: float, windows_s: list[tuple[float, float]] | None) -> int | None:
    if windows_s is None:
        return 0
    return next((i for i, (start_s, end_s) in enumerate(windows_s) if start_s <= t_s <= end_s), None)


def gyro_angles(samples: Iterable) -> GyroAngles:
    """The ImuSamples' gyro integrated (trapezoid) over their t_s [s], in time order."""
    imu = [m for m in samples if isinstance(m, ImuSample)]
    t_s = np.array([m.t_s for m in imu], dtype=float)
    gyro = np.array([m.gyro_frd_radps for m in imu], dtype=float).reshape(-1, 3)
    t_s, first = np.unique(t_s, return_index=True)  # sorted, repeated stamps dropped
    gyro = gyro[first]
    steps = 0.5 * (gyro[1:] + gyro[:-1]) * np.diff(t_s)[:, None]
    return GyroAngles(t_s, np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)]))


# ----- estimate -----------------------------------------------------------------------------------


def estimate_offset(rotations: ScanRotations, gyro: GyroAngles) -> OffsetEstimate:
    """delta_s over every offset where the scans and the gyro overlap; InputError when there is too
    little to correlate (distinctness is the caller's to judge: OffsetEstimate.distinct)."""
    gyro_span_s = float(gyro.t_s[-1] - gyro.t_s[0]) if len(gyro.t_s) else 0.0
    if len(rotations) < MIN_PAIRS or gyro_span_s < MIN_GYRO_SPAN_S:
        raise InputError(
            f"too little to correlate: {len(rotations)} consecutive complete scan pairs (at least {MIN_PAIRS}) "
            f"and {gyro_span_s:.1f} s of IMU samples (at least {MIN_GYRO_SPAN_S:.0f} s)"
        )
    deltas_s, rho = coarse_correlation(rotations, gyro)
    best = int(np.argmax(rho))
    if not np.isfinite(rho[best]):
        raise InputError("the LiDAR and the IMU overlap by less than half the shorter at every offset")
    far = np.abs(deltas_s - deltas_s[best]) > EXCLUSION_S
    second = int(np.argmax(np.where(far, rho, -np.inf))) if far.any() else best
    delta_s, fit, pairs = fine_peak(rotations, gyro, float(deltas_s[best]))
    second_peak = float(rho[second]) if far.any() and np.isfinite(rho[second]) else -1.0
    return OffsetEstimate(delta_s, fit, float(rho[best]), second_peak, float(deltas_s[second]), pairs)


def coarse_correlation(rotations: ScanRotations, gyro: GyroAngles) -> tuple[np.ndarray, np.ndarray]:
    """(delta_s (M,), Pearson correlation (M,), -inf where the overlap is too short) on the GRID_S grid."""
    lidar_t0_s, x, mx = _lidar_rate_grid(rotations)
    period_s = float(np.median(rotations.t1_s - rotations.t0_s))
    imu_t0_s, y = _gyro_rate_grid(gyro, period_s)
    lags, rho = masked_ncc(x, mx, y, np.ones_like(y), min_overlap=0.5 * min(mx.sum(), len(y)))
    return lidar_t0_s - imu_t0_s + lags * GRID_S, rho


def _lidar_rate_grid(rotations: ScanRotations) -> tuple[float, np.ndarray, np.ndarray]:
    """(grid start [s], rate [rad/s] per grid point, mask): each pair's mean rate over its interval."""
    start_s = float(rotations.t0_s.min())
    n = int(np.ceil((rotations.t1_s.max() - start_s) / GRID_S)) + 1
    rate, mask = np.zeros(n), np.zeros(n)
    first = np.ceil((rotations.t0_s - start_s) / GRID_S).astype(int)
    last = np.ceil((rotations.t1_s - start_s) / GRID_S).astype(int)
    for i, j, r in zip(first, last, rotations.angle_rad / (rotations.t1_s - rotations.t0_s)):
        rate[i:j], mask[i:j] = r, 1.0
    return start_s, rate, mask


def _gyro_rate_grid(gyro: GyroAngles, period_s: float) -> tuple[float, np.ndarray]:
    """(grid start [s], the gyro's mean rate [rad/s] over a period_s window centred on each point)."""
    half_s = 0.5 * period_s
    t_s = np.arange(gyro.t_s[0] + half_s, gyro.t_s[-1] - half_s, GRID_S)
    return float(t_s[0]) if len(t_s) else 0.0, gyro.interval_angle_rad(t_s - half_s, t_s + half_s) / period_s


def masked_ncc(x, mx, y, my, min_overlap: float) -> tuple[np.ndarray, np.ndarray]:
    """(lags, Pearson correlation of x[j] with y[j - lag] over the samples both masks keep); -inf
    where fewer than min_overlap samples overlap. Masks are 0/1 arrays of x's and y's lengths."""
    corr = lambda a, b: signal.correlate(a, b, mode="full", method="fft")  # noqa: E731
    x, y = x * mx, y * my
    n = np.rint(corr(mx, my))
    sx, sy, sxy = corr(x, my), corr(mx, y), corr(x, y)
    sxx, syy = corr(x * x, my), corr(mx, y * y)
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = sxy - sx * sy / n
        var = (sxx - sx * sx / n) * (syy - sy * sy / n)
        rho = cov / np.sqrt(var)
    ok = (n >= max(min_overlap, 2)) & (var > 0) & np.isfinite(rho)
    return signal.correlation_lags(len(x), len(y)), np.where(ok, rho, -np.inf)


def fine_peak(rotations: ScanRotations, gyro: GyroAngles, delta_s: float) -> tuple[float, float, int]:
    """(delta_s, fit, pairs used) at the best FINE_STEP_S step within FINE_HALF_S of delta_s: the one
    where the gyro's rotation vectors, rotated into the LiDAR's frame (the best rotation, Kabsch), leave
    the least of the LiDAR's (fit = 1 - residual / total sum of squares), on the scan intervals the
    gyro covers over the whole fine range."""
    candidates_s = delta_s + np.arange(-FINE_HALF_S, FINE_HALF_S + 1e-12, FINE_STEP_S)
    t0_s, t1_s = rotations.t0_s, rotations.t1_s
    inside = (t0_s - candidates_s.max() >= gyro.t_s[0]) & (t1_s - candidates_s.min() <= gyro.t_s[-1])
    lidar = rotations.rotvec_rad[inside]
    total = float(np.sum((lidar - lidar.mean(axis=0)) ** 2))
    if len(lidar) < 3 or total == 0:
        return delta_s, float("nan"), int(len(lidar))
    residual = [
        _rotated_residual(lidar, gyro.interval_rotvec_rad(t0_s[inside] - d, t1_s[inside] - d)) for d in candidates_s
    ]
    best = int(np.argmin(residual))
    return float(candidates_s[best]), 1.0 - residual[best] / total, int(len(lidar))


def _rotated_residual(a: np.ndarray, b: np.ndarray) -> float:
    """min over rotations R of sum |a_k - R b_k|^2 (Kabsch)."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    return float(np.sum((a - b @ (vt.T @ d @ u.T).T) ** 2))


def sync_windows(
    first_s: float, last_s: float, max_s: float = 120.0, count: int = 6
) -> list[tuple[float, float]] | None:
    """The LiDAR time [s] to run odometry over: everything (None) up to max_s, else `count` windows of
    max_s / count seconds spread evenly over [first_s, last_s] (the cost stays bounded; a boat at rest
    at the start does not decide)."""
    if last_s - first_s <= max_s:
        return None
    length_s = max_s / count
    starts = np.linspace(first_s, last_s - length_s, count)
    return [(float(s), float(s + length_s)) for s in starts]
