"""One robot's SLAM step: scan-to-submap tracking, loop closure and a pose graph (pure: no
clock, no RNG, no I/O; after Hess et al. 2016, "Real-time loop closure in 2D LIDAR SLAM").

``slam_step(state, ranges, angles, range_max, odom_pose, params)`` returns a new
``SlamState``; the previous state stays valid and unchanged (its arrays are read-only and
never written, the new state shares the ones that did not change).

Frames: the map frame is the odometry frame at the first scan; ``pose`` is T_map_robot,
the laser sits at the robot origin. Tracking runs in a *local* frame that starts equal to
the map frame and is never corrected (it drifts smoothly); the pose graph supplies
``T_map_local``.

Per scan:
1. Tracking (``tracking``): predict from odometry, match the scan to the older active
   submap, fall back to the prediction when nothing matches.
2. When the robot has moved or turned enough since the last node, and the match was good
   (or the scan sees only unmapped ground), the scan becomes a *node*: it goes into the
   active submaps (``submaps``) and into the map-frame grid (see below), and joins the pose graph
   (``pose_graph``) with what tracking measured.
3. Loop closure (``loop_closure``): the node is searched for in older finished submaps
   nearby; verified matches become robust constraints.
4. When new loop constraints wait and the graph's schedule allows (``GraphParams``), the
   graph is solved, ``T_map_local`` follows the newest node, and if any node moved more
   than the redraw tolerance from where its scan was drawn (``drawn``), the map-frame grid
   is repainted (``render``): the submaps holding such a node, and those that took scans
   since, at their new poses; the others stay where they were drawn.

The map-frame grid is built when read (``SlamState.grid``): the new nodes' scans drawn in,
or, after a solve that moved the map or when more than ``SlamParams.max_pending_draws`` scans wait, the
repaint of step 4. A robot that reads it at every scan gets what eager drawing gives; one
that reads it now and then (a log replay: maps for snapshots and merges) skips the copies
and renders in between (on fr-campus half of the SLAM's CPU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import NamedTuple

import numpy as np

from agent.core.slam.appendlog import AppendLog
from agent.core.slam.loop_closure import LoopParams, closed_loops
from agent.core.slam.mapping import LogOddsGrid, ScanFootprint, apply_footprints, scan_footprint
from agent.core.slam.matching.scan_matcher import (
    LikelihoodField,
    MatchParams,
    field_from_grid,
    refreshed_field,
    scan_points,
)
from agent.core.slam.pose_graph import (
    GraphParams,
    SlamGraph,
    due,
    first_graph,
    frozen,
    solved,
    with_loops,
    with_node,
    with_submap,
)
from agent.core.slam.render import Canvas, Part, painted, repainted
from agent.core.slam.submaps import Submap, SubmapParams, active, new_submap, submap_correction
from agent.core.slam.submaps import with_node as submaps_with_node
from agent.core.slam.tracking import (
    Prediction,
    TrackingParams,
    odometry_agrees,
    predict,
    track,
    voxel_filtered,
)
from protocol.grid import GridGeometry
from protocol.params import Params, nested, non_negative, positive
from protocol.se2 import between, compose, inverse


@dataclass(frozen=True)
class SlamParams(Params):
    """SLAM settings; the components hold their own."""

    min_range_m: float = non_negative(0.1)  # beams shorter than this are ignored (self-hits), m
    # readings beyond this count as no return (real lasers see far; far endpoints cost time and
    # add little), m
    max_range_m: float = positive(50.0)
    insert_min_distance_m: float = non_negative(0.2)  # a new node once moved this far since the last node, m
    insert_min_rotation_rad: float = non_negative(0.2)  # ... or turned this much since it, rad
    node_voxel_m: float = positive(0.1)  # a node keeps one endpoint per voxel for loop search, m
    # after a solve a submap is repainted only if one of its nodes moved a point
    # ``redraw_reach_m`` from it more than this, m
    redraw_tolerance_m: float = non_negative(0.025)
    redraw_reach_m: float = non_negative(10.0)  # the lever arm of a node's turn in that test, m
    # scans drawn into a map nobody read; one more and the next read repaints it instead
    max_pending_draws: int = non_negative(4)
    tracking: TrackingParams = nested(TrackingParams)
    submaps: SubmapParams = nested(SubmapParams)
    loop: LoopParams = nested(LoopParams)
    graph: GraphParams = nested(GraphParams)

    @property
    def matching(self) -> MatchParams:
        return self.tracking.matching


@dataclass(frozen=True)
class SlamState:
    """After a step: ``pose`` T_map_robot; ``odom_pose`` the odometry pose of that scan;
    the map-frame map as last materialized (``map_base``) and the new nodes' scans still to
    be drawn into it (``map_pending``: their footprints on its lattice, or None when the next
    read repaints it from the submaps instead); ``map_drawn`` [N, 3] the map poses at which
    the nodes' scans are, or will be, drawn; ``map_canvas`` the unclamped sum of the submaps
    as last rendered (None before the first render); ``local_pose`` T_local_robot;
    ``T_map_local``; ``odom_anchor`` the odometry and local poses [2, 3] at the last scan
    whose odometry moved and agreed with its match (``tracking.odometry_agrees``), or the
    second of two in a row that did not; ``anchor_held`` the last scan that moved did not
    agree and so did not anchor; ``submaps`` every submap (the last one or two are active);
    ``tracking_field`` the likelihood field of the submap tracking matches against;
    ``graph`` the pose graph; ``trajectory_log`` per scan (node, T_node_scan); ``params``
    the settings it was made with; ``match_quality`` of this step's match (nan on the first
    scan); ``lost_travel_m`` odometry distance since the last good match; counters of scans
    seen, nodes inserted, rejected matches (odometry used instead) and correlative searches
    run.

    The map is materialized when first read (``grid``, ``canvas``, ``drawn``; ``field`` its
    likelihood field), so a robot that reads it now and then (a log replay) neither copies
    the map for every node nor renders it after every solve; one that reads it at every scan
    (exploration) gets the same map as if it were drawn eagerly. ``map_geometry`` is the
    geometry as last materialized, without materializing."""

    pose: np.ndarray
    odom_pose: np.ndarray
    map_base: LogOddsGrid
    map_drawn: np.ndarray
    map_pending: tuple[ScanFootprint, ...] | None
    map_canvas: Canvas | None
    local_pose: np.ndarray
    T_map_local: np.ndarray
    odom_anchor: np.ndarray
    anchor_held: bool
    submaps: tuple[Submap, ...]
    tracking_field: LikelihoodField
    graph: SlamGraph
    trajectory_log: AppendLog
    params: SlamParams
    match_quality: float
    lost_travel_m: float
    scans: int
    inserted: int
    rejected: int
    searched: int

    @cached_property
    def _map(self) -> tuple[LogOddsGrid, Canvas | None, np.ndarray]:
        return _materialized(
            self.map_base,
            self.map_pending,
            self.map_canvas,
            self.map_drawn,
            self.submaps,
            self.graph,
            self.params,
        )

    @property
    def grid(self) -> LogOddsGrid:
        """The map (map frame)."""
        return self._map[0]

    @property
    def canvas(self) -> Canvas | None:
        """The unclamped sum of the submaps the map was last rendered from."""
        return self._map[1]

    @property
    def drawn(self) -> np.ndarray:
        """[N, 3] the map poses at which the nodes' scans are in ``grid``."""
        return self._map[2]

    @property
    def map_geometry(self) -> GridGeometry:
        """The map's geometry as last materialized (a read of ``grid`` may grow it)."""
        return self._map[0].geometry if "_map" in self.__dict__ else self.map_base.geometry

    @property
    def matching(self) -> MatchParams:
        return self.params.matching

    @property
    def T_map_odom(self) -> np.ndarray:
        return compose(self.pose, inverse(self.odom_pose))

    @property
    def last_insert_pose(self) -> np.ndarray:
        """T_local_robot of the newest node."""
        return self.graph.node_local[-1]

    @property
    def loops(self) -> int:
        """Loop-closure constraints accepted so far."""
        return self.graph.loops

    @cached_property
    def field(self) -> LikelihoodField:
        return field_from_grid(self.grid, self.matching)

    def trajectory(self) -> np.ndarray:
        """[scans, 3] T_map_robot of every scan so far, at the graph's current node poses
        (what the robot now believes; ``pose`` was its belief at each scan's time)."""
        log = self.trajectory_log.array()
        return compose(self.graph.node_map[log[:, 0].astype(np.int64)], log[:, 1:])


def _checked(ranges, angles, range_max, odom_pose):
    ranges = np.asarray(ranges, float)
    angles = np.asarray(angles, float)
    odom = np.asarray(odom_pose, float)
    if ranges.ndim != 1 or ranges.shape != angles.shape:
        raise ValueError(
            f"slam_step: ranges {ranges.shape} and angles {angles.shape} must be equal 1-D shapes"
        )
    if not (math.isfinite(range_max) and range_max > 0.0):
        raise ValueError(f"slam_step: range_max must be finite and > 0, got {range_max}")
    if np.isnan(ranges).any() or (ranges < 0.0).any():
        raise ValueError("slam_step: ranges must be >= 0 and not NaN (+inf means no return)")
    if not np.isfinite(angles).all():
        raise ValueError("slam_step: beam angles must be finite")
    if odom.shape != (3,) or not np.isfinite(odom).all():
        raise ValueError(f"slam_step: odom_pose must be 3 finite numbers (x, y, theta), got {odom_pose!r}")
    return np.minimum(ranges, range_max), angles, odom


def _first_state(ranges, angles, range_max, odom, points, params: SlamParams) -> SlamState:
    blank = new_submap(odom, 0, params.submaps)
    footprint = scan_footprint(blank.grid.geometry, odom, ranges, angles, range_max, params.submaps.mapping)
    submaps, _ = submaps_with_node((blank,), footprint, 0, odom, params.submaps)
    graph = with_submap(first_graph(odom, voxel_filtered(points, params.node_voxel_m)), odom)
    pose = frozen(odom)
    return SlamState(
        pose=pose,
        odom_pose=pose,
        map_base=submaps[0].grid,
        map_drawn=frozen([odom]),
        map_pending=(),
        map_canvas=None,
        local_pose=pose,
        T_map_local=frozen(np.zeros(3)),
        odom_anchor=frozen([odom, odom]),
        anchor_held=False,
        submaps=submaps,
        tracking_field=field_from_grid(submaps[0].grid, params.matching),
        graph=graph,
        trajectory_log=AppendLog(4).appended([0.0, 0.0, 0.0, 0.0]),
        params=params,
        match_quality=math.nan,
        lost_travel_m=0.0,
        scans=1,
        inserted=1,
        rejected=0,
        searched=0,
    )


def _part(submaps: tuple[Submap, ...], graph: SlamGraph, i: int) -> Part:
    return submaps[i].grid, submap_correction(graph.submap_map[i], submaps[i].anchor)


def _painted_map(submaps: tuple[Submap, ...], graph: SlamGraph) -> Canvas:
    """The canvas of the even submaps (they hold every node once) at the graph's poses."""
    return painted([_part(submaps, graph, i) for i in range(0, len(submaps), 2)])


def _repainted_map(
    canvas: Canvas | None, submaps: tuple[Submap, ...], graph: SlamGraph, drawn: np.ndarray, moved: np.ndarray
) -> tuple[Canvas, np.ndarray]:
    """(canvas, drawn poses) after a solve that ``moved`` [N] some nodes beyond the redraw
    tolerance: an even submap holding such a node, or whose grid changed since it was drawn,
    is drawn at the graph's pose (and its nodes' drawn poses become theirs); the others stay
    as they were drawn."""
    if canvas is None:
        return _painted_map(submaps, graph), graph.node_map
    drawn = drawn.copy()
    parts = []
    for k, i in enumerate(range(0, len(submaps), 2)):
        submap = submaps[i]
        nodes = slice(submap.first_node, submap.first_node + submap.nodes)
        if k < len(canvas.parts) and canvas.parts[k][0] is submap.grid and not moved[nodes].any():
            parts.append(canvas.parts[k])
        else:
            parts.append(_part(submaps, graph, i))
            drawn[nodes] = graph.node_map[nodes]
    return repainted(canvas, parts), frozen(drawn)


def _redraw_offset(shift: np.ndarray, params: SlamParams) -> np.ndarray:
    """How far (m) a shift [..., 3] moves a point ``redraw_reach_m`` away: |xy| + reach |theta|."""
    shift = np.asarray(shift, float)
    return np.hypot(shift[..., 0], shift[..., 1]) + np.abs(shift[..., 2]) * params.redraw_reach_m


def _moved(drawn: np.ndarray, graph: SlamGraph, params: SlamParams) -> np.ndarray:
    """bool [N]: the nodes whose scans the graph has moved beyond the redraw tolerance from
    the map poses ``drawn`` [N, 3] they were drawn at."""
    return _redraw_offset(between(drawn, graph.node_map).reshape(-1, 3), params) > params.redraw_tolerance_m


def _materialized(
    base: LogOddsGrid,
    pending: tuple[ScanFootprint, ...] | None,
    canvas: Canvas | None,
    drawn: np.ndarray,
    submaps: tuple[Submap, ...],
    graph: SlamGraph,
    params: SlamParams,
) -> tuple[LogOddsGrid, Canvas | None, np.ndarray]:
    """(map, canvas, drawn poses): ``base`` with the ``pending`` footprints drawn in, or,
    when ``pending`` is None, the map repainted from the submaps where they moved or
    changed (``_repainted_map``)."""
    if pending is not None:
        return apply_footprints(base, pending, params.submaps.mapping)[0], canvas, drawn
    canvas, drawn = _repainted_map(canvas, submaps, graph, drawn, _moved(drawn, graph, params))
    return canvas.clamped(params.submaps.mapping.clamp_logodds), canvas, drawn


class MapSoFar(NamedTuple):
    """The map-frame map a step builds on (``SlamState``'s fields of the same names)."""

    map_base: LogOddsGrid
    map_pending: tuple[ScanFootprint, ...] | None
    map_canvas: Canvas | None
    map_drawn: np.ndarray


def _map_now(state: SlamState) -> MapSoFar:
    """The map to build on: the materialized map if it was read."""
    if "_map" in state.__dict__:
        grid, canvas, drawn = state._map
        return MapSoFar(map_base=grid, map_pending=(), map_canvas=canvas, map_drawn=drawn)
    return MapSoFar(
        map_base=state.map_base,
        map_pending=state.map_pending,
        map_canvas=state.map_canvas,
        map_drawn=state.map_drawn,
    )


def _map_footprint(
    lattice: GridGeometry,
    footprint: ScanFootprint,
    T_map_local,
    local,
    ranges,
    angles,
    range_max,
    params: SlamParams,
) -> tuple[ScanFootprint, np.ndarray]:
    """The node's scan as a footprint on the map's ``lattice``, and the map pose it is drawn
    at. When ``T_map_local`` is within the redraw tolerance of a whole-cell shift, the local
    ``footprint`` is reused, shifted; else the scan is traced at T_map_local * local."""
    res = footprint.lattice.resolution
    cells = np.rint(np.asarray(T_map_local[:2]) / res)
    off = _redraw_offset([*(np.asarray(T_map_local[:2]) - cells * res), float(T_map_local[2])], params)
    if off <= params.redraw_tolerance_m:
        lat = footprint.lattice
        shifted = replace(
            footprint,
            lattice=GridGeometry(res, lat.origin_x + cells[0] * res, lat.origin_y + cells[1] * res, 1, 1),
        )
        return shifted, compose([cells[0] * res, cells[1] * res, 0.0], local)
    T_map_robot = compose(T_map_local, local)
    return scan_footprint(
        lattice, T_map_robot, ranges, angles, range_max, params.submaps.mapping
    ), T_map_robot


class NodeAdded(NamedTuple):
    """What a new node changes in the state (``SlamState``'s fields of the same names)."""

    submaps: tuple[Submap, ...]
    tracking_field: LikelihoodField
    map_base: LogOddsGrid
    map_pending: tuple[ScanFootprint, ...] | None
    map_canvas: Canvas | None
    map_drawn: np.ndarray
    graph: SlamGraph
    T_map_local: np.ndarray


def _node_added(
    state: SlamState, local: np.ndarray, ranges, angles, range_max, points, params: SlamParams
) -> NodeAdded:
    """The state's parts once the scan at ``local`` became a node."""
    node = state.graph.nodes
    T_map_local = state.T_map_local
    T_map_robot = compose(T_map_local, local)
    tracked = active(state.submaps, params.submaps)[0]
    footprint = scan_footprint(
        state.submaps[tracked].grid.geometry, local, ranges, angles, range_max, params.submaps.mapping
    )
    submaps, changed = submaps_with_node(state.submaps, footprint, node, local, params.submaps)
    now_tracked = active(submaps, params.submaps)[0]
    if now_tracked == tracked:
        tracking_field = refreshed_field(
            state.tracking_field, submaps[tracked].grid, changed, params.matching
        )
    else:
        tracking_field = field_from_grid(submaps[now_tracked].grid, params.matching)
    base, pending, canvas, drawn = _map_now(state)
    if pending is not None and len(pending) < params.max_pending_draws:
        drawing, drawn_pose = _map_footprint(
            base.geometry, footprint, T_map_local, local, ranges, angles, range_max, params
        )
        pending = pending + (drawing,)
    else:
        pending, drawn_pose = None, T_map_robot
    graph = state.graph
    for _ in range(len(submaps) - len(state.submaps)):
        graph = with_submap(graph, T_map_robot)
    own = [
        i for i, submap in enumerate(submaps) if submap.first_node <= node < submap.first_node + submap.nodes
    ]
    graph = with_node(
        graph,
        local,
        T_map_robot,
        voxel_filtered(points, params.node_voxel_m),
        [(i, submaps[i].anchor) for i in own],
        params.graph,
    )
    graph = with_loops(
        graph,
        closed_loops(
            graph, submaps, node, own, params.submaps.nodes_per_submap, params.loop, params.matching
        ),
        params.graph,
    )
    drawn = frozen(np.vstack([drawn, drawn_pose]))
    if due(graph, params.graph):
        graph = solved(graph, params.graph)
        T_map_local = frozen(compose(graph.node_map[-1], inverse(local)))
        if _moved(drawn, graph, params).any():
            pending = None  # the next read repaints where the solve moved the map
    return NodeAdded(
        submaps=submaps,
        tracking_field=tracking_field,
        map_base=base,
        map_pending=pending,
        map_canvas=canvas,
        map_drawn=drawn,
        graph=graph,
        T_map_local=T_map_local,
    )


def slam_step(
    state: SlamState | None, ranges, angles, range_max: float, odom_pose, params: SlamParams
) -> SlamState:
    """Process one scan. ``state`` is None for the first scan. ``ranges`` [k] m (a beam
    reading ``range_max`` or +inf had no return), ``angles`` [k] rad in the robot frame,
    ``odom_pose`` (x, y, theta) the odometry pose at capture time."""
    ranges, angles, odom = _checked(ranges, angles, range_max, odom_pose)
    range_max = min(range_max, params.max_range_m)
    ranges = np.minimum(ranges, range_max)
    usable = ranges >= params.min_range_m
    ranges, angles = ranges[usable], angles[usable]
    points = scan_points(ranges, angles, range_max)
    if state is None:
        return _first_state(ranges, angles, range_max, odom, points, params)

    prediction: Prediction = predict(
        state.odom_anchor[0], state.odom_anchor[1], state.odom_pose, state.local_pose, odom, params.tracking
    )
    tracked_submap = state.submaps[active(state.submaps, params.submaps)[0]]
    tracked = track(
        tracked_submap.grid, state.tracking_field, points, prediction, state.lost_travel_m, params.tracking
    )
    local = frozen(tracked.pose if tracked.pose is not None else prediction.pose)
    good = tracked.pose is not None and tracked.quality >= params.tracking.good_match_quality
    lost_travel_m = 0.0 if good else state.lost_travel_m + prediction.driven_m

    moved = between(state.last_insert_pose, local)
    far_enough = (
        math.hypot(moved[0], moved[1]) >= params.insert_min_distance_m
        or abs(moved[2]) >= params.insert_min_rotation_rad
    )
    # A scan that contradicts the map stays out of it; one that sees only new ground goes in.
    if far_enough and (good or tracked.mapped < params.tracking.min_match_points):
        submaps, tracking_field, base, pending, canvas, drawn, graph, T_map_local = _node_added(
            state, local, ranges, angles, range_max, points, params
        )
        inserted = state.inserted + 1
        log = state.trajectory_log.appended([graph.nodes - 1, 0.0, 0.0, 0.0])
    else:
        submaps, tracking_field, graph = state.submaps, state.tracking_field, state.graph
        base, pending, canvas, drawn = _map_now(state)
        T_map_local, inserted = state.T_map_local, state.inserted
        log = state.trajectory_log.appended([graph.nodes - 1, *between(graph.node_local[-1], local)])
    # A scan odometry disagrees with does not anchor; two in a row: odometry changed for good.
    held = (
        prediction.live and not state.anchor_held and not odometry_agrees(prediction, local, params.tracking)
    )
    anchored = prediction.live and not held
    anchor = frozen([odom, local]) if anchored else state.odom_anchor
    return SlamState(
        pose=frozen(compose(T_map_local, local)),
        odom_pose=frozen(odom),
        map_base=base,
        map_drawn=drawn,
        map_pending=pending,
        map_canvas=canvas,
        local_pose=local,
        T_map_local=T_map_local,
        odom_anchor=anchor,
        anchor_held=held if prediction.live else state.anchor_held,
        submaps=submaps,
        tracking_field=tracking_field,
        graph=graph,
        trajectory_log=log,
        params=params,
        match_quality=tracked.quality,
        lost_travel_m=lost_travel_m,
        scans=state.scans + 1,
        inserted=inserted,
        rejected=state.rejected + int(tracked.pose is None),
        searched=state.searched + tracked.searched,
    )


def finished(state: SlamState, params: SlamParams) -> SlamState:
    """``state`` with the loop constraints still waiting for a solve taken in (the final
    optimisation at the end of a run): the graph solved, the map re-rendered, the pose on
    the newest node. ``state`` itself when nothing waits."""
    if state.graph.pending_loops == 0:
        return state
    graph = solved(state.graph, params.graph)
    last_node = graph.node_local[-1]
    T_map_local = frozen(compose(graph.node_map[-1], inverse(last_node)))
    canvas = _painted_map(state.submaps, graph)
    return replace(
        state,
        pose=frozen(compose(T_map_local, state.local_pose)),
        map_base=canvas.clamped(params.submaps.mapping.clamp_logodds),
        map_drawn=graph.node_map,
        map_pending=(),
        map_canvas=canvas,
        T_map_local=T_map_local,
        graph=graph,
        params=params,
    )
