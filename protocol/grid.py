"""Occupancy-grid geometry, said once for the whole project.

A grid is indexed ``[row, col] = [y, x]``: cell (r, c) covers
``x in origin_x + [c, c+1) * resolution`` and ``y in origin_y + [r, r+1) * resolution``
of its frame (metres). Row 0 is the lowest y, so an image of a grid is flipped vertically.
Cell values in a ``LogOddsGrid`` are log-odds of occupancy (0 = unknown); ``occupancy_int8``
gives the ROS convention (-1 unknown, 0..100 occupied %).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FREE_LOGODDS = -0.4  # added to cells a beam passes through
OCC_LOGODDS = 0.85  # added to the cell a beam ends in
CLAMP_LOGODDS = 5.0  # |log-odds| is clamped here so cells can still change
FREE_BELOW = -0.2  # a cell with log-odds below this is free
OCC_ABOVE = 0.2  # ... above this, occupied; in between, unknown


@dataclass(frozen=True)
class GridGeometry:
    """Where a grid lies in its frame: ``resolution`` m per cell, ``origin`` (x, y) of the
    lower-left corner of cell (0, 0), and its ``shape`` (rows, cols)."""

    resolution: float
    origin_x: float
    origin_y: float
    rows: int
    cols: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def cell_of(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Metric points [n, 2] -> (row, col) integer arrays (possibly outside the grid)."""
        xy = np.asarray(xy, float)
        col = np.floor((xy[..., 0] - self.origin_x) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin_y) / self.resolution).astype(np.int64)
        return row, col

    def center_of(self, row, col) -> np.ndarray:
        """Cell indices -> metric centres [n, 2]."""
        x = self.origin_x + (np.asarray(col) + 0.5) * self.resolution
        y = self.origin_y + (np.asarray(row) + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def inside(self, row, col) -> np.ndarray:
        return (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)


def occupancy_int8(logodds: np.ndarray) -> np.ndarray:
    """Log-odds -> ROS int8 occupancy: -1 where unknown (|l| small), else round(100 p)."""
    p = 1.0 / (1.0 + np.exp(-logodds))
    out = np.rint(100.0 * p).astype(np.int8)
    out[(logodds > FREE_BELOW) & (logodds < OCC_ABOVE)] = -1
    return out


def _logodds_of_int8_table() -> np.ndarray:
    """float32 [256]: the log-odds of each int8 occupancy value, indexed by its uint8 view."""
    occ = np.arange(-128, 128, dtype=np.int16).astype(np.int8)
    p = np.clip(occ.astype(np.float32) / 100.0, 0.005, 0.995)
    values = np.log(p / (1.0 - p)).astype(np.float32)
    values[occ < 0] = 0.0
    table = np.zeros(256, np.float32)
    table[occ.view(np.uint8)] = values
    return table


_LOGODDS_OF_INT8 = _logodds_of_int8_table()


def logodds_from_int8(occ: np.ndarray) -> np.ndarray:
    """Inverse of ``occupancy_int8`` (unknown -> 0), float32."""
    return _LOGODDS_OF_INT8[np.ascontiguousarray(occ, np.int8).view(np.uint8)]


def free_mask(occ: np.ndarray) -> np.ndarray:
    """ROS int8 occupancy -> boolean free cells (known and below 50 %)."""
    return (occ >= 0) & (occ < 50)


def occupied_mask(occ: np.ndarray) -> np.ndarray:
    return occ >= 50
