"""The tree of a whole run (``FleetParams``: the run, world, agent and score sections of a
params file) and how a command builds it: defaults, then the command's own defaults (a
replay's), then ``--params FILE``, then the flags given."""

from __future__ import annotations

import math
from dataclasses import dataclass

from agent.params import AgentParams
from orchestrator.bench.params import BenchParams
from orchestrator.scoring.params import ScoringParams
from protocol.flags import with_flags
from protocol.params import (
    Params,
    as_dict,
    at_least,
    load_sections,
    nested,
    one_of,
    overlaid,
    positive,
    require,
    within,
    write_params_file,
)
from protocol.run import RunParams
from worldsim.params import WorldParams

FLEET_SECTIONS = ("run", "world", "agent", "score", "report", "record", "view")

# `clusterslam run`'s own defaults over the tree's: the fleet it starts runs in lockstep
RUN_DEFAULTS = {"run": {"lockstep": True}}
# `clusterslam replay`'s: in lockstep too, one robot, no merging, driven by the log, the whole
# log, and sparse map snapshots (a replay has no coverage to sample: at 2 s a sparse log's
# snapshots cost a fifth of the agent's CPU)
REPLAY_DEFAULTS = {
    "run": {"robots": 1, "lockstep": True, "max_sim_time_s": math.inf, "map_every_s": 30.0},
    "agent": {"meeting": {"mode": "single"}, "robot": {"drive": False}},
}


@dataclass(frozen=True)
class ReportParams(Params):
    """How the charts of a run's and a bench's report.html are drawn (matplotlib, Agg)."""

    chart_width_in: float = positive(8.0)  # a chart's width (inches)
    chart_height_in: float = positive(3.4)  # a chart's height (inches), per panel
    chart_dpi: int = at_least(110, 30)  # pixels per inch of the PNGs


@dataclass(frozen=True)
class RecordParams(Params):
    """How ``--record FILE.mcap`` writes the run (``orchestrator/recorder.py``)."""

    # messages the zenoh callbacks hand the writer thread ahead of it; beyond, dropped and counted
    queue_messages: int = at_least(10_000, 1)
    compression: str = one_of("zstd", ("zstd", "lz4", "none"))  # of the MCAP chunks
    chunk_bytes: int = at_least(1024 * 1024, 1024)  # MCAP chunk size (the unit a reader seeks to)
    # sim s between a cluster's merged maps (/clusters/rK/map): fusing 4 members' 720 x 540
    # grids costs ~0.1 s of the orchestrator's CPU
    cluster_map_every_s: float = positive(10.0)


@dataclass(frozen=True)
class ViewParams(Params):
    """The live page of ``run --view``, ``replay --view`` and ``clusterslam view``
    (``orchestrator/view``), served by the orchestrator's own process."""

    # where it listens: loopback unless asked; port 0 lets the OS choose a free one (printed at
    # the start): several runs and tests share this machine, and a fixed port would refuse the
    # second of them
    host: str = "127.0.0.1"
    port: int = within(0, 0, 65535)
    poll_hz: float = within(4.0, 0.5, 30.0)  # the page asks for the run's state this often (wall)
    trail_s: float = positive(60.0)  # sim s of each robot's trail
    trail_points: int = at_least(150, 2)  # points of a trail at most (evenly thinned)
    timeline_entries: int = at_least(400, 1)  # timeline entries a page gets per answer at most
    # wall s between two encodings of one map or cluster image at least (a page asking sooner
    # gets the last one): 8 robots' snapshots change a cluster's merged map every quarter second
    image_every_s: float = positive(1.0)
    # wall s `clusterslam view` waits to hear a process of the fleet before it gives up
    attach_timeout_s: float = positive(5.0)

    def check(self):
        require(
            self.host.strip() == self.host and self.host != "",
            f"host: expected an address, got {self.host!r}",
        )


@dataclass(frozen=True)
class FleetParams(Params):
    """Everything one run is made of, one field per section of its params file."""

    run: RunParams = nested(RunParams)
    world: WorldParams = nested(WorldParams)
    agent: AgentParams = nested(AgentParams)
    score: ScoringParams = nested(ScoringParams)
    report: ReportParams = nested(ReportParams)
    record: RecordParams = nested(RecordParams)
    view: ViewParams = nested(ViewParams)

    def sections(self) -> dict[str, Params]:
        return {name: getattr(self, name) for name in FLEET_SECTIONS}


def fleet_defaults(replay: bool = False) -> FleetParams:
    """The tree a ``run`` (or, with ``replay``, a ``replay``) starts from."""
    return overlaid(FleetParams(), REPLAY_DEFAULTS if replay else RUN_DEFAULTS)


def fleet_params(args, flags, replay: bool = False) -> FleetParams:
    """The tree of a command: its defaults, ``args.params`` over them, the flags over that.
    ParamsError (one line, naming the file and the field) on a bad file or value."""
    sections = fleet_defaults(replay).sections()
    if getattr(args, "params", None) is not None:
        sections = load_sections(args.params, sections)
    return FleetParams(**with_flags(sections, args, flags))


def write_fleet_params(path, params: FleetParams) -> None:
    """The run folder's params file: ``--params`` takes it back and repeats the run."""
    write_params_file(path, as_dict(params))


def bench_params(args, flags) -> tuple[FleetParams, BenchParams]:
    """The runs' tree and the bench's own params of a ``bench`` command, built as
    ``fleet_params`` builds a run's (the file's bench section included)."""
    sections = {**fleet_defaults().sections(), "bench": BenchParams()}
    if getattr(args, "params", None) is not None:
        sections = load_sections(args.params, sections)
    sections = with_flags(sections, args, flags)
    bench = sections.pop("bench")
    return FleetParams(**sections), bench


def write_bench_params(path, fleet: FleetParams, bench: BenchParams) -> None:
    """A bench folder's params file: ``--params`` takes it back and repeats the bench."""
    write_params_file(path, {**as_dict(fleet), "bench": as_dict(bench)})
