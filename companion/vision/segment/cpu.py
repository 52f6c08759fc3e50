"""CPU segmenter without weights: colour/texture class models + column-wise layering.

Every image column is modelled as sky on top, then land, then water at the bottom (each layer may be
empty). At a reduced working resolution (160 px wide), pixels carry Lab colour and local contrast;
sky and water are Gaussians whose mean is linear in the pixel position (they brighten towards the
horizon and the sun), land a Gaussian of constant mean. The two layer boundaries per column that
maximise the likelihood are found by dynamic programming over prefix sums, the water boundary as one
curve across the columns (Viterbi with a truncated-L1 step cost: the waterline is continuous except
at occlusions), and the class models are re-estimated from that split (EM-like; warm-started from
the previous frame). Daylight colour priors seed and check the layers: sky and water are initialised
from sky-/water-like pixels at the top / bottom, land from the warmest (Lab b*) pixels; a textured or
yellow/green 'sky', a sand-coloured 'water' and a land layer no warmer than sky and water are dropped
(near a cliff, with no water in view, on an open horizon); land pays a soft prior for cool pixels
(bright far water, haze), and a yellowish pixel (b* >= land_colour_min_b: no daylight sky or water
is) keeps a floor on its land likelihood whatever the land model says (dark rock, soil). No water
lies in the top and no sky in the bottom `geometry_margin` of the view. Calm water mirrors the bank
about the waterline: each candidate waterline row gains the likelihood of the rows below it that
are better explained as Fresnel-darkened copies of the land rows mirrored about it than as water
(`reflection_gain`). The water's colour trend is refitted from its water-coloured pixels only (a
beach taken for water would bend it towards the sand). Each boundary is then refined on the
full-resolution column: the water-land one by the class models (the best split into land above and
water below, water a mixture with the bank-coloured far mirror images), its downward excursions
narrower than `waterline_opening_px` (patches of mirror image taken for land) cut off before and
after, and moved down onto a colour step below it that ends a land-coloured ramp (a wet beach
darkening towards the water); the sky-land one by a two-segment Gaussian change point of the
colour; sea horizons (sky directly on water) are searched well above the layer split (far water
looks like sky) and below it (haze over the horizon looks like far water), made one smooth curve
by a RANSAC quadratic and snapped onto the sky-water step, pooled along it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import grey_closing, grey_opening, median_filter, uniform_filter1d

from companion.config import CpuSegmenterConfig
from companion.vision.segment.base import Segmenter, labels_from_water_sky, reject_input


# layer order in a column, top to bottom
_SKY, _LAND, _WATER = 0, 1, 2


@dataclass
class Gaussian:
    """A class model: features given the normalised pixel position q = (y, x) (y 0 top .. 1 bottom,
    x -0.5 left .. 0.5 right) are Gaussian with a mean linear in q (sky and water brighten towards
    the horizon and the sun) and a constant covariance."""

    coef: np.ndarray  # (3, D): mean(q) = coef[0] + q @ coef[1:]
    cov: np.ndarray  # (D, D)
    pixel_mean: np.ndarray  # (D,) plain mean of the pixels it was fitted to

    @classmethod
    def fit(cls, x: np.ndarray, q: np.ndarray, var_floor: np.ndarray, ridge: float = 1.0) -> Gaussian:
        """Ridge regression of x (N, D) on [1, q - mean(q)]: slopes shrink where q spans little."""
        q_mean, x_mean = q.mean(axis=0), x.mean(axis=0)
        dq = q - q_mean
        slope = np.linalg.solve(dq.T @ dq + ridge * np.eye(q.shape[1]), dq.T @ (x - x_mean))
        coef = np.vstack([x_mean - q_mean @ slope, slope])
        resid = x - cls._predict(coef, q)
        cov = resid.T @ resid / max(1, len(x) - 1) + np.diag(var_floor)
        return cls(coef, cov, x_mean)

    @staticmethod
    def _predict(coef: np.ndarray, q: np.ndarray) -> np.ndarray:
        return coef[0] + q @ coef[1:]

    def marginal(self, dims: int) -> Gaussian:
        """The model of the first `dims` features."""
        return Gaussian(self.coef[:, :dims], self.cov[:dims, :dims], self.pixel_mean[:dims])

    def mean(self, q: np.ndarray) -> np.ndarray:
        """Mean feature vector(s) at positions q (..., 2)."""
        return self._predict(self.coef, np.asarray(q, dtype=float))

    def log_likelihood(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        """log N(x; mean(q), cov) up to the shared constant, of x (N, D) at positions q (N, 2)."""
        chol = np.linalg.cholesky(self.cov)
        z = (x - self.mean(q)) @ np.linalg.inv(chol).T
        return -0.5 * np.einsum("ij,ij->i", z, z) - np.log(np.diag(chol)).sum()


# variance floors: Lab units^2 and texture (log) units^2
_VAR_FLOOR = np.array([4.0, 1.0, 1.0, 0.01])
_LAND_RIDGE = 1e9  # land colour has no trend with image position: its fitted mean is constant


def features(image_bgr: np.ndarray, work_size: tuple[int, int]) -> np.ndarray:
    """(h, w, 4) float32 features at the working size (w, h): L*, a*, b* and log local contrast."""
    small = cv2.resize(image_bgr, work_size, interpolation=cv2.INTER_AREA)
    lab = cv2.cvtColor(small.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)
    mid = (work_size[0] * 2, work_size[1] * 2)
    gray = cv2.cvtColor(cv2.resize(image_bgr, mid, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    contrast = np.abs(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=3))
    texture = np.log1p(cv2.resize(contrast, work_size, interpolation=cv2.INTER_AREA))
    return np.dstack([lab, texture])


def positions(rows: np.ndarray, cols: np.ndarray, height: int, width: int) -> np.ndarray:
    """(len(rows) * len(cols), 2) normalised (y, x) of the grid rows x cols, row-major."""
    yy, xx = np.meshgrid((rows + 0.5) / height, (cols + 0.5) / width - 0.5, indexing="ij")
    return np.column_stack([yy.ravel(), xx.ravel()])


def column_layers(
    ll: np.ndarray, jump_cost: float = 0.0, break_cost: float = np.inf, water_gain: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood split of every column into sky [0, s), land [s, w), water [w, h).

    ll: (3, h, w) log-likelihoods in layer order sky, land, water. Returns s, w (w,) int, s <= w.
    With jump_cost > 0 the water boundary is one curve across the columns (Viterbi): a step of n rows
    between neighbouring columns costs min(jump_cost * n, break_cost) (the waterline is continuous,
    except where a nearer shore occludes a farther one); the sky boundary is then the best per column.
    water_gain: optional (h+1, w) log-likelihood added to a water boundary at row w (mirror images).
    """
    _, h, width = ll.shape
    prefix = np.zeros((3, h + 1, width))
    np.cumsum(ll, axis=1, out=prefix[:, 1:])
    a = prefix[_SKY] - prefix[_LAND]  # (h+1, w): gain of sky over land above row s
    best_a = np.maximum.accumulate(a, axis=0)
    total = best_a + prefix[_LAND] + prefix[_WATER][-1] - prefix[_WATER]
    if water_gain is not None:
        total = total + water_gain
    w = np.argmax(total, axis=0) if jump_cost <= 0 else _smooth_argmax(total, jump_cost, break_cost)
    rows = np.arange(h + 1)[:, None]
    s = np.argmax(np.where(rows <= w, a, -np.inf), axis=0)
    return s, w


def reflection_gain(
    x: np.ndarray,
    body: np.ndarray,
    chol: np.ndarray,
    max_gain: float,
    cost: float,
    reach: int,
    source_ok: np.ndarray,
    max_misfit: float = np.inf,
) -> np.ndarray:
    """Per column of x (k, n, c) and split row b in [0, k]: log-likelihood gained by the water rows
    [b, b + reach) when each may be the calm-water mirror image of the row reflected about b.

    A still surface mirrors the bank about the waterline (a bank point z above the water at distance
    d appears (z - h)/d above the horizontal, its reflection (z + h)/d below: symmetric about the
    waterline at -h/d), and the reflection is the water body mixed with the mirrored scene by the
    Fresnel reflectance: x(b + j) = body + f (x(b - 1 - j) - body), 0 <= f <= max_gain < 1, darker
    and duller than its source (f fitted per pair). A pixel gains where that explains it better than
    the water model and better than a plain continuation of its source (f = 1: uniform land or sky
    is mirror-symmetric about any row), less a prior `cost`, if the fit is good (half the squared
    whitened residual <= max_misfit); residuals are whitened by the water model's Cholesky factor
    `chol`. body: (k, n, c) water body mean; source_ok: (k, n) bool, rows
    that may be mirrored (land-coloured: the reflected sky is part of the water model)."""
    k = x.shape[0]
    inv = np.linalg.inv(chol).T
    xw, bw = (np.moveaxis(a @ inv, -1, 0).astype(np.float32) for a in (x, body))  # whitened, (c, k, n)
    dx_all = xw - bw  # pixel relative to the body
    dot = lambda a, b: sum(a[i] * b[i] for i in range(len(a)))  # noqa: E731  over the channels
    dxx_all = dot(dx_all, dx_all)
    gain = np.zeros((k + 1,) + x.shape[1:-1], np.float32)
    for j in range(min(reach, k // 2)):
        # splits b = j+1 .. k-j-1: the pixel b + j (rows 2j+1 ..) and its mirror b - 1 - j (rows 0 ..)
        dx, dxx = dx_all[:, 2 * j + 1 :], dxx_all[2 * j + 1 :]
        ds = xw[:, : k - 2 * j - 1] - bw[:, 2 * j + 1 :]  # mirrored source relative to the body
        sx, ss = dot(dx, ds), dot(ds, ds)
        f = np.clip(sx / np.maximum(ss, 1e-6), 0.0, max_gain)
        misfit = 0.5 * (dxx - 2.0 * f * sx + f * f * ss)  # 0.5 |dx - f ds|^2
        other = np.minimum(0.5 * np.minimum(dxx, dxx - 2.0 * sx + ss), 50.0)  # water model, or f = 1
        ok = source_ok[: k - 2 * j - 1] & (misfit <= max_misfit)
        gain[j + 1 : k - j] += np.where(ok, np.maximum(0.0, other - misfit - cost), 0.0)
    return gain


def _smooth_argmax(score: np.ndarray, jump_cost: float, break_cost: float) -> np.ndarray:
    """Rows r_c maximising sum_c score[r_c, c] - sum_c min(jump_cost |r_c - r_c+1|, break_cost)
    (Viterbi; the L1 part of each transition by two running maxima, O(rows) per column)."""
    n, width = score.shape
    ramp = jump_cost * np.arange(n)
    values = np.empty((width, n))
    value = score[:, 0]
    values[0] = value
    for c in range(1, width):
        from_above = np.maximum.accumulate(value + ramp) - ramp  # best from rows r' <= r
        from_below = np.maximum.accumulate((value - ramp)[::-1])[::-1] + ramp  # from rows r' >= r
        value = np.maximum(np.maximum(from_above, from_below), value.max() - break_cost) + score[:, c]
        values[c] = value
    out = np.empty(width, dtype=int)
    out[-1] = int(np.argmax(value))
    for c in range(width - 1, 0, -1):
        step = np.minimum(np.abs(ramp - ramp[out[c]]), break_cost)
        out[c - 1] = int(np.argmax(values[c - 1] - step))
    return out


def layer_masks(s: np.ndarray, w: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(sky, water) (height, len(s)) bool masks of per-column boundaries (rows, may be fractional)."""
    rows = np.arange(height)[:, None] + 0.5
    return rows < s[None, :], rows >= w[None, :]


def changepoint(x: np.ndarray, var_floor: float = 1.0) -> np.ndarray:
    """Per row of x (n, k, c): the split b in [2, k-2] of the k samples into two segments, each
    Gaussian with its own mean and (per channel) variance, of the highest likelihood: it finds a step
    in colour as well as a change of texture (smooth sky over rippled water)."""
    k = x.shape[1]
    s1 = np.cumsum(x, axis=1)
    s2 = np.cumsum(x**2, axis=1)
    b = np.arange(2, k - 1)  # samples above the split
    n_up, n_dn = b[None, :, None], (k - b)[None, :, None]
    up1, up2 = s1[:, b - 1], s2[:, b - 1]
    dn1, dn2 = s1[:, -1:] - up1, s2[:, -1:] - up2
    var_up = np.maximum(up2 / n_up - (up1 / n_up) ** 2, var_floor)
    var_dn = np.maximum(dn2 / n_dn - (dn1 / n_dn) ** 2, var_floor)
    cost = (n_up * np.log(var_up) + n_dn * np.log(var_dn)).sum(axis=2)
    return b[np.argmin(cost, axis=1)]


def _linear_fit_variance(s_x, s_xt, s_xx, s_t, s_tt, m, var_floor):
    """Per-channel residual variance of a least-squares line through m samples from their sums."""
    sxx_c = s_xx - s_x**2 / m
    stt_c = np.maximum(s_tt - s_t**2 / m, 1e-9)
    sxt_c = s_xt - s_t * s_x / m
    return np.maximum((sxx_c - sxt_c**2 / stt_c) / m, var_floor)


def ramp_changepoint(x: np.ndarray, var_floor: float = 1.0) -> np.ndarray:
    """Like `changepoint`, but each segment is a linear ramp with its own residual variance: the sky
    brightens smoothly towards the horizon and the water darkens away from it (the Fresnel
    reflectance falls as the ray steepens), so a constant-mean model of either side would pull the
    split into the ramp. Returns the split b in [3, k-3] (rows above it) per row of x (n, k, c)."""
    n, k, _ = x.shape
    t = np.arange(k, dtype=float)[None, :, None]
    sums = [np.cumsum(a, axis=1) for a in (x, x * t, x**2, np.broadcast_to(t, x.shape), np.broadcast_to(t**2, x.shape))]
    b = np.arange(3, k - 2)  # rows above the split
    m_up = b[None, :, None].astype(float)
    m_dn = (k - b)[None, :, None].astype(float)
    up = [s[:, b - 1] for s in sums]
    dn = [s[:, -1:] - u for s, u in zip(sums, up)]
    var_up = _linear_fit_variance(*up, m_up, var_floor)
    var_dn = _linear_fit_variance(*dn, m_dn, var_floor)
    cost = (m_up * np.log(var_up) + m_dn * np.log(var_dn)).sum(axis=2)
    return b[np.argmin(cost, axis=1)]


def snap_to_edge(
    image_bgr: np.ndarray, curve: np.ndarray, valid: np.ndarray, radius: int, along_px: int = 48, step_rows: int = 2
) -> np.ndarray:
    """Move a boundary curve (first water row per column) onto the colour edge next to it.

    The Lab samples across the curve (rows round(curve) + j, |j| <= radius) of the valid columns are
    pooled along the curve over `along_px` neighbouring valid columns: a real edge is coherent along
    the curve, while wave ripples and cloud texture are not. In each column the edge is the split with
    the largest two-sample statistic |mean above - mean below|^2 / (var above + var below) of the
    `step_rows` rows either side (sub-pixel by a parabola through the peak): the step from the smooth
    sky to the water beats the stronger but noisier ripple edges further down."""
    height = image_bgr.shape[0]
    cols = np.nonzero(valid)[0]
    if len(cols) == 0:
        return curve
    offsets = np.arange(-radius - step_rows, radius + step_rows)
    base = np.round(curve[cols]).astype(int)
    rows = np.clip(base[:, None] + offsets[None, :], 0, height - 1)
    lab = cv2.cvtColor(image_bgr[rows, cols[:, None]].astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)
    size = min(along_px, len(cols))
    m1, m2 = (uniform_filter1d(a, size=size, axis=0, mode="nearest") for a in (lab, lab**2))
    c1, c2 = (np.concatenate([np.zeros((len(cols), 1, 3)), np.cumsum(m, axis=1)], axis=1) for m in (m1, m2))
    split = np.arange(step_rows, len(offsets) - step_rows + 1)  # profile rows above the edge
    side = lambda c, a, b: (c[:, b] - c[:, a]) / step_rows  # noqa: E731  mean over rows [a, b)
    mean_up, mean_dn = side(c1, split - step_rows, split), side(c1, split, split + step_rows)
    var_up = side(c2, split - step_rows, split) - mean_up**2
    var_dn = side(c2, split, split + step_rows) - mean_dn**2
    jump = ((mean_up - mean_dn) ** 2).sum(axis=2) / ((var_up + var_dn).sum(axis=2) + 1.0)  # (columns, splits)
    k = np.clip(np.argmax(jump, axis=1), 1, len(split) - 2)
    j0, j1, j2 = (jump[np.arange(len(cols)), k + d] for d in (-1, 0, 1))
    curvature = j0 - 2 * j1 + j2
    sub = np.clip(0.5 * (j0 - j2) / np.where(curvature < 0, curvature, -np.inf), -0.5, 0.5)
    out = curve.copy()
    out[cols] = base + offsets[0] + split[k] + sub
    return out


def cut_excursions(rows: np.ndarray, valid: np.ndarray, width_px: int, notches: bool = False) -> np.ndarray:
    """A waterline (first water row per column) with its downward excursions narrower than
    `width_px` columns cut off (grey opening over the valid columns, taken side by side): patches
    of mirror image taken for land hang below the bank; with notches=True the upward notches are
    filled instead (grey closing). width_px < 2: unchanged."""
    cols = np.nonzero(valid)[0]
    if width_px < 2 or len(cols) == 0:
        return rows
    morph = grey_closing if notches else grey_opening
    out = rows.copy()
    out[cols] = morph(rows[cols], size=width_px, mode="nearest")
    return out


class CpuSegmenter(Segmenter):
    name = "cpu"

    def __init__(self, config: CpuSegmenterConfig, strip_max_px: int = 3):
        self.config = config
        self.strip_max_px = strip_max_px
        self.models: list[Gaussian] | None = None
        self.counters = {"frames": 0, "no_water": 0, "no_sky": 0, "no_land": 0, "bad_input": 0}

    def reset(self) -> None:
        self.models = None

    def segment(self, image_bgr: np.ndarray) -> np.ndarray:
        rejected = reject_input(image_bgr, self.counters)
        if rejected is not None:
            return rejected
        height, width = image_bgr.shape[:2]
        work_w = min(self.config.work_width_px, width)
        work_h = max(8, round(height * work_w / width))
        x = features(image_bgr, (work_w, work_h)).reshape(work_h * work_w, -1).astype(np.float64)
        s, w, models, present = self._layers(
            x, positions(np.arange(work_h), np.arange(work_w), work_h, work_w), (work_h, work_w)
        )
        s_full, w_full = self._upsample(s, w, work_h, height, width)
        if self.config.refine_boundaries:
            half = int(np.ceil(3.0 * height / work_h))
            s_full, w_full = self._refine(image_bgr, s_full, w_full, half, models, present)
        sky, water = layer_masks(s_full, w_full, height)
        return labels_from_water_sky(water, sky, self.strip_max_px)

    # ----- class models and layers at the working resolution -------------------------------------

    def _layers(self, x, y, shape) -> tuple[np.ndarray, np.ndarray, list[Gaussian], dict[int, bool]]:
        """Per work column the sky end s and water start w: EM over the layer split, then the layers
        the frame really has, a land-warmth prior and the cool-band check. Also the class models and
        which layers the frame has."""
        work_h, work_w = shape
        warm = self.config.warm_start and self.models is not None
        models = self.models if warm else self._initial_models(x, y, work_h)
        iterations = self.config.warm_em_iterations if warm else self.config.em_iterations
        present = {_SKY: True, _LAND: True, _WATER: True}
        b_star = x[:, 2].reshape(shape)
        for _ in range(iterations):
            ll = self._log_likelihoods(models, x, y, shape, present)
            ll[_LAND] += self._warmth_prior(b_star, models, present)
            mirror = self._mirror_gain(models, x, y, shape)  # the final split keeps the last one
            s, w = self._column_layers(ll, mirror)
            models = self._refit(models, x, y, s, w, work_h)
        present = self._plausible(models, s, w, work_h)
        if not all(present.values()):  # drop the implausible layers and settle the others once more
            s, w = self._column_layers(self._log_likelihoods(models, x, y, shape, present))
            models = self._refit(models, x, y, s, w, work_h)
        for layer, name in ((_WATER, "no_water"), (_SKY, "no_sky"), (_LAND, "no_land")):
            self.counters[name] += not present[layer]
        self.models = models if all(present.values()) else None
        ll = self._log_likelihoods(models, x, y, shape, present)
        if not all(present.values()):
            return *self._column_layers(ll), models, present
        ll[_LAND] += self._warmth_prior(b_star, models, present)
        split = self._column_layers(ll, mirror)
        return *self._drop_cool_land(ll, b_star, *split, models), models, present

    def _column_layers(self, ll, gain=None) -> tuple[np.ndarray, np.ndarray]:
        """The layer split with the water boundary one curve across the columns."""
        return column_layers(ll, self.config.boundary_jump_cost, self.config.boundary_break_cost, gain)

    def _mirror_gain(self, models, x, y, shape) -> np.ndarray | None:
        """`reflection_gain` of the work image under the water model (Lab): (h+1, w)."""
        cfg = self.config
        reach = int(round(cfg.reflection_reach * shape[0]))
        if reach < 1:
            return None
        water = models[_WATER].marginal(3)
        lab = x[:, :3].reshape(*shape, 3)
        body = water.mean(y).reshape(*shape, 3)
        # mirrored sources are land: warmer (Lab b*) than the water (a sky or water gradient
        # darkening downwards would otherwise pass for its own Fresnel-darkened reflection)
        warm_b = models[_WATER].pixel_mean[2] + cfg.min_land_warmth
        return reflection_gain(
            lab,
            body,
            np.linalg.cholesky(water.cov),
            cfg.reflection_max_gain,
            cfg.reflection_cost,
            reach,
            lab[..., 2] >= max(cfg.land_colour_min_b, warm_b),
            cfg.reflection_max_misfit,
        )

    def _initial_models(self, x, y, work_h) -> list[Gaussian]:
        """Sky from the top rows, water from the bottom rows (the pixels of both that look like sky /
        water where there are enough), land from the warmest (highest Lab b*: vegetation, sand, rock
        in daylight against blue-grey sky and water) pixels in between."""
        cfg = self.config
        top = y[:, 0] < max(2, work_h // 12) / work_h
        bottom = y[:, 0] > 1.0 - max(2, work_h // 8) / work_h
        between = ~top & ~bottom
        sky_like = (y[:, 0] < 0.5) & (x[:, 2] <= cfg.max_sky_b) & (x[:, 3] <= cfg.max_sky_texture)
        top = top & sky_like if (top & sky_like).sum() >= 30 else (sky_like if sky_like.sum() >= 30 else top)
        water_like = bottom & (x[:, 2] <= cfg.max_water_b)
        bottom = water_like if water_like.sum() >= 30 else bottom
        warm = between & (x[:, 2] >= np.percentile(x[between, 2], 85))
        land = Gaussian.fit(x[warm], y[warm], _VAR_FLOOR, ridge=_LAND_RIDGE)
        land.cov *= 2.0
        return [Gaussian.fit(x[top], y[top], _VAR_FLOOR), land, Gaussian.fit(x[bottom], y[bottom], _VAR_FLOOR)]

    def _log_likelihoods(self, models, x, y, shape, present: dict[int, bool]) -> np.ndarray:
        ll = np.stack([m.log_likelihood(x, y).reshape(shape) for m in models])
        ll = np.maximum(ll, -50.0)  # outliers (sparkles, masts) cost a bounded amount
        ll[_LAND] = self._land_colour_floor(ll[_LAND], x[:, 2].reshape(shape))
        for k in range(3):
            ll[k] = cv2.blur(ll[k], (3, 3))
        margin = int(round(self.config.geometry_margin * shape[0]))
        ll[_WATER, :margin] = -1e6  # the top of the view is above the horizon, the bottom below it
        ll[_SKY, shape[0] - margin :] = -1e6
        for layer, ok in present.items():
            if not ok:
                ll[layer] = -1e6
        return ll

    def _refit(self, models, x, y, s, w, h) -> list[Gaussian]:
        """Re-estimate each class from the pixels of its layer, one row away from the boundaries;
        water from its pixels that are not sand coloured (b* <= water_fit_max_b): a beach taken for
        water would otherwise bend the water's colour trend towards the sand and keep it there."""
        rows = np.arange(h)[:, None]
        water_coloured = x[:, 2].reshape(h, -1) <= self.config.water_fit_max_b
        masks = [rows < s - 1, (rows >= s + 1) & (rows < w - 1), (rows >= w + 1) & water_coloured]
        refit = []
        for layer, (model, mask) in enumerate(zip(models, masks)):
            keep = mask.ravel()
            ridge = _LAND_RIDGE if layer == _LAND else 1.0
            refit.append(Gaussian.fit(x[keep], y[keep], _VAR_FLOOR, ridge) if keep.sum() >= 20 else model)
        return refit

    def _warmth_prior(self, b_star, models, present: dict[int, bool]) -> np.ndarray:
        """Log prior of land per pixel: land is warmer (Lab b*) than the sky and water the frame has;
        pixels that are not (bright far water, haze) pay a Gaussian penalty (1 b* unit per sigma)."""
        cool = [models[k].pixel_mean[2] for k in (_SKY, _WATER) if present[k]]
        if not cool:
            return np.zeros_like(b_star)
        reference = max(cool) + self.config.min_land_warmth
        return -0.5 * (np.maximum(0.0, reference - b_star) / 1.0) ** 2

    def _drop_cool_land(self, ll, b_star, s, w, models) -> tuple[np.ndarray, np.ndarray]:
        """Columns whose land layer is not warmer (Lab b*) than sky and water hold a band of far
        water or haze, not land: split them again into sky and water only."""
        rows = np.arange(ll.shape[1])[:, None]
        band = (rows >= s) & (rows < w)
        n = band.sum(axis=0)
        mean_b = (b_star * band).sum(axis=0) / np.maximum(n, 1)
        reference = max(models[_SKY].pixel_mean[2], models[_WATER].pixel_mean[2])
        cool = (n > 0) & (mean_b < reference + self.config.min_land_warmth)
        if cool.any():
            no_land = ll[:, :, cool].copy()
            no_land[_LAND] = -1e6
            s, w = s.copy(), w.copy()
            s[cool], w[cool] = column_layers(no_land)
        return s, w

    def _plausible(self, models, s, w, work_h) -> dict[int, bool]:
        """Which layers the frame really has:
        water not sand/vegetation coloured and distinct from land; daylight sky smooth, blue to
        white and bright (else it is land filling the top of the view, e.g. a cliff in its own
        shadow); land warmer (Lab b*) than sky and water
        (else the 'land' layer is a band of far water or haze on an open horizon)."""
        cfg = self.config
        sky, land, water = models
        b = 2
        water_ok = (w < work_h).any() and water.pixel_mean[b] <= cfg.max_water_b
        if water_ok and ((w - s) > 0).any():
            diff = water.pixel_mean - land.pixel_mean
            water_ok = (
                float(np.sqrt(diff @ np.linalg.solve(0.5 * (water.cov + land.cov), diff))) >= cfg.min_water_separation
            )
        sky_ok = (
            (s > 0).any()
            and sky.pixel_mean[3] <= cfg.max_sky_texture
            and sky.pixel_mean[b] <= cfg.max_sky_b
            and sky.pixel_mean[0] >= cfg.min_sky_lightness
        )
        cool = [m.pixel_mean[b] for m, ok in ((sky, sky_ok), (water, water_ok)) if ok]
        land_ok = not cool or land.pixel_mean[b] - max(cool) >= cfg.min_land_warmth
        return {_SKY: bool(sky_ok), _LAND: bool(land_ok), _WATER: bool(water_ok)}

    # ----- full-resolution boundaries -------------------------------------------------------------

    @staticmethod
    def _upsample(s, w, work_h, height, width) -> tuple[np.ndarray, np.ndarray]:
        """Boundary rows at full resolution for every full-res column (linear between work columns)."""
        work_w = len(s)
        centres = (np.arange(work_w) + 0.5) * width / work_w - 0.5
        cols = np.arange(width)
        scale = height / work_h
        return np.interp(cols, centres, s * scale), np.interp(cols, centres, w * scale)

    def _refine(self, image_bgr, s_full, w_full, half, models, present) -> tuple[np.ndarray, np.ndarray]:
        """Move each boundary to the best colour change point nearby on the full-res column, the
        water boundary's window kept below the sky and the sky boundary's above the water; where the
        column has no land layer the sky ends where the water begins."""
        height = image_bgr.shape[0]
        land_band = (w_full - s_full) > 0.5
        has_water = w_full < height - 0.5
        cfg = self.config
        waterline = has_water & land_band
        w_full = cut_excursions(w_full, waterline, cfg.waterline_opening_px)
        w_ref, mirrored = self._refine_waterline(image_bgr, w_full, half, waterline, np.ceil(s_full), models, present)
        w_ref = cut_excursions(w_ref, waterline, cfg.waterline_fine_opening_px)
        if cfg.waterline_step_ratio > 0:  # not under a mirror image: that is water, not a wet beach
            w_ref = self._waterline_step(image_bgr, w_ref, waterline & ~mirrored, 2 * half)
            w_ref = cut_excursions(w_ref, waterline, cfg.waterline_closing_px, notches=True)
        # a sky-water horizon: bright far water looks like sky, so the layer split tends to lie below
        # the horizon; search from `horizon_search` of the height above it to `horizon_search_below` below
        up, down = self.config.horizon_search * height, self.config.horizon_search_below * height
        horizon = has_water & ~land_band
        sampled = horizon & (np.arange(len(w_ref)) % 4 == 0)  # the curve fit below fills the others in
        shifted = self._refine_one(
            image_bgr, w_ref - 0.5 * (up - down), int(0.5 * (up + down)), sampled, split=ramp_changepoint
        )
        w_ref = np.where(horizon, self._smooth_horizon(image_bgr, shifted, sampled, horizon, half), w_ref)
        s_ref = self._refine_one(image_bgr, s_full, half, land_band & (s_full > 0.5), highest_row=w_ref - 1)
        s_ref = np.where(land_band, np.minimum(s_ref, w_ref), w_ref)
        return s_ref, w_ref

    def _waterline_step(self, image_bgr, boundary, valid, reach, m: int = 3) -> np.ndarray:
        """A beach darkens and greys towards the water (wet sand) and the class models take that band
        for water. Where the colour step (Lab distance of the means of the m rows either side)
        at most `reach` rows below the waterline is the strongest below it, exceeds
        `waterline_step_min_lab` and `waterline_step_ratio` times the step at the waterline, and the
        band it crosses is a ramp (no step of half its size: not patchy mirror images) of
        land-coloured pixels (mean b* >= land_colour_min_b: not bright far water), the waterline moves
        down onto it."""
        cfg = self.config
        r = max(2, reach // 2)
        window = self._windows(image_bgr, boundary + r, r + m, valid)
        if window is None:
            return boundary
        cols, start, _, lab = window
        n, k, _ = lab.shape
        c = np.zeros((n, k + 1, 3), np.float32)
        np.cumsum(lab, axis=1, out=c[:, 1:])
        split = np.arange(m, k - m + 1)  # first row below the candidate edge, in the window
        d = (2 * c[:, split] - c[:, split - m] - c[:, split + m]) / m
        step2 = np.einsum("ijk,ijk->ij", d, d)  # squared step
        rows = start[:, None] + split[None, :]
        at = boundary[cols, None]
        idx = np.arange(n)
        best = np.argmax(np.where(rows > at + 0.5, step2, -1.0), axis=1)
        top2, best_row = step2[idx, best], rows[idx, best][:, None]
        here2 = step2[idx, np.argmin(np.abs(rows - at), axis=1)]
        ramp = np.where((rows > at + m) & (rows < best_row - m), step2, 0.0).max(axis=1) < 0.25 * top2
        band = (rows >= at) & (rows < best_row)
        band_b = (lab[:, split, 2] * band).sum(axis=1) / np.maximum(band.sum(axis=1), 1)
        move = (
            (top2 > cfg.waterline_step_min_lab**2)
            & (top2 > cfg.waterline_step_ratio**2 * here2)
            & ramp
            & (band_b >= cfg.land_colour_min_b)
        )
        out = boundary.copy()
        out[cols[move]] = best_row[move, 0]
        return out

    def _smooth_horizon(self, image_bgr, rows, sampled, horizon, half) -> np.ndarray:
        """The sea horizon is one smooth curve (a line bent by the lens): a RANSAC quadratic through
        the change points of the sampled columns replaces the outliers (cloud edges, wave crests),
        then every horizon column is refined again close to the curve."""
        cols = np.nonzero(sampled)[0]
        if len(cols) < 8:
            return np.interp(np.arange(len(rows)), cols, rows[cols]) if len(cols) else rows
        rng = np.random.default_rng(0)
        u = (cols - cols.mean()) / max(1.0, cols.std())
        samples = np.stack([rng.choice(len(cols), 3, replace=False) for _ in range(100)])
        powers = np.stack([u**2, u, np.ones_like(u)])  # (3, n): quadratic coefficients, highest first
        vander = powers.T[samples]  # (100, 3, 3): each sample's quadratic through its 3 points
        ok = np.abs(np.linalg.det(vander)) > 1e-9
        coefs = np.linalg.solve(vander[ok], rows[cols][samples[ok]][..., None])[..., 0]
        counts = (np.abs(coefs @ powers - rows[cols]) < 3.0).sum(axis=1)
        all_cols = np.arange(len(rows))
        if not len(counts) or counts.max() < 0.3 * len(cols):
            return np.interp(all_cols, cols, median_filter(rows[cols], size=5, mode="nearest"))
        inliers = np.abs(coefs[int(np.argmax(counts))] @ powers - rows[cols]) < 3.0
        coef = np.polyfit(u[inliers], rows[cols][inliers], 2)
        curve = np.polyval(coef, (all_cols - cols.mean()) / max(1.0, cols.std()))
        return snap_to_edge(image_bgr, curve, horizon, radius=max(4, half // 2))

    @staticmethod
    def _windows(image_bgr, boundary, half, valid, lowest_row=None, highest_row=None):
        """Per valid column a window of 2*half rows around `boundary`: (cols, start row, rows (n, k),
        Lab colours (n, k, 3) averaged over 5 neighbouring columns); window rows outside
        [lowest_row, highest_row] repeat the edge row, so another boundary cannot win. None if empty."""
        height = image_bgr.shape[0]
        cols = np.nonzero(valid)[0]
        if len(cols) == 0 or height <= 2 * half:
            return None
        start = np.clip(np.round(boundary[cols]).astype(int) - half, 0, height - 2 * half)
        rows = start[:, None] + np.arange(2 * half)[None, :]
        lo = 0 if lowest_row is None else np.asarray(lowest_row)[cols, None].astype(int)
        hi = height - 1 if highest_row is None else np.asarray(highest_row)[cols, None].astype(int)
        rows = np.clip(rows, lo, np.maximum(lo, hi))
        lab = cv2.cvtColor(image_bgr[rows, cols[:, None]].astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)
        return cols, start, rows, uniform_filter1d(lab, size=5, axis=0, mode="nearest")

    def _refine_one(
        self, image_bgr, boundary, half, valid, lowest_row=None, highest_row=None, split=changepoint
    ) -> np.ndarray:
        """Colour change point (`split` of the Lab window) around `boundary` in each valid column."""
        window = self._windows(image_bgr, boundary, half, valid, lowest_row, highest_row)
        if window is None:
            return boundary
        cols, start, _, lab = window
        refined = boundary.copy()
        refined[cols] = start + split(lab)
        return refined

    def _land_colour_floor(self, ll_land: np.ndarray, b_star: np.ndarray) -> np.ndarray:
        """Land is heterogeneous (vegetation, sand, dark rock, soil) and one Gaussian fits only the bulk
        of it, but daylight sky and water are blue to grey: a yellowish pixel (b* >= land_colour_min_b)
        the land model does not explain (dark rock at the waterline) is still at least this likely land."""
        cfg = self.config
        return np.where(b_star >= cfg.land_colour_min_b, np.maximum(ll_land, cfg.land_colour_loglik), ll_land)

    def _refine_waterline(
        self, image_bgr, boundary, half, valid, lowest_row, models, present
    ) -> tuple[np.ndarray, np.ndarray]:
        """Water-land boundary on the full-res column: the split of each window with the highest
        likelihood of land (the frame's land model, its colour floor and warmth prior, on Lab) above
        and water below. A colour change point would take the strongest edge, e.g. vegetation over a
        thin beach, instead of where the water begins. Water is a mixture: with `reflection_share`
        a pixel is a mirror image of the bank, which far off (Fresnel reflectance near 1) has the
        bank's colour, so land-like pixels below the split cost little and the split is the top of
        the clearly-water pixels (the reflected sky between the ripple-broken images) under the bank.
        The `reflection_refine_px` rows under a split also gain where they are the Fresnel-darkened
        mirror image of the rows above it (`reflection_gain` at full resolution: on calm water the
        bank's foot continues below the waterline, and only its mirror symmetry places the split).
        Returns the rows and, per column, whether the mirror gain at the split exceeds
        `reflection_keeps_waterline`."""
        window = self._windows(image_bgr, boundary, half, valid, lowest_row)
        height, width = image_bgr.shape[:2]
        if window is None:
            return boundary, np.zeros(width, bool)
        cols, start, rows, lab = window
        n, k, _ = lab.shape
        q = np.column_stack([((rows + 0.5) / height).ravel(), np.repeat((cols + 0.5) / width - 0.5, k)])
        x = lab.reshape(-1, 3).astype(np.float64)
        land, water = (models[layer].marginal(3) for layer in (_LAND, _WATER))
        ll_land = np.maximum(land.log_likelihood(x, q), -50.0) + self._warmth_prior(x[:, 2], models, present)
        ll_land = self._land_colour_floor(ll_land, x[:, 2])
        ll_water = np.maximum(water.log_likelihood(x, q), -50.0)
        if self.config.reflection_share > 0:  # far off, the mirror image of the bank looks like the bank
            share = self.config.reflection_share
            ll_water = np.logaddexp(np.log(share) + ll_land, np.log1p(-share) + ll_water)
        gain = np.cumsum((ll_land - ll_water).reshape(n, k), axis=1)  # land over water in rows [0, b]
        reach = self.config.reflection_refine_px
        if reach > 0:  # the rows under the split may be the bank's mirror image about it
            w_lab = water.mean(q).reshape(n, k, 3)
            mirror = reflection_gain(
                np.swapaxes(lab, 0, 1),
                np.swapaxes(w_lab, 0, 1),
                np.linalg.cholesky(water.cov),
                self.config.reflection_max_gain,
                self.config.reflection_cost,
                reach,
                np.swapaxes(lab[..., 2] >= self.config.land_colour_min_b, 0, 1),
                self.config.reflection_max_misfit,
            )
            gain = gain + mirror[1:].T
        best = np.argmax(gain[:, :-1], axis=1)
        refined = boundary.copy()
        refined[cols] = start + 1 + best
        mirrored = np.zeros(width, bool)
        if reach > 0:  # a strong mirror image, broken up row by row by the ripples (a wet beach is a smooth ramp)
            below = np.arange(k - 1)[None, :] - best[:, None]
            below = (below > 0) & (below <= reach)
            roughness = (np.abs(np.diff(lab[..., 0], axis=1)) * below).sum(axis=1) / np.maximum(below.sum(axis=1), 1)
            mirrored[cols] = (mirror[1 + best, np.arange(n)] > self.config.reflection_keeps_waterline) & (
                roughness > self.config.reflection_min_roughness
            )
        return refined, mirrored
