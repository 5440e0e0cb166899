"""The world benchmark measures what it says (figures, not speed, are checked here)."""

import numpy as np

from worldsim.bench import bench_world, wander_commands
from worldsim.params import WorldParams


def test_bench_world_reports_consistent_figures():
    r = bench_world(3, 2.0, seed=1, world="area1", params=WorldParams())
    assert r["robots"] == 3 and r["ticks"] == 20 and abs(r["sim_seconds"] - 2.0) < 1e-9
    assert r["sim_per_wall"] == r["sim_seconds"] / r["wall_seconds"] > 0
    assert r["ms_per_tick"] == 1e3 * r["wall_seconds"] / 20
    # 3 robots x (181 float32 ranges + headers) x 10 Hz at least
    assert r["bytes_per_sim_second"] > 3 * 181 * 4 * 10


def test_wander_commands_are_deterministic_within_limits():
    phases = np.array([0.0, 1.0])
    a = wander_commands(["r1", "r2"], 3.0, phases)
    assert a == wander_commands(["r1", "r2"], 3.0, phases)
    assert a["r1"][0] == 0.5 and wander_commands(["r1"], 14.0, phases)["r1"][0] < 0
    assert all(abs(w) <= 0.8 for _, w in a.values())
