"""Segmentation metrics of the paper's table: IoU per class, shoreline error, failures, horizon error."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from companion.config import HorizonConfig
from companion.vision.boundary import extract_boundary
from companion.vision.horizon import LineFit, check_fit, fit_line_ransac
from companion.vision.segment.base import IGNORE, LAND, SKY, WATER

SCORED_CLASSES = {"water": WATER, "sky": SKY, "land": LAND}


def class_intersection_union(pred: np.ndarray, truth: np.ndarray) -> dict[str, tuple[int, int]]:
    """Per scored class: (intersection, union) pixel counts; IGNORE truth pixels are left out."""
    scored = truth != IGNORE
    out = {}
    for name, value in SCORED_CLASSES.items():
        p, t = (pred == value) & scored, (truth == value) & scored
        out[name] = (int((p & t).sum()), int((p | t).sum()))
    return out


def shoreline_errors_px(
    pred: np.ndarray, truth: np.ndarray, water_margin: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """|row difference| of the upper water boundary per column where both label images have one
    (the prediction's sub-pixel with a water margin), and the number of truth columns with a
    boundary (coverage denominator)."""
    gt_rows = extract_boundary(np.where(truth == IGNORE, 3, truth)).rows_by_column()
    pred_rows = extract_boundary(pred, water_margin).rows_by_column()
    both = np.isfinite(gt_rows) & np.isfinite(pred_rows)
    return np.abs(pred_rows[both] - gt_rows[both]), int(np.isfinite(gt_rows).sum())


def horizon_rows_from_mask(mask: np.ndarray) -> np.ndarray:
    """(W,) horizon row (edge between pixels) of a mask that is 1 below the horizon; NaN if none."""
    below = mask > 0
    first = np.argmax(below, axis=0).astype(float) - 0.5
    first[~below.any(axis=0) | below[0]] = np.nan
    return first


def image_horizon_line(
    pred: np.ndarray, config: HorizonConfig, water_margin: np.ndarray | None = None
) -> tuple[LineFit | None, str]:
    """Image-space horizon line from all upper-water boundary points (water-sky and water-land):
    the evaluation proxy for the horizon on photographs, with the estimator's rejection rules."""
    uv = extract_boundary(pred, water_margin).uv
    fit = fit_line_ransac(uv, config.ransac_threshold_px, config.ransac_iterations)
    return fit, check_fit(fit, len(uv), pred.shape[1], config)


def reason_kind(reason: str) -> str:
    """The kind of a horizon rejection reason, its numbers left out ('inlier fraction 0.52 < 0.6'
    -> 'inlier fraction')."""
    return re.split(r"[\d(]", reason, maxsplit=1)[0].strip(" :")


@dataclass
class SegScores:
    """Accumulates per-image results; summary() gives the table row."""

    iou_counts: dict[str, list[int]] = field(default_factory=lambda: {k: [0, 0] for k in SCORED_CLASSES})
    shoreline_err_px: list[np.ndarray] = field(default_factory=list)
    shoreline_err_512w_px: list[np.ndarray] = field(default_factory=list)  # scaled to a 512 px wide image
    shoreline_gt_columns: int = 0
    labelled_images: int = 0
    images: int = 0
    failures: int = 0
    horizon_images: int = 0
    horizon_rejected: int = 0
    horizon_reject_reasons: dict[str, int] = field(default_factory=dict)  # count per kind of reason
    horizon_row_err_px: list[np.ndarray] = field(default_factory=list)
    horizon_roll_err_deg: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def add(
        self,
        pred: np.ndarray,
        seconds: float,
        truth: np.ndarray | None = None,
        horizon_mask: np.ndarray | None = None,
        horizon_config: HorizonConfig | None = None,
        water_margin: np.ndarray | None = None,
    ) -> dict:
        """Score one prediction (boundary rows sub-pixel with its water margin); returns the
        per-image numbers."""
        self.images += 1
        self.seconds += seconds
        row: dict = {"failure": not (pred == WATER).any() or len(extract_boundary(pred).cols) == 0}
        self.failures += row["failure"]
        if truth is not None:
            self.labelled_images += 1
            for name, (i, u) in class_intersection_union(pred, truth).items():
                self.iou_counts[name][0] += i
                self.iou_counts[name][1] += u
                row[f"{name}_iou"] = i / u if u else None
            err, n_gt = shoreline_errors_px(pred, truth, water_margin)
            self.shoreline_err_px.append(err)
            self.shoreline_err_512w_px.append(err * (512.0 / pred.shape[1]))
            self.shoreline_gt_columns += n_gt
            row["shoreline_p95_px"] = float(np.percentile(err, 95)) if len(err) else None
        if horizon_mask is not None:
            row.update(self._add_horizon(pred, horizon_mask, horizon_config or HorizonConfig(), water_margin))
        return row

    def _add_horizon(self, pred, horizon_mask, config, water_margin) -> dict:
        self.horizon_images += 1
        gt = horizon_rows_from_mask(horizon_mask)
        cols = np.nonzero(np.isfinite(gt))[0]
        gt_fit = np.polyfit(cols, gt[cols], 1)
        fit, reason = image_horizon_line(pred, config, water_margin)
        if reason:
            self.horizon_rejected += 1
            kind = reason_kind(reason)
            self.horizon_reject_reasons[kind] = self.horizon_reject_reasons.get(kind, 0) + 1
            return {"horizon": f"rejected: {reason}"}
        row_err = np.abs(fit.row_at(cols) - gt[cols])
        roll_err = float(np.degrees(abs(fit.angle_rad - np.arctan(gt_fit[0]))))
        self.horizon_row_err_px.append(row_err)
        self.horizon_roll_err_deg.append(roll_err)
        return {"horizon_row_p95_px": float(np.percentile(row_err, 95)), "horizon_roll_err_deg": roll_err}

    def summary(self) -> dict:
        iou = {k: (i / u if u else None) for k, (i, u) in self.iou_counts.items()}
        scored = [v for v in iou.values() if v is not None]
        err = np.concatenate(self.shoreline_err_px) if self.shoreline_err_px else np.zeros(0)
        err_512w = np.concatenate(self.shoreline_err_512w_px) if self.shoreline_err_512w_px else np.zeros(0)
        hz = np.concatenate(self.horizon_row_err_px) if self.horizon_row_err_px else np.zeros(0)
        out: dict = {
            "images": self.images,
            "fps": self.images / self.seconds if self.seconds > 0 else None,
            "failure_rate": self.failures / self.images if self.images else None,
        }
        if self.labelled_images:
            out.update(
                {
                    "miou": float(np.mean(scored)) if scored else None,
                    **{f"{k}_iou": v for k, v in iou.items()},
                    "shoreline_p95_px": float(np.percentile(err, 95)) if len(err) else None,
                    "shoreline_median_px": float(np.median(err)) if len(err) else None,
                    "shoreline_p95_512w_px": float(np.percentile(err_512w, 95)) if len(err) else None,
                    "shoreline_median_512w_px": float(np.median(err_512w)) if len(err) else None,
                    "shoreline_coverage": len(err) / self.shoreline_gt_columns if self.shoreline_gt_columns else None,
                }
            )
        if self.horizon_images:
            out.update(
                {
                    "horizon_images": self.horizon_images,
                    "horizon_rejected": self.horizon_rejected,
                    "horizon_reject_reasons": dict(sorted(self.horizon_reject_reasons.items())),
                    "horizon_row_p95_px": float(np.percentile(hz, 95)) if len(hz) else None,
                    "horizon_roll_err_p95_deg": float(np.percentile(self.horizon_roll_err_deg, 95))
                    if self.horizon_roll_err_deg
                    else None,
                    "horizon_roll_err_max_deg": max(self.horizon_roll_err_deg) if self.horizon_roll_err_deg else None,
                    "horizon_roll_err_mean_deg": float(np.mean(self.horizon_roll_err_deg))
                    if self.horizon_roll_err_deg
                    else None,
                }
            )
        return out
