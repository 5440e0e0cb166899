"""The relation-based error (Kuemmerle et al. 2009, Cartographer's formula) on hand-made trajectories."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orchestrator.scoring.relations import (
    KIND_FILE,
    KIND_LOOP,
    KIND_NEIGHBOUR,
    LookupParams,
    RelationParams,
    Relations,
    RelationsError,
    lookup_poses,
    parse_relations,
    read_relations,
    relation_errors,
    relations_from_reference,
)
from protocol.se2 import between, compose


def _square_loop(n_per_side=20, side=8.0):
    """Around an 8 m square, counter-clockwise, back to the start: times 1 s apart."""
    poses = []
    for k, heading in enumerate([0.0, math.pi / 2, math.pi, -math.pi / 2]):
        corner = {0: (0, 0), 1: (side, 0), 2: (side, side), 3: (0, side)}[k]
        for i in range(n_per_side):
            d = side * i / n_per_side
            poses.append((corner[0] + d * math.cos(heading), corner[1] + d * math.sin(heading), heading))
    poses.append((0.0, 0.0, 0.0))
    poses = np.array(poses)
    return np.arange(len(poses), dtype=float), poses


def test_identity_gives_zero_error():
    t, ref = _square_loop()
    relations = relations_from_reference(t, ref)
    errors = relation_errors(relations, t, ref)
    assert errors.count == len(relations) and errors.missing == 0
    for value in (errors.trans_error_mean_m, errors.rot_error_mean_deg, errors.trans_error_sq_mean_m2):
        assert value == pytest.approx(0.0, abs=1e-12)


@given(x=st.floats(-100, 100), y=st.floats(-100, 100), theta=st.floats(-math.pi, math.pi))
@settings(max_examples=25)
def test_a_rigid_offset_of_the_whole_estimate_gives_zero_error(x, y, theta):
    t, ref = _square_loop()
    relations = relations_from_reference(t, ref)
    moved = compose(np.array([x, y, theta]), ref)  # the estimate in another fixed frame
    errors = relation_errors(relations, t, moved)
    assert errors.trans_error_mean_m < 1e-9 and errors.rot_error_mean_deg < 1e-7


def test_one_displaced_pose_shows_in_exactly_its_relations():
    t, ref = _square_loop()
    relations = relations_from_reference(t, ref)
    d = 0.3
    estimate = ref.copy()
    estimate[10] = compose(ref[10], np.array([d, 0.0, 0.0]))  # moved 0.3 m along its own heading
    touched = (relations.t1_s == t[10]) | (relations.t2_s == t[10])
    errors = relation_errors(relations, t, estimate)
    expected = np.where(touched, d, 0.0)
    assert errors.trans_error_mean_m == pytest.approx(expected.mean())
    assert errors.trans_error_std_m == pytest.approx(expected.std(ddof=1))
    assert errors.trans_error_sq_mean_m2 == pytest.approx((expected**2).mean())
    assert errors.rot_error_mean_deg == pytest.approx(0.0, abs=1e-9)


def test_a_pure_rotation_of_the_second_pose():
    t = np.array([0.0, 1.0])
    ref = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.5]])
    phi = math.radians(4.0)
    relations = Relations(
        np.array([0.0, 0.0]),
        np.array([1.0, 1.0]),
        between(ref[[0, 0]], ref[[1, 1]]),
        np.array([KIND_FILE, KIND_FILE], np.int8),
        "hand-made",
    )
    estimate = ref.copy()
    estimate[1] = compose(ref[1], np.array([0.0, 0.0, phi]))  # turned in place by 4 degrees
    errors = relation_errors(relations, t, estimate)
    # E = B R(phi) B^-1: rotation phi, translation (I - R(phi)) t_B of norm 2 |t_B| sin(phi / 2)
    assert errors.rot_error_mean_deg == pytest.approx(4.0)
    assert errors.trans_error_mean_m == pytest.approx(2 * math.hypot(2.0, 1.0) * math.sin(phi / 2))
    assert errors.rot_error_sq_mean_deg2 == pytest.approx(16.0)
    assert errors.rot_error_std_deg == pytest.approx(0.0, abs=1e-12) and errors.count == 2


def test_interpolated_lookup_and_missing_relations():
    # a straight line at 1 m/s, sampled every 0.5 s; relations at whole seconds up to 12 s
    t_est = np.arange(0.0, 10.01, 0.5) + 0.25
    est = np.column_stack([t_est, np.zeros_like(t_est), np.zeros_like(t_est)])
    t_ref = np.arange(0.0, 13.0)
    ref = np.column_stack([t_ref, np.zeros_like(t_ref), np.zeros_like(t_ref)])
    relations = relations_from_reference(t_ref, ref)
    errors = relation_errors(relations, t_est, est)
    # 0 s is before the estimate, 11 and 12 s after it: relations touching them are missing
    assert errors.missing == 3 and errors.count == len(relations) - 3
    assert errors.trans_error_mean_m == pytest.approx(0.0, abs=1e-12)
    poses, covered = lookup_poses([0.25, 0.5, 3.0001, 20.0], t_est, est)
    np.testing.assert_array_equal(covered, [True, True, True, False])
    np.testing.assert_allclose(poses[:3, 0], [0.25, 0.5, 3.0001])


def test_interpolation_takes_the_short_way_round_and_refuses_long_gaps():
    t = np.array([0.0, 1.0, 10.0])
    poses = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, -3.0], [9.0, 0.0, -3.0]])
    looked, covered = lookup_poses([0.5, 5.0, 10.0005], t, poses, LookupParams(max_interpolation_gap_s=2.0))
    assert abs(abs(looked[0, 2]) - math.pi) < 1e-9  # halfway between 3 and -3 rad across pi
    np.testing.assert_array_equal(
        covered, [True, False, True]
    )  # 9 s gap; 0.5 ms past the end is within tolerance


def test_neighbour_and_loop_relations_from_a_reference():
    t, ref = _square_loop()
    params = RelationParams(loop_radius_m=1.0, loop_min_travel_m=10.0, loop_anchor_stride=1)
    relations = relations_from_reference(t, ref, params)
    neighbours, loops = relations.of_kind(KIND_NEIGHBOUR), relations.of_kind(KIND_LOOP)
    np.testing.assert_array_equal(neighbours.t1_s, t[:-1])
    np.testing.assert_array_equal(neighbours.t2_s, t[1:])
    np.testing.assert_allclose(neighbours.T_1_2, between(ref[:-1], ref[1:]))
    # the square closes on itself: the start pairs with the end
    assert len(loops) >= 1 and (0.0, t[-1]) in set(zip(loops.t1_s, loops.t2_s, strict=True))
    index = {v: i for i, v in enumerate(t)}
    travel = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ref[:, :2], axis=0).T))])
    for t1, t2 in zip(loops.t1_s, loops.t2_s, strict=True):
        i, j = index[t1], index[t2]
        assert j > i and np.hypot(*(ref[j, :2] - ref[i, :2])) <= 1.0 and travel[j] - travel[i] >= 10.0
    straight = np.column_stack([np.arange(50.0), np.zeros(50), np.zeros(50)])
    assert len(relations_from_reference(np.arange(50.0), straight, params).of_kind(KIND_LOOP)) == 0


def test_loop_anchor_stride_thins_the_loop_relations():
    t, ref = _square_loop()
    dense = relations_from_reference(t, ref, RelationParams(loop_radius_m=3.0, loop_anchor_stride=1))
    sparse = relations_from_reference(t, ref, RelationParams(loop_radius_m=3.0, loop_anchor_stride=4))
    n_dense, n_sparse = len(dense.of_kind(KIND_LOOP)), len(sparse.of_kind(KIND_LOOP))
    assert 0 < n_sparse < n_dense
    assert set(sparse.of_kind(KIND_LOOP).t1_s) <= set(t[::4])


def test_relations_file_reader(tmp_path):
    path = tmp_path / "x.relations"
    path.write_text(
        "# timestamp1 timestamp2 x y z roll pitch yaw\n"
        "1232658478.161285 1232658644.149293 1.031273 -0.003531 0.000000 0.000000 -0.000000 -0.009755\n"
        "\n"
        "1232658478.161285 1232658647.058497 2.039538 -0.014451 0.000000 0.000000 -0.000000 -0.016492\n"
    )
    relations = read_relations(path)
    assert len(relations) == 2 and np.all(relations.kind == KIND_FILE)
    np.testing.assert_array_equal(relations.t2_s, [1232658644.149293, 1232658647.058497])
    np.testing.assert_allclose(relations.T_1_2[1], [2.039538, -0.014451, -0.016492])


@pytest.mark.parametrize(
    "line, problem",
    [
        ("1 2 3 4 5 6 7", "expected 8 fields"),
        ("1 2 x 0 0 0 0 0", "non-numeric"),
        ("1 2 nan 0 0 0 0 0", "not finite"),
        ("1 2 1 0 0 0.2 0 0", "not planar"),
    ],
)
def test_relations_file_errors_name_the_line(line, problem):
    with pytest.raises(RelationsError, match=rf"^f:3: .*{problem}"):
        parse_relations(["# header", "1 2 0.5 0 0 0 0 0.1", line], source="f")


def test_bad_inputs_are_refused():
    t, ref = _square_loop()
    relations = relations_from_reference(t, ref)
    with pytest.raises(ValueError, match="at least 2 relations"):
        relation_errors(relations, t[:2], ref[:2])
    with pytest.raises(ValueError, match="strictly increasing"):
        relation_errors(relations, t[::-1], ref)
    with pytest.raises(ValueError, match="finite"):
        relations_from_reference(t, np.where(np.arange(len(t))[:, None] == 3, np.nan, ref))
