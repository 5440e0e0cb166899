"""Partial localization of a peer robot in my map (thesis 4.1, after Howard): a particle
filter over the peer's recent scans, seeded by my sighting of it (pure numpy).

Frames: ``a`` is my (robot A's) map frame, ``A`` my robot frame, ``B`` the peer's robot
frame, ``b`` the peer's map frame. I know my grid and field (frame a), my pose ``T_a_A`` at
the sighting, and the sighting (range m, bearing rad in frame A). Over the radio B sent a
few recent scans, each with B's pose in one frame of B's own (odometry or map frame: only
increments between them are used), and its pose ``T_b_B`` at the last scan.

Filter:
1. Prior at the sighting's scan: B's position from my pose plus the range and bearing, with
   the detector's standard deviations times ``prior_inflation``; B's heading uniform over
   the circle (stratified), or, when B's detector saw me at a bearing, Gaussian around the
   heading that bearing implies.
2. The prior is carried back to B's first scan along B's own motion (exactly), then per
   scan: move the particles by B's motion increment plus noise and weight them by the
   likelihood of a subsample of the scan's endpoints in my likelihood field. A scan is
   weighed in tempered stages: each takes the largest part of its likelihood exponent that
   keeps the effective sample size above a fraction of the particles, and between stages
   the particles are resampled (low variance) and jittered, so the first scan, against a
   uniform heading, does not collapse onto the few particles that happened to lie near
   the peak.
3. Estimate at the last scan: the weighted mean of the particles near the heaviest one
   (the dominant mode), refined by Gauss-Newton scan matching
   (``scan_matcher.refine_pose``); covariance of all particles about it (so a second mode shows).

The endpoint model is a mixture robust to beams my map cannot explain: a Gaussian on the
distance to my nearest obstacle, plus a floor for outliers; endpoints in unmapped space get
a constant likelihood (neither evidence for nor against), and endpoints on my own body (B
sees me, I am not in my map) count as hits. ``converged``: the particles' spread is below
thresholds. ``consistent``: enough of B's scan falls in my mapped space, the fraction of it
that lies on my obstacles is high enough, and the estimate is within the sighting's gate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.core.align.strategies import MeetingPrior
from agent.core.slam.mapping import LogOddsGrid
from agent.core.slam.matching.scan_matcher import LikelihoodField, MatchParams, refine_pose, scan_points
from protocol.grid import FREE_BELOW, OCC_ABOVE, GridGeometry
from protocol.params import Params, at_least, fraction, nested, non_negative, positive, require, within
from protocol.se2 import between, compose, inverse, wrap

_JITTER_REACH_M = 0.5  # room left for the roughening's drift beyond the prior and B's travel, m


@dataclass(frozen=True)
class PeerLocParams(Params):
    """Partial-localization settings."""

    n_particles: int = at_least(600, 10)  # particles of the filter
    beams_per_scan: int = at_least(60, 3)  # endpoints weighted per scan (evenly subsampled)
    min_range_m: float = non_negative(0.1)  # shorter returns are self-hits and are ignored, m
    range_sigma_m: float = positive(0.05)  # std of the detector's range (worldsim PeerParams), m
    bearing_sigma_rad: float = positive(0.02)  # std of the detector's bearing (worldsim PeerParams), rad
    # the prior's stds are the detector's times this (covers my own pose error too)
    prior_inflation: float = positive(1.5)
    prior_min_sigma_xy_m: float = positive(0.03)  # floor of the prior's range and lateral stds, m
    # my body, a circle this size; B's endpoints on it are hits, m
    observer_radius_m: float = non_negative(0.25)
    hit_sigma_m: float = positive(0.08)  # std of an endpoint's distance to my nearest obstacle, m
    outlier_probability: float = fraction(0.1)  # mixture weight of endpoints my map cannot explain
    # likelihood of an endpoint in unmapped space (a perfect hit has 1)
    unmapped_likelihood: float = within(0.25, 0.0, 1.0, lo_open=True)
    # a scan weighs like this many independent endpoints (beams are correlated; tempers the weights)
    effective_beams: float = positive(20.0)
    motion_sigma_xy_per_m: float = non_negative(0.1)  # std of the motion noise per m travelled, m/m
    motion_sigma_theta_per_rad: float = non_negative(0.1)  # heading noise per rad turned, rad/rad
    motion_sigma_theta_per_m: float = non_negative(0.05)  # heading noise per m travelled, rad/m
    roughening_xy_m: float = non_negative(0.01)  # position noise added every step (keeps diversity), m
    roughening_theta_rad: float = non_negative(0.005)  # heading noise added every step, rad
    # resample when n_eff falls below this fraction of n_particles; a scan is weighed in
    # tempered stages that keep n_eff at least this high
    resample_below_fraction: float = fraction(0.5)
    max_tempering_stages: int = at_least(16, 1)  # most stages per scan (the last takes what is left)
    mode_radius_m: float = positive(0.3)  # particles this close to the heaviest one form the mode, m
    mode_radius_rad: float = positive(0.2)  # ... and this close in heading, rad
    converged_xy_std_m: float = positive(0.15)  # converged: position std (largest axis) below this, m
    converged_theta_std_rad: float = positive(math.radians(3.0))  # ... and heading std below this, rad
    inlier_distance_m: float = positive(0.1)  # a mapped endpoint this close to my obstacles agrees, m
    min_quality: float = fraction(0.75)  # consistent: agreeing fraction of the mapped endpoints
    min_mapped_fraction: float = fraction(0.3)  # consistent: at least this fraction of the endpoints
    min_mapped_points: int = at_least(20, 1)  # ... and this many fall in my mapped space
    # consistent: estimate within this many prior stds of the sighting (range, bearing; heading if seen)
    gate_sigmas: float = positive(3.0)
    min_prior_sigma_xy_m: float = positive(0.05)  # floor of meeting_prior's position std, m
    min_prior_sigma_theta_rad: float = positive(0.01)  # floor of meeting_prior's heading std, rad
    matching: MatchParams = nested(MatchParams)  # final refinement


def _check_pose(what: str, pose: np.ndarray) -> np.ndarray:
    """``pose`` if it is 3 finite numbers (x, y, theta), else a one-line ValueError."""
    require(pose.shape == (3,), f"{what} must be 3 numbers (x, y, theta), got shape {pose.shape}")
    require(bool(np.isfinite(pose).all()), f"{what} must be finite, got {pose.tolist()}")
    return pose


@dataclass(frozen=True)
class PeerScan:
    """One scan of the peer B: ``ranges`` [k] m and ``angles`` [k] rad (B's robot frame), beams
    reading ``range_max`` or more had no return; ``T_o_B`` B's pose (x, y, theta) at the scan
    in a frame of B's own, the same for all scans of a sequence."""

    ranges: np.ndarray
    angles: np.ndarray
    range_max: float
    T_o_B: np.ndarray

    def __post_init__(self):
        ranges, angles = np.asarray(self.ranges, float), np.asarray(self.angles, float)
        pose = np.asarray(self.T_o_B, float)
        require(
            ranges.ndim == 1 and ranges.shape == angles.shape and len(ranges) > 0,
            f"PeerScan: ranges and angles must be equal non-empty 1-D arrays, "
            f"got {ranges.shape} and {angles.shape}",
        )
        require(
            bool(np.isfinite(angles).all() and not np.isnan(ranges).any()),
            "PeerScan: angles must be finite and ranges not NaN",
        )
        require(
            math.isfinite(self.range_max) and self.range_max > 0.0,
            f"PeerScan: range_max must be finite and > 0, got {self.range_max}",
        )
        _check_pose("PeerScan: T_o_B", pose)
        for name, value in (("ranges", ranges), ("angles", angles), ("T_o_B", pose)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class PeerFix:
    """The peer's pose ``T_a_B`` (x, y, theta) in my map at its last scan, the particles'
    covariance ``cov`` [3, 3] about it (m^2, m rad, rad^2), ``converged`` (spread below the
    thresholds), ``consistent`` (scan agrees with my map and the sighting), ``quality`` (the
    agreeing fraction of the mapped endpoints of the last scan, 0..1), ``n_eff`` (effective
    sample size of the final weights) and ``reason`` (why it is not usable, or 'ok')."""

    T_a_B: np.ndarray
    cov: np.ndarray
    converged: bool
    consistent: bool
    quality: float
    n_eff: float
    reason: str

    @property
    def usable(self) -> bool:
        return self.converged and self.consistent


@dataclass(frozen=True)
class _MapLookup:
    """My map around the meeting as B's endpoints see it. ``geometry``: a window of my grid
    with a border of one unmapped cell (everything beyond the window reads as that border);
    ``codes`` int16 [rows, cols] per cell: k = round((distance / resolution)^2), the
    squared cell distance to my nearest obstacle (``truncated`` at the field's truncation),
    or ``unmapped`` for a cell unknown and beyond the truncation; ``loglik[k]`` the endpoint
    log-likelihood of each code; ``observer_uv`` my body's centre (column, row coordinates
    of the window) and its radius ``observer_radius_cells``."""

    geometry: GridGeometry
    codes: np.ndarray
    loglik: np.ndarray
    truncated: int
    unmapped: int
    observer_uv: np.ndarray
    observer_radius_cells: float


def _endpoint_loglik(distance_m, params: PeerLocParams):
    """Mixture log-likelihood of endpoints at ``distance_m`` from my nearest obstacle."""
    hit = np.exp(-0.5 * (np.asarray(distance_m, float) / params.hit_sigma_m) ** 2)
    return np.log(params.outlier_probability + (1.0 - params.outlier_probability) * hit)


def _map_lookup(
    grid: LogOddsGrid,
    field: LikelihoodField,
    T_a_A: np.ndarray,
    center_xy: np.ndarray,
    half_size_m: float,
    params: PeerLocParams,
) -> _MapLookup:
    """The lookup of the window of my map within ``half_size_m`` of ``center_xy`` (m, frame a)."""
    g = field.geometry
    max_cells = int(round(field.max_distance_m / g.resolution))
    unmapped = (max_cells + 1) ** 2
    (r0, c0), (r1, c1) = (g.cell_of(np.asarray(center_xy) + sign * half_size_m) for sign in (-1.0, 1.0))
    r0, c0 = min(max(int(r0), 0), g.rows), min(max(int(c0), 0), g.cols)
    r1, c1 = max(min(int(r1) + 1, g.rows), r0), max(min(int(c1) + 1, g.cols), c0)
    logodds, distance = grid.logodds[r0:r1, c0:c1], field.distance[r0:r1, c0:c1]
    mapped = (logodds <= FREE_BELOW) | (logodds >= OCC_ABOVE) | (distance < field.max_distance_m)
    cells = distance * np.float32(1.0 / g.resolution)
    codes = np.full((r1 - r0 + 2, c1 - c0 + 2), unmapped, np.int16)
    codes[1:-1, 1:-1] = np.where(mapped, np.rint(cells * cells).astype(np.int16), np.int16(unmapped))
    loglik = _endpoint_loglik(np.sqrt(np.arange(unmapped + 1)) * g.resolution, params)
    loglik[unmapped] = math.log(params.unmapped_likelihood)
    window = GridGeometry(
        g.resolution,
        g.origin_x + (c0 - 1) * g.resolution,
        g.origin_y + (r0 - 1) * g.resolution,
        codes.shape[0],
        codes.shape[1],
    )
    observer_uv = np.array(
        [(T_a_A[0] - window.origin_x) / g.resolution, (T_a_A[1] - window.origin_y) / g.resolution]
    )
    return _MapLookup(
        geometry=window,
        codes=codes,
        loglik=loglik,
        truncated=max_cells**2,
        unmapped=unmapped,
        observer_uv=observer_uv,
        observer_radius_cells=params.observer_radius_m / g.resolution,
    )


def _placed(lookup: _MapLookup, points: np.ndarray, poses: np.ndarray):
    """Endpoints [n, 2] (robot frame, m) placed at poses [P, 3] (my map frame): window-cell
    coordinates u (columns), v (rows), float32 [P, n]."""
    g = lookup.geometry
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    pu = (poses[:, 0] - g.origin_x) / g.resolution
    pv = (poses[:, 1] - g.origin_y) / g.resolution
    homogeneous = np.vstack([np.ones(len(points)), points.T / g.resolution]).astype(np.float32)
    u = np.column_stack([pu, c, -s]).astype(np.float32) @ homogeneous
    v = np.column_stack([pv, s, c]).astype(np.float32) @ homogeneous
    return u, v


def _body_distance(lookup: _MapLookup, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Distance (cells) of endpoints at window coordinates to the surface of my body."""
    du, dv = u - lookup.observer_uv[0], v - lookup.observer_uv[1]
    return np.abs(np.sqrt(du * du + dv * dv) - lookup.observer_radius_cells)


def _codes_at(lookup: _MapLookup, u: np.ndarray, v: np.ndarray, maybe_on_me: np.ndarray) -> np.ndarray:
    """Codes [P, n] of the endpoints at window coordinates u, v [P, n]: my map's at their
    cells (beyond the window: the unmapped border), or, for the columns flagged in
    ``maybe_on_me`` [n], my body's when it is closer than my map's truncation distance."""
    g = lookup.geometry
    col = np.clip(u, 0.0, g.cols - 1).astype(np.intp)
    row = np.clip(v, 0.0, g.rows - 1).astype(np.intp)
    codes = lookup.codes.reshape(-1)[row * g.cols + col]
    if maybe_on_me.any():
        gap = _body_distance(lookup, u[:, maybe_on_me], v[:, maybe_on_me])
        body = np.rint(gap * gap)
        body = np.where(body < lookup.truncated, body, lookup.unmapped).astype(codes.dtype)
        codes[:, maybe_on_me] = np.minimum(codes[:, maybe_on_me], body)
    return codes


def _scan_loglik(
    lookup: _MapLookup, points: np.ndarray, maybe_on_me: np.ndarray, poses: np.ndarray, params: PeerLocParams
) -> np.ndarray:
    """Tempered log-likelihood [P] of the endpoints [n, 2] at each pose [P, 3]; those flagged
    in ``maybe_on_me`` [n] (their range could put them on my body) may hit my body."""
    u, v = _placed(lookup, points, poses)
    loglik = lookup.loglik[_codes_at(lookup, u, v, maybe_on_me)]
    return (params.effective_beams / len(points)) * loglik.sum(axis=1, dtype=np.float64)


def _agreement(
    lookup: _MapLookup, points: np.ndarray, pose: np.ndarray, params: PeerLocParams
) -> tuple[int, float]:
    """(endpoints [n, 2] in my mapped space or on my body, the fraction of those within
    ``inlier_distance_m`` of an obstacle or my body) at ``pose``."""
    if len(points) == 0:
        return 0, 0.0
    u, v = _placed(lookup, points, pose[None])
    codes = _codes_at(lookup, u, v, np.ones(len(points), bool))[0]
    mapped = codes != lookup.unmapped
    count = int(mapped.sum())
    inlier = codes[mapped] < (params.inlier_distance_m / lookup.geometry.resolution) ** 2
    return count, float(np.mean(inlier)) if count else 0.0


def _low_variance_indices(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0
    return np.searchsorted(cumulative, positions, side="right")


def _sighting_sigmas(range_m: float, params: PeerLocParams) -> tuple[float, float]:
    """The prior's stds of the sighting: range (m) and bearing (rad)."""
    sigma_range = max(params.prior_inflation * params.range_sigma_m, params.prior_min_sigma_xy_m)
    sigma_bearing = max(
        params.prior_inflation * params.bearing_sigma_rad, params.prior_min_sigma_xy_m / range_m
    )
    return sigma_range, sigma_bearing


def _heading_sigma(params: PeerLocParams) -> float:
    """Std (rad) of B's heading implied by two bearings (mine of B, B's of me)."""
    return params.prior_inflation * math.sqrt(2.0) * params.bearing_sigma_rad


def _implied_heading(T_a_A: np.ndarray, xy_B: np.ndarray, observer_bearing: float) -> np.ndarray:
    """B's heading(s) in my map given its position(s) [.., 2] and the bearing at which it sees me."""
    to_me = np.arctan2(T_a_A[1] - xy_B[..., 1], T_a_A[0] - xy_B[..., 0])
    return wrap(to_me - observer_bearing)


def _prior(sighting: _Checked, params: PeerLocParams, rng: np.random.Generator) -> np.ndarray:
    """Particles [n, 3] of B's pose at the sighting's scan: its position from my pose plus the
    range and bearing, its heading uniform (stratified) or, when B saw me, around the heading
    that bearing implies."""
    n = params.n_particles
    T_a_A = sighting.T_a_A
    sigma_range, sigma_bearing = _sighting_sigmas(sighting.range_m, params)
    r = np.maximum(sighting.range_m + sigma_range * rng.standard_normal(n), 0.0)
    phi = T_a_A[2] + sighting.bearing_rad + sigma_bearing * rng.standard_normal(n)
    xy = T_a_A[:2] + r[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    if sighting.observer_bearing_rad is None:
        theta = -math.pi + 2.0 * math.pi * (np.arange(n) + rng.random(n)) / n
    else:
        heading = _implied_heading(T_a_A, xy, sighting.observer_bearing_rad)
        theta = heading + _heading_sigma(params) * rng.standard_normal(n)
    return np.column_stack([xy, wrap(theta)])


def _normalized(log_w: np.ndarray) -> np.ndarray:
    weights = np.exp(log_w - log_w.max())
    return weights / weights.sum()


def _n_eff(log_w: np.ndarray) -> float:
    weights = _normalized(log_w)
    return float(1.0 / (weights @ weights))


def _tempering_step(log_w: np.ndarray, loglik: np.ndarray, remaining: float, target: float) -> float:
    """The largest exponent in (0, remaining] of the scan likelihood ``loglik`` [P] that keeps
    the effective sample size of ``log_w`` [P] at ``target`` or more (bisection, 8 halvings;
    at least the smallest bracket, so the filter always progresses)."""
    if _n_eff(log_w + remaining * loglik) >= target:
        return remaining
    low, high = 0.0, remaining
    for _ in range(8):
        middle = 0.5 * (low + high)
        if _n_eff(log_w + middle * loglik) >= target:
            low = middle
        else:
            high = middle
    return max(low, remaining / 256.0)


def _roughened(
    particles: np.ndarray, weighed: float, params: PeerLocParams, rng: np.random.Generator
) -> np.ndarray:
    """Resampled particles jittered by the roughening noise widened by 1 / sqrt(``weighed``),
    the likelihood exponent taken so far: wide while the filter is still hot, so the few
    survivors of the first scan spread out again, and the plain roughening once a scan has
    been fully weighed."""
    scale = 1.0 / math.sqrt(min(weighed, 1.0))
    sigma = scale * np.array([params.roughening_xy_m, params.roughening_xy_m, params.roughening_theta_rad])
    jittered = particles + sigma * rng.standard_normal(particles.shape)
    jittered[:, 2] = wrap(jittered[:, 2])
    return jittered


def _moved(
    particles: np.ndarray, step: np.ndarray, params: PeerLocParams, rng: np.random.Generator
) -> np.ndarray:
    """Particles moved by the increment ``step`` (in the robot frame) plus noise."""
    n = len(particles)
    travel, turn = math.hypot(step[0], step[1]), abs(float(step[2]))
    sigma_xy = params.motion_sigma_xy_per_m * travel + params.roughening_xy_m
    sigma_theta = (
        params.motion_sigma_theta_per_rad * turn
        + params.motion_sigma_theta_per_m * travel
        + params.roughening_theta_rad
    )
    noise = rng.standard_normal((n, 3)) * np.array([sigma_xy, sigma_xy, sigma_theta])
    return compose(particles, step + noise)


def _mode(particles: np.ndarray, weights: np.ndarray, params: PeerLocParams) -> np.ndarray:
    """Weighted mean of the particles near the heaviest one."""
    best = particles[int(np.argmax(weights))]
    dtheta = wrap(particles[:, 2] - best[2])
    near = (np.hypot(particles[:, 0] - best[0], particles[:, 1] - best[1]) <= params.mode_radius_m) & (
        np.abs(dtheta) <= params.mode_radius_rad
    )
    w = weights * near
    w = w / w.sum()
    return np.array([w @ particles[:, 0], w @ particles[:, 1], wrap(best[2] + w @ dtheta)])


def _covariance(particles: np.ndarray, weights: np.ndarray, center: np.ndarray) -> np.ndarray:
    residual = particles - center
    residual[:, 2] = wrap(residual[:, 2])
    return (residual * weights[:, None]).T @ residual


def _subsample(points: np.ndarray, count: int) -> np.ndarray:
    if len(points) <= count:
        return points
    return points[np.linspace(0, len(points) - 1, count).round().astype(np.int64)]


@dataclass(frozen=True, eq=False)
class Sighting:
    """My detector saw the peer B: my pose ``T_a_A`` (x m, y m, theta rad; my map frame)
    then, B's range (m) and bearing (rad, my robot frame), the bearing at which B's detector
    saw me then (rad, B's robot frame) or None, and ``index``: the scan of B's it belongs
    to (into B's scans, oldest first; -1 the last)."""

    T_a_A: tuple
    range_m: float
    bearing_rad: float
    observer_bearing_rad: float | None = None
    index: int = -1


@dataclass(frozen=True, eq=False)
class _Checked:
    """What ``localize_peer`` was given, checked: my pose ``T_a_A`` [3] at the sighting, its
    range (m) and bearing (rad, my robot frame), the bearing at which B saw me (rad, B's robot
    frame) or None, B's ``scans`` (oldest first), the ``index`` of the scan at the sighting
    (>= 0) and each scan's endpoints [k, 2] (``points``, B's robot frame)."""

    T_a_A: np.ndarray
    range_m: float
    bearing_rad: float
    observer_bearing_rad: float | None
    scans: tuple
    index: int
    points: tuple

    @property
    def xy(self) -> np.ndarray:
        """Where the sighting puts B (m, my map frame)."""
        heading = self.T_a_A[2] + self.bearing_rad
        return self.T_a_A[:2] + self.range_m * np.array([math.cos(heading), math.sin(heading)])


def localize_peer(
    grid: LogOddsGrid,
    field: LikelihoodField,
    sighting: Sighting,
    peer_scans: Sequence[PeerScan],
    params: PeerLocParams,
    rng: np.random.Generator,
) -> PeerFix:
    """Localize the peer B in my map (frame a) from my ``sighting`` of it and B's recent
    scans ``peer_scans`` (oldest first). ``grid`` and ``field`` (same geometry) are my map and
    its likelihood field. Returns B's pose at its last scan."""
    if field.geometry != grid.geometry:
        raise ValueError("localize_peer: field and grid have different geometries")
    sighting = _checked(sighting, peer_scans, params)
    particles = _prior(sighting, params, rng)
    lookup, body_margin = _lookup_around(grid, field, sighting, particles, params)
    particles, log_w = _filtered(sighting, particles, lookup, body_margin, params, rng)
    return _fix(sighting, particles, log_w, lookup, field, params)


def _checked(sighting: Sighting, peer_scans, params: PeerLocParams) -> _Checked:
    """The inputs of ``localize_peer``, checked; a one-line ValueError naming the first one
    that is bad."""
    range_m, bearing_rad, observer_bearing_rad = (
        sighting.range_m,
        sighting.bearing_rad,
        sighting.observer_bearing_rad,
    )
    index = sighting.index
    T_a_A = _check_pose("localize_peer: T_a_A", np.asarray(sighting.T_a_A, float))
    if not (math.isfinite(range_m) and range_m > 0.0):
        raise ValueError(f"localize_peer: the sighting's range_m must be finite and > 0, got {range_m}")
    if not math.isfinite(bearing_rad):
        raise ValueError(f"localize_peer: the sighting's bearing_rad must be finite, got {bearing_rad}")
    if observer_bearing_rad is not None and not math.isfinite(observer_bearing_rad):
        raise ValueError(f"localize_peer: observer_bearing_rad must be finite, got {observer_bearing_rad}")
    scans = tuple(peer_scans)
    if not scans or not all(isinstance(scan, PeerScan) for scan in scans):
        raise ValueError("localize_peer: peer_scans must be a non-empty sequence of PeerScan")
    if not -len(scans) <= index < len(scans):
        raise ValueError(f"localize_peer: the sighting's index {index} is outside {len(scans)} scans")
    points = tuple(scan_points(s.ranges, s.angles, s.range_max, params.min_range_m) for s in scans)
    return _Checked(
        T_a_A=T_a_A,
        range_m=range_m,
        bearing_rad=bearing_rad,
        observer_bearing_rad=observer_bearing_rad,
        scans=scans,
        index=index % len(scans),
        points=points,
    )


def _lookup_around(
    grid: LogOddsGrid,
    field: LikelihoodField,
    sighting: _Checked,
    particles: np.ndarray,
    params: PeerLocParams,
) -> tuple[_MapLookup, float]:
    """The lookup of my map where B's endpoints can fall, and ``body_margin`` (m): B stays
    within its travel, the prior's spread and some jitter of the sighting, so its endpoints
    lie within its range of that, and only those at about the sighting's range from B can be
    on my body."""
    scans, sighting_xy = sighting.scans, sighting.xy
    at_sighting = scans[sighting.index].T_o_B
    travel = max(math.hypot(*between(at_sighting, s.T_o_B)[:2]) for s in scans)
    spread = float(np.max(np.hypot(*(particles[:, :2] - sighting_xy).T)))
    body_margin = travel + spread + 2.0 * params.motion_sigma_xy_per_m * travel + _JITTER_REACH_M
    half_size_m = max(s.range_max for s in scans) + body_margin + _JITTER_REACH_M
    return _map_lookup(grid, field, sighting.T_a_A, sighting_xy, half_size_m, params), body_margin


def _filtered(
    sighting: _Checked,
    particles: np.ndarray,
    lookup: _MapLookup,
    body_margin: float,
    params: PeerLocParams,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """The prior carried back to B's first scan along B's own motion, then moved and weighed
    scan by scan: (particles at the last scan, their log weights)."""
    scans = sighting.scans
    particles = compose(particles, between(scans[sighting.index].T_o_B, scans[0].T_o_B))
    log_w = np.zeros(len(particles))
    weighed = 0.0  # sum of the likelihood exponents so far
    for k, scan in enumerate(scans):
        if k > 0:
            particles = _moved(particles, between(scans[k - 1].T_o_B, scan.T_o_B), params, rng)
        if len(sighting.points[k]) == 0:
            continue
        subsample = _subsample(sighting.points[k], params.beams_per_scan)
        maybe_on_me = (
            np.abs(np.hypot(subsample[:, 0], subsample[:, 1]) - sighting.range_m)
            <= params.observer_radius_m + body_margin
        )
        particles, log_w, weighed = _weighed(
            particles, log_w, weighed, lookup, subsample, maybe_on_me, params, rng
        )
    return particles, log_w


def _weighed(
    particles: np.ndarray,
    log_w: np.ndarray,
    weighed: float,
    lookup: _MapLookup,
    subsample: np.ndarray,
    maybe_on_me: np.ndarray,
    params: PeerLocParams,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, float]:
    """One scan's endpoints ``subsample`` weighed in tempered stages, resampling (low
    variance, then roughened) whenever n_eff falls below the target: (particles, log
    weights, the likelihood exponent taken so far)."""
    target = params.resample_below_fraction * params.n_particles
    remaining = 1.0  # of this scan's likelihood exponent
    for stage in range(params.max_tempering_stages):
        if _n_eff(log_w) < target:
            particles = particles[_low_variance_indices(_normalized(log_w), rng)]
            log_w = np.zeros(len(particles))
            if weighed > 0.0:
                particles = _roughened(particles, weighed, params, rng)
        loglik = _scan_loglik(lookup, subsample, maybe_on_me, particles, params)
        last = stage == params.max_tempering_stages - 1
        step = remaining if last else _tempering_step(log_w, loglik, remaining, target)
        log_w = log_w + step * loglik
        remaining -= step
        weighed += step
        if remaining <= 0.0:
            break
    return particles, log_w, weighed


def _fix(
    sighting: _Checked,
    particles: np.ndarray,
    log_w: np.ndarray,
    lookup: _MapLookup,
    field: LikelihoodField,
    params: PeerLocParams,
) -> PeerFix:
    """The estimate at B's last scan (the dominant mode, refined by scan matching), its
    covariance, and the checks that make it usable."""
    weights = _normalized(log_w)
    estimate = _mode(particles, weights, params)
    cov = _covariance(particles, weights, estimate)
    last_points = sighting.points[-1]
    pose, mapped_count, quality = _refined(lookup, field, last_points, estimate, cov, params)
    sighted = compose(pose, between(sighting.scans[-1].T_o_B, sighting.scans[sighting.index].T_o_B))
    gate = _gate_sigmas(sighting, sighted, params)
    std_xy, std_theta = _stds(cov)
    failures = []
    if not (std_xy < params.converged_xy_std_m and std_theta < params.converged_theta_std_rad):
        failures.append(
            f"not converged: position std {std_xy:.3f} m (limit {params.converged_xy_std_m} m), "
            f"heading std {math.degrees(std_theta):.1f} deg "
            f"(limit {math.degrees(params.converged_theta_std_rad):.1f} deg)"
        )
    converged = not failures
    if mapped_count < max(params.min_mapped_points, params.min_mapped_fraction * len(last_points)):
        failures.append(
            f"only {mapped_count} of {len(last_points)} endpoints of the last scan fall in my mapped space"
        )
    if quality < params.min_quality:
        failures.append(f"scan disagrees with my map: quality {quality:.2f} < {params.min_quality}")
    if gate > params.gate_sigmas:
        failures.append(f"outside the sighting gate: {gate:.1f} sigmas > {params.gate_sigmas}")
    for array in (pose, cov):
        array.setflags(write=False)
    return PeerFix(
        T_a_B=pose,
        cov=cov,
        converged=converged,
        consistent=len(failures) == (0 if converged else 1),
        quality=quality,
        n_eff=_n_eff(log_w),
        reason="; ".join(failures) or "ok",
    )


def _stds(cov: np.ndarray) -> tuple[float, float]:
    """Position std along the widest axis (m) and heading std (rad) of a covariance."""
    return (
        math.sqrt(max(float(np.linalg.eigvalsh(cov[:2, :2]).max()), 0.0)),
        math.sqrt(max(float(cov[2, 2]), 0.0)),
    )


def _refined(
    lookup: _MapLookup,
    field: LikelihoodField,
    points: np.ndarray,
    estimate: np.ndarray,
    cov: np.ndarray,
    params: PeerLocParams,
) -> tuple[np.ndarray, int, float]:
    """The estimate refined by scan matching the last scan's endpoints [n, 2] (those not on
    my body) when that agrees better with my map; with its mapped count and quality."""
    count, quality = _agreement(lookup, points, estimate, params)
    u, v = _placed(lookup, points, estimate[None])
    off_body = _body_distance(lookup, u, v)[0] * lookup.geometry.resolution >= params.inlier_distance_m
    if off_body.sum() < 3:
        return estimate, count, quality
    std_xy, std_theta = _stds(cov)
    sigma = (max(std_xy, params.min_prior_sigma_xy_m), max(std_theta, params.min_prior_sigma_theta_rad))
    refined = refine_pose(field, points[off_body], estimate, estimate, sigma, params.matching)
    refined_count, refined_quality = _agreement(lookup, points, refined, params)
    if refined_quality >= quality:
        return refined, refined_count, refined_quality
    return estimate, count, quality


def _gate_sigmas(sighting: _Checked, T_a_B: np.ndarray, params: PeerLocParams) -> float:
    """How many prior stds the pose ``T_a_B`` lies from the sighting: the largest of its
    range, bearing and (if B saw me) heading errors, each over its std."""
    T_a_A = sighting.T_a_A
    sigma_range, sigma_bearing = _sighting_sigmas(sighting.range_m, params)
    delta = T_a_B[:2] - T_a_A[:2]
    errors = [
        abs(math.hypot(delta[0], delta[1]) - sighting.range_m) / sigma_range,
        abs(float(wrap(math.atan2(delta[1], delta[0]) - T_a_A[2] - sighting.bearing_rad))) / sigma_bearing,
    ]
    if sighting.observer_bearing_rad is not None:
        implied = _implied_heading(T_a_A, T_a_B[:2], sighting.observer_bearing_rad)
        errors.append(abs(float(wrap(T_a_B[2] - implied))) / _heading_sigma(params))
    return max(errors)


def meeting_prior(fix: PeerFix, T_b_B, params: PeerLocParams) -> MeetingPrior:
    """The map-transform guess of a usable ``fix`` given B's pose ``T_b_B`` in its own map at
    its last scan, for the merge search: T_a_b = T_a_B * inverse(T_b_B); ``sigma_xy_m`` the
    std of B's localized position (the meeting point ``meeting_xy_a`` = B's position in my
    map; the translation of T_a_b itself also swings with the heading error, by |T_b_B xy|
    per rad), ``sigma_theta_rad`` of its heading; both floored by ``min_prior_sigma_xy_m`` /
    ``min_prior_sigma_theta_rad``."""
    if not fix.usable:
        raise ValueError(f"meeting_prior: the fix is not usable ({fix.reason})")
    T_b_B = _check_pose("meeting_prior: T_b_B", np.asarray(T_b_B, float))
    std_xy, std_theta = _stds(fix.cov)
    T_a_b = compose(fix.T_a_B, inverse(T_b_B))
    meeting = np.array(fix.T_a_B[:2], float)
    for array in (T_a_b, meeting):
        array.setflags(write=False)
    return MeetingPrior(
        T_a_b,
        max(std_xy, params.min_prior_sigma_xy_m),
        max(std_theta, params.min_prior_sigma_theta_rad),
        meeting,
    )
