"""Transform hypotheses for T_a_b from no prior: headings from edge orientations, then
translations by FFT cross-correlation (pure numpy / scipy).

Headings. The edges of a map's free space (walls, and the rim of what it has seen) vote,
weighted by gradient strength, for the direction of their normal: a histogram over 2 pi.
Turning map b by theta turns its histogram by theta, so the circular cross-correlation of
the two histograms peaks at the headings that line b's edges up with a's (in a building of
right angles, four near-equal peaks: each is tried). This is the Hough-spectrum idea
(Carpin 2008) on edge normals, which also keeps the sign of each edge (free on which side).

Translations. Each map becomes a signed raster on coarse cells: the free fraction of a
cell (0..1), a wall cell (and its neighbours, for tolerance) ``-wall_weight``, unknown 0.
For a heading, b's raster is turned and its cross-correlation with a's over every shift
is one FFT product: sum over cells of a * b = free-on-free + wall_weight^2 wall-on-wall -
wall_weight (free-on-wall), i.e. agreement minus disagreement, where both maps know the
cell. The highest local maxima are the hypotheses.

Frames: each raster lies in its own map's frame (m); a hypothesis is T_a_b (x m, y m,
theta rad) mapping points of frame b into frame a.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft
from scipy import ndimage

from agent.core.align.distance_maps import known_window
from protocol.grid import GridGeometry, free_mask, occupied_mask
from protocol.params import Params, at_least, non_negative, positive
from protocol.se2 import wrap


@dataclass(frozen=True, eq=False)
class SignedRaster:
    """A map on coarse cells, for correlation: ``values`` float32 [rows, cols] (free
    fraction 0..1, ``-wall_weight`` on and next to walls, 0 unknown), ``origin_xy`` (m, the
    map's frame) of the lower-left corner of cell (0, 0), ``cell_m`` the cell size (m)."""

    values: np.ndarray
    origin_xy: np.ndarray
    cell_m: float

    def __post_init__(self):
        for array in (self.values, self.origin_xy):
            array.setflags(write=False)


def _block_mean(mask: np.ndarray, factor: int) -> np.ndarray:
    """float32 [ceil(rows / factor), ceil(cols / factor)]: the fraction of True cells in
    each factor x factor block (cells beyond the mask count as False)."""
    rows, cols = mask.shape
    r, c = -(-rows // factor), -(-cols // factor)
    padded = np.zeros((r * factor, c * factor), np.float32)
    padded[:rows, :cols] = mask
    return padded.reshape(r, factor, c, factor).mean(axis=(1, 3))


def _known_crop(occupancy: np.ndarray, geometry: GridGeometry, factor: int):
    """The map's box of known cells, its start aligned to whole blocks of ``factor``:
    (occupancy crop, (x, y) of its lower-left corner in m)."""
    window = known_window(occupancy)
    if window is None:
        raise ValueError("the map has no known cell")
    r0 = window[0].start // factor * factor
    c0 = window[1].start // factor * factor
    crop = occupancy[r0 : window[0].stop, c0 : window[1].stop]
    origin = np.array(
        [geometry.origin_x + c0 * geometry.resolution, geometry.origin_y + r0 * geometry.resolution]
    )
    return crop, origin


def _factor(cell_m: float, geometry: GridGeometry) -> int:
    return max(1, int(round(cell_m / geometry.resolution)))


def signed_raster(
    occupancy: np.ndarray, geometry: GridGeometry, cell_m: float, wall_weight: float, wall_dilation_cells: int
) -> SignedRaster:
    """The ``SignedRaster`` of ROS int8 map ``occupancy`` laid out by ``geometry``, on
    cells of ``cell_m`` (m, rounded to whole map cells). A cell is a wall when its walls
    would draw a line across it (occupied fraction >= 1 / factor); walls spread
    ``wall_dilation_cells`` cells, but not onto cells that are mostly free."""
    factor = _factor(cell_m, geometry)
    crop, origin = _known_crop(occupancy, geometry, factor)
    free = _block_mean(free_mask(crop), factor)
    walls = np.minimum(1.0, _block_mean(occupied_mask(crop), factor) * factor)
    if wall_dilation_cells > 0:
        walls = ndimage.maximum_filter(walls, size=2 * wall_dilation_cells + 1)
    values = np.where((walls > 0.0) & (free < 0.5), -wall_weight * walls, free).astype(np.float32)
    return SignedRaster(values, origin, factor * geometry.resolution)


def heading_histogram(occupancy: np.ndarray, geometry: GridGeometry, cell_m: float, bins: int) -> np.ndarray:
    """float64 [bins]: over headings -pi + (k + 1/2) 2 pi / bins (rad, the map's frame), the
    summed gradient strength of the map's free-space fraction on cells of ``cell_m`` (m)
    whose gradient points that way (into free space)."""
    factor = _factor(cell_m, geometry)
    crop, _ = _known_crop(occupancy, geometry, factor)
    free = ndimage.gaussian_filter(_block_mean(free_mask(crop), factor), 1.0)
    gy, gx = ndimage.sobel(free, 0), ndimage.sobel(free, 1)
    hist, _ = np.histogram(np.arctan2(gy, gx), bins=bins, range=(-math.pi, math.pi), weights=np.hypot(gx, gy))
    return hist


def heading_candidates(hist_a: np.ndarray, hist_b: np.ndarray, count: int, smooth_bins: float) -> np.ndarray:
    """At most ``count`` headings theta (rad) of T_a_b, best first: the local maxima of
    the circular cross-correlation sum_k hist_a[k + lag] hist_b[k] (smoothed by a Gaussian
    of ``smooth_bins`` bins), at theta = lag * 2 pi / bins."""
    if hist_a.shape != hist_b.shape or hist_a.ndim != 1:
        raise ValueError(f"heading_candidates: histograms differ: {hist_a.shape} and {hist_b.shape}")
    score = np.real(np.fft.ifft(np.fft.fft(hist_a) * np.conj(np.fft.fft(hist_b))))
    if smooth_bins > 0.0:
        score = ndimage.gaussian_filter1d(score, smooth_bins, mode="wrap")
    peaks = np.flatnonzero((score >= np.roll(score, 1)) & (score > np.roll(score, -1)))
    peaks = peaks[np.argsort(-score[peaks], kind="stable")][:count]
    return wrap(peaks * (2.0 * math.pi / len(score)))


def rotated_values(raster: SignedRaster, theta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """``raster`` turned by ``theta_rad`` about its frame's origin, resampled (bilinear) on
    an axis-aligned grid of the same cell size: (values [rows, cols], (x, y) m of the
    lower-left corner of its cell (0, 0) in the turned frame)."""
    rows, cols = raster.values.shape
    cell = raster.cell_m
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    rotation = np.array([[c, -s], [s, c]])
    corners = raster.origin_xy + np.array([[0, 0], [cols, 0], [0, rows], [cols, rows]], float) * cell
    turned = corners @ rotation.T
    lo = turned.min(axis=0)
    size = np.ceil((turned.max(axis=0) - lo) / cell).astype(int)
    # Output cell (row i, col j) has its centre y = lo + (j + 1/2, i + 1/2) cell; its source
    # is R^T y - origin in the raster's frame, at raster index (row, col) = that / cell - 1/2.
    # With (x, y) swapped to (row, col) order R^T becomes R, so source = R (i, j) + offset.
    offset = (rotation.T @ (lo + 0.5 * cell) - raster.origin_xy)[::-1] / cell - 0.5
    values = ndimage.affine_transform(
        raster.values, rotation, offset, output_shape=(int(size[1]), int(size[0])), order=1, cval=0.0
    )
    return values.astype(np.float32), lo


def _local_maxima(score: np.ndarray, count: int, window_cells: int) -> np.ndarray:
    """Flat indices of at most ``count`` cells of ``score`` that are the maximum of their
    window, highest first."""
    peak = score == ndimage.maximum_filter(score, size=2 * window_cells + 1, mode="constant", cval=-np.inf)
    flat = np.flatnonzero(peak)
    return flat[np.argsort(-score.ravel()[flat], kind="stable")][:count]


@dataclass(frozen=True)
class HypothesisParams(Params):
    """How many hypotheses the coarse stage makes and how."""

    cell_m: float = positive(0.2)  # cell of the signed rasters
    wall_weight: float = non_negative(4.0)  # a wall cell weighs this many free cells
    wall_dilation_cells: int = non_negative(1)  # walls spread this many raster cells
    heading_cell_m: float = positive(0.1)  # cell of the raster whose edges vote for headings
    heading_bins: int = at_least(360, 8)  # heading histogram bins over 2 pi
    heading_smooth_bins: float = non_negative(1.0)  # Gaussian smoothing of the heading correlation, bins
    headings: int = at_least(8, 1)  # heading peaks tried
    peaks_per_heading: int = at_least(3, 1)  # translation peaks kept per heading
    peak_window_m: float = positive(0.6)  # a translation peak is the best within this radius


def hypotheses(
    map_a: np.ndarray, geom_a: GridGeometry, map_b: np.ndarray, geom_b: GridGeometry, params: HypothesisParams
) -> tuple[np.ndarray, np.ndarray]:
    """Coarse T_a_b hypotheses of two ROS int8 maps (same cell size), best first:
    (T_a_b float64 [n, 3] (x m, y m, theta rad), correlation scores float64 [n], in
    agreement-minus-disagreement raster cells). Translations are whole raster cells, headings
    whole histogram bins: a refinement should follow."""
    raster_a = signed_raster(map_a, geom_a, params.cell_m, params.wall_weight, params.wall_dilation_cells)
    raster_b = signed_raster(map_b, geom_b, params.cell_m, params.wall_weight, params.wall_dilation_cells)
    thetas = heading_candidates(
        heading_histogram(map_a, geom_a, params.heading_cell_m, params.heading_bins),
        heading_histogram(map_b, geom_b, params.heading_cell_m, params.heading_bins),
        params.headings,
        params.heading_smooth_bins,
    )
    cell = raster_a.cell_m
    diagonal = int(math.ceil(math.hypot(*raster_b.values.shape))) + 2  # any turn of b fits
    shape = [sfft.next_fast_len(n + diagonal - 1, real=True) for n in raster_a.values.shape]
    spectrum_a = sfft.rfft2(raster_a.values, shape)
    window = max(1, int(round(params.peak_window_m / cell)))
    found_T, found_score = [], []
    for theta in thetas:
        values_b, lo_b = rotated_values(raster_b, float(theta))
        # score[m] = sum_i a[i + m - (n_b - 1)] b[i]: b's cell i on a's cell i + k, k = m - (n_b - 1)
        score = sfft.irfft2(spectrum_a * sfft.rfft2(values_b[::-1, ::-1], shape), shape)
        score = score[
            : raster_a.values.shape[0] + values_b.shape[0] - 1,
            : raster_a.values.shape[1] + values_b.shape[1] - 1,
        ]
        for flat in _local_maxima(score, params.peaks_per_heading, window):
            m_row, m_col = divmod(int(flat), score.shape[1])
            k = np.array([m_col - (values_b.shape[1] - 1), m_row - (values_b.shape[0] - 1)], float)
            t = raster_a.origin_xy + k * cell - lo_b
            found_T.append([t[0], t[1], float(theta)])
            found_score.append(float(score[m_row, m_col]))
    order = np.argsort(-np.asarray(found_score), kind="stable")
    return np.asarray(found_T, float).reshape(-1, 3)[order], np.asarray(found_score, float)[order]
