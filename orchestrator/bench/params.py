"""Every knob of the benchmarks (the ``bench`` section of a params file). The runs a bench
launches take the ``run``, ``world``, ``agent`` and ``score`` sections as any run does; a
bench sets only what it varies (world, seed, mode, alpha ...)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from agent.core.align import STRATEGIES
from agent.core.explore.explorer import EXPLORE_STRATEGIES
from orchestrator.bench.datasets import LOGS
from orchestrator.scoring.reference_check import ReferenceCheckParams
from orchestrator.scoring.scan_check import ScanCheckParams
from protocol.params import Params, at_least, nested, non_negative, one_of, positive, require, within

DATASETS = (
    Path(__file__).resolve().parents[3] / "shared" / "datasets"
)  # ../shared/datasets beside the checkout


@dataclass(frozen=True)
class MergePairsParams(Params):
    """The bench's conventions and thresholds."""

    resolution_m: float = positive(0.025)  # nominal metres per pixel of the maps (see the module docstring)
    tolerance_px: float = positive(10.0)  # a right proposal is within this of the truth at b's key points
    tolerance_deg: float = positive(2.0)  # ... and within this in heading
    near_px: float = positive(40.0)  # a near miss is within this
    near_deg: float = positive(5.0)  # ... and this
    outlier_factor: float = at_least(
        5.0, 1.0
    )  # a key-point pair is an outlier above this x the median residual
    outlier_floor_px: float = non_negative(30.0)  # ... and above this
    wall_agreement_px: float = non_negative(2.0)  # a wall pixel of b agrees when this close to a wall of a
    seed: int = at_least(0, 0)  # the strategies' generators are seeded (seed, pair index)

    def check(self):
        require(
            self.tolerance_px <= self.near_px and self.tolerance_deg <= self.near_deg,
            "need tolerance <= near, in px and in degrees",
        )
        require(self.outlier_factor > 1.0, "need outlier_factor > 1")


def _require_known(field: str, names: tuple, known: tuple, what: str) -> None:
    require(len(names) > 0, f"{field}: name at least one {what}")
    unknown = [n for n in names if n not in known]
    require(
        not unknown, f"{field}: no {what} named {unknown[0]!r}; known: {', '.join(known)}" if unknown else ""
    )


@dataclass(frozen=True)
class SlamBenchParams(Params):
    scans: int = at_least(600, 1)  # recorded scans the SLAM step is timed on
    repeats: int = at_least(3, 1)  # timed passes over them (the fastest counts)
    world_sim_s: float = positive(20.0)  # sim seconds the world benchmark runs per fleet size
    fleet_sizes: tuple[int, ...] = (2, 8, 16)  # fleet sizes the world benchmark runs

    def check(self):
        require(
            self.fleet_sizes and min(self.fleet_sizes) >= 1, "fleet_sizes: at least one fleet of 1 or more"
        )


@dataclass(frozen=True)
class ThesisBenchParams(Params):
    runs: int = at_least(5, 1)  # seeds per configuration


@dataclass(frozen=True)
class AlphaBenchParams(Params):
    runs: int = at_least(5, 1)  # seeds per alpha (the thesis's Table 5.1 ran 3)


@dataclass(frozen=True)
class SlamAccuracyBenchParams(Params):
    data: str = str(DATASETS)  # a folder laid out like ../shared/datasets
    logs: tuple[str, ...] = tuple(spec.name for spec in LOGS)  # which of them
    # raw logs as ROS bags (NAME.bag or NAME.orig.bag) beside the authors' NAME.relations
    benchmark: str = str(DATASETS / "slam-benchmark")
    benchmark_only: bool = False  # replay only the benchmark's bags, none of ``logs``
    # a bad bag message stops the replay, or is skipped and counted (intel's last scan lies
    # 8 ms past its last odometry)
    benchmark_on_error: str = one_of("skip", ("fail", "skip"))
    scan_check: ScanCheckParams = nested(ScanCheckParams)
    reference_check: ReferenceCheckParams = nested(ReferenceCheckParams)

    def check(self):
        _require_known("logs", self.logs, tuple(spec.name for spec in LOGS), "log")


@dataclass(frozen=True)
class BenchmarkMergeParams(Params):
    """The benchmark's raw bags replayed as K robots in ``--mode global`` (``merge_replays``)."""

    folder: str = str(DATASETS / "slam-benchmark")  # NAME.bag or NAME.orig.bag beside NAME.relations
    robots: tuple[int, ...] = (2, 3, 4)  # K: contiguous segments, one robot each
    # the segments were logged at different times, so where they are at one tick says nothing
    # about their radio: it reaches across the building and every robot hears every other
    radio_range_m: float = positive(1000.0)
    on_error: str = one_of("skip", ("fail", "skip"))  # a bad bag message (see slam_accuracy)
    goal_error_m: float = positive(0.05)  # every committed merge within this of the truth
    goal_error_deg: float = positive(0.5)  # ... and this
    goal_decision_cpu_s: float = positive(1.0)  # every search and verification under this CPU time

    def check(self):
        require(len(self.robots) > 0 and all(k >= 2 for k in self.robots), "robots: counts of 2 or more")


@dataclass(frozen=True)
class MergePairsBenchParams(Params):
    data: str = str(DATASETS / "map-merging" / "halmstad-robot-maps")  # maps in the Halmstad layout
    strategies: tuple[str, ...] = tuple(STRATEGIES)  # the merge strategies tried
    pairs: MergePairsParams = nested(MergePairsParams)
    benchmark: BenchmarkMergeParams = nested(BenchmarkMergeParams)

    def check(self):
        _require_known("strategies", self.strategies, tuple(STRATEGIES), "strategy")


CHAOS_SCENARIOS = (
    "kill",
    "kill-mid-transfer",
    "kill-mid-negotiation",
    "kill-restart-20s",
    "restart-after-merge",
    "freeze-lockstep",
    "freeze-realtime",
    "orchestrator-kill",
    "partition",
    "late-joiner",
    "churn-10",
    "wrong-merge",
    "kernel-loss-30",
    "world-restart",
)


@dataclass(frozen=True)
class ChaosBenchParams(Params):
    runs: int = at_least(3, 1)  # seeds per scenario
    scenarios: tuple[str, ...] = CHAOS_SCENARIOS  # which of them

    def check(self):
        _require_known("scenarios", self.scenarios, CHAOS_SCENARIOS, "scenario")


@dataclass(frozen=True)
class HostileBenchParams(Params):
    """A clustered secure fleet with and without a hostile member (``bench hostile``)."""

    messages: int = at_least(100_000, 1)  # puts of the hostile member's campaign
    seed: int = at_least(1, 0)  # of the fleet's runs and of the campaign
    robots: int = at_least(3, 2)  # the fleet's robots, r1..rN (the attacker is one more)
    world: str = "area2"
    # sim s of each run (no coverage stop): 100,000 messages over 240 s are 42 a tick
    sim_s: float = positive(300.0)
    # real time at this speed: the scan rate says whether the agents keep up with their lidars,
    # the robot's question; 0: both runs in lockstep (repeatable, but the scan rate is then the
    # fleet's wall speed, which the attacker's own CPU shares on a small machine)
    speed: float = non_negative(1.0)
    # the campaign spreads over this share of the run's ticks, from the first one the attacker
    # hears: the attack lasts most of the run, however fast the machine runs it
    attack_share: float = within(0.8, 0.0, 1.0, lo_open=True)
    grace_s: float = positive(5.0)  # wall s from SIGTERM to SIGKILL of the attacker
    run_timeout_s: float = positive(1800.0)  # wall s a run may take before it is a hang
    ready_timeout_s: float = positive(120.0)  # wall s for the run's hub to come up


@dataclass(frozen=True)
class ViewBenchParams(Params):
    """The same real-time run without and with ``--view`` and a page's requests (``bench view``)."""

    world: str = "area2"
    robots: int = at_least(8, 1)
    speed: float = positive(1.0)  # real time: an agent that cannot keep up drops scans
    sim_s: float = positive(60.0)  # sim s of each run
    seed: int = at_least(1, 0)
    rounds: int = at_least(2, 1)  # pairs of runs, interleaved (plain, view; then view, plain; ...)
    # what the bench's page asks for besides the state: nothing (world), the first robot's map
    # (robot), or the largest cluster's merged map (cluster; the first robot's until one forms),
    # each once per new version, as the page does
    frame: str = one_of("cluster", ("world", "robot", "cluster"))
    run_timeout_s: float = positive(900.0)  # wall s a run may take before it is a hang
    ready_timeout_s: float = positive(120.0)  # wall s for the run to print its page's address


@dataclass(frozen=True)
class ExploreBenchParams(Params):
    """``bench explore``: lockstep runs of each fleet size in each world, per exploration
    strategy (``agent.robot.explore.strategy``), seeds 1..runs."""

    worlds: tuple[str, ...] = ("area2", "office")  # built-in names or floor-plan files
    robots: tuple[int, ...] = (1, 2, 4, 8, 16)  # fleet sizes; the speedup is over 1 robot (needs 1)
    runs: int = at_least(5, 1)  # seeds per world, fleet size and strategy
    strategies: tuple[str, ...] = EXPLORE_STRATEGIES  # the first is the default one
    parallel_runs: int = at_least(1, 1)  # runs at once (each is the world and N agents)
    # sim s a run may last (run.max_sim_time_s of its runs): one robot maps 95 % of office in
    # about 2000 s
    max_sim_time_s: float = positive(3600.0)
    run_timeout_s: float = positive(14400.0)  # wall s a run may take before it is stopped
    stop_grace_s: float = positive(60.0)  # wall s a stopped run has to stop its fleet and report
    # idle: a robot that neither moves idle_still_m nor turns idle_still_rad for longer than
    # idle_window_s before the coverage target (the run's until_coverage)
    idle_window_s: float = positive(5.0)
    idle_still_m: float = positive(0.02)
    idle_still_rad: float = positive(0.02)

    def check(self):
        require(len(self.worlds) > 0, "worlds: name at least one world")
        require(len(set(self.worlds)) == len(self.worlds), "worlds: each world once")
        require(len(self.robots) > 0 and min(self.robots) >= 1, "robots: fleet sizes of 1 or more")
        require(list(self.robots) == sorted(set(self.robots)), "robots: increasing fleet sizes, each once")
        _require_known("strategies", self.strategies, EXPLORE_STRATEGIES, "strategy")
        require(len(set(self.strategies)) == len(self.strategies), "strategies: each strategy once")


@dataclass(frozen=True)
class BenchParams(Params):
    slam: SlamBenchParams = nested(SlamBenchParams)
    thesis: ThesisBenchParams = nested(ThesisBenchParams)
    alpha: AlphaBenchParams = nested(AlphaBenchParams)
    slam_accuracy: SlamAccuracyBenchParams = nested(SlamAccuracyBenchParams)
    merge_pairs: MergePairsBenchParams = nested(MergePairsBenchParams)
    chaos: ChaosBenchParams = nested(ChaosBenchParams)
    hostile: HostileBenchParams = nested(HostileBenchParams)
    view: ViewBenchParams = nested(ViewBenchParams)
    explore: ExploreBenchParams = nested(ExploreBenchParams)
