"""`bench explore`'s figures from its runs (pure: synthetic reports and trajectories)."""

import numpy as np
import pytest

from orchestrator.bench.explore import RunSpec, markdown, run_figures, run_params, run_specs, summarize
from orchestrator.bench.params import ExploreBenchParams
from orchestrator.params import FleetParams
from protocol.params import ParamsError, overlaid

BENCH = ExploreBenchParams(worlds=("area2",), robots=(1, 2, 4), runs=2)


def _row(strategy, robots, seed, t90, t95, idle_s=0.0, idle_robots=0, distance=10.0, **extra):
    return {
        "world": "area2",
        "strategy": strategy,
        "robots": robots,
        "seed": seed,
        "exit": 0 if t95 is not None else 3,
        "timed_out": False,
        "wall_s": 30.0,
        "time_to_90_s": t90,
        "time_to_95_s": t95,
        "fleet_time_to_95_s": t95,  # every robot's map together: no sooner than the best
        "idle_robot_s": idle_s,
        "idle_robots": idle_robots,
        "distance_m_mean": distance,
        **extra,
    }


def _rows():
    return [
        _row("minpos", 1, 1, 250.0, 280.0, distance=120.0),
        _row("minpos", 1, 2, 270.0, 300.0, distance=130.0),
        _row("minpos", 2, 1, 130.0, 150.0),
        {**_row("minpos", 2, 2, 140.0, 160.0, idle_s=12.0, idle_robots=1), "fleet_time_to_95_s": 120.0},
        _row("minpos", 4, 1, 70.0, 75.0),
        _row("minpos", 4, 2, 72.0, None),  # never reached 95 %
        _row("avoid", 1, 1, 250.0, 290.0),
        _row("avoid", 1, 2, None, None),
        _row("avoid", 2, 1, 130.0, 150.0),
        _row("avoid", 2, 2, 130.0, 150.0),
        {**_row("avoid", 4, 1, None, None), "error": "no report"},
        {**_row("avoid", 4, 2, 80.0, 90.0), "exit": 1},  # a process failed: its figures count for nothing
    ]


def test_times_are_means_over_the_seeds_and_the_speedup_is_of_those_means():
    s = summarize(_rows(), BENCH)
    assert list(s) == ["minpos", "avoid"]
    one, two = s["minpos"]["worlds"]["area2"]["1"], s["minpos"]["worlds"]["area2"]["2"]
    assert one["time_to_95_s"] == 290.0 and one["speedup"] == 1.0 and one["distance_m_mean"] == 125.0
    assert two["time_to_95_s"] == 155.0 and two["speedup"] == pytest.approx(290.0 / 155.0)
    assert two["idle_robot_s"] == 6.0 and two["idle_robots"] == 1
    assert two["fleet_time_to_95_s"] == 135.0  # the explored area reached 95 % sooner


def test_a_seed_that_never_reached_the_target_makes_the_mean_null_never_a_partial_mean():
    s = summarize(_rows(), BENCH)
    four = s["minpos"]["worlds"]["area2"]["4"]
    assert four["time_to_90_s"] == 71.0
    assert four["time_to_95_s"] is None and four["speedup"] is None
    assert four["runs_reaching_95"] == 1 and four["time_to_95_s_per_seed"] == [75.0, None]
    avoid = s["avoid"]["worlds"]["area2"]
    assert avoid["1"]["time_to_95_s"] is None and avoid["2"]["speedup"] is None  # no 1-robot mean
    assert avoid["4"]["failed_runs"] == 2 and avoid["4"]["time_to_90_s"] is None
    assert avoid["4"]["time_to_95_s_per_seed"] == [None, None]
    table = markdown(s)
    assert "| minpos | 4 | 2 | 71.0 | not reached (1 of 2 runs did) | - | - |" in table
    assert "| minpos | 2 | 2 | 135.0 | 155.0 | 135.0 | 1.87 |" in table
    assert "| avoid | 4 | 2 (2 failed) | not reached (0 of 2 runs did) |" in table


def test_run_figures_count_idle_before_the_target_and_the_distance_driven():
    t = np.arange(0, 60.05, 0.1)
    driving = np.column_stack([0.5 * t, np.zeros_like(t), np.zeros_like(t)])
    parked = np.column_stack([np.minimum(0.5 * t, 2.0), np.zeros_like(t), np.zeros_like(t)])  # still from 4 s
    report = {
        "coverage": {
            "t_s": [0.0, 20.0, 40.0, 60.0],
            "fraction": [0.1, 0.5, 0.92, 0.96],
            "fleet_fraction": [0.2, 0.6, 0.95, 0.97],
        },
        "sim_time_s": 60.0,
        "stop_reason": "coverage",
    }
    figures = run_figures(report, {"r1": (t, driving), "r2": (t, parked)}, BENCH, target=0.95)
    assert figures["time_to_90_s"] == 40.0 and figures["time_to_95_s"] == 60.0 and figures["target_s"] == 60.0
    assert figures["fleet_time_to_95_s"] == 40.0
    assert figures["idle_robots"] == 1 and figures["idle_robot_s"] == pytest.approx(56.0)
    assert figures["distance_m"] == {"r1": pytest.approx(30.0), "r2": pytest.approx(2.0)}
    early = run_figures(report, {"r2": (t, parked)}, BENCH, target=0.5)  # reached at 20 s
    assert early["idle_robot_s"] == pytest.approx(16.0)


def test_the_runs_interleave_the_strategies_and_select_each_by_the_params_overlay():
    specs = run_specs({"area2": "area2"}, BENCH)
    assert [(s.robots, s.seed, s.strategy) for s in specs[:4]] == [
        (1, 1, "minpos"),
        (1, 1, "avoid"),
        (1, 2, "minpos"),
        (1, 2, "avoid"),
    ]
    params = run_params(FleetParams(), RunSpec("area2", "area2", "avoid", 4, 2), BENCH)
    assert params.agent.robot.explore.strategy == "avoid"
    assert (params.run.world, params.run.robots, params.run.seed, params.run.lockstep) == (
        "area2",
        4,
        2,
        True,
    )
    assert params.run.max_sim_time_s == BENCH.max_sim_time_s


@pytest.mark.parametrize(
    "values, message",
    [
        ({"robots": (2, 1)}, "robots: increasing fleet sizes"),
        ({"robots": (0, 1)}, "robots: fleet sizes of 1 or more"),
        ({"strategies": ("greedy",)}, "no strategy named 'greedy'"),
        ({"worlds": ()}, "worlds: name at least one world"),
    ],
)
def test_bad_bench_params_are_one_line(values, message):
    with pytest.raises(ParamsError, match=message):
        overlaid(ExploreBenchParams(), values, "bench.explore")


def test_the_strategy_field_takes_only_the_two_strategies():
    from agent.core.explore.explorer import ExploreParams

    assert ExploreParams().strategy == "minpos"
    assert overlaid(ExploreParams(), {"strategy": "avoid"}, "explore").strategy == "avoid"
    with pytest.raises(ParamsError, match="strategy"):
        overlaid(ExploreParams(), {"strategy": "nearest"}, "explore")
