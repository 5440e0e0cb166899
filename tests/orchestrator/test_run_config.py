"""The run's map-snapshot interval: the coverage curve's sampling in a simulated world, sparse
in a replay (no coverage to sample), each read from the run's params."""

from dataclasses import replace

from protocol.run import LogSource, RunParams


def test_a_simulated_world_samples_coverage_every_two_seconds():
    assert RunParams().snapshot_interval_s == RunParams().map_every_s == 2.0


def test_a_replay_snapshots_sparsely():
    replay = RunParams(replay=LogSource(log="some.clf"))
    assert replay.snapshot_interval_s == replay.replay_map_every_s > RunParams().map_every_s


def test_an_explicit_interval_wins():
    assert (
        replace(RunParams(replay=LogSource(log="some.clf")), replay_map_every_s=5.0).snapshot_interval_s
        == 5.0
    )
    assert RunParams(map_every_s=0.5).snapshot_interval_s == 0.5
