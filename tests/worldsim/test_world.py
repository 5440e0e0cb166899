"""World.step: message contents, frames, determinism."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from protocol import codec
from protocol.messages import LaserScan, LinkFault, LinkRow, Odometry, PeerDetections, TruthFrame
from protocol.params import ParamsError
from protocol.se2 import compose
from worldsim.floorplan import load_world
from worldsim.params import WorldParams
from worldsim.resume import load_resume, resume_table, world_resume
from worldsim.sensors import OdometryParams
from worldsim.world import World

IDS = ("r1", "r2", "r3")


def _commands(k):
    return {"r1": (0.5, 0.3 * math.sin(k / 5)), "r2": (0.4, -0.2), "r3": (-0.2, 0.8)}


def _run(seed, ticks=30, params=WorldParams()):
    world = World(load_world("area1"), IDS, params, np.random.default_rng(seed))
    outs = [world.step(_commands(k)) for k in range(ticks)]
    return world, outs


def _encoded(out):
    msgs = [*out.scans.values(), *out.odometry.values(), *out.peers.values(), *out.links.values(), out.truth]
    return [codec.encode(m) for m in msgs]


def test_same_seed_same_bytes_other_seed_other_bytes():
    _, a = _run(7)
    _, b = _run(7)
    _, c = _run(8)
    assert [_encoded(o) for o in a] == [_encoded(o) for o in b]
    assert [_encoded(o) for o in a] != [_encoded(o) for o in c]


def test_messages_carry_tick_and_sim_time_and_pass_the_codec():
    world, outs = _run(1, ticks=5)
    for k, out in enumerate(outs, 1):
        assert out.seq == k and out.stamp == pytest.approx(0.1 * k)
        for rid in IDS:
            for msg, cls in (
                (out.scans[rid], LaserScan),
                (out.odometry[rid], Odometry),
                (out.peers[rid], PeerDetections),
                (out.links[rid], LinkRow),
            ):
                assert (msg.robot, msg.seq, msg.stamp) == (rid, k, out.stamp)
                wire = codec.encode(msg)
                assert codec.encode(codec.decode(wire, cls)) == wire
            assert out.scans[rid].odom == out.odometry[rid].pose
            assert [e.peer for e in out.links[rid].links] == [r for r in IDS if r != rid]
        truth = codec.decode(codec.encode(out.truth), TruthFrame)
        assert truth.robots == IDS and truth.poses.shape == (3, 3)
    assert len(outs[0].scans["r1"].ranges) == 181


def test_odometry_starts_at_zero_and_truth_holds_the_odom_origins():
    params = WorldParams(odometry=OdometryParams(alpha1=0, alpha2=0, alpha3=0, alpha4=0))
    world = World(load_world("area1"), IDS, params, np.random.default_rng(3))
    origins = world.true_poses()
    assert np.allclose(origins[:2], [s for s in load_world("area1").starts])
    first = world.step({})
    assert all(np.allclose(first.odometry[r].pose, 0.0, atol=1e-9) for r in IDS)  # standing still
    for k in range(40):
        out = world.step(_commands(k))
    assert np.array_equal(out.truth.odom_origins, origins)
    odom = np.array([out.odometry[r].pose for r in IDS])
    recomposed = compose(out.truth.odom_origins, odom)
    assert np.allclose(recomposed[:, :2], out.truth.poses[:, :2], atol=1e-6)
    assert np.allclose(np.cos(recomposed[:, 2] - out.truth.poses[:, 2]), 1.0)
    assert np.linalg.norm(out.truth.poses[:, :2] - origins[:, :2], axis=1).min() > 0.5  # they moved


def test_only_truth_holds_world_poses():
    world, outs = _run(2, ticks=3)
    out = outs[-1]
    true_xy = out.truth.poses[:, :2]
    for rid in IDS:
        assert not np.allclose(out.odometry[rid].pose[:2], true_xy[IDS.index(rid)], atol=0.5)


def test_commands_for_unknown_robots_are_refused():
    world = World(load_world("area1"), IDS, WorldParams(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown robot 'r9'"):
        world.step({"r9": (0.1, 0.0)})
    with pytest.raises(ValueError, match="distinct"):
        World(load_world("area1"), ("r1", "r1"), WorldParams(), np.random.default_rng(0))


def test_link_rows_tell_the_frames_in_flight():
    import numpy as np

    from worldsim.floorplan import load_world
    from worldsim.params import WorldParams
    from worldsim.world import World

    w = World(load_world("area1"), ["r1", "r2"], WorldParams(), np.random.default_rng(0))
    out = w.step({}, {"r1": {"r2": 4}})
    assert [(f.peer, f.frames) for f in out.links["r1"].in_flight] == [("r2", 4)]
    assert out.links["r2"].in_flight == ()


def test_a_cut_silences_the_pair_only_while_it_lasts():
    import numpy as np

    from worldsim.floorplan import load_world
    from worldsim.params import WorldParams
    from worldsim.world import World

    w = World(
        load_world("area1"),
        ["r1", "r2", "r3"],
        WorldParams(cuts=(("r1", "r2", 0.15, 0.35),)),
        np.random.default_rng(0),
    )
    losses = []
    for _ in range(4):
        out = w.step({})
        row = {e.peer: e.loss for e in out.links["r2"].links}
        losses.append((round(out.stamp, 2), row["r1"]))
    assert [loss for t, loss in losses if 0.15 <= t < 0.35] == [1.0, 1.0]
    assert all(loss < 1.0 for t, loss in losses if not 0.15 <= t < 0.35)


def test_a_robot_spawned_into_a_running_world_is_sensed_linked_and_in_the_truth_from_then_on():
    plan = load_world("area1")
    world, _ = _run(4, ticks=5)
    pose = (plan.starts[0][0] + 1.5, plan.starts[0][1], 0.5)
    world.add_robot("r4", pose)
    out = world.step({**_commands(5), "r4": (0.3, 0.0)})
    assert set(out.scans) == set(out.odometry) == set(out.links) == {*IDS, "r4"}
    assert out.truth.robots == (*IDS, "r4")
    assert np.allclose(out.truth.odom_origins[3], pose)  # its odometry frame is where it joined
    assert out.odometry["r4"].pose[0] > 0.0  # it drove from its own origin
    assert {e.peer for e in out.links["r1"].links} == {"r2", "r3", "r4"}
    with pytest.raises(ValueError, match="in the world already"):
        world.add_robot("r4", pose)
    with pytest.raises(ValueError, match="in a wall"):
        world.add_robot("r5", (*plan.walls[0][:2], 0.0))
    with pytest.raises(ValueError, match="outside"):
        world.add_robot("r5", (-50.0, -50.0, 0.0))
    assert world.robot_ids == (*IDS, "r4")


def test_spawning_keeps_the_run_of_the_others_the_same_until_it():
    """The robots already there move the same whatever joins later: a spawn draws nothing
    from the world's generator until it is sensed."""
    a, outs_a = _run(9, ticks=8)
    b, outs_b = _run(9, ticks=8)
    assert [_encoded(o) for o in outs_a] == [_encoded(o) for o in outs_b]
    b.add_robot("r4", (load_world("area1").starts[0][0] + 1.5, load_world("area1").starts[0][1], 0.0))
    assert np.array_equal(a.true_poses(), b.true_poses()[:3])


def test_a_restarted_robot_s_odometry_starts_again_where_it_stands():
    world, outs = _run(6, ticks=20)
    before = outs[-1].odometry["r2"].pose
    assert math.hypot(*before[:2]) > 0.5  # r2 drove away from its first origin
    world.reset_odometry("r2")
    out = world.step({**_commands(20), "r2": (0.0, 0.0)})
    i = out.truth.robots.index("r2")
    assert np.allclose(out.truth.odom_origins[i], outs[-1].truth.poses[i])  # the frame where it stood
    assert math.hypot(*out.odometry["r2"].pose[:2]) < 0.1 and out.scans["r2"].odom == out.odometry["r2"].pose
    assert np.allclose(out.truth.odom_origins[0], outs[-1].truth.odom_origins[0])  # the others' stay
    with pytest.raises(ValueError, match="not in the world"):
        world.reset_odometry("r9")


def _resumed(world, restarts=1, faults=(), agents=IDS):
    truth = world.step({}).truth
    poses = {rid: truth.poses[i] for i, rid in enumerate(truth.robots)}
    return world_resume(restarts, truth.seq, truth.stamp, poses, agents, faults, commands_taken=len(faults))


def test_a_resumed_world_goes_on_from_the_poses_ticks_and_faults_of_the_one_before(tmp_path):
    world, _ = _run(3, ticks=20)
    open_loss = LinkFault(1, "loss", ("r1",), ("r2",), 0.4, 0.5, math.inf)
    cut = LinkFault(2, "cut", ("r2",), ("r3",), 1.0, 1.0, 60.0)
    healed = LinkFault(3, "cut", ("r1",), ("r3",), 1.0, 0.5, 1.5)
    resume = _resumed(world, faults=(open_loss, cut, healed), agents=("r1", "r3"))
    path = tmp_path / "resume.json"
    path.write_text(json.dumps(resume_table(resume)))
    loaded = load_resume(path)
    assert loaded == resume and loaded.awaited == ["r1", "r3"] and loaded.link_faults() == [open_loss, cut]
    again = World(load_world("area1"), ("ignored",), WorldParams(), np.random.default_rng([3, 1]), loaded)
    assert again.robot_ids == IDS and again.seq == 21 and again.sim_time == pytest.approx(2.1)
    np.testing.assert_array_equal(again.true_poses(), world.true_poses())
    out = again.step({})  # standing still: where the world before left them
    assert (out.seq, out.stamp) == (22, pytest.approx(2.2))
    np.testing.assert_allclose(out.truth.poses, world.true_poses(), atol=1e-9)
    np.testing.assert_array_equal(out.truth.odom_origins, world.true_poses())  # odometry starts again
    assert out.odometry["r1"].pose == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    loss = {(row.robot, e.peer): e.loss for row in out.links.values() for e in row.links}
    assert loss[("r2", "r3")] == 1.0 and loss[("r1", "r2")] >= 0.4


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"seq": -1}, "seq must be >= 0"),
        ({"robot": []}, "robot: name at least one robot"),
        (
            {"robot": [{"robot": "r1", "pose": [1, 2]}]},
            "robot[0]: ResumedRobot: pose: expected [x, y, theta]",
        ),
        ({"robot": [{"robot": "r1", "pose": [1, 2, 0]}] * 2}, "robot: a robot named twice"),
        ({"link_fault": [{"number": 1, "side_a": ["r1"]}]}, "link_fault[0]: ResumedFault: side_a, side_b"),
        ({"link_fault": [{"number": 1, "kind": "jam"}]}, "kind must be one of cut, loss, partition"),
        ({"stamps": 1.0}, "stamps: no such field in WorldResume"),
    ],
)
def test_a_bad_resume_file_is_one_line_naming_the_field(tmp_path, change, needle):
    world, _ = _run(3, ticks=2)
    path = tmp_path / "resume.json"
    path.write_text(json.dumps({**resume_table(_resumed(world)), **change}))
    with pytest.raises(ParamsError) as err:
        load_resume(path)
    assert needle in str(err.value) and str(path) in str(err.value) and "\n" not in str(err.value), err.value


def test_a_resume_stamp_must_be_its_tick_s():
    world, _ = _run(3, ticks=2)
    resume = replace(_resumed(world), stamp_s=7.0)
    with pytest.raises(ValueError, match=r"resume: stamp_s 7 is not tick 3's \(0.3 s"):
        World(load_world("area1"), IDS, WorldParams(), np.random.default_rng(1), resume)
