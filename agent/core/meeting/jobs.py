"""The heavy part of a meeting, as jobs the shell runs (and times) outside the tick loop.

A ``MergeJob`` holds everything one decision needs, so ``run_merge_job`` is a pure function
of it, the params and a seeded generator (safe to run in another thread or process):

- ``propose`` (the pair's proposer, on the peer's exchange bundle): in 'clustered' mode,
  the gated search around the ``prior`` its probe's localization gave (the thesis localizes
  once per meeting, Algorithm 1 lines 4-6); without one, partial localization of the peer
  in my map (``peer_localization.localize_peer`` from my sighting and the bundle's scans) first, and
  an unusable fix ends the job, no merge is tried (thesis Table 4.1, line 6). In 'basic'
  and 'global' mode, the search over the whole transform space, no prior.
- ``localize`` (the pair's proposer in 'clustered' mode, on the peer's ``ScanProbe``, before
  any map travels): the same partial localization alone; only a usable fix (its
  ``meeting_prior`` in the result) leads on to the data exchange (thesis 4.1: a robot that
  cannot localize its peer ignores the meeting).
- ``verify`` (the addressee of a proposal): the strategy's verdict on the proposed
  transform, from my current map and the proposer's map of its bundle, no search.
- ``recheck`` (an end of a committed edge, ``agent.core.meeting.recheck``): the same verdict
  on the edge's transform, from my current map and the other end's latest shared map, and
  (``recheck.realign``) the best transform near it on those maps with its verdict.

The coordinator issues jobs with ``new_job`` and keeps them in its ``JobBook`` until their
results come back (``meeting_job_done``); a result of a job it does not hold is ignored.

Frames: ``a`` is my map frame, ``b`` the peer's; ``T_a_b`` maps the peer's map into mine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.align.strategies import STRATEGIES, MeetingPrior, MergeDecision, Refinement, refined
from agent.core.meeting.cluster import MergeEvidence as EdgeEvidence
from agent.core.meeting.params import MeetingParams
from agent.core.meeting.peer_localization import PeerFix, Sighting, localize_peer, meeting_prior
from agent.core.meeting.step import Group, Step
from agent.core.slam.mapping import LogOddsGrid
from agent.core.slam.matching.scan_matcher import LikelihoodField
from protocol.grid import GridGeometry
from protocol.peer import ExchangeBundle, MergePropose

PROPOSE, LOCALIZE, VERIFY, RECHECK = "propose", "localize", "verify", "recheck"


@dataclass(frozen=True)
class Localization:
    """What localizing a peer takes: my ``sighting`` of it, its scans (oldest first, poses in
    its map frame) and its pose ``T_b_B`` at the last of them."""

    sighting: Sighting
    peer_scans: tuple  # agent.core.meeting.peer_localization.PeerScan
    T_b_B: tuple


@dataclass(frozen=True, eq=False)
class MergeJob:
    """One decision for robot ``me`` about ``peer``. ``my_map`` / ``peer_map``: ROS int8
    occupancy with their geometries (each in its own map frame). ``propose`` jobs in
    'clustered' mode carry my ``grid`` and its likelihood ``field`` and the ``localization``
    inputs; ``verify`` jobs carry the ``proposal`` and ``T_a_b`` it proposes (as T_me_peer),
    ``recheck`` jobs the edge's ``T_a_b`` (as T_me_peer). ``my_path``: where I have been,
    for the verdict's wall contradictions (``align.strategies.VerdictParams.observed_within_m``)."""

    job_id: int
    kind: str  # PROPOSE, LOCALIZE, VERIFY or RECHECK
    me: str
    peer: str
    strategy: str  # 'basic' or 'clustered'
    my_map: np.ndarray
    my_geometry: GridGeometry
    peer_map: np.ndarray
    peer_geometry: GridGeometry
    grid: LogOddsGrid | None = None
    field: LikelihoodField | None = None
    localization: Localization | None = None
    proposal: MergePropose | None = None
    T_a_b: tuple | None = None
    prior: MeetingPrior | None = None  # clustered proposals: the probe's localization
    # rechecks: where the re-alignment's search is centred (the edge carried by its anchors,
    # ``anchors.anchored``; None: at T_a_b)
    T_centre_a_b: tuple | None = None
    my_path: np.ndarray | None = None  # [n, 2] m, my map frame: my SLAM nodes' positions (the verdict's)


@dataclass(frozen=True, eq=False)
class JobResult:
    """What a job found: the localization ``fix`` (clustered proposals), the strategy's
    ``decision`` (None when no search or verification ran), whether the merge is
    ``accepted`` and a one-line ``reason``; a usable localization's ``prior``."""

    job_id: int
    fix: PeerFix | None
    decision: MergeDecision | None
    accepted: bool
    reason: str
    prior: MeetingPrior | None = None
    out_of_memory: bool = False  # the job could not run: the maps it was given cost too much
    refinement: Refinement | None = None  # a recheck's re-alignment of the edge (``recheck.realign``)

    @property
    def localized(self) -> bool:
        return self.fix is None or self.fix.usable


@dataclass(frozen=True, eq=False)
class JobBook(Group):
    """The jobs I issued whose results I wait for."""

    in_flight: dict = field(default_factory=dict)  # job id -> (kind, peer)
    next_id: int = 0


def bundle_map(bundle: ExchangeBundle | None) -> tuple[np.ndarray, GridGeometry] | None:
    """The map of a peer's bundle (int8 occupancy, its geometry), None without a bundle."""
    if bundle is None:
        return None
    geometry = GridGeometry(bundle.resolution, bundle.origin[0], bundle.origin[1], *bundle.occupancy.shape)
    return bundle.occupancy, geometry


def new_job(step: Step, kind: str, peer: str, peer_map: tuple | None, **inputs) -> int:
    """Issue a job about ``peer`` on my map and ``peer_map`` (int8 occupancy, its geometry; a
    localize job has none: one unknown cell stands in); ``inputs`` are the kind's fields of
    ``MergeJob``. Its job id."""
    my_map, my_geometry = step.my_map()
    if peer_map is None:
        peer_map = (np.full((1, 1), -1, np.int8), GridGeometry(my_geometry.resolution, 0.0, 0.0, 1, 1))
    peer_map, peer_geometry = peer_map
    book = step.jobs
    job = MergeJob(
        job_id=book.next_id,
        kind=kind,
        me=step.me,
        peer=peer,
        strategy=step.params.mode,
        my_map=my_map,
        my_geometry=my_geometry,
        peer_map=peer_map,
        peer_geometry=peer_geometry,
        my_path=np.asarray(step.slam.map_drawn[:, :2], float),
        **inputs,
    )
    book.in_flight[job.job_id] = (kind, peer)
    book.next_id += 1
    step.new_jobs.append(job)
    return job.job_id


def edge_evidence(decision: MergeDecision | None, strategy: str, resolution_m: float) -> EdgeEvidence:
    """A strategy's evidence as a cluster edge carries it: omega, the picture distance in
    cells and the overlap in cells (zeros without a decision)."""
    if decision is None:
        return EdgeEvidence(0.0, 0.0, 0, strategy)
    evidence = decision.evidence
    omega = (
        min(max(float(evidence.acceptance_index), 0.0), 1.0)
        if math.isfinite(evidence.acceptance_index)
        else 0.0
    )
    psi = evidence.picture_distance_m / resolution_m
    overlap = evidence.overlap_m2 / (resolution_m * resolution_m)
    return EdgeEvidence(
        omega,
        psi if math.isfinite(psi) and psi >= 0.0 else 0.0,
        int(round(overlap)) if math.isfinite(overlap) and overlap >= 0.0 else 0,
        strategy,
    )


def strategy_params(strategy: str, params: MeetingParams):
    return {"basic": params.basic, "clustered": params.clustered, "global": params.global_search}[strategy]


def _localize(job: MergeJob, params: MeetingParams, rng: np.random.Generator) -> PeerFix:
    localization = job.localization
    return localize_peer(
        job.grid, job.field, localization.sighting, localization.peer_scans, params.peerloc, rng
    )


def _result(
    job: MergeJob, reason: str, fix: PeerFix | None = None, decision: MergeDecision | None = None
) -> JobResult:
    """The result of ``job``: accepted as ``decision`` is, a rejection without one."""
    accepted = decision is not None and decision.accepted
    return JobResult(job_id=job.job_id, fix=fix, decision=decision, accepted=accepted, reason=reason)


def _not_localized(job: MergeJob, fix: PeerFix) -> JobResult:
    return _result(job, f"peer not localized: {fix.reason}", fix)


def _propose(job: MergeJob, params: MeetingParams, rng: np.random.Generator) -> JobResult:
    strategy = STRATEGIES[job.strategy]
    fix, prior = None, job.prior
    if job.strategy == "clustered" and prior is None:
        fix = _localize(job, params, rng)
        if not fix.usable:
            return _not_localized(job, fix)
        prior = meeting_prior(fix, job.localization.T_b_B, params.peerloc)
    try:
        decision = strategy.propose(
            job.my_map,
            job.my_geometry,
            job.peer_map,
            job.peer_geometry,
            prior,
            strategy_params(job.strategy, params),
            rng,
            job.my_path,
        )
    except ValueError as err:
        return _result(job, f"{job.strategy}: {err}", fix)
    return _result(job, decision.reason, fix, decision)


def _verify(job: MergeJob, params: MeetingParams) -> JobResult:
    decision = STRATEGIES[job.strategy].verify(
        job.my_map,
        job.my_geometry,
        job.peer_map,
        job.peer_geometry,
        np.asarray(job.T_a_b, float),
        strategy_params(job.strategy, params),
        job.my_path,
    )
    return _result(job, decision.reason, decision=decision)


def _recheck(job: MergeJob, params: MeetingParams, rng: np.random.Generator) -> JobResult:
    result = _verify(job, params)
    if not params.recheck.realign:
        return result
    refinement = refined(
        job.my_map,
        job.my_geometry,
        job.peer_map,
        job.peer_geometry,
        job.T_a_b,
        params.recheck.refine,
        strategy_params(job.strategy, params).verdict,
        rng,
        job.my_path,
        job.T_centre_a_b,
    )
    return replace(result, refinement=refinement)


def _localize_only(job: MergeJob, params: MeetingParams, rng: np.random.Generator) -> JobResult:
    fix = _localize(job, params, rng)
    if not fix.usable:
        return _not_localized(job, fix)
    return JobResult(
        job_id=job.job_id,
        fix=fix,
        decision=None,
        accepted=True,
        reason="peer localized",
        prior=meeting_prior(fix, job.localization.T_b_B, params.peerloc),
    )


def run_merge_job(job: MergeJob, params: MeetingParams, rng: np.random.Generator) -> JobResult:
    """Run ``job`` (see the module docstring). Never raises on what the maps hold: a map the
    strategy cannot use (e.g. no walls yet) gives a rejection with the strategy's reason, one
    too large to work on a rejection that says it ran ``out_of_memory``."""
    try:
        if job.kind == PROPOSE:
            return _propose(job, params, rng)
        if job.kind == LOCALIZE:
            return _localize_only(job, params, rng)
        if job.kind == VERIFY:
            return _verify(job, params)
        if job.kind == RECHECK:
            return _recheck(job, params, rng)
    except ValueError as err:
        return _result(job, f"{job.strategy}: {err}")
    except MemoryError as err:
        return replace(_result(job, f"{job.strategy}: out of memory ({err})"), out_of_memory=True)
    raise ValueError(f"run_merge_job: unknown job kind {job.kind!r}")
