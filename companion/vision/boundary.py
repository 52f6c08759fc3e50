"""Upper edge of the water mask, one point per image column, labelled coastline or horizon."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.vision.segment.base import LAND, SKY, WATER

COASTLINE, HORIZON = 0, 1  # Boundary.kind: water-land, water-sky


@dataclass(frozen=True)
class Boundary:
    """Boundary points in pixel coordinates (u = column, v = row, pixel centres at integers)."""

    cols: np.ndarray  # (N,) int
    rows: np.ndarray  # (N,) float; between two pixels it is the half-integer edge row
    kind: np.ndarray  # (N,) uint8 COASTLINE / HORIZON
    width: int
    height: int

    @property
    def uv(self) -> np.ndarray:
        return np.column_stack([self.cols.astype(float), self.rows])

    def select(self, kind: int) -> Boundary:
        keep = self.kind == kind
        return Boundary(self.cols[keep], self.rows[keep], self.kind[keep], self.width, self.height)

    def rows_by_column(self) -> np.ndarray:
        """(width,) boundary row per column, NaN where the column has none."""
        out = np.full(self.width, np.nan)
        out[self.cols] = self.rows
        return out


def extract_boundary(labels: np.ndarray, water_margin: np.ndarray | None = None) -> Boundary:
    """Column-wise bottom-up search: from the lowest water pixel up to the first land or sky pixel;
    the boundary point is the midpoint between the top of that water run and the bottom of the
    land/sky above (background pixels in between are skipped). Columns without water, or whose water
    reaches the top, have no point. With a water margin (H, W; > 0 on water, Segmenter.
    segment_with_margin), a point whose land/sky pixel is right above the water is placed where the
    margin crosses zero between the two pixel centres (linear interpolation, sub-pixel)."""
    height, width = labels.shape
    if height == 0 or width == 0:
        return Boundary(np.zeros(0, int), np.zeros(0), np.zeros(0, np.uint8), width, height)
    rows = np.arange(height)[:, None]
    water = labels == WATER
    other = (labels == LAND) | (labels == SKY)
    lowest_water = np.where(water, rows, -1).max(axis=0)
    other_above = np.where(other & (rows < lowest_water), rows, -1).max(axis=0)
    top_water = np.where(water & (rows > other_above), rows, height).min(axis=0)
    valid = (lowest_water >= 0) & (other_above >= 0)
    cols = np.nonzero(valid)[0]
    above = labels[other_above[cols], cols]
    kind = np.where(above == SKY, HORIZON, COASTLINE).astype(np.uint8)
    boundary_rows = 0.5 * (top_water[cols] + other_above[cols])
    if water_margin is not None:
        boundary_rows = _margin_crossing(water_margin, cols, top_water[cols], other_above[cols], boundary_rows)
    return Boundary(cols, boundary_rows.astype(float), kind, width, height)


def _margin_crossing(
    margin: np.ndarray, cols: np.ndarray, top: np.ndarray, above: np.ndarray, rows: np.ndarray
) -> np.ndarray:
    """Rows where the margin crosses zero between pixel `above` (<= 0) and `top` (> 0) of each column,
    where the two are adjacent; `rows` elsewhere."""
    adjacent = (top - above == 1) & (top < margin.shape[0])
    m_top = margin[np.minimum(top, margin.shape[0] - 1), cols]
    m_above = margin[above, cols]
    ok = adjacent & (m_top > 0) & (m_above <= 0)
    out = rows.astype(float).copy()
    out[ok] = above[ok] + m_above[ok] / (m_above[ok] - m_top[ok])
    return out
