"""ROS bags as replayable laser logs: a ROS 1 ``.bag``, a ROS 2 bag directory or an ``.mcap``
file, read with ``rosbags`` (pure Python, no ROS needed), becomes a ``CarmenLog`` with each
scan's own beam geometry.

``read_bag`` is the shell (it opens the bag and turns each message into a plain record);
``bag_log`` the pure conversion of the records.

Sources (``protocol.run.BagTopics``; an empty field is found):
- Scans: the ``sensor_msgs/msg/LaserScan`` topic (the bag's only one when not given), each
  stamped by its header and with its own angle_min, angle_increment, beam count and
  range_min/range_max (a laser may interleave scans of different start angles and beam
  counts). A finite reading in [range_min, range_max] is a return; one above range_max, or
  +inf, is no return (REP 117; SICK scanners log 81.83 or 81.91 m at a range_max of 80 m):
  kept as logged, the replay clips it to range_max. NaN, -inf or a reading below range_min is
  an error.
- Odometry: a ``nav_msgs/msg/Odometry`` topic (header stamp, pose.pose; base frame its
  child_frame_id), the bag's only one when neither a topic nor frames are given; otherwise
  the ``/tf`` transforms from the odometry frame to the base frame (one parent-child edge;
  REP 105's ``odom`` and ``base_link`` when not given). Poses are projected onto the plane
  (x, y, yaw). Samples sharing a stamp: the first is kept.
- Mounting: T_base_laser from ``/tf_static``, composed from the scans' frame up to the base
  frame; each step must be level (roll and pitch within ``BagParams.level_tolerance_rad``).
  Identity when ``/tf_static`` holds no such chain (the note says so).

The odometry at a scan: linear interpolation between the two odometry samples whose stamps
bracket the scan's header stamp (x and y linearly, the heading along the shorter arc); a scan
stamped outside the odometry's first..last stamp is an error. The robot the replay plays is
the laser: ``odom_poses`` = ``laser_poses`` = T_odom_laser = T_odom_base * T_base_laser, and
the ODOM stream (``odom_stream``) the odometry samples in the same way.

Errors: ``BagError`` (a ``CarmenError``), one line: ``<file>: <topic> message <i>:
<problem>``, ``i`` counted from 0 on its topic in the bag's order. An unreadable bag or a
missing topic always stops; with ``on_error="skip"`` a bad scan or odometry message is
skipped instead, counted in ``skipped_lines``, the first ``max_reported_errors`` kept in
``errors``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.typesys import Stores, get_typestore

from protocol.messages import MAX_BEAMS
from protocol.params import Params, at_least, positive
from protocol.run import BagTopics
from protocol.se2 import compose, wrap
from worldsim.carmen import CarmenError, CarmenLog

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
IDENTITY = np.zeros(3)


class BagError(CarmenError):
    """A bag that cannot be replayed as it stands; the message is one line."""


@dataclass(frozen=True)
class BagParams(Params):
    default_odom_frame: str = "odom"  # REP 105: the odometry frame on /tf
    default_base_frame: str = "base_link"  # REP 105: the robot's frame
    level_tolerance_rad: float = positive(0.01)  # a mounting tilted more is not a planar laser
    max_reported_errors: int = at_least(5, 0)  # skipped-message texts kept in CarmenLog.errors


@dataclass(frozen=True)
class ScanRecord:
    """One LaserScan message: ``ranges`` float32 m as logged, angles rad, stamp s."""

    index: int
    stamp_s: float
    frame: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray


@dataclass(frozen=True)
class PoseRecord:
    """A stamped 3D pose (position m, quaternion x y z w) of ``child`` in ``parent``: one
    odometry message, or one transform of a /tf or /tf_static message."""

    index: int
    stamp_s: float
    parent: str
    child: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


@dataclass(frozen=True)
class BagRecords:
    """What a bag holds for a replay, as plain records; ``odom_source`` names where the
    odometry came from (a topic, or /tf with its frames), ``base_frame`` the robot's frame."""

    source: str
    scan_topic: str
    scans: tuple[ScanRecord, ...]
    odom_source: str
    base_frame: str
    odometry: tuple[PoseRecord, ...]
    static: tuple[PoseRecord, ...]


# ---------------------------------------------------------------- the shell


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` names a ROS bag (by suffix, or a directory with metadata.yaml)."""
    path = Path(path)
    return path.suffix in BAG_SUFFIXES or (path.is_dir() and (path / "metadata.yaml").is_file())


def read_bag(
    path: str | Path,
    topics: BagTopics = BagTopics(),
    *,
    on_error: str = "fail",
    params: BagParams = BagParams(),
) -> tuple[CarmenLog, str]:
    """The scans and odometry of the bag at ``path`` (``bag_log``), and a one-line note of the
    topics and the mounting used."""
    path = Path(path)
    if on_error not in ("fail", "skip"):
        raise ValueError(f"on_error must be 'fail' or 'skip', got {on_error!r}")
    errors = _Errors(str(path), on_error, params.max_reported_errors)
    try:
        # bags without message definitions (older ROS 2 ones) are read with ROS 2's stock types
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            available = {c.topic: c.msgtype for c in reader.connections}
            scan_topic, odom_source, odom_topic, frames = choose_sources(str(path), available, topics, params)
            wanted = [c for c in reader.connections if c.topic in {scan_topic, odom_topic, TF_STATIC_TOPIC}]
            scans, odometry, static = [], [], []
            counts = dict.fromkeys(available, 0)
            for connection, _, raw in reader.messages(connections=wanted):
                index = counts[connection.topic]
                counts[connection.topic] += 1
                try:
                    message = reader.deserialize(raw, connection.msgtype)
                except AnyReaderError as exc:
                    errors.bad(connection.topic, index, f"cannot decode: {' '.join(str(exc).split())}")
                    continue
                if connection.topic == scan_topic:
                    scans.append(_scan_record(index, message))
                elif connection.topic == TF_STATIC_TOPIC:
                    static += _transform_records(index, message)
                elif odom_topic == TF_TOPIC:
                    odometry += [
                        p for p in _transform_records(index, message) if (p.parent, p.child) == frames
                    ]
                else:
                    odometry.append(_odometry_record(index, message))
    except (AnyReaderError, Reader1Error, Reader2Error, OSError, EOFError, struct.error) as exc:
        raise BagError(
            f"{path}: cannot read the bag: {' '.join(str(exc).split()) or type(exc).__name__}"
        ) from None
    base_frame = frames[1] if odom_topic == TF_TOPIC else (odometry[0].child if odometry else "")
    records = BagRecords(
        source=str(path),
        scan_topic=scan_topic,
        scans=tuple(scans),
        odom_source=odom_source,
        base_frame=base_frame or params.default_base_frame,
        odometry=tuple(odometry),
        static=tuple(static),
    )
    return bag_log(records, errors, params)


def _stamp_s(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _scan_record(index: int, m) -> ScanRecord:
    return ScanRecord(
        index=index,
        stamp_s=_stamp_s(m.header),
        frame=m.header.frame_id,
        angle_min=float(m.angle_min),
        angle_increment=float(m.angle_increment),
        range_min=float(m.range_min),
        range_max=float(m.range_max),
        ranges=np.asarray(m.ranges, np.float32),
    )


def _odometry_record(index: int, m) -> PoseRecord:
    p, q = m.pose.pose.position, m.pose.pose.orientation
    return PoseRecord(
        index, _stamp_s(m.header), m.header.frame_id, m.child_frame_id, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)
    )


def _transform_records(index: int, m) -> list[PoseRecord]:
    records = []
    for t in m.transforms:
        p, q = t.transform.translation, t.transform.rotation
        records.append(
            PoseRecord(
                index,
                _stamp_s(t.header),
                t.header.frame_id,
                t.child_frame_id,
                (p.x, p.y, p.z),
                (q.x, q.y, q.z, q.w),
            )
        )
    return records


# ---------------------------------------------------------------- the pure core


class _Errors:
    """A bad message stops the read (``fail``) or is counted and its text kept (``skip``)."""

    def __init__(self, source: str, on_error: str, max_reported: int):
        self.source, self.on_error, self.max_reported = source, on_error, max_reported
        self.skipped, self.texts = 0, []

    def bad(self, topic: str, index: int, problem: str) -> None:
        text = f"{self.source}: {topic} message {index}: {problem}"
        if self.on_error == "fail":
            raise BagError(text)
        self.skipped += 1
        if len(self.texts) < self.max_reported:
            self.texts.append(text)


def choose_sources(
    source: str, available: dict[str, str], topics: BagTopics, params: BagParams
) -> tuple[str, str, str, tuple[str, str]]:
    """(scan topic, how the odometry is named, odometry topic, (odometry frame, base frame)) of
    a bag whose topics are ``available`` {topic: message type}; raises ``BagError`` for a topic
    that is missing, of the wrong type, or not the only one of its type."""

    def pick(given: str, msgtype: str, what: str) -> str | None:
        if given:
            if given not in available:
                raise BagError(f"{source}: no topic {given} ({what}); the bag has {_listed(available)}")
            if available[given] != msgtype:
                raise BagError(f"{source}: topic {given} is {available[given]}, not {msgtype}")
            return given
        found = sorted(t for t, m in available.items() if m == msgtype)
        if len(found) > 1:
            raise BagError(
                f"{source}: {len(found)} {msgtype} topics ({', '.join(found)}): choose one for {what}"
            )
        return found[0] if found else None

    scan_topic = pick(topics.scan_topic, SCAN_TYPE, "--scan-topic")
    if scan_topic is None:
        raise BagError(f"{source}: no {SCAN_TYPE} topic; the bag has {_listed(available)}")
    frames = (topics.odom_frame or params.default_odom_frame, topics.base_frame or params.default_base_frame)
    odom_topic = None
    if not (topics.odom_frame or topics.base_frame):
        odom_topic = pick(topics.odom_topic, ODOMETRY_TYPE, "--odom-topic")
    if odom_topic is not None:
        return scan_topic, odom_topic, odom_topic, frames
    if available.get(TF_TOPIC) != TF_TYPE:
        problem = (
            f"no {TF_TOPIC} ({TF_TYPE}) for the odometry {frames[0]} -> {frames[1]}"
            if topics.odom_frame or topics.base_frame
            else f"no odometry: no {ODOMETRY_TYPE} topic and no {TF_TOPIC}"
        )
        raise BagError(f"{source}: {problem}; the bag has {_listed(available)}")
    return scan_topic, f"{TF_TOPIC} {frames[0]} -> {frames[1]}", TF_TOPIC, frames


def _listed(available: dict[str, str]) -> str:
    return ", ".join(f"{t} ({m})" for t, m in sorted(available.items())) or "no topics"


def planar(record: PoseRecord) -> tuple[np.ndarray, float] | str:
    """(x m, y m, yaw rad) of a 3D pose projected onto the plane, and its tilt (rad: the angle
    between its z axis and its parent's), or what is wrong with it."""
    values = (*record.position, *record.quaternion)
    if not all(map(math.isfinite, values)):
        return f"pose not finite: position {record.position}, orientation {record.quaternion}"
    qx, qy, qz, qw = record.quaternion
    norm2 = qx * qx + qy * qy + qz * qz + qw * qw
    if norm2 < 0.25:
        return f"orientation {record.quaternion} is not a rotation (norm {math.sqrt(norm2):.3g})"
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
    tilt = math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (qx * qx + qy * qy) / norm2)))
    return np.array([record.position[0], record.position[1], yaw]), tilt


def scan_problem(scan: ScanRecord) -> str | None:
    """What makes a LaserScan unusable, or None (see the module docstring)."""
    n = len(scan.ranges)
    geometry = (scan.stamp_s, scan.angle_min, scan.angle_increment, scan.range_min, scan.range_max)
    if not all(map(math.isfinite, geometry)):
        return f"stamp or geometry not finite: {geometry}"
    if not 1 <= n <= MAX_BEAMS:
        return f"{n} beams, outside 1..{MAX_BEAMS}"
    if not (
        scan.angle_increment != 0.0
        and abs(scan.angle_min) <= 2 * math.pi
        and abs(scan.angle_increment) * (n - 1) <= 2 * math.pi + 1e-6
    ):
        return f"bad geometry: angle_min {scan.angle_min}, angle_increment {scan.angle_increment}, {n} beams"
    if not 0.0 <= scan.range_min < scan.range_max:
        return f"bad limits: range_min {scan.range_min}, range_max {scan.range_max}"
    bad = np.nonzero(np.isnan(scan.ranges) | (scan.ranges < scan.range_min))[0]
    if len(bad):
        b = int(bad[0])
        return (
            f"range {scan.ranges[b]:.6g} at beam {b} outside the message's limits "
            f"[{scan.range_min:.6g}, {scan.range_max:.6g}] ({len(bad)} such beams)"
        )
    return None


def odometry_at(t_s: np.ndarray, odom_t_s: np.ndarray, odom_poses: np.ndarray) -> np.ndarray:
    """Odometry poses [len(t_s), 3] at times ``t_s`` (s, inside ``odom_t_s``' first..last,
    strictly increasing [m]): linear between the bracketing samples, the heading along the
    shorter arc."""
    j = np.clip(np.searchsorted(odom_t_s, t_s, side="right"), 1, max(len(odom_t_s) - 1, 1))
    if len(odom_t_s) == 1:
        return np.repeat(odom_poses, len(t_s), axis=0)
    a, b = odom_poses[j - 1], odom_poses[j]
    f = ((t_s - odom_t_s[j - 1]) / (odom_t_s[j] - odom_t_s[j - 1]))[:, None]
    xy = a[:, :2] + f * (b[:, :2] - a[:, :2])
    theta = wrap(a[:, 2] + f[:, 0] * wrap(b[:, 2] - a[:, 2]))
    return np.column_stack([xy, theta])


def mounting(static: tuple[PoseRecord, ...], laser_frame: str, base_frame: str, params: BagParams):
    """(T_base_laser (x, y, yaw), how it was found) from the /tf_static records, or a problem
    text; identity when the laser frame is the base frame or no chain leads to it."""
    parent_of = {}
    for record in static:
        parent_of.setdefault(record.child, record)
    T_base_laser, frame, chain = IDENTITY, laser_frame, [laser_frame]
    while frame != base_frame:
        record = parent_of.get(frame)
        if record is None or record.parent in chain:
            return (
                IDENTITY,
                f"laser mounting identity (no {TF_STATIC_TOPIC} chain {base_frame} -> {laser_frame})",
            )
        pose = planar(record)
        if isinstance(pose, str):
            return f"{record.parent} -> {record.child}: {pose}"
        if pose[1] > params.level_tolerance_rad:
            tilt_deg = math.degrees(pose[1])
            return f"{record.parent} -> {record.child} tilted {tilt_deg:.2f} deg: not a planar laser"
        T_base_laser, frame = compose(pose[0], T_base_laser), record.parent
        chain.append(frame)
    if len(chain) == 1:
        return IDENTITY, f"laser frame {laser_frame} is the base frame"
    x, y, yaw = T_base_laser
    return (
        T_base_laser,
        f"laser mounting {' -> '.join(reversed(chain))} from {TF_STATIC_TOPIC}: "
        f"({x:.3f} m, {y:.3f} m, {math.degrees(yaw):.2f} deg)",
    )


def bag_log(records: BagRecords, errors: _Errors, params: BagParams = BagParams()) -> tuple[CarmenLog, str]:
    """The ``CarmenLog`` of a bag's records (see the module docstring), and a one-line note."""
    source, scan_topic = records.source, records.scan_topic
    odom_t, odom_poses, odom_index = [], [], []
    for record in records.odometry:
        pose = planar(record)
        if isinstance(pose, str):
            errors.bad(records.odom_source, record.index, pose)
        else:
            odom_t.append(record.stamp_s)
            odom_poses.append(pose[0])
            odom_index.append(record.index)
    if not odom_t:
        raise BagError(f"{source}: no odometry on {records.odom_source}")
    order = np.argsort(np.array(odom_t), kind="stable")
    odom_t_s, first = np.unique(np.array(odom_t)[order], return_index=True)
    odom_poses = np.array(odom_poses)[order][first]

    if not records.scans:
        raise BagError(f"{source}: no messages on {scan_topic}")
    laser_frame = records.scans[0].frame
    found = mounting(records.static, laser_frame, records.base_frame, params)
    if isinstance(found, str):
        raise BagError(f"{source}: {TF_STATIC_TOPIC}: {found}")
    T_base_laser, mount_note = found
    kept: list[ScanRecord] = []
    for scan in sorted(records.scans, key=lambda s: s.stamp_s):
        problem = scan_problem(scan)
        if problem is None and scan.frame != laser_frame:
            problem = f"frame {scan.frame!r}, not the first scan's {laser_frame!r}"
        if problem is None and not odom_t_s[0] <= scan.stamp_s <= odom_t_s[-1]:
            problem = (
                f"stamp {scan.stamp_s:.6f} s outside the odometry's {odom_t_s[0]:.6f}..{odom_t_s[-1]:.6f} s "
                f"on {records.odom_source}"
            )
        if problem is None and kept and scan.stamp_s == kept[-1].stamp_s:
            problem = f"stamp {scan.stamp_s:.6f} s repeats message {kept[-1].index}'s"
        if problem is None:
            kept.append(scan)
        else:
            errors.bad(scan_topic, scan.index, problem)
    if not kept:
        raise BagError(f"{source}: no usable scans on {scan_topic}")

    t_s = np.array([s.stamp_s for s in kept])
    beam_count = np.array([len(s.ranges) for s in kept], np.int64)
    ranges = np.full((len(kept), int(beam_count.max())), np.nan, np.float32)
    for i, s in enumerate(kept):
        ranges[i, : len(s.ranges)] = s.ranges
    T_odom_laser = compose(odometry_at(t_s, odom_t_s, odom_poses), T_base_laser)
    m = len(odom_t_s)
    log = CarmenLog(
        source=source,
        scan_message=f"{SCAN_TYPE} on {scan_topic}",
        t_s=t_s,
        time_source="header_stamp",
        retimed_scans=0,
        ranges=ranges,
        beam_count=beam_count,
        angle_min=np.array([s.angle_min for s in kept]),
        angle_increment=np.array([s.angle_increment for s in kept]),
        range_max=np.array([s.range_max for s in kept]),
        laser_poses=T_odom_laser.copy(),
        odom_poses=T_odom_laser,
        odom_t_s=odom_t_s,
        odom_stream=compose(odom_poses, T_base_laser).reshape(m, 3),
        odom_twist=np.zeros((m, 2)),
        odom_scan_index=np.searchsorted(t_s, odom_t_s, side="left"),
        params=(),
        skipped_lines=errors.skipped,
        errors=tuple(errors.texts),
    )
    note = (
        f"scans {scan_topic} ({len(kept)}), odometry {records.odom_source} ({m} samples, "
        f"interpolated at the scan stamps), {mount_note}"
    )
    return log, note
