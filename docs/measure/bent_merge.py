"""Why office's merge r1-r4 (8 robots, lockstep, seed 1, at 3c9cbb9) passed, from the maps it
was decided on (``tests/data/merges/office-r1-r4-214s.npz``): the search's evidence, each
map's walls fitted to the true floor plan over the whole overlap and around the meeting
point, and the wall contradictions there. Usage: ``python3 docs/measure/bent_merge.py``."""

import math
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from agent.core.align import STRATEGIES, ClusteredParams, MeetingPrior
from agent.core.align.strategies import meeting_contradictions
from protocol import se2
from protocol.grid import GridGeometry
from worldsim.floorplan import distance_to_walls, load_world

DATA = Path(__file__).parents[2] / "tests" / "data" / "merges" / "office-r1-r4-214s.npz"


def walls_of(occupancy, geometry):
    rows, cols = np.nonzero(occupancy >= 65)
    return geometry.center_of(rows, cols)


def fitted(walls_map, T_world_map, plan):
    """T_world_map fitting these walls to the true ones (robust least squares from the start
    pose), and the median wall distance (m) before and after."""

    def residual(T):
        return distance_to_walls(se2.transform_points(T, walls_map), plan.walls)

    fit = least_squares(residual, T_world_map, loss="soft_l1", f_scale=0.05, diff_step=1e-3)
    return fit.x, float(np.median(residual(T_world_map))), float(np.median(residual(fit.x)))


def show(name, T, T_true, at_b):
    """T against T_true as displacement of the point at_b (frame b) and the turn."""
    shift = se2.transform_points(T, at_b[None]) - se2.transform_points(T_true, at_b[None])
    turn = math.degrees(float(se2.wrap(T[2] - T_true[2])))
    print(f"  {name}: the committed T is {np.hypot(*shift[0]):.3f} m, {turn:+.2f} deg off")


def main() -> None:
    data = np.load(DATA)
    res, plan = float(data["resolution"]), load_world("office")
    maps = {}
    for k in ("a", "b"):
        occupancy = data[f"map_{k}"]
        maps[k] = (occupancy, GridGeometry(res, *data[f"origin_{k}"], *occupancy.shape))
    (map_a, geom_a), (map_b, geom_b) = maps["a"], maps["b"]
    prior = MeetingPrior(data["T_a_b_guess"], *data["sigmas"], data["meeting_xy_a"])
    params = ClusteredParams()
    rng = np.random.default_rng([int(v) for v in data["rng_seed"]])
    decision = STRATEGIES["clustered"].propose(map_a, geom_a, map_b, geom_b, prior, params, rng)
    T, e = decision.T_a_b, decision.evidence
    print(f"search: T_a_b {np.round(T, 3)}, {decision.reason}")
    print(
        f"  omega {e.acceptance_index:.3f}, overlap {e.overlap_m2:.1f} m2, contradictions "
        f"{e.wall_contradiction_rate:.3f}, margin {e.ambiguity_margin:.2f} (runner-up "
        f"{e.runner_up_picture_distance_m}), {e.prior_sigmas:.2f} sigmas from the prior "
        f"{np.round(prior.T_a_b_guess, 3)}"
    )
    walls_a, walls_b = walls_of(map_a, geom_a), walls_of(map_b, geom_b)
    meeting_a = prior.meeting_xy_a
    meeting_b = se2.transform_points(se2.inverse(T), meeting_a[None])[0]
    near_a = np.hypot(*(walls_a - meeting_a).T) < params.meeting_radius_m
    near_b = np.hypot(*(walls_b - meeting_b).T) < params.meeting_radius_m
    b_in_a = se2.transform_points(T, walls_b)
    overlap_a = cKDTree(b_in_a).query(walls_a)[0] < 0.3
    overlap_b = cKDTree(walls_a).query(b_in_a)[0] < 0.3
    for region, sel_a, sel_b, at_b in (
        ("the whole overlap", overlap_a, overlap_b, meeting_b),
        (f"within {params.meeting_radius_m:g} m of the meeting point", near_a, near_b, meeting_b),
    ):
        print(f"{region}: walls a {int(sel_a.sum())}, b {int(sel_b.sum())}")
        fits = []
        for name, walls, T_world in (
            ("a", walls_a[sel_a], data["T_world_a"]),
            ("b", walls_b[sel_b], data["T_world_b"]),
        ):
            fit, before, after = fitted(walls, np.asarray(T_world, float), plan)
            d = se2.between(T_world, fit)
            print(
                f"  map {name} fitted to the truth: median wall distance {before:.3f} -> {after:.3f} m, "
                f"turned {math.degrees(d[2]):+.2f} deg from its start pose"
            )
            fits.append(fit)
        show("against these fits", T, se2.compose(se2.inverse(fits[0]), fits[1]), at_b)
    for name, TT in (("the committed T", T), ("the prior's T", prior.T_a_b_guess)):
        rate = meeting_contradictions(map_a, geom_a, map_b, geom_b, TT, meeting_a, params)
        print(
            f"wall contradictions within {params.meeting_radius_m:g} m of the meeting point, "
            f"{name}: {rate:.3f}"
        )


if __name__ == "__main__":
    main()
