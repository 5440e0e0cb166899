"""The radio link model on small hand-made layouts."""

import math

import numpy as np
import pytest

from protocol.messages import LinkFault
from worldsim.radio import (
    LinkParams,
    cut_faults,
    fault_loss,
    link_loss,
    link_table,
    pairwise_walls_crossed,
    walls_crossed,
)

# A vertical wall at x = 5 from y = 0 to 10, and a second one at x = 7.
ONE_WALL = np.array([[5.0, 0.0, 5.0, 10.0]])
TWO_WALLS = np.array([[5.0, 0.0, 5.0, 10.0], [7.0, 0.0, 7.0, 10.0]])


def test_walls_crossed_counts_each_wall_on_the_way():
    p = np.array([[0.0, 5.0], [0.0, 5.0], [6.0, 5.0], [0.0, 5.0]])
    q = np.array([[4.0, 5.0], [6.0, 5.0], [8.0, 5.0], [9.0, 5.0]])
    assert walls_crossed(p, q, TWO_WALLS).tolist() == [0, 1, 1, 2]


def test_walls_crossed_ignores_lines_that_pass_beside_touch_or_run_along_a_wall():
    p = np.array(
        [
            [0.0, 11.0],  # passes above the wall's end
            [0.0, 5.0],  # stops exactly on the wall
            [5.0, 1.0],  # runs along the wall
            [0.0, 10.0],
        ]
    )  # grazes the wall's end point
    q = np.array([[9.0, 11.0], [5.0, 5.0], [5.0, 9.0], [9.0, 10.0]])
    assert walls_crossed(p, q, ONE_WALL).tolist() == [0, 0, 0, 0]


def test_walls_crossed_matches_a_brute_force_loop_across_chunks():
    rng = np.random.default_rng(4)
    walls = rng.uniform(0, 20, (300, 4))
    p, q = rng.uniform(0, 20, (4000, 2)), rng.uniform(0, 20, (4000, 2))  # > one chunk of pairs x walls

    def crosses(a, b, w):
        def side(o, u, v):
            return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])

        c, d = w[:2], w[2:]
        return side(a, b, c) * side(a, b, d) < 0 and side(c, d, a) * side(c, d, b) < 0

    expected = [sum(crosses(p[i], q[i], w) for w in walls) for i in range(0, 4000, 97)]
    assert walls_crossed(p, q, walls)[::97].tolist() == expected


def test_pairwise_walls_crossed_is_symmetric_with_zero_diagonal():
    pos = np.array([[1.0, 5.0], [6.0, 5.0], [9.0, 5.0], [1.0, 8.0]])
    m = pairwise_walls_crossed(pos, TWO_WALLS)
    assert (m == m.T).all() and (np.diag(m) == 0).all()
    assert m[0, 1] == 1 and m[0, 2] == 2 and m[1, 2] == 1 and m[0, 3] == 0


def test_loss_is_base_loss_nearby_and_one_beyond_range():
    params = LinkParams(radio_range_m=15.0, base_loss=0.05, wall_loss=0.3, fade_start=0.8)
    pos = np.array([[0.0, 20.0], [3.0, 20.0], [0.0, 36.0]])  # no wall anywhere near
    distance, crossed, loss = link_table(pos, ONE_WALL, params)
    assert distance[0, 1] == pytest.approx(3.0) and distance[0, 2] == pytest.approx(16.0)
    assert loss[0, 1] == pytest.approx(0.05)
    assert loss[0, 2] == 1.0 and loss[1, 2] == 1.0
    assert (np.diag(loss) == 0).all() and (crossed == 0).all()


def test_each_wall_multiplies_the_pass_probability():
    params = LinkParams(radio_range_m=15.0, base_loss=0.1, wall_loss=0.25, fade_start=1.0)
    pos = np.array([[1.0, 5.0], [6.0, 5.0], [9.0, 5.0]])
    _, crossed, loss = link_table(pos, TWO_WALLS, params)
    assert loss[0, 1] == pytest.approx(1 - 0.9 * 0.75)
    assert loss[0, 2] == pytest.approx(1 - 0.9 * 0.75**2)
    assert loss[1, 2] == pytest.approx(1 - 0.9 * 0.75)
    assert (loss == loss.T).all()


def test_fade_is_linear_between_fade_start_and_range():
    params = LinkParams(radio_range_m=10.0, base_loss=0.0, wall_loss=0.5, fade_start=0.6)
    d = np.array([5.0, 6.0, 8.0, 9.0, 10.0, 12.0])
    loss = link_loss(d, np.zeros(6, int), params)
    assert loss == pytest.approx([0.0, 0.0, 0.5, 0.75, 1.0, 1.0])


def test_extra_loss_adds_to_the_model_on_the_given_ordered_pairs_only():
    pos = np.array([[0.0, 20.0], [3.0, 20.0], [6.0, 20.0]])
    extra = np.full((3, 3), np.nan)
    extra[0, 1] = 1.0  # robot 0 cannot hear robot 1; robot 1 still hears robot 0
    extra[0, 2] = 0.5
    _, _, base = link_table(pos, ONE_WALL, LinkParams())
    _, _, loss = link_table(pos, ONE_WALL, LinkParams(), extra_loss=extra)
    assert loss[0, 1] == 1.0 and loss[1, 0] == base[1, 0]
    assert loss[0, 2] == pytest.approx(1.0 - (1.0 - base[0, 2]) * 0.5)  # independent of the model's
    assert loss[2, 1] == base[2, 1]
    with pytest.raises(ValueError, match="shape"):
        link_table(pos, ONE_WALL, LinkParams(), extra_loss=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="probabilities"):
        link_table(pos, ONE_WALL, LinkParams(), extra_loss=np.full((3, 3), 2.0))


IDS = ("r1", "r2", "r3", "r4")


def _pairs_at(faults, t_s):
    """{(a, b): loss} of the pairs a fault holds at ``t_s``, from ``fault_loss``."""
    extra = fault_loss(faults, IDS, t_s)
    if extra is None:
        return {}
    return {
        (IDS[i], IDS[j]): float(extra[i, j]) for i in range(4) for j in range(4) if np.isfinite(extra[i, j])
    }


def test_a_partition_cuts_every_pair_across_its_sides_both_ways_and_heals_at_its_end():
    partition = LinkFault(1, "partition", ("r1", "r2"), ("r3", "r4"), 1.0, 20.0, 80.0)
    assert _pairs_at([partition], 19.9) == {}
    across = {(a, b) for a in ("r1", "r2") for b in ("r3", "r4")}
    held = _pairs_at([partition], 20.0)
    assert set(held) == across | {(b, a) for a, b in across} and set(held.values()) == {1.0}
    assert _pairs_at([partition], 79.9) == held and _pairs_at([partition], 80.0) == {}


def test_on_a_pair_the_latest_active_fault_wins_and_the_earlier_one_returns_after_it():
    lossy = LinkFault(1, "loss", ("r1",), ("r2",), 0.3, 0.0, math.inf)
    cut = LinkFault(2, "cut", ("r2",), ("r1",), 1.0, 10.0, 20.0)
    healed = LinkFault(3, "loss", ("r1",), ("r2",), 0.0, 30.0, math.inf)
    faults = [cut, healed, lossy]  # the order they arrive in does not matter: their numbers do
    assert _pairs_at(faults, 5.0) == {("r1", "r2"): 0.3, ("r2", "r1"): 0.3}
    assert _pairs_at(faults, 15.0) == {("r1", "r2"): 1.0, ("r2", "r1"): 1.0}
    assert _pairs_at(faults, 25.0)[("r1", "r2")] == 0.3
    assert _pairs_at(faults, 35.0) == {("r1", "r2"): 0.0, ("r2", "r1"): 0.0}


def test_a_fault_naming_a_robot_not_in_the_world_leaves_it_out_and_world_cuts_are_faults():
    spawned_later = LinkFault(1, "cut", ("r1",), ("r9",), 1.0, 0.0, 10.0)
    assert _pairs_at([spawned_later], 1.0) == {}
    (cut,) = cut_faults([("r1", "r3", 5.0, 65.0)])
    assert (cut.number, cut.loss, cut.from_s, cut.until_s) == (0, 1.0, 5.0, 65.0)
    assert _pairs_at([cut], 5.0) == {("r1", "r3"): 1.0, ("r3", "r1"): 1.0}


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"radio_range_m": 0.0}, "radio_range_m"),
        ({"base_loss": 1.5}, "base_loss"),
        ({"wall_loss": -0.1}, "wall_loss"),
        ({"fade_start": math.nan}, "fade_start"),
    ],
)
def test_link_params_reject_nonsense(kwargs, field):
    with pytest.raises(ValueError, match=field):
        LinkParams(**kwargs)
