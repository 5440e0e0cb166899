"""The relation-based SLAM error of Kuemmerle et al. 2009, as Cartographer computes it.

Kuemmerle, Steder, Dornhege, Ruhnke, Grisetti, Stachniss, Kleiner, "On measuring the accuracy
of SLAM algorithms", Autonomous Robots 27(4), 2009. A relation is (t1, t2, expected T_1_2):
the true motion from the pose at t1 to the pose at t2, in the frame of the first. As in
Cartographer's ``ground_truth/compute_relations_metrics_main.cc``, each relation's error is

    E = (pose(t1)^-1 * pose(t2)) * expected^-1

with translational error |E.translation| (m) and rotational error |E.angle| (deg); we report
the mean and standard deviation (sample, n - 1) of the absolute errors and of their squares,
and the number of relations used. The metric compares relative motions only, so it needs
no alignment of the estimate's frame to the reference's.

Pose lookup (``lookup_poses``): an estimated pose within ``time_tolerance_s`` of the
relation's timestamp is used as it is; otherwise the pose is interpolated between the two
estimated poses around that time (position linearly, heading along the shorter arc), as
Cartographer's ``TransformInterpolationBuffer`` does, but only when those two are at most
``max_interpolation_gap_s`` apart. A relation with a timestamp outside the estimate, or in a
larger gap, is counted in ``missing``, never silently dropped.

Relations built from a reference trajectory (``relations_from_reference``), two kinds:

- neighbour: every pair of consecutive reference poses. The corrected logs keep one scan per
  GMapping update (consecutive poses are a median 1.05 m / 0.35 rad apart in
  csail-corrected, 0.67 m / 0.38 rad in intel, 1.03 m / 0.02 rad in fr-campus), so these
  measure local accuracy at the spacing the reference itself chose, with no assumed rate.
- loop: from every ``loop_anchor_stride``-th reference pose, to the later pose nearest to
  it in position among those within ``loop_radius_m`` and at least ``loop_min_travel_m`` of
  travel further along the reference. These are the revisits where a SLAM without loop
  closure shows its accumulated drift, so the metric sees global consistency too; one
  partner per anchor, and anchors spaced out, keep them from outnumbering the local ones.
  Pairs between distant unrelated places are left out: Kuemmerle et al. argue against
  measures in which one early error dominates everything after it.

Relations files (``read_relations``): Kuemmerle's text format, ``t1 t2 x y z roll pitch yaw``
per line (m, rad), ``#`` comments and blank lines allowed; only planar relations (z, roll,
pitch zero) are accepted.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from protocol.params import Params, at_least, non_negative, positive, require
from protocol.se2 import between, compose, inverse, wrap

KIND_NEIGHBOUR, KIND_LOOP, KIND_FILE = 0, 1, 2
KIND_NAMES = ("neighbour", "loop", "file")
PLANAR_TOLERANCE = 1e-6  # m and rad: a relations-file z, roll or pitch beyond this is not planar


class RelationsError(ValueError):
    """A relations file that cannot be read; the message is one line."""


@dataclass(frozen=True)
class Relations:
    """Relations: ``t1_s``, ``t2_s`` float64 [m] s; ``T_1_2`` float64 [m, 3] the expected
    motion (x m, y m, theta rad) from the pose at t1 to the pose at t2, in the first's frame;
    ``kind`` int8 [m] (KIND_NEIGHBOUR, KIND_LOOP, KIND_FILE); ``source`` where they came from."""

    t1_s: np.ndarray
    t2_s: np.ndarray
    T_1_2: np.ndarray
    kind: np.ndarray
    source: str

    def __post_init__(self):
        m = len(self.t1_s)
        require(
            self.t2_s.shape == (m,) and self.T_1_2.shape == (m, 3) and self.kind.shape == (m,),
            f"{self.source}: relation arrays disagree in shape",
        )

    def __len__(self) -> int:
        return len(self.t1_s)

    def of_kind(self, kind: int) -> Relations:
        keep = self.kind == kind
        return Relations(
            self.t1_s[keep],
            self.t2_s[keep],
            self.T_1_2[keep],
            self.kind[keep],
            f"{self.source} ({KIND_NAMES[kind]})",
        )


@dataclass(frozen=True)
class RelationParams(Params):
    loop_radius_m: float = positive(2.0)  # a later pose this close to an anchor's position can pair with it
    loop_min_travel_m: float = non_negative(10.0)  # travel along the reference between anchor and partner
    loop_anchor_stride: int = at_least(5, 1)  # every this-many-th reference pose is a loop anchor


@dataclass(frozen=True)
class LookupParams(Params):
    # an estimated pose this close in time is used as is (TUM files print 6 decimals)
    time_tolerance_s: float = non_negative(1e-3)
    # interpolate only between estimated poses at most this far apart
    max_interpolation_gap_s: float = non_negative(2.0)


@dataclass(frozen=True)
class RelationErrors:
    """Relation-based error: ``count`` relations used, ``missing`` not covered by the
    estimate; mean and sample standard deviation of the translational error (m), the
    rotational error (deg), and of their squares (m^2, deg^2)."""

    count: int
    missing: int
    trans_error_mean_m: float
    trans_error_std_m: float
    rot_error_mean_deg: float
    rot_error_std_deg: float
    trans_error_sq_mean_m2: float
    trans_error_sq_std_m2: float
    rot_error_sq_mean_deg2: float
    rot_error_sq_std_deg2: float

    def as_dict(self) -> dict:
        return asdict(self)


def _checked_trajectory(t_s, poses, what: str) -> tuple[np.ndarray, np.ndarray]:
    t_s = np.asarray(t_s, np.float64)
    poses = np.asarray(poses, np.float64)
    if t_s.ndim != 1 or poses.shape != (len(t_s), 3):
        raise ValueError(f"{what}: need times [n] and poses [n, 3], got {t_s.shape} and {poses.shape}")
    if not (np.all(np.isfinite(t_s)) and np.all(np.isfinite(poses))):
        raise ValueError(f"{what}: times and poses must be finite")
    if np.any(np.diff(t_s) <= 0.0):
        raise ValueError(f"{what}: times must be strictly increasing")
    return t_s, poses


def relations_from_reference(
    t_s, poses, params: RelationParams = RelationParams(), source: str = "reference"
) -> Relations:
    """Neighbour and loop relations from a reference trajectory (times [n] s strictly
    increasing, poses [n, 3] T_world_robot); see the module docstring for the choice."""
    t_s, poses = _checked_trajectory(t_s, poses, source)
    n = len(t_s)
    pairs = [(i, i + 1, KIND_NEIGHBOUR) for i in range(n - 1)]
    xy = poses[:, :2]
    travel = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    for i in range(0, n, params.loop_anchor_stride):
        distance = np.hypot(*(xy - xy[i]).T)
        candidate = (travel - travel[i] >= params.loop_min_travel_m) & (distance <= params.loop_radius_m)
        candidate[: i + 1] = False
        if candidate.any():
            pairs.append((i, int(np.argmin(np.where(candidate, distance, np.inf))), KIND_LOOP))
    table = np.array(pairs, np.int64).reshape(-1, 3)
    first, second = table[:, 0], table[:, 1]
    return Relations(
        t_s[first],
        t_s[second],
        between(poses[first], poses[second]).reshape(-1, 3),
        table[:, 2].astype(np.int8),
        source,
    )


def read_relations(path: str | Path) -> Relations:
    """Read a Kuemmerle relations file (``t1 t2 x y z roll pitch yaw`` per line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except OSError as exc:
        raise RelationsError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise RelationsError(f"{path}: not an ASCII text file") from None
    return parse_relations(text.splitlines(), source=str(path))


def parse_relations(lines: Iterable[str], *, source: str) -> Relations:
    """Parse relations-file lines; a bad line raises ``RelationsError("<source>:<line>: ...")``."""
    rows = []
    for number, line in enumerate(lines, 1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if len(words) != 8:
            raise RelationsError(
                f"{source}:{number}: expected 8 fields (t1 t2 x y z roll pitch yaw), got {len(words)}"
            )
        try:
            values = [float(w) for w in words]
        except ValueError:
            raise RelationsError(f"{source}:{number}: non-numeric field: {line.strip()!r}") from None
        if not all(map(math.isfinite, values)):
            raise RelationsError(f"{source}:{number}: not finite: {line.strip()!r}")
        t1, t2, x, y, z, roll, pitch, yaw = values
        if max(abs(z), abs(roll), abs(pitch)) > PLANAR_TOLERANCE:
            raise RelationsError(
                f"{source}:{number}: relation is not planar (z {z}, roll {roll}, pitch {pitch})"
            )
        rows.append((t1, t2, x, y, yaw))
    table = np.array(rows, np.float64).reshape(-1, 5)
    return Relations(
        table[:, 0].copy(),
        table[:, 1].copy(),
        np.column_stack([table[:, 2:4], wrap(table[:, 4])]),
        np.full(len(table), KIND_FILE, np.int8),
        source,
    )


def lookup_poses(t_query, t_s, poses, params: LookupParams = LookupParams()) -> tuple[np.ndarray, np.ndarray]:
    """Estimated poses at ``t_query`` [q] s from a trajectory (``t_s`` [n] strictly
    increasing, ``poses`` [n, 3]): returns (poses [q, 3], covered bool [q]); uncovered rows
    hold zeros. Exact within the time tolerance, else interpolated across short gaps."""
    t_s, poses = _checked_trajectory(t_s, poses, "estimated trajectory")
    t_query = np.asarray(t_query, np.float64)
    out = np.zeros((len(t_query), 3))
    if len(t_s) == 0:
        return out, np.zeros(len(t_query), bool)
    upper = np.clip(np.searchsorted(t_s, t_query), 1, max(len(t_s) - 1, 1))
    lower = upper - 1
    upper = np.minimum(upper, len(t_s) - 1)
    nearest = np.where(np.abs(t_query - t_s[lower]) <= np.abs(t_s[upper] - t_query), lower, upper)
    exact = np.abs(t_query - t_s[nearest]) <= params.time_tolerance_s
    gap = t_s[upper] - t_s[lower]
    between_two = (t_query > t_s[lower]) & (t_query < t_s[upper]) & (gap <= params.max_interpolation_gap_s)
    interpolate = between_two & ~exact
    out[exact] = poses[nearest[exact]]
    lo, hi = lower[interpolate], upper[interpolate]
    alpha = ((t_query[interpolate] - t_s[lo]) / gap[interpolate])[:, None]
    out[interpolate, :2] = (1.0 - alpha) * poses[lo, :2] + alpha * poses[hi, :2]
    out[interpolate, 2] = wrap(poses[lo, 2] + alpha[:, 0] * wrap(poses[hi, 2] - poses[lo, 2]))
    return out, exact | interpolate


def relation_residuals(
    relations: Relations, t_s, poses, params: LookupParams = LookupParams()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per relation covered by an estimated trajectory (``t_s`` [n] s, ``poses`` [n, 3] in
    any fixed frame): its translational error (m) and rotational error (deg), and which
    relations were covered (bool [m])."""
    pose1, covered1 = lookup_poses(relations.t1_s, t_s, poses, params)
    pose2, covered2 = lookup_poses(relations.t2_s, t_s, poses, params)
    covered = covered1 & covered2
    error = compose(between(pose1[covered], pose2[covered]), inverse(relations.T_1_2[covered])).reshape(-1, 3)
    return np.hypot(error[:, 0], error[:, 1]), np.degrees(np.abs(wrap(error[:, 2]))), covered


def relation_errors(
    relations: Relations, t_s, poses, params: LookupParams = LookupParams()
) -> RelationErrors:
    """The relation-based error of an estimated trajectory (``t_s`` [n] s, ``poses`` [n, 3]
    in any fixed frame) against ``relations``. Needs at least two covered relations."""
    trans, rot_deg, covered = relation_residuals(relations, t_s, poses, params)
    count = int(covered.sum())
    if count < 2:
        raise ValueError(
            f"{relations.source}: need at least 2 relations covered by the estimated trajectory, "
            f"got {count} of {len(relations)}"
        )
    return RelationErrors(
        count=count,
        missing=len(relations) - count,
        trans_error_mean_m=float(trans.mean()),
        trans_error_std_m=float(trans.std(ddof=1)),
        rot_error_mean_deg=float(rot_deg.mean()),
        rot_error_std_deg=float(rot_deg.std(ddof=1)),
        trans_error_sq_mean_m2=float((trans**2).mean()),
        trans_error_sq_std_m2=float((trans**2).std(ddof=1)),
        rot_error_sq_mean_deg2=float((rot_deg**2).mean()),
        rot_error_sq_std_deg2=float((rot_deg**2).std(ddof=1)),
    )
