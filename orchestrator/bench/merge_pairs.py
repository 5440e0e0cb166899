"""`clusterslam bench merge-pairs`: merge accuracy on real map pairs with annotated key points
(the Halmstad Robot Maps layout: ``maps/<ENV>/pseudo_occupancy/<MAP>.png``,
``annotations/keypoints_<MAP>.npy``, ``annotations/association_<A>_<B>.npy``).

For every pair of sensor maps of one environment with an association file, the true T_a_b
is the least-squares rigid fit (2-D Kabsch) of b's key points onto a's, after dropping
gross outliers one at a time (a residual above ``outlier_factor`` x the median and above
``outlier_floor_px``: one E5_08 key point is associated twice, 1300 px apart). Each
strategy then proposes T_a_b from the two maps alone (no prior) and is scored against it.

Error of a proposal: the distance (px) between where the proposal and the truth put the
centroid of b's key points (the point the fit pins best, so the rotation's lever arm does
not inflate it), and the heading difference (deg). Right: within ``tolerance_px`` and
``tolerance_deg`` (the issue's 10 px and 2 degrees); near: within ``near_px`` and
``near_deg`` (the same alignment up to the maps' own bending: the annotations' triangle
closure is 7 px median, 16 px at the 90th percentile); wrong otherwise. Success: accepted
and right. ``wrong_accepted``: accepted and not right (the issue's count);
``gross_wrong_accepted``: accepted and not even near.

Wall agreement (``wall_agreement``), a check on the key-point fit itself: of b's wall pixels
that a transform puts on a's mapped ground, the fraction within ``wall_agreement_px`` of a
wall of a. It is reported for the fit and for every proposal, and the summary counts the
accepted near misses whose walls agree better than the fit's (on E5 the key points fit a
rigid transform only to 7-27 px, as its maps bend, so a proposal that lines up the walls can
sit more than 10 px from the fit).

Pixels. The PNGs are flipped upside down on loading (the key points' origin is the
lower-left corner), so pixel (col, row) is grid cell (row, col) and a key point (x, y) in
pixels is the metric point ((x + 1/2) r, (y + 1/2) r) of a grid with origin (0, 0) and cell
``resolution_m`` = r. The maps carry no scale; r = 0.025 m makes their doors about 0.9 m
and E5's corridors about 2 m wide (35 and 80 px), so the strategies' metric parameters
(tuned on 5 cm robot maps) meet the sizes they were made for. The tolerances stay in px.
"""

from __future__ import annotations

import math
import pickle
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
from PIL import Image
from scipy.ndimage import distance_transform_edt

from agent.core.align import STRATEGIES
from agent.core.align.global_search import PSEUDO_OCCUPANCY_VERDICT, GlobalSearchParams
from orchestrator import plots
from orchestrator.bench import merge_replays
from orchestrator.bench.command import Bench
from orchestrator.bench.datasets import LOGS
from orchestrator.bench.pages import merge_pairs_page
from orchestrator.bench.params import BenchParams, MergePairsParams
from orchestrator.outputs import write_json
from orchestrator.params import FleetParams, ReportParams, write_bench_params
from protocol.flags import Flag
from protocol.grid import GridGeometry
from protocol.se2 import transform_points, wrap

OCCUPIED_BELOW = 64  # a pixel darker than this is occupied
FREE_ABOVE = 191  # ... brighter than this is free; in between (the maps' 127) unknown
NO_PRIOR = {"clustered": "needs a MeetingPrior (the peer sighted and localized); there is no prior here"}
# Params per strategy (the others run with their defaults): ``global`` judges these maps with
# its pseudo-occupancy verdict (see ``global_search``: their walls carry clutter).
BENCH_PARAMS = {"global": GlobalSearchParams(verdict=PSEUDO_OCCUPANCY_VERDICT)}


@dataclass(frozen=True)
class TruthFit:
    """The true T_a_b (x m, y m, theta rad) fitted to a pair's key points, the centroid of
    b's inlier key points (m, frame b), how many pairs were used and dropped, and the
    inliers' mean and largest residual (m)."""

    T_a_b: np.ndarray
    centroid_b: np.ndarray
    inliers: int
    dropped: int
    mean_residual_m: float
    max_residual_m: float


def rigid_fit(points_b: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """Least-squares rigid T_a_b (x, y, theta) with points_a ~ R points_b + t (2-D Kabsch /
    Umeyama without scale); points [n, 2] in any one unit, n >= 2 and not all coincident."""
    points_b, points_a = np.asarray(points_b, float), np.asarray(points_a, float)
    if points_b.shape != points_a.shape or points_b.ndim != 2 or points_b.shape[1] != 2 or len(points_b) < 2:
        raise ValueError(
            f"rigid_fit: need two [n, 2] arrays with n >= 2, got {points_b.shape} and {points_a.shape}"
        )
    mean_b, mean_a = points_b.mean(axis=0), points_a.mean(axis=0)
    cross = (points_b - mean_b).T @ (points_a - mean_a)  # sum of b a^T
    sin = cross[0, 1] - cross[1, 0]
    cos = cross[0, 0] + cross[1, 1]
    if math.hypot(sin, cos) == 0.0:
        raise ValueError("rigid_fit: the points do not fix a rotation (all coincident)")
    theta = math.atan2(sin, cos)
    c, s = math.cos(theta), math.sin(theta)
    t = mean_a - np.array([c * mean_b[0] - s * mean_b[1], s * mean_b[0] + c * mean_b[1]])
    return np.array([t[0], t[1], theta])


def robust_rigid_fit(points_b: np.ndarray, points_a: np.ndarray, params: MergePairsParams) -> TruthFit:
    """``rigid_fit`` after dropping, one at a time, the worst pair while its residual
    exceeds both ``outlier_factor`` x the inliers' median and ``outlier_floor_px``, keeping
    at least 3 pairs. Points in m."""
    points_b, points_a = np.asarray(points_b, float), np.asarray(points_a, float)
    floor_m = params.outlier_floor_px * params.resolution_m
    inlier = np.ones(len(points_b), bool)
    while True:
        T = rigid_fit(points_b[inlier], points_a[inlier])
        residual = np.linalg.norm(transform_points(T, points_b) - points_a, axis=1)
        worst = int(np.argmax(np.where(inlier, residual, -1.0)))
        limit = max(params.outlier_factor * float(np.median(residual[inlier])), floor_m)
        if inlier.sum() <= 3 or residual[worst] <= limit:
            break
        inlier[worst] = False
    return TruthFit(
        T,
        points_b[inlier].mean(axis=0),
        int(inlier.sum()),
        int((~inlier).sum()),
        float(residual[inlier].mean()),
        float(residual[inlier].max()),
    )


def transform_error(T_est, T_true, pivot_b) -> tuple[float, float]:
    """(distance m between where T_est and T_true put ``pivot_b`` (m, frame b), |heading
    difference| rad)."""
    pivot = np.asarray(pivot_b, float).reshape(1, 2)
    d = (
        transform_points(np.asarray(T_est, float), pivot)[0]
        - transform_points(np.asarray(T_true, float), pivot)[0]
    )
    return float(math.hypot(d[0], d[1])), abs(float(wrap(float(T_est[2]) - float(T_true[2]))))


def wall_distance_px(occupancy: np.ndarray) -> np.ndarray:
    """Per cell of an int8 occupancy grid, the distance (px) to the nearest wall (100) cell."""
    return distance_transform_edt(occupancy != 100)


def wall_agreement(
    occupancy_a: np.ndarray,
    wall_distance_a: np.ndarray,
    occupancy_b: np.ndarray,
    T_a_b,
    resolution_m: float,
    tolerance_px: float,
) -> float:
    """Of b's wall cells that ``T_a_b`` (m, rad; both grids with origin 0, 0 and cells of
    ``resolution_m``) puts on a's known cells, the fraction within ``tolerance_px`` of a wall
    of a (``wall_distance_a`` from ``wall_distance_px``); nan when none lands there."""
    rows, cols = np.nonzero(occupancy_b == 100)
    centres_b = np.column_stack([(cols + 0.5) * resolution_m, (rows + 0.5) * resolution_m])
    cells = np.floor(transform_points(np.asarray(T_a_b, float), centres_b) / resolution_m).astype(np.int64)
    height, width = occupancy_a.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < width) & (cells[:, 1] >= 0) & (cells[:, 1] < height)
    c, r = cells[inside, 0], cells[inside, 1]
    known = occupancy_a[r, c] >= 0
    if not np.any(known):
        return math.nan
    return float(np.mean(wall_distance_a[r[known], c[known]] <= tolerance_px))


def occupancy_from_png(path: Path, resolution_m: float) -> tuple[np.ndarray, GridGeometry]:
    """ROS int8 occupancy (100 black, 0 white, -1 gray) and its geometry (origin 0, 0) of a
    grayscale map image, flipped so that row 0 is the image's bottom row."""
    try:
        with Image.open(path) as image:
            gray = np.asarray(image.convert("L"))
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not a readable map image ({error})") from None
    gray = np.flipud(gray)
    occupancy = np.full(gray.shape, -1, np.int8)
    occupancy[gray < OCCUPIED_BELOW] = 100
    occupancy[gray > FREE_ABOVE] = 0
    return occupancy, GridGeometry(resolution_m, 0.0, 0.0, *gray.shape)


def load_keypoints(path: Path) -> np.ndarray:
    """Key points float64 [n, 2] (x, y pixels, origin lower-left) of one map."""
    points = np.asarray(_load_npy(path), float)
    if points.ndim != 2 or points.shape[1] != 2 or not np.all(np.isfinite(points)):
        raise ValueError(f"{path}: key points must be a finite [n, 2] array, got shape {points.shape}")
    return points


def load_association(path: Path, count_a: int, count_b: int) -> tuple[np.ndarray, int]:
    """(index pairs int64 [m, 2] (row i of a's key points <-> row j of b's), checked against
    the key-point counts; the rows dropped because a key point has no partner (``None`` in
    the source's object arrays))."""
    pairs = _load_npy(path)
    dropped = 0
    if pairs.dtype == object and pairs.ndim == 2:
        unpaired = np.array([any(v is None for v in row) for row in pairs], bool)
        pairs, dropped = pairs[~unpaired], int(unpaired.sum())
    try:
        pairs = np.asarray(pairs.tolist() if pairs.dtype == object else pairs, dtype=np.int64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: associations must be integer index pairs") from None
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"{path}: associations must be an [m, 2] array, got shape {pairs.shape}")
    if pairs.size and (pairs.min() < 0 or pairs[:, 0].max() >= count_a or pairs[:, 1].max() >= count_b):
        raise ValueError(f"{path}: an index is outside the key points ({count_a} and {count_b} of them)")
    return pairs, dropped


# What numpy's own pickles of integer arrays and scalars name, and nothing else: the array
# and scalar rebuilders (under numpy 1's ``numpy.core`` and numpy 2's ``numpy._core``), the
# array and dtype types.
_REBUILD_ARRAY, _REBUILD_SCALAR = np.zeros(1).__reduce__()[0], np.int64(0).__reduce__()[0]
NUMPY_PICKLE_NAMES = {
    **{(m, "_reconstruct"): _REBUILD_ARRAY for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "scalar"): _REBUILD_SCALAR for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and scalars only: any other global is refused."""

    def find_class(self, module: str, name: str):
        if (module, name) not in NUMPY_PICKLE_NAMES:
            raise pickle.UnpicklingError(f"refused to unpickle {module}.{name}: only numpy arrays are read")
        return NUMPY_PICKLE_NAMES[module, name]


def _load_npy(path: Path) -> np.ndarray:
    """A .npy array; an object array (62 association files of the source, pickled by Python
    2) is unpickled admitting numpy arrays and scalars only (``_NumpyOnlyUnpickler``)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f".npy format version {version} is not read")
            if not dtype.hasobject:
                f.seek(0)
                return np.load(f)
            array = _NumpyOnlyUnpickler(f, encoding="latin1").load()
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error})") from None
    except (ValueError, EOFError, pickle.UnpicklingError, TypeError, AttributeError) as error:
        raise ValueError(f"{path}: not a readable .npy array ({' '.join(str(error).split())})") from None
    if not isinstance(array, np.ndarray) or array.shape != shape:
        raise ValueError(f"{path}: the pickled array does not match its header's shape {shape}")
    return array


@dataclass(frozen=True)
class MapPair:
    """Two sensor maps of one environment and their associated key points (m, each in its
    own map's frame: ``keypoints_b[i]`` is the same place as ``keypoints_a[i]``)."""

    name_a: str
    name_b: str
    path_a: Path
    path_b: Path
    keypoints_a: np.ndarray
    keypoints_b: np.ndarray
    unpaired_dropped: int = 0  # association rows dropped: a key point without a partner (None)


def find_pairs(data_dir: Path, resolution_m: float) -> list[MapPair]:
    """Every pair (a, b), a before b by name, of sensor maps of one environment with an
    association file (``a_b``, or else ``b_a`` read the other way round)."""
    maps = sorted(data_dir.glob("maps/*/pseudo_occupancy/*.png"))
    if not maps:
        raise ValueError(f"{data_dir}: no sensor maps (maps/<ENV>/pseudo_occupancy/*.png)")
    notes = data_dir / "annotations"
    by_env: dict[str, list[Path]] = {}
    for path in maps:
        by_env.setdefault(path.parents[1].name, []).append(path)
    pairs = []
    for _, paths in sorted(by_env.items()):
        for i, path_a in enumerate(paths):
            for path_b in paths[i + 1 :]:
                a, b = path_a.stem, path_b.stem
                forward, backward = notes / f"association_{a}_{b}.npy", notes / f"association_{b}_{a}.npy"
                if not (forward.exists() or backward.exists()):
                    continue
                kp_a, kp_b = (
                    load_keypoints(notes / f"keypoints_{a}.npy"),
                    load_keypoints(notes / f"keypoints_{b}.npy"),
                )
                if forward.exists():
                    index, unpaired = load_association(forward, len(kp_a), len(kp_b))
                else:
                    index, unpaired = load_association(backward, len(kp_b), len(kp_a))
                    index = index[:, ::-1]
                pairs.append(
                    MapPair(
                        a,
                        b,
                        path_a,
                        path_b,
                        (kp_a[index[:, 0]] + 0.5) * resolution_m,
                        (kp_b[index[:, 1]] + 0.5) * resolution_m,
                        unpaired,
                    )
                )
    return pairs


def _verdict_class(error_px: float, error_deg: float, params: MergePairsParams) -> str:
    if error_px <= params.tolerance_px and error_deg <= params.tolerance_deg:
        return "right"
    if error_px <= params.near_px and error_deg <= params.near_deg:
        return "near"
    return "wrong"


def _number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _better_aligned(row: dict, truth_agreement: float | None) -> bool:
    return None not in (row["wall_agreement"], truth_agreement) and row["wall_agreement"] > truth_agreement


def _summary(rows: list[dict], truth_agreements: list[float | None]) -> dict:
    """A strategy's figures over its ``rows``, one per pair; ``truth_agreements`` the key-point
    fits' wall agreements, pair by pair."""
    n = len(rows)
    accepted = [r for r in rows if r["accepted"]]
    near_accepted = [
        (r, t) for r, t in zip(rows, truth_agreements, strict=True) if r["accepted"] and r["class"] == "near"
    ]
    times, cpu = [r["time_s"] for r in rows], [r["cpu_s"] for r in rows]
    return {
        "applicable": True,
        "pairs": n,
        "success_rate": sum(r["class"] == "right" for r in accepted) / n,
        "successes": sum(r["class"] == "right" for r in accepted),
        "wrong_accepted": sum(r["class"] != "right" for r in accepted),
        "near_accepted": len(near_accepted),
        "near_accepted_better_aligned": sum(_better_aligned(r, t) for r, t in near_accepted),
        "gross_wrong_accepted": sum(r["class"] == "wrong" for r in accepted),
        "accepted": len(accepted),
        "found_rate": sum(r["class"] == "right" for r in rows) / n,
        "found_or_near_rate": sum(r["class"] != "wrong" for r in rows) / n,
        "rejected_right": sum(r["class"] == "right" and not r["accepted"] for r in rows),
        "median_time_s": statistics.median(times),
        "max_time_s": max(times),
        "median_cpu_s": statistics.median(cpu),
        "max_cpu_s": max(cpu),
    }


def run_merge_pairs(
    data_dir: Path,
    strategies: list[str] | None,
    log: TextIO = sys.stderr,
    params: MergePairsParams = MergePairsParams(),
    strategy_params: dict | None = None,
) -> dict:
    """Run every strategy named (all of ``STRATEGIES`` when None) on every annotated pair of
    ``data_dir`` from no prior and score it (see the module docstring). ``strategy_params``:
    params by strategy name (default ``BENCH_PARAMS``; a strategy not in it runs with its
    defaults). Returns ``{"strategies": {name: summary}, "pairs": [per pair: truth and each
    proposal], ...}``; a strategy that needs a prior is reported as not applicable."""
    chosen = BENCH_PARAMS if strategy_params is None else strategy_params
    names = list(STRATEGIES) if strategies is None else list(strategies)
    unknown = [n for n in names if n not in STRATEGIES]
    if unknown:
        raise ValueError(f"unknown strategies {unknown}; known: {sorted(STRATEGIES)}")
    pairs = find_pairs(Path(data_dir), params.resolution_m)
    if not pairs:
        raise ValueError(f"{data_dir}: no pair of sensor maps has an association file")
    res = params.resolution_m
    maps: dict[str, tuple[np.ndarray, GridGeometry]] = {}
    walls: dict[str, np.ndarray] = {}  # per map name, its wall_distance_px
    rows: dict[str, list[dict]] = {n: [] for n in names if n not in NO_PRIOR}
    report_pairs, truth_agreements = [], []
    for index, pair in enumerate(pairs):
        for name, path in ((pair.name_a, pair.path_a), (pair.name_b, pair.path_b)):
            if name not in maps:
                maps[name] = occupancy_from_png(path, res)
                walls[name] = wall_distance_px(maps[name][0])
        truth = robust_rigid_fit(pair.keypoints_b, pair.keypoints_a, params)
        (map_a, geom_a), (map_b, geom_b) = maps[pair.name_a], maps[pair.name_b]

        def agreement(T_a_b, pair=pair, map_a=map_a, map_b=map_b) -> float | None:
            return _number(
                wall_agreement(map_a, walls[pair.name_a], map_b, T_a_b, res, params.wall_agreement_px)
            )

        entry = {
            "a": pair.name_a,
            "b": pair.name_b,
            "keypoint_pairs": truth.inliers + truth.dropped,
            "keypoints_dropped": truth.dropped,
            "unpaired_dropped": pair.unpaired_dropped,
            "truth": {
                "x_px": truth.T_a_b[0] / res,
                "y_px": truth.T_a_b[1] / res,
                "theta_deg": math.degrees(truth.T_a_b[2]),
                "mean_residual_px": truth.mean_residual_m / res,
                "max_residual_px": truth.max_residual_m / res,
                "wall_agreement": agreement(truth.T_a_b),
            },
            "proposals": {},
        }
        for name in rows:
            strategy = STRATEGIES[name]
            rng = np.random.default_rng([params.seed, index])
            start, start_cpu = time.perf_counter(), time.process_time()
            decision = strategy.propose(
                map_a, geom_a, map_b, geom_b, None, chosen.get(name, strategy.params_type()), rng
            )
            elapsed, cpu = time.perf_counter() - start, time.process_time() - start_cpu
            metres, radians = transform_error(decision.T_a_b, truth.T_a_b, truth.centroid_b)
            e = decision.evidence
            row = {
                "x_px": float(decision.T_a_b[0]) / res,
                "y_px": float(decision.T_a_b[1]) / res,
                "theta_deg": math.degrees(float(decision.T_a_b[2])),
                "error_px": metres / res,
                "error_deg": math.degrees(radians),
                "class": _verdict_class(metres / res, math.degrees(radians), params),
                "wall_agreement": agreement(decision.T_a_b),
                "accepted": bool(decision.accepted),
                "reason": decision.reason,
                "time_s": elapsed,
                "cpu_s": cpu,
                "acceptance_index": _number(e.acceptance_index),
                "ambiguity_margin": _number(e.ambiguity_margin),
                "overlap_m2": _number(e.overlap_m2),
                "wall_contradiction_rate": _number(e.wall_contradiction_rate),
            }
            rows[name].append(row)
            entry["proposals"][name] = row
            print(
                f"{pair.name_a} {pair.name_b} {name}: {row['error_px']:.1f} px {row['error_deg']:.2f} deg "
                f"{row['class']}, {'accepted' if row['accepted'] else 'rejected'} ({decision.reason}), "
                f"{elapsed:.2f} s",
                file=log,
            )
        report_pairs.append(entry)
        truth_agreements.append(entry["truth"]["wall_agreement"])
    summaries = {
        name: {
            "applicable": False,
            "reason": NO_PRIOR[name],
            "success_rate": None,
            "wrong_accepted": None,
            "median_time_s": None,
        }
        for name in names
        if name in NO_PRIOR
    }
    summaries.update(
        {
            name: {**_summary(r, truth_agreements), "params": "bench" if name in chosen else "defaults"}
            for name, r in rows.items()
        }
    )
    return {
        "bench": "merge-pairs",
        "data": str(data_dir),
        "resolution_m": res,
        "tolerance": {"px": params.tolerance_px, "deg": params.tolerance_deg},
        "near": {"px": params.near_px, "deg": params.near_deg},
        "wall_agreement_px": params.wall_agreement_px,
        "unpaired_dropped": sum(p.unpaired_dropped for p in pairs),
        "pairs_with_unpaired": sum(p.unpaired_dropped > 0 for p in pairs),
        "strategies": {n: summaries[n] for n in names},
        "pairs": report_pairs,
    }


def markdown(report: dict) -> str:
    """The per-strategy table of a ``run_merge_pairs`` report."""
    lines = [
        f"{len(report['pairs'])} pairs of {report['data']}, {report['resolution_m']} m per px; right within "
        f"{report['tolerance']['px']:g} px and {report['tolerance']['deg']:g} deg, near within "
        f"{report['near']['px']:g} px and {report['near']['deg']:g} deg; "
        f"{report['unpaired_dropped']} association rows without a partner (None) dropped, in "
        f"{report['pairs_with_unpaired']} pairs",
        "",
        "| strategy | success | accepted wrong (near / gross) | proposed right | right or near "
        "| median s (CPU) | max s (CPU) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in report["strategies"].items():
        if not s["applicable"]:
            lines.append(f"| {name} | not applicable: {s['reason']} | | | | | |")
            continue
        lines.append(
            f"| {name} | {s['successes']}/{s['pairs']} ({100 * s['success_rate']:.0f} %) | "
            f"{s['wrong_accepted']} ({s['near_accepted']} / {s['gross_wrong_accepted']}) | "
            f"{100 * s['found_rate']:.0f} % | {100 * s['found_or_near_rate']:.0f} % | "
            f"{s['median_time_s']:.2f} ({s['median_cpu_s']:.2f}) | "
            f"{s['max_time_s']:.2f} ({s['max_cpu_s']:.2f}) |"
        )
    aligned = [
        f"{name} {s['near_accepted_better_aligned']} of {s['near_accepted']}"
        for name, s in report["strategies"].items()
        if s["applicable"] and s["near_accepted"]
    ]
    if aligned:
        lines += [
            "",
            f"Accepted near misses whose walls agree better than the key-point fit's (within "
            f"{report['wall_agreement_px']:g} px): " + ", ".join(aligned),
        ]
    return "\n".join(lines) + "\n"


def write_page(out: Path, report: dict, params: ReportParams) -> None:
    """``out``/report.html, with the chart of every applicable strategy's error per pair."""
    names = [n for n, s in report["strategies"].items() if s["applicable"]]
    tolerance, near = report["tolerance"]["px"], report["near"]["px"]
    chart = plots.pair_errors_chart(report["pairs"], names, tolerance, near, params)
    (out / "report.html").write_text(merge_pairs_page(report, {"pair_errors": chart}), encoding="utf-8")


def main(args, fleet: FleetParams, params: BenchParams) -> int:
    """CLI entry: the Halmstad pairs in ``bench.merge_pairs.data``, then (when the logs are
    there) two replayed halves of mit-csail and intel, and (when the bags are there) the
    benchmark's bags as K robots merging in global mode; ``args.out`` (Path or None)."""
    bench = params.merge_pairs
    try:
        report = run_merge_pairs(Path(bench.data), list(bench.strategies), sys.stderr, bench.pairs)
    except (ValueError, OSError) as e:  # a folder not in the layout, an unreadable map
        print(f"clusterslam bench merge-pairs: error: {e}", file=sys.stderr)
        return 2
    table = markdown(report)
    logs = Path(params.slam_accuracy.data)
    out = args.out or Path("runs") / f"bench-merge-pairs-{time.strftime('%Y%m%d-%H%M%S')}"
    if all((logs / s.log).is_file() for s in LOGS if s.name in merge_replays.REPLAYED):
        names = [n for n in report["strategies"] if report["strategies"][n]["applicable"]]
        report["replays"] = merge_replays.run_merge_replays(fleet, logs, out, names, sys.stderr)
        table += "\n" + merge_replays.markdown(report["replays"])
    else:
        print(f"(no replayed pairs: the logs are not in {logs})", file=sys.stderr)
    if merge_replays.benchmark_logs(Path(bench.benchmark.folder)):
        report["benchmark"] = merge_replays.run_benchmark_merges(fleet, bench.benchmark, out, sys.stderr)
        table += "\n" + merge_replays.benchmark_markdown(report["benchmark"])
    else:
        print(f"(no benchmark bags in {bench.benchmark.folder})", file=sys.stderr)
    print(table, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_json(args.out / "report.json", report)
        write_bench_params(args.out / "params.toml", fleet, params)
        (args.out / "table.md").write_text(table)
        write_page(args.out, report, fleet.report)
        print(f"figures written to {args.out / 'report.json'}", file=sys.stderr)
    return 0


BENCH = Bench(
    name="merge-pairs",
    summary="merge strategies on real map pairs, no prior",
    description="Every merge strategy on the Halmstad map pairs from no prior, scored against the annotated "
    "key points; then mit-csail and intel replayed as two robots each and their final maps merged; then the "
    "SLAM benchmark's raw bags replayed as 2, 3 and 4 robots merging in global mode, scored on the authors' "
    "relations.",
    flags=(
        Flag("--data", "bench.merge_pairs.data", "a folder of maps in the Halmstad layout", metavar="DIR"),
        Flag(
            "--strategies",
            "bench.merge_pairs.strategies",
            "only these merge strategies",
            metavar="NAME",
            many=True,
        ),
        Flag(
            "--benchmark",
            "bench.merge_pairs.benchmark.folder",
            "the SLAM benchmark's folder (NAME.bag or NAME.orig.bag beside NAME.relations), "
            "replayed as K robots",
            metavar="DIR",
        ),
        Flag(
            "--benchmark-robots",
            "bench.merge_pairs.benchmark.robots",
            "replay each benchmark bag as this many robots (each count a run)",
            metavar="K",
            many=True,
        ),
        Flag(
            "--seed",
            "run.seed",
            "seed of the replayed pairs' runs and merges (the Halmstad pairs draw from "
            "bench.merge_pairs.pairs.seed)",
            metavar="S",
        ),
    ),
    main=main,
)
