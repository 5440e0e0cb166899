"""The run's map-snapshot interval: the coverage curve's sampling in a simulated world, sparse
in a replay (no coverage to sample), and whatever the caller sets."""

from pathlib import Path

from orchestrator.run import REPLAY_MAP_EVERY_S, SIM_MAP_EVERY_S, RunConfig, snapshot_interval_s


def _cfg(**kw) -> RunConfig:
    return RunConfig(
        world="area1",
        robots=2,
        seed=1,
        lockstep=True,
        speed=1.0,
        max_sim_time=60.0,
        until_coverage=None,
        out=Path("unused"),
        **kw,
    )


def test_a_simulated_world_samples_coverage_every_two_seconds():
    assert snapshot_interval_s(_cfg()) == SIM_MAP_EVERY_S == 2.0


def test_a_replay_snapshots_sparsely():
    assert snapshot_interval_s(_cfg(log="some.clf")) == REPLAY_MAP_EVERY_S > SIM_MAP_EVERY_S


def test_an_explicit_interval_wins():
    assert snapshot_interval_s(_cfg(log="some.clf", map_every_s=5.0)) == 5.0
    assert snapshot_interval_s(_cfg(map_every_s=0.5)) == 0.5
